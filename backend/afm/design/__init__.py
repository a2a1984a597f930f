"""Design documents: spec in, synthesis, analysis, JSON out; the hybrid controller as objects."""

from afm.design.build import run_design
from afm.design.document import (
    compensators_from_doc,
    controller_from_doc,
    default_design_path,
    dumps_design,
    load_design,
    model_from_doc,
    models_from_doc,
    parse_design,
    save_design,
)
from afm.design.hybrid import HybridController
from afm.design.spec import load_preset, load_spec, parse_spec, preset_names

__all__ = [
    "HybridController",
    "compensators_from_doc",
    "controller_from_doc",
    "default_design_path",
    "dumps_design",
    "load_design",
    "load_preset",
    "load_spec",
    "model_from_doc",
    "models_from_doc",
    "parse_design",
    "parse_spec",
    "preset_names",
    "run_design",
    "save_design",
]
