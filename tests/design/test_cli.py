"""The CLI from a user's point of view: real processes, real files."""

import json
import math
import re
import subprocess
import sys

import numpy as np
import pytest

from afm.design import default_design_path, load_design, load_preset, run_design
from afm.design.document import dumps_design
from afm.design.spec import on_actuator_file
from afm.model.actuator import default_actuator_path
from afm_shared.schemas import DesignSpec
from tests.service.conftest import small_spec

REL = 1e-5
_NUMBER = re.compile(r"[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?")
REL_HINF = 1e-3
REL_HINF_ANALYSIS = 1e-2
FAR_POLE_RAD_S = 1e7
#: the realisation of a controller without a fixed state basis: compared by its frequency response
_REALISATION = ("Ac", "Bcy", "Bcr", "Cc", "Dcy", "Dcr", "Bcu")


def _close(a, b, path):
    # the H-infinity baseline's realisation is badly conditioned (poles from 2e5 to 4.5e8 rad/s, cond(A) ~ 1e14):
    # what is computed from it (closed-loop poles, step metrics on marginal models) moves by up to ~3e-3 with the
    # state basis the solver picks; its own figures (and its summary line) are held to 1e-2
    hinf = path.startswith("hinf") or (isinstance(a, str) and a.startswith("hinf:"))
    rel = REL_HINF_ANALYSIS if hinf else REL
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), f"{path}: keys differ"
        for k in a:
            if path == "hinf" and k in _REALISATION:
                continue
            _close(a[k], b[k], f"{path}.{k}" if path else k)
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), f"{path}: lengths differ"
        if path.endswith("poles") and a and isinstance(a[0], list):  # a set of poles: any order
            pa, pb = (np.array([complex(*p) for p in x]) for x in (a, b))
            # poles beyond 1e7 rad/s (200x the sample rate; the baseline has a cluster near 1e9) are numerically
            # ill-determined and play no part in a loop sampled at 50 kHz
            for p in pa[np.abs(pa) < FAR_POLE_RAD_S]:
                assert np.min(np.abs(pb - p)) <= rel * max(abs(p), 1.0), f"{path}: pole {p} not found"
            return
        for i, (x, y) in enumerate(zip(a, b)):
            _close(x, y, f"{path}[{i}]")
    elif isinstance(a, str) and isinstance(b, str) and a != b:
        # a report line: the same words, its numbers equal to their last printed digit
        na, nb = _NUMBER.findall(a), _NUMBER.findall(b)
        assert _NUMBER.sub("#", a) == _NUMBER.sub("#", b) and len(na) == len(nb), f"{path}: {a!r} != {b!r}"
        for x, y in zip(na, nb):
            digit = 10.0 ** -len(x.split(".")[1].split("e")[0]) if "." in x else 1.0
            assert abs(float(x) - float(y)) <= digit + rel * abs(float(x)), f"{path}: {a!r} != {b!r}"
    elif isinstance(a, float) or isinstance(b, float):
        assert math.isclose(a, b, rel_tol=rel, abs_tol=1e-12), f"{path}: {a} != {b}"
    else:
        assert a == b, f"{path}: {a!r} != {b!r}"


def _frequency_response(c: dict, w: np.ndarray) -> np.ndarray:
    A = np.array(c["Ac"])
    B = np.column_stack([np.ravel(c["Bcy"]), np.ravel(c["Bcr"])])
    C, D = np.atleast_2d(c["Cc"]), np.array([[np.ravel(c["Dcy"])[0], np.ravel(c["Dcr"])[0]]])
    eye = np.eye(A.shape[0])
    return np.array([C @ np.linalg.solve(1j * wi * eye - A, B) + D for wi in w])


