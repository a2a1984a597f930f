"""``afm serve`` killed (SIGKILL) in the middle of a sweep, then restarted on the same data folder.

A crash or a power cut of the PC: no shutdown, no last block, no verdict. What
the service had acknowledged before (``n_samples`` of ``GET /api/sweeps/{id}``
counts only the blocks already committed to SQLite, in the same transaction
that stores them, ``synchronous=FULL``) must all be there after the restart:
the sweep is listed as ``interrupted``, its CSV downloads, says in its header
that it is a partial record, and holds at least those samples. The restarted
loop starts retracted and runs.
"""

from __future__ import annotations

import numpy as np
import pytest

from afm.service.live import BLOCK_SAMPLES
from afm_shared.sweep_csv import read_sweep_csv
from tests.targets.conftest import service, wait_for

pytestmark = pytest.mark.slow

#: 3 cycles at 1 rad/s: ~19 s of sweep, far longer than it takes to see two blocks committed (~2 s)
SWEEP = {"omega_rad_s": 1.0, "amplitude_m": 100e-9, "cycles": 3}


def test_a_sweep_killed_mid_way_keeps_every_acknowledged_sample(tmp_path):
    data = tmp_path / "data"
    # (the targets' helper: it gives a start-up 90 s, for a busy machine, and shows the output on a failure)
    with service(data, "sim") as svc, svc.wait_ready().client("operator") as op:
        assert op.post("/api/lease").status_code == 200
        r = op.post("/api/loop/land", json={})
        assert r.status_code == 202, r.text
        wait_for("landed", lambda: op.get("/api/loop").json()["mode"] == "in_contact_region", 150, 0.2)
        r = op.post("/api/sweeps", json=SWEEP)
        assert r.status_code == 202, r.text
        sid = r.json()["sweep_id"]
        # two committed blocks or more: what the service acknowledged, read just before the kill
        acked = wait_for(
            "two committed blocks",
            lambda: (s := op.get(f"/api/sweeps/{sid}").json())["n_samples"] >= 2 * BLOCK_SAMPLES and s,
            30,
            0.05,
        )
        loop = op.get("/api/loop").json()
        svc.proc.kill()  # SIGKILL: no shutdown at all
    assert acked["state"] == "running" and (loop["mode"], loop["sweep_id"]) == ("sweeping", sid)
    duration_s = SWEEP["cycles"] * 2 * np.pi / SWEEP["omega_rad_s"]
    record_rate_hz = 5000.0  # SweepRequest's default
    assert acked["n_samples"] < 0.5 * duration_s * record_rate_hz  # killed well before the end

    with service(data, "sim") as svc, svc.wait_ready().client("reader") as c:
        listed = {s["sweep_id"]: s for s in c.get("/api/sweeps").json()}
        s = listed[sid]
        assert s["state"] == "interrupted" and "restart" in s["message"], s
        assert s["n_samples"] >= acked["n_samples"]
        assert c.get(f"/api/sweeps/{sid}").json() == s

        r = c.get(f"/api/sweeps/{sid}.csv")
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
        meta, cols = read_sweep_csv(r.text)
        assert (meta["sweep_id"], meta["state"], meta["partial"]) == (sid, "interrupted", "true"), meta
        assert "interrupted by a service restart" in meta["message"]
        t = cols["time_s"]
        assert len(t) == s["n_samples"] >= acked["n_samples"]  # no acknowledged sample lost
        # the blocks are consecutive: one record grid from the first sample to the last, no gap, no repeat
        step = np.diff(t)
        assert np.allclose(step, 1 / record_rate_hz, rtol=1e-3), (step.min(), step.max())
        assert set(cols["branch"]) <= {0, 1} and cols["cycle"].min() == 0
        assert np.isfinite(cols["z_m"]).all() and np.isfinite(cols["delta_f_hz"]).all()

        recovery = c.get("/api/events", params={"kind": "recovery"}).json()["events"]
        assert recovery and "1 sweep(s) marked interrupted" in recovery[0]["message"]

        # the restarted loop: retracted, with controller 1, and running
        st = c.get("/api/loop").json()
        assert (st["mode"], st["online_controller"], st["sweep_id"]) == ("retracted", "c1", None), st
        assert st["z_m"] < 2e-8 and not st["contact_detected"]
        t1 = st["time_s"]
        wait_for("loop time advancing", lambda: c.get("/api/loop").json()["time_s"] > t1 + 0.2, 10, 0.1)
        h = c.get("/api/health").json()
        assert h["status"] == "ok" and h["target_online"]
