"""The design document carries its actuator typed: read as attributes, validated as a model file is."""

from __future__ import annotations

import json

import pytest

from afm.design import default_design_path, dumps_design, load_design, parse_design
from afm.errors import DesignFileError
from afm_shared.schemas import ActuatorFile


def test_the_actuator_of_a_design_is_typed_and_the_shipped_file_round_trips():
    doc = load_design()
    assert isinstance(doc.actuator, ActuatorFile)
    assert doc.actuator.limits.fine_travel_m == 1.5e-6 and doc.actuator.fundamental_range_hz[0] > 0
    # typed, the document still writes the bytes it was read from
    assert dumps_design(doc) == default_design_path().read_text()


@pytest.mark.parametrize(
    ("path", "value", "named"),
    [
        (("limits", "u_min_v"), 200.0, "u_min_v must be below u_max_v"),
        (("limits", "fine_travel_m"), None, "actuator.limits.fine_travel_m"),
        (("static_gain_m_per_v", "max"), 0.5, "implausible"),
        (("colour",), "red", "actuator.colour"),
    ],
)
def test_a_design_whose_actuator_is_wrong_is_refused_naming_the_field(path, value, named):
    raw = json.loads(default_design_path().read_text())
    target = raw["actuator"]
    for key in path[:-1]:
        target = target[key]
    if value is None:
        del target[path[-1]]
    else:
        target[path[-1]] = value
    with pytest.raises(DesignFileError, match=named):
        parse_design(raw, "test design")
