"""The uncertain actuator model G(Delta) (paper Section II) and the linear controller every design produces."""

from afm.model.actuator import ActuatorFile, default_actuator_path, load_actuator, parse_actuator
from afm.model.controller import Controller, closed_loop
from afm.model.grid import box_corners, find_in, model_grid, nominal_model, sample_box
from afm.model.plant import ModelSet, PlantModel, actuator_model

__all__ = [
    "ActuatorFile",
    "Controller",
    "ModelSet",
    "PlantModel",
    "actuator_model",
    "box_corners",
    "closed_loop",
    "default_actuator_path",
    "find_in",
    "load_actuator",
    "model_grid",
    "nominal_model",
    "parse_actuator",
    "sample_box",
]
