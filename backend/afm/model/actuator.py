"""The actuator model file (format ``afm-actuator/1``) and its validation.

One JSON file holds everything physical about the Z actuator: the
fundamental frequency of each actuator of the batch (uncertainty Delta(1)),
the modal shape shared by all of them (frequency ratios, damping,
participation), the ranges of static gain (Delta(2)) and measurement delay
(Delta(3)), the nominal model and the hard limits. Users replace the bundled
reconstruction with their own identified actuator; everything is validated
on load and every problem is named. The schema is shared with the design
document, which carries the model its grid was built from
(:mod:`afm_shared.schemas.actuator`); this module reads the files.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from afm.documents import read_json, validate_document
from afm.errors import ModelFileError
from afm_shared.schemas.actuator import (
    ACTUATOR_FORMAT,
    ActuatorEntry,
    ActuatorFile,
    Limits,
    Mode,
    Nominal,
    Range,
)

__all__ = [
    "ACTUATOR_FORMAT",
    "ActuatorEntry",
    "ActuatorFile",
    "Limits",
    "Mode",
    "Nominal",
    "Range",
    "actuator_names",
    "default_actuator_path",
    "load_actuator",
    "load_named_actuator",
    "parse_actuator",
]


def default_actuator_path() -> Path:
    """Path of the bundled SLC-1720 reconstruction."""
    return Path(str(resources.files("afm") / "data" / "actuators" / "slc1720.json"))


def actuator_names() -> list[str]:
    """Names of the models the tool ships (``slc1720``): what a spec's ``actuator_name`` may say."""
    folder = resources.files("afm") / "data" / "actuators"
    return sorted(p.name.removesuffix(".json") for p in folder.iterdir() if p.name.endswith(".json"))


def load_named_actuator(name: str) -> ActuatorFile:
    """A shipped model by name (see :func:`actuator_names`); only those files are ever read."""
    if name not in actuator_names():
        raise ModelFileError(f"unknown actuator model {name!r}; available: {', '.join(actuator_names())}")
    return load_actuator(Path(str(resources.files("afm") / "data" / "actuators" / f"{name}.json")))


def load_actuator(path: str | Path | None = None) -> ActuatorFile:
    """Read and validate an actuator model file.

    Parameters
    ----------
    path : str or Path, optional
        An ``afm-actuator/1`` JSON file. Default: the bundled reconstruction
        of the paper's SLC-1720 actuators.

    Returns
    -------
    ActuatorFile

    Raises
    ------
    ModelFileError
        The file is missing, not JSON, or inconsistent; the message names the
        offending field.
    """
    p = Path(path) if path is not None else default_actuator_path()
    return parse_actuator(read_json(p, "actuator model file", ModelFileError), source=str(p))


def parse_actuator(raw: object, source: str = "<data>") -> ActuatorFile:
    """Validate an already-parsed actuator document (see :func:`load_actuator`)."""
    return validate_document(raw, ActuatorFile, ModelFileError, source, "an actuator model file")
