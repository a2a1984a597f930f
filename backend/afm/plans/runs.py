"""Complete runs on the simulated AFM: a protocol on a model, a landing and a sweep, their files."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from afm.design.hybrid import HybridController
from afm.model.controller import Controller
from afm.model.plant import PlantModel
from afm.plans.plan import Plan, load_plan
from afm.plans.summary import CONTROLLER_NAMES, summarize
from afm.plans.supervisor import RunResult, Supervisor
from afm.plans.sweep import land_and_run_sweep
from afm.simulation import kernel as kn
from afm.simulation.config import SimConfig
from afm.simulation.engine import SimulationDiverged, Simulator
from afm_shared.schemas import DesignDocument, SweepRequest

RUN_COLUMNS = ("time_s", "z_ref_m", "z_m", "delta_f_hz", "u_v", "controller", "phase", "z_true_m", "gap_m", "coarse_m")


def run_seed(base: int, index: int) -> int:
    """The noise seed of run ``index`` of a study whose base seed is ``base``.

    ``numpy.random.SeedSequence([base, index])``: reproducible, independent
    streams per run (neighbouring indices give unrelated noise), the same
    whoever computes the run and in whatever order.

    >>> run_seed(1, 0) == run_seed(1, 0) != run_seed(1, 1)
    True
    """
    if base < 0 or index < 0:
        raise ValueError("seeds and run indices are >= 0")
    return int(np.random.SeedSequence([base, index]).generate_state(1, np.uint64)[0])


def config_for_run(config: SimConfig, index: int) -> SimConfig:
    """``config`` with the noise seed of run ``index`` (:func:`run_seed` of its own seed)."""
    return config.model_copy(update={"seed": run_seed(config.seed, index)})


def settling_specs(design: DesignDocument) -> dict[str, float]:
    return {
        "c1": design.spec.c1.specs.settling_time_max_s,
        "c2": design.spec.c2.specs.settling_time_max_s,
        "force": design.spec.force_pid.response_time_target_s,
    }


def run_plan(
    design: DesignDocument | HybridController,
    protocol: Plan,
    model: PlantModel | None,
    config: SimConfig,
    *,
    compensators: bool = True,
    decimation: int = 1,
    max_time_s: float | None = None,
    crash_guard: bool = True,
    controllers: Mapping[str, Controller] | None = None,
) -> tuple[RunResult, dict]:
    """Run ``protocol`` on one model with the protocol's scenario; return the result and its summary.

    A diverging simulation is not an exception here: the run ends in state
    ``"diverged"`` with the message, and only the finite samples before it.
    ``controllers`` run in place of the document's (see :class:`Simulator`).

    Raises
    ------
    PlanError
        A reference outside the fine travel (before anything runs).
    """
    sim = Simulator(
        design,
        model,
        protocol.scenario.apply(config),
        decimation=decimation,
        compensators=compensators,
        crash_guard=crash_guard,
        controllers=controllers,
    )
    sup = Supervisor(sim, protocol)
    try:
        res = sup.run(max_time_s)
    except SimulationDiverged as exc:
        res = sup.result()
        res.state, res.message = "diverged", str(exc)
    return res, summarize(res, settling_specs(sim.design), sim=sim)


def write_run_csv(path: Path, res: RunResult, model: PlantModel | None = None) -> None:
    """Per-run CSV: commented metadata, header, one row per recorded sample (SI units)."""
    r = res.records
    with open(path, "w") as f:
        f.write(f"# afm simulate: protocol {res.protocol}; final state {res.state}\n")
        if model is not None:
            f.write(f"# model: {model.label()}\n")
        f.write("# units: s, m, m, Hz, V, -, -, m, m, m\n")
        f.write(",".join(RUN_COLUMNS) + "\n")
        names = res.phase_names
        for row in r:
            f.write(
                f"{row[kn.C_T]:.6f},{row[kn.C_REF]:.6e},{row[kn.C_Z]:.6e},{row[kn.C_DF]:.5f},{row[kn.C_U]:.4f},"
                f"{CONTROLLER_NAMES.get(int(row[kn.C_CTRL]), 'none')},{names[int(row[kn.C_PHASE])]},"
                f"{row[kn.C_ZTRUE]:.6e},{row[kn.C_GAP]:.6e},{row[kn.C_COARSE]:.6e}\n"
            )


def positions_figure(results: list[RunResult], path: Path, title: str) -> None:
    """Positions of every run against time (the paper's Fig. 13)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for res in results:
        r = res.records
        ax.plot(r[:, kn.C_T], r[:, kn.C_ZTRUE] * 1e6, lw=0.6, alpha=0.6)
    if results:
        r = results[0].records
        ax.plot(r[:, kn.C_T], r[:, kn.C_REF] * 1e6, "k--", lw=0.8, label="reference (first run)")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("Z actuator position (um)")
    ax.set_title(f"{title}: closed-loop displacements of {len(results)} model(s)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def land(sim: Simulator, on_event=None) -> Supervisor:
    """Protocol III steps 1-2 (approach, detection, characterisation) up to the landed hold.

    The rows are not kept (a woodpecker approach from far away lasts minutes of
    simulated time); the recorded characterisation phases are.
    """
    sup = Supervisor(sim, load_plan("protocol-iii"), stop_before_force=True, on_event=on_event, keep_records=False)
    sup.run()
    return sup


def land_and_sweep(
    design: DesignDocument, req: SweepRequest, config: SimConfig, model: PlantModel | None = None
) -> tuple[str, dict]:
    """Land the tip, then record one characterisation sweep; returns the CSV text and figures.

    The ``afm sweep`` path (:func:`afm.plans.sweep.land_and_run_sweep`), its
    figures as a dict: ``n_samples``, ``max_slope_hz_per_m``,
    ``loop_area_hz_m``, ``center_m``, ``columns``.

    Raises
    ------
    PlanError
        A given ``center_m`` puts the sine outside the fine travel (checked before the landing).
    RunIncomplete
        The landing or the sweep did not complete (the message says why).
    SimulationDiverged
        The simulation produced a non-finite value.
    """
    run = land_and_run_sweep(design, req, config, model)
    info = {
        "n_samples": int(run.columns["time_s"].size),
        "max_slope_hz_per_m": run.max_slope_hz_per_m,
        "loop_area_hz_m": run.loop_area_hz_m,
        "center_m": run.center_m,
        "columns": run.columns,
    }
    return run.text, info