def assert_same_design(fresh: dict, shipped: dict) -> None:
    """Two design documents are the same design (see the test below for what may differ)."""
    _close(fresh, shipped, "")
    # up to the Nyquist frequency of the 50 kHz loop (1.6e5 rad/s): beyond, the badly conditioned realisation's
    # response depends on its basis at the percent level (1.8 % at 1e6 rad/s), and no implemented loop sees it
    w = np.logspace(0, 5, 51)
    h_fresh, h_shipped = _frequency_response(fresh["hinf"], w), _frequency_response(shipped["hinf"], w)
    # a change of basis alone moves the baseline's response by ~1e-5; another controller would move it by far more
    rel = np.abs(h_fresh - h_shipped) / np.abs(h_shipped)
    assert rel.max() <= REL_HINF, f"hinf: frequency response differs by {rel.max():.2e} (relative)"


def afm(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "afm.cli", *args], capture_output=True, text=True, cwd=cwd, timeout=600
    )


@pytest.mark.slow
def test_design_preset_regenerates_the_shipped_default_design_with_report(tmp_path):
    out = tmp_path / "design.json"
    r = afm("design", "--preset", "paper", "--out", str(out), "--report", str(tmp_path / "fig"))
    assert r.returncode == 0, r.stderr
    assert "c1: order 5" in r.stdout and "c2: order 5" in r.stdout
    assert "iteration 2" in r.stderr  # progress while it runs
    fresh, shipped = json.loads(out.read_text()), json.loads(default_design_path().read_text())
    # the shipped design is what the documented command produces, to what another CPU or BLAS can change:
    # the same structure, verdicts and text, every number within 1e-5 relative, the H-infinity baseline (whose
    # state basis the solver may choose differently) by its frequency response
    assert_same_design(fresh, shipped)
    for name in ("c1_poles", "c1_steps", "c2_poles", "c2_steps", "hinf_steps"):
        png = tmp_path / "fig" / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000


def test_design_json_has_the_documented_content(paper_design):
    d = paper_design
    assert len(d.models) == 90 and len(d.models[0].A) == 7
    for c in (d.c1, d.c2):
        assert len(c.Ac) == c.order and len(c.Bcy) == c.order and len(c.Cc[0]) == c.order
        assert len(c.analysis) == 90 and c.history
    assert {c.name for c in d.compensators} == {"Cp1", "Cp2"}


def test_analyze_montecarlo(tmp_path):
    out = tmp_path / "mc.json"
    r = afm("analyze", str(default_design_path()), "--montecarlo", "40", "--seed", "3", "--out", str(out))
    assert r.returncode == 0, r.stderr
    mc = json.loads(out.read_text())
    assert mc["n_models"] == 40 and mc["seed"] == 3
    m = mc["models"][0]
    assert {"fundamental_hz", "static_gain_m_per_v", "delay_s", "A", "B", "C", "c1", "c2", "hinf"} <= m.keys()
    assert mc["summary"]["c1"]["fraction_pass"] == 1.0 and mc["summary"]["c2"]["fraction_pass"] == 1.0
    again = tmp_path / "mc2.json"
    afm("analyze", str(default_design_path()), "--montecarlo", "40", "--seed", "3", "--out", str(again))
    assert json.loads(again.read_text()) == mc


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["design", "--preset", "nope", "--out", "x.json"], "unknown preset"),
        (["design", "--spec", "missing.json"], "does not exist"),
        (["design"], "one of the arguments --preset --spec is required"),
        (["design", "--preset", "paper", "--out", "/no/such/dir/d.json"], "does not exist"),
        (["design", "--preset", "paper", "--actuator", "missing.json"], "missing.json"),
        (["design", "--preset", "paper", "--actuator", "NOT_A_MODEL"], "not-a-model.json: name: Field required"),
        (["design", "--preset", "paper", "--workers", "0"], "--workers must be between 1 and 256, got 0"),
        (["analyze", "missing.json", "--montecarlo", "5", "--out", "mc.json"], "does not exist"),
        (["analyze", "DESIGN", "--montecarlo", "0", "--out", "mc.json"], "--montecarlo"),
        (["analyze", "DESIGN", "--montecarlo", "ten", "--out", "mc.json"], "invalid int value"),
    ],
)
def test_bad_command_lines_exit_2_with_a_message_and_no_traceback(tmp_path, args, message):
    (tmp_path / "not-a-model.json").write_text(json.dumps({"format": "afm-actuator/1", "modes": []}))
    args = [str(default_design_path()) if a == "DESIGN" else a for a in args]
    args = ["not-a-model.json" if a == "NOT_A_MODEL" else a for a in args]
    r = afm(*args, cwd=tmp_path)
    assert r.returncode == 2
    assert message in r.stderr
    assert "Traceback" not in r.stderr


