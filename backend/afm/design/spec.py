"""Loading design specs: bundled presets and user files, validated."""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

from afm.documents import read_json, validate_document
from afm.errors import SpecError
from afm_shared.schemas import DesignSpec
from afm_shared.schemas.actuator import ActuatorFile


def preset_names() -> list[str]:
    """Names of the bundled presets (``paper``)."""
    folder = resources.files("afm") / "data" / "presets"
    return sorted(p.name.removesuffix(".json") for p in folder.iterdir() if p.name.endswith(".json"))


def load_preset(name: str) -> DesignSpec:
    """The bundled spec called ``name``."""
    if name not in preset_names():
        raise SpecError(f"unknown preset {name!r}; available: {', '.join(preset_names())}")
    raw = json.loads((resources.files("afm") / "data" / "presets" / f"{name}.json").read_text())
    return parse_spec(raw, f"preset {name}")


def load_spec(path: str | Path) -> DesignSpec:
    """Read and validate a user's design spec (JSON)."""
    p = Path(path)
    spec = parse_spec(read_json(p, "spec file", SpecError), str(p))
    if spec.actuator_file is not None and not Path(spec.actuator_file).is_absolute():
        # a model file named by a spec file is found beside it, wherever the command runs
        spec = spec.model_copy(update={"actuator_file": str(p.parent / spec.actuator_file)})
    return spec


def on_actuator_file(spec: DesignSpec, path: str | Path) -> DesignSpec:
    """``spec`` designing on the actuator model file ``path`` instead of its own model.

    The way from an identified stage to its controllers (``afm identify``
    writes the file, ``afm design --actuator FILE`` designs on it); the file
    is validated here, so a bad one is refused before any synthesis. Both
    controllers take the file's nominal model (chosen as the paper chose its
    own: the stiffest stage, the softest gain, the longest delay of the box),
    the rest of the spec (specifications, searches, compensators) is kept.

    Raises
    ------
    ModelFileError
        The file is missing, not JSON, or not a consistent ``afm-actuator/1``
        model; the message names the offending field.
    """
    from afm.model.actuator import load_actuator

    model = load_actuator(path)
    return spec.designing_on(actuator_file=str(path), model_name=model.name)


def on_actuator_model(spec: DesignSpec, model: ActuatorFile) -> DesignSpec:
    """``spec`` designing on ``model``, carried inline: what a client sends the service (it reads no file).

    As :func:`on_actuator_file`: both controllers on the model's own nominal, the rest of the spec kept.
    """
    return spec.designing_on(actuator_model=model.model_dump(mode="json"))


def parse_spec(raw: object, source: str = "spec") -> DesignSpec:
    """Validate an already-parsed spec; every problem names its field."""
    return validate_document(raw, DesignSpec, SpecError, source, "a design spec")
