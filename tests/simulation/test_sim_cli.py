"""``afm simulate`` and ``afm sweep`` from a user's point of view: real processes, real files."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from afm.cli import main
from afm.design import default_design_path
from afm.plans import load_plan
from afm.plans.runs import RUN_COLUMNS
from afm.plans.sweep import DRIFT_METHOD, detrend
from afm_shared.schemas import SweepRequest
from afm_shared.sweep_csv import read_sweep_csv


def afm(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "afm.cli", *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=600
    )


def _read_run_csv(path):
    lines = path.read_text().splitlines()
    comments = [ln for ln in lines if ln.startswith("#")]
    body = [ln for ln in lines if not ln.startswith("#")]
    header, rows = body[0].split(","), [ln.split(",") for ln in body[1:]]
    return comments, header, rows


def _numeric(header, rows):
    num = [i for i, c in enumerate(header) if c not in ("controller", "phase")]
    return {header[i]: np.array([float(r[i]) for r in rows]) for i in num}


@pytest.mark.slow
def test_simulate_protocol_i_on_the_grid_writes_90_runs_a_summary_and_the_figure(tmp_path):
    out = tmp_path / "p1"
    r = afm("simulate", "protocol-i", "--models", "grid", "--linear", "--report", "--out", out)
    assert r.returncode == 0, r.stderr
    assert "90 run(s) of protocol-i" in r.stdout and "[100.0 %]" in r.stderr  # progress while it runs
    csvs = sorted(out.glob("run-*.csv"))
    assert [p.name for p in csvs] == [f"run-{i:03d}.csv" for i in range(90)]
    phases = {p.name for p in load_plan("protocol-i").phases}
    labels = set()
    for p in csvs:
        comments, header, rows = _read_run_csv(p)
        assert header == list(RUN_COLUMNS)
        assert comments[0] == "# afm simulate: protocol protocol-i; final state done"
        assert comments[1].startswith("# model: actuator ") and comments[2].startswith("# units: s, m, m, Hz, V")
        labels.add(comments[1])
        assert all(len(row) == len(RUN_COLUMNS) for row in rows)
        assert {row[5] for row in rows} == {"c1", "c2"} and {row[6] for row in rows} == phases
        num = _numeric(header, rows)
        assert all(np.all(np.isfinite(v)) for v in num.values())
        assert np.allclose(np.diff(num["time_s"]), 10 / 50_000)  # --decimation 10 (default) at 50 kHz
        assert num["z_ref_m"].max() == pytest.approx(1e-6) and num["z_m"].max() < 0.9e-6
    assert len(labels) == 90
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_runs"] == 90 and summary["final_states"] == {"done": 90} and summary["models"] == "grid"
    assert summary["max_switch_jump_v"] < 0.1 and not summary["crash_limit_crossed_in_any_run"]
    assert {run["csv"] for run in summary["runs"]} == {p.name for p in csvs}
    for run in summary["runs"]:
        (c2,) = [ph for ph in run["phases"] if ph["phase"] == "c2_sine"]
        assert c2["overshoot_pct"] < 5.0 and c2["settling_time_s"] < 0.006
    png = out / "positions.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000


def test_simulate_without_compensators_shows_the_jump(tmp_path):
    out = tmp_path / "free"
    r = afm("simulate", "protocol-i", "--linear", "--no-compensators", "--out", out, "--quiet")
    assert r.returncode == 1  # it ran, and the kick tripped the travel limit
    assert "travel limit" in r.stderr and "Traceback" not in r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["max_switch_jump_v"] > 10.0 and summary["final_states"] == {"fault": 1}


def test_a_diverging_simulation_ends_with_status_1_and_no_nan_in_the_csv(tmp_path, unstable_design):
    design = tmp_path / "unstable.json"
    design.write_text(json.dumps(unstable_design.model_dump(mode="json")))
    out = tmp_path / "div"
    r = afm("simulate", "protocol-ii", "--design", design, "--out", out, "--decimation", "1", "--quiet")
    assert r.returncode == 1, r.stderr
    assert "diverged" in r.stderr and "non-finite" in r.stderr and "Traceback" not in r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["final_states"] == {"diverged": 1}
    assert summary["runs"][0]["final_state"] == "diverged"
    comments, header, rows = _read_run_csv(out / "run-000.csv")
    assert comments[0].endswith("final state diverged")
    text = (out / "run-000.csv").read_text().lower()
    assert "nan" not in text and "inf" not in text
    num = _numeric(header, rows)
    assert len(rows) > 100 and all(np.all(np.isfinite(v)) for v in num.values())
    assert num["time_s"][-1] < 5.0


@pytest.mark.slow
def test_sweep_writes_an_approach_retract_csv_with_metadata(tmp_path):
    out = tmp_path / "curve.csv"
    r = afm("sweep", "--omega", "0.5", "--amplitude", "200e-9", "--cycles", "2", "--out", out)
    assert r.returncode == 0, r.stderr
    assert "loop area" in r.stdout and str(out) in r.stdout
    text = out.read_text()
    assert text.startswith("# afm approach/retract curve (format afm-sweep-csv/1)\n# units: ")
    meta, cols = read_sweep_csv(text)
    assert float(meta["omega_rad_s"]) == 0.5 and float(meta["amplitude_m"]) == 200e-9 and meta["cycles"] == "2"
    assert meta["design"] == "paper" and meta["model"].startswith("actuator 3") and "written" in meta
    # the drift removed, named as the service's files name it (tests/security/test_work_limits.py)
    assert meta["drift_removed"] == DRIFT_METHOD
    rate_back = detrend(cols["time_s"], cols["z_m"], cols["delta_f_hz"])[1]  # from the rounded columns
    assert float(meta["drift_removed_hz_per_s"]) == pytest.approx(rate_back, rel=1e-5), rate_back
    assert float(meta["threshold_z_m"]) > float(meta["detection_z_m"]) > 0
    n = cols["time_s"].size
    rate = float(meta["record_rate_hz"])
    assert rate == SweepRequest.model_fields["record_rate_hz"].default  # the default rate, recorded in the file
    assert n == pytest.approx(2 * 2 * math.pi / 0.5 * rate, rel=1e-3)
    assert 0.45 * n < np.sum(cols["branch"] == 0) < 0.55 * n  # both branches, marked per row
    assert set(cols["cycle"].tolist()) == {0, 1}
    assert np.ptp(cols["z_ref_m"]) == pytest.approx(400e-9, rel=1e-3)
    top = cols["z_ref_m"].max()
    assert top < float(meta["threshold_z_m"])  # stops short of the contact-threshold point
    assert not np.array_equal(cols["delta_f_hz"], cols["delta_f_detrended_hz"])  # raw kept beside detrended


# --- bad input: exit 2, a message, no traceback, nothing written ------------------------------------------------


@pytest.fixture(scope="module")
def bad_files(tmp_path_factory, paper_design):
    d = tmp_path_factory.mktemp("bad")
    raw = load_plan("protocol-i").model_dump(mode="json")
    raw["phases"][0]["reference"]["value"] = 2e-6
    (d / "far.json").write_text(json.dumps(raw))
    doc = paper_design.model_dump(mode="json")
    doc["c1"]["Ac"] = doc["c1"]["Ac"][:-1]
    (d / "design.json").write_text(json.dumps(doc))
    (d / "sim.json").write_text(json.dumps({"format": "afm-sim/1", "sample_rate_hz": float("nan")}))
    return d


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["simulate", "protocol-iv", "--out", "o"], "unknown protocol 'protocol-iv'"),
        (["simulate", "BAD/far.json", "--out", "o"], "outside the fine travel"),
        (["simulate", "protocol-i", "--design", "BAD/design.json", "--out", "o"], "c1: Ac must be 5x5"),
        (["simulate", "protocol-i", "--sim", "BAD/sim.json", "--out", "o"], "sample_rate_hz"),
        (["simulate", "protocol-i", "--models", "all", "--out", "o"], "--models must be nominal, grid or montecarlo:N"),
        (["simulate", "protocol-i"], "the following arguments are required: --out"),
        (["sweep", "--omega", "nan", "--amplitude", "2e-7", "--out", "c.csv"], "--omega: "),
        (["sweep", "--omega", "0.5", "--amplitude", "2e-7", "--cycles", "0", "--out", "c.csv"], "--cycles: "),
    ],
)
def test_bad_command_lines_exit_2_with_a_message_and_no_traceback(tmp_path, bad_files, args, message):
    args = [a.replace("BAD", str(bad_files)) for a in args]
    r = afm(*args, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert message in r.stderr.replace("\n", " ")
    assert "Traceback" not in r.stderr
    assert list(tmp_path.iterdir()) == []  # refused before anything ran: no output at all


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["simulate", "protocol-i", "--decimation", "0", "--out", "o"], "--decimation"),
        (["simulate", "protocol-i", "--max-time", "-1", "--out", "o"], "--max-time"),
        (["simulate", "protocol-i", "--max-time", "nan", "--out", "o"], "--max-time"),
        (["simulate", "protocol-i", "--seed", "-3", "--out", "o"], "--seed"),
        (["simulate", "protocol-i", "--models", "montecarlo:ten", "--out", "o"], "montecarlo:N"),
        (["simulate", "protocol-i", "--models", "montecarlo:0", "--out", "o"], "montecarlo:N"),
        (["simulate", "protocol-i", "--out", "FILE"], "is not a folder"),
        (["simulate", "missing.json", "--out", "o"], "does not exist"),
        (["sweep", "--omega", "0.5", "--amplitude", "2e-6", "--out", "c.csv"], "--amplitude: "),
        (["sweep", "--omega", "0.5", "--amplitude", "2e-7", "--center", "1.4e-6", "--out", "c.csv"], "fine travel"),
        (["sweep", "--omega", "0.5", "--amplitude", "2e-7", "--out", "no/such/c.csv"], "does not exist"),
        (["sweep", "--omega", "0.5", "--amplitude", "2e-7", "--out", "."], "is a folder"),
        (["sweep", "--omega", "0.5", "--amplitude", "2e-7", "--design", "BAD/design.json", "--out", "c.csv"], "Ac"),
        (["sweep", "--omega", "0.5", "--amplitude", "2e-7", "--sim", "BAD/sim.json", "--out", "c.csv"], "sample_rate"),
    ],
)
def test_more_bad_arguments_are_refused_in_process(tmp_path, monkeypatch, capsys, bad_files, args, message):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "FILE").write_text("x")
    args = [a.replace("BAD", str(bad_files)) for a in args]
    assert main(args) == 2  # an exception other than the product's errors would fail this test: no traceback
    err = capsys.readouterr().err
    assert message in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["FILE"]


def test_the_bundled_design_is_the_default(tmp_path):
    out = tmp_path / "o"
    assert main(["simulate", "protocol-i", "--linear", "--out", str(out), "--quiet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["design"] == json.loads(default_design_path().read_text())["name"]
    assert summary["n_runs"] == 1 and summary["runs"][0]["model"]["label"] == "actuator 3, 12.4 nm/V, 0.25 ms"