def test_a_spec_on_another_actuator_is_named_after_it(tmp_path):
    # a design of the paper's spec on an identified stage is not the paper's design: its name says on what
    model = json.loads(default_actuator_path().read_text())
    model["name"] = "stage A,\n identified"  # one line in lists and CSV headers
    (tmp_path / "identified.json").write_text(json.dumps(model))
    spec = on_actuator_file(load_preset("paper"), tmp_path / "identified.json")
    assert spec.name == "paper on stage A, identified" and spec.actuator_file.endswith("identified.json")
    assert load_preset("paper").designing_on(actuator_model=model).name == "paper on stage A, identified"
    model["name"] = "x" * 200  # the spec's name has at most 100 characters, as a spec file's
    long = load_preset("paper").designing_on(actuator_model=model)
    assert DesignSpec.model_validate(long.model_dump()).name == long.name and len(long.name) == 100


def test_the_design_does_not_depend_on_how_many_processes_score_its_candidates(tmp_path):
    # two iterations: the second, robustified one scores on the corners, as implemented and on the margin models;
    # the H-infinity baseline, made after both syntheses in one process and beside the other search with more
    (tmp_path / "small.json").write_text(json.dumps(small_spec(maxiter=3, max_iterations=2, hinf=True)))
    docs = []
    for workers in (1, 2, 3):  # 2 and 3: c2 synthesised beside c1, scoring its own candidates or not
        out = tmp_path / f"workers-{workers}.json"
        r = afm("design", "--spec", "small.json", "--workers", str(workers), "--out", out.name, "--quiet", cwd=tmp_path)
        assert f"({workers} process" in r.stdout and out.exists(), r.stderr
        docs.append(out.read_bytes())
    assert json.loads(docs[0])["hinf"]["order"] > 0
    assert docs[0] == docs[1] == docs[2]


@pytest.mark.parametrize("longer", ["c1", "c2"])
def test_the_baseline_is_the_same_whichever_process_makes_it(longer):
    # the process whose search ends first makes the H-infinity baseline: here most likely c2's process when c1
    # searches longer, this one when c2 does (what holds either way is asserted: the same document)
    spec = small_spec(maxiter=1, max_iterations=2, hinf=True)
    spec[longer]["search"].update(maxiter=6, popsize=8)
    spec = DesignSpec.model_validate(spec)
    messages = []
    beside = run_design(spec, workers=2, progress=lambda fraction, message: messages.append(message))
    assert dumps_design(beside.to_document()) == dumps_design(run_design(spec, workers=1).to_document())
    assert sum("H-infinity baseline, beside the synthesis of" in m for m in messages) == 1


def test_a_malformed_design_file_is_refused(tmp_path):
    bad = tmp_path / "d.json"
    d = json.loads(default_design_path().read_text())
    d["c1"]["Ac"] = d["c1"]["Ac"][:-1]
    bad.write_text(json.dumps(d))
    r = afm("analyze", str(bad), "--montecarlo", "5", "--out", str(tmp_path / "mc.json"))
    assert r.returncode == 2 and "c1: Ac must be 5x5" in r.stderr.replace("\n", " ")
    assert load_design(default_design_path()).c1.order == 5
