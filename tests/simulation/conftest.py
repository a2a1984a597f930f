"""Fixtures of the simulator tests: simulation settings, probe landmarks, and a cache for expensive runs.

The expensive results (90-model protocol runs, sweeps, a landing) are computed
once per test session, even with ``pytest -n 2``: the first worker that needs
one computes it under a file lock and pickles it next to the workers' temporary
folders; the other worker loads it.
"""

from __future__ import annotations

import fcntl
import pickle
from collections.abc import Callable

import pytest

from afm.simulation.config import ProbeCfg, SimConfig, load_sim_config
from afm.simulation.probe import CurveLandmarks, curve_landmarks, delta_f_table, load_probe


class SharedResults:
    """``get(name, compute)``: ``compute()`` once per session, shared by the xdist workers."""

    def __init__(self, root, worker_id: str):
        self.root, self.worker_id = root, worker_id
        self._mine: dict[str, object] = {}

    def get(self, name: str, compute: Callable[[], object]) -> object:
        if name in self._mine:
            return self._mine[name]
        if self.worker_id == "master":  # no xdist: nothing to share
            value = compute()
        else:
            path = self.root / f"afm-sim-{name}.pkl"
            with open(self.root / f"afm-sim-{name}.lock", "w") as lock:
                fcntl.flock(lock, fcntl.LOCK_EX)
                if path.exists():
                    value = pickle.loads(path.read_bytes())
                else:
                    value = compute()
                    path.write_bytes(pickle.dumps(value))
        self._mine[name] = value
        return value


@pytest.fixture(scope="session")
def shared(request, tmp_path_factory) -> SharedResults:
    worker_id = getattr(request.config, "workerinput", {}).get("workerid", "master")  # xdist or not
    root = tmp_path_factory.getbasetemp()
    if worker_id != "master":
        root = root.parent  # common to every worker of this session
    return SharedResults(root, worker_id)


@pytest.fixture(scope="session")
def sim_default() -> SimConfig:
    """The bundled settings: every effect on (saturation, hysteresis, true delay, noise, drift...)."""
    return load_sim_config()


@pytest.fixture(scope="session")
def sim_linear(sim_default) -> SimConfig:
    """Every nonlinear effect off: the linear grid models (paper Fig. 13)."""
    return sim_default.linear()


@pytest.fixture(scope="session")
def sim_linear_no_probe(sim_linear) -> SimConfig:
    """Linear, no probe: position control only, nothing can trip a Delta-f rule."""
    return sim_linear.model_copy(update={"probe": ProbeCfg(enabled=False)})


@pytest.fixture(scope="session")
def probe():
    return load_probe()


@pytest.fixture(scope="session")
def marks(probe) -> CurveLandmarks:
    return curve_landmarks(probe, delta_f_table(probe))


@pytest.fixture(scope="session")
def fine_travel(paper_design) -> float:
    return paper_design.actuator.limits.fine_travel_m


@pytest.fixture(scope="session")
def unstable_design(paper_design):
    """The paper design with controller 2's gains scaled to twice its largest gain margin: unstable on every model."""
    from afm.design.document import parse_design

    gm_db = max(a.gain_margin_db for a in paper_design.c2.analysis if a.gain_margin_db is not None)
    k = 2.0 * 10 ** (gm_db / 20)
    raw = paper_design.model_dump(mode="json")
    raw["c2"]["Cc"] = [[v * k for v in raw["c2"]["Cc"][0]]]
    raw["c2"]["Dcy"] = [[raw["c2"]["Dcy"][0][0] * k]]
    return parse_design(raw, "destabilised design")


def _protocol_ii_grid_runs(design, config) -> list[dict]:
    """Protocol II on the 90 grid models, every effect on, each model with its own noise seed, every sample.

    One study for the suite: the protocol tests read its events and extremes, the crash-guard tests its
    margins (the same runs: ``run_seed(1, i)``, as ``afm simulate protocol-ii --models grid``).
    """
    import numpy as np

    from afm.design.document import models_from_doc
    from afm.plans import load_plan
    from afm.plans.runs import run_plan, run_seed
    from afm.simulation import kernel as kn
    from tests.parallel import map_runs

    protocol, drift_hz_per_s = load_plan("protocol-ii"), load_probe().drift_hz_per_s

    def one(i, model):
        run_cfg = config.model_copy(update={"seed": run_seed(1, i)})
        res, summary = run_plan(design, protocol, model, run_cfg)
        r = res.records
        return {
            "label": model.label(),
            "state": summary["final_state"],
            "final_state": summary["final_state"],
            "message": summary["message"],
            "events": [e["kind"] for e in res.events],
            "min_df": float(r[:, kn.C_DF].min()),
            # what the contact threshold reads: the measured Delta-f less the drift bound since the zero (t = 0)
            "min_df_drift_bound": float((r[:, kn.C_DF] - drift_hz_per_s * r[:, kn.C_T]).min()),
            "min_gap": float(r[:, kn.C_GAP].min()),
            "crash_flag": bool(np.any(r[:, kn.C_FLAGS].astype(int) & kn.F_CRASH)),
            "saturated": summary["saturated"],
            "max_jump": summary["max_switch_jump_v"],
            "n_rows": r.shape[0],
            "duration": summary["duration_s"],
            "margin_m": summary["margin_m"],
            "touched": summary["touched"],
            "guard_room_hz": summary["guard_room_hz"],
        }

    return map_runs(one, models_from_doc(design))


@pytest.fixture(scope="session")
def protocol_ii_grid(paper_design, sim_default, shared) -> list[dict]:
    """Protocol II on the 90 grid models (computed once per suite, whichever worker asks first)."""
    return shared.get("protocol-ii-grid", lambda: _protocol_ii_grid_runs(paper_design, sim_default))
