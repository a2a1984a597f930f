"""Property-based fuzzing of every file and body a user can hand the product.

Each parser must either return a valid object or raise its domain error with
a message; never another exception, never a silently wrong object.
"""

from __future__ import annotations

import copy
import json

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from afm.design import default_design_path, load_preset, parse_design, parse_spec
from afm.errors import AFMError
from afm.model import default_actuator_path, parse_actuator
from afm.plans import load_plan, parse_plan
from afm.simulation.config import default_sim_path, parse_sim_config
from afm_shared.schemas import SweepRequest
from afm_shared.sweep_csv import SweepCSVError, read_sweep_csv

FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# JSON values of every kind, including the awkward numbers a JSON file can hold
scalars = st.one_of(
    st.none(), st.booleans(), st.integers(-(10**12), 10**12),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12),
    st.sampled_from([0, -0.0, 1e-300, 1e300, -1, 0.5, "nominal", "worst", "real", "pair", ""]),
)  # fmt: skip
json_values = st.recursive(
    scalars, lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c, max_size=4), max_leaves=12
)


def _paths(doc, prefix=()):
    """Every (path, value) of a JSON document, to mutate one place at a time."""
    yield prefix, doc
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from _paths(v, (*prefix, i))


def _mutate(doc, path, value):
    d = copy.deepcopy(doc)
    if not path:
        return value
    node = d
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    return d


def mutations(base: dict):
    paths = [p for p, _ in _paths(base)]
    return st.tuples(st.sampled_from(paths), json_values).map(lambda pv: _mutate(base, *pv))


SPEC = load_preset("paper").model_dump(mode="json")
ACTUATOR = json.loads(default_actuator_path().read_text())
PROTOCOL = load_plan("protocol-iii").model_dump(mode="json")
SIM = json.loads(default_sim_path().read_text())


@FUZZ
@given(mutations(SPEC))
def test_design_spec(doc):
    try:
        spec = parse_spec(doc)
    except AFMError as exc:
        assert str(exc)
        return
    # accepted: it must be a spec whose fixed poles are all in the open left half plane
    for c in (spec.c1, spec.c2):
        for b in c.blocks:
            for p in b.poles:
                if isinstance(p, float):
                    assert p < 0


@FUZZ
@given(mutations(ACTUATOR))
def test_actuator_model_file(doc):
    try:
        act = parse_actuator(doc)
    except AFMError as exc:
        assert str(exc)
        return
    assert abs(sum(m.participation for m in act.modes) - 1.0) < 1e-6


@FUZZ
@given(mutations(PROTOCOL))
def test_protocol_definition(doc):
    try:
        p = parse_plan(doc)
    except AFMError as exc:
        assert str(exc)
        return
    names = {ph.name for ph in p.phases}
    assert p.start in names and all(e.next in names | {"end"} for ph in p.phases for e in ph.exits)


@FUZZ
@given(mutations(SIM))
def test_simulation_settings(doc):
    try:
        cfg = parse_sim_config(doc)
    except AFMError as exc:
        assert str(exc)
        return
    assert cfg.sample_rate_hz >= 5000


@FUZZ
@given(
    st.dictionaries(
        st.sampled_from(["omega_rad_s", "amplitude_m", "cycles", "center_m", "detrend", "x"]), scalars, max_size=6
    )
)
def test_sweep_parameters(body):
    try:
        req = SweepRequest.model_validate(body)
    except ValidationError as exc:
        assert exc.errors()
        return
    assert req.omega_rad_s > 0 and 0 < req.amplitude_m <= 1.5e-6 and req.cycles >= 1


@FUZZ
@given(
    st.text(max_size=400)
    | st.lists(st.text(alphabet="0123456789.,-e#: approachretractcyle\n", max_size=40), max_size=20).map("\n".join)
)
def test_uploaded_sweep_csv(text):
    header = "time_s,z_ref_m,z_m,delta_f_hz,delta_f_detrended_hz,u_v,branch,cycle\n"
    for candidate in (text, header + text):
        try:
            _, cols = read_sweep_csv(candidate)
        except SweepCSVError as exc:
            assert str(exc)
            continue
        assert set(cols) >= {"time_s", "branch", "cycle"}


DESIGN = json.loads(default_design_path().read_text())


@settings(max_examples=60, deadline=None)
@given(st.sampled_from(["c1", "c2", "models", "compensators", "force_pid", "spec", "actuator"]), json_values)
def test_uploaded_design_file(key, value):
    doc = dict(DESIGN)
    doc[key] = value
    try:
        parse_design(doc)
    except AFMError as exc:
        assert str(exc)


@pytest.mark.parametrize("bad", ["", "{", "[]", "null", '{"format": 3}', "\x00\xff"])
def test_unreadable_documents_are_refused_by_every_parser(bad):
    for parser in (parse_spec, parse_actuator, parse_plan, parse_sim_config, parse_design):
        try:
            raw = json.loads(bad)
        except (ValueError, UnicodeDecodeError):
            continue
        with pytest.raises(AFMError):
            parser(raw)
