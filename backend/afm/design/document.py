"""Reading and writing design documents, and turning them back into objects."""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

import numpy as np

from afm.documents import read_json, validate_document
from afm.errors import DesignFileError
from afm.model.controller import Controller
from afm.model.plant import ModelSet, PlantModel
from afm.synthesis.compensator import Compensator
from afm_shared.schemas import ControllerDoc, DesignDocument, GridModelDoc


def default_design_path() -> Path:
    """The paper preset's design, shipped so that start-up never waits for a synthesis."""
    return Path(str(resources.files("afm") / "data" / "designs" / "paper.json"))


def dumps_design(doc: DesignDocument, *, compact: bool = False) -> str:
    """The document as JSON: indented for a file, or ``compact`` (one line, no spaces: an upload carries it)."""
    if compact:
        return json.dumps(doc.model_dump(mode="json"), allow_nan=False, separators=(",", ":"))
    return json.dumps(doc.model_dump(mode="json"), indent=1, allow_nan=False) + "\n"


def save_design(doc: DesignDocument, path: str | Path) -> None:
    Path(path).write_text(dumps_design(doc))


def load_design(path: str | Path | None = None) -> DesignDocument:
    """Read and validate a design document (default: the bundled paper design).

    Raises
    ------
    DesignFileError
        Missing file, invalid JSON, or a document of the wrong shape; the
        message names the offending field.
    """
    p = Path(path) if path is not None else default_design_path()
    return parse_design(read_json(p, "design file", DesignFileError), str(p))


def parse_design(raw: object, source: str = "design") -> DesignDocument:
    return validate_document(raw, DesignDocument, DesignFileError, source, "a design document")


def controller_from_doc(doc: ControllerDoc) -> Controller:
    """The controller of a document, with its observer form (``Bcu``) when it has one."""
    mats = (np.array(getattr(doc, k), dtype=float) for k in ("Ac", "Bcy", "Bcr", "Cc", "Dcy", "Dcr"))
    bcu = None if doc.Bcu is None else np.array(doc.Bcu, dtype=float)
    return Controller(*mats, name=doc.name, Bcu=bcu)


def model_from_doc(doc: GridModelDoc) -> PlantModel:
    return PlantModel(
        np.array(doc.A),
        np.array(doc.B),
        np.array(doc.C),
        doc.fundamental_hz,
        doc.static_gain_m_per_v,
        doc.delay_s,
        doc.actuator,
        doc.index,
    )


def models_from_doc(doc: DesignDocument) -> ModelSet:
    return ModelSet.of([model_from_doc(m) for m in doc.models])


def compensators_from_doc(doc: DesignDocument) -> dict[str, Compensator]:
    """Compensators by the controller they drive: ``{"c2": Cp1, "c1": Cp2}``."""
    return {c.drives: Compensator(c.name, c.drives, c.ky, c.ki, tuple(c.poles)) for c in doc.compensators}
