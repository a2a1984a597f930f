"""What a protocol run did, in numbers: switches, step metrics per phase, Delta-f margin, landing.

Step metrics are measured on the true displacement (the simulator knows it;
the encoder's 5 nm steps would otherwise dominate nanometre-level
vibration). The settling band is 5 % of the step, as in the design analysis.

The margin to the sample, in every summary: ``min_true_gap_m`` (the smallest
true tip-sample gap of the run, every sample), ``touch_gap_m`` (probe
amplitude + a0, the gap below which the oscillation touches the sample once
per cycle: :attr:`afm.simulation.probe.ProbeParams.periodic_contact_gap_m`),
``margin_m = min_true_gap_m - touch_gap_m`` and ``touched`` (the margin is
negative). ``end_state`` says where the stage is when the run ends (measured
and true position, gap, voltage, the hysteresis' remanent extension) and
``retracted`` whether it is as far back as it goes (``Simulator.fine_retracted``).
"""

from __future__ import annotations

import numpy as np

from afm.plans.supervisor import RunResult, margins
from afm.simulation import kernel as kn
from afm_shared.schemas.loop import CONTROLLER_CODES

#: the recorded controller codes back to their names (afm_shared's CONTROLLER_CODES, "none" left out)
CONTROLLER_NAMES = {code: name for name, code in CONTROLLER_CODES.items() if name != "none"}


def phase_segments(res: RunResult) -> list[dict]:
    """Consecutive runs of one phase code in the record."""
    r = res.records
    if not r.size:
        return []
    code = r[:, kn.C_PHASE].astype(int)
    cuts = np.nonzero(np.diff(code))[0] + 1
    starts = np.concatenate([[0], cuts])
    ends = np.concatenate([cuts, [len(code)]])
    return [{"phase": res.phase_names[code[a]], "start": int(a), "end": int(b)} for a, b in zip(starts, ends)]


def step_metrics(r: np.ndarray, a: int, b: int, before: float, settling_s: float, band: float = 0.05) -> dict:
    """Overshoot, settling and residual vibration of a phase that starts with a reference step.

    Measured over the first ``3 * settling_s`` of the phase (a sine added to
    the step must not count as overshoot); the residual vibration is the
    largest tracking error from ``settling_s`` to ``3 * settling_s``.
    """
    t = r[a:b, kn.C_T] - r[a, kn.C_T]
    w = t <= 3 * settling_s
    t, ref, z = t[w], r[a:b, kn.C_REF][w], r[a:b, kn.C_ZTRUE][w]
    step = ref[0] - before
    out: dict[str, float | None] = {"step_m": float(step)}
    if abs(step) < 1e-9 or t.size < 3:
        return out
    sgn = np.sign(step)
    err = z - ref
    out["overshoot_pct"] = float(max(0.0, np.max(sgn * err)) / abs(step) * 100.0)
    outside = np.nonzero(np.abs(err) > band * abs(step))[0]
    if not outside.size:
        out["settling_time_s"] = 0.0
    elif outside[-1] + 1 < t.size:
        out["settling_time_s"] = float(t[outside[-1] + 1])
    else:
        out["settling_time_s"] = None  # not settled within the window
    after = t >= settling_s
    out["residual_vibration_m"] = float(np.abs(err[after]).max()) if after.any() else None
    return out


def spread(values) -> dict | None:
    """``{"min", "median", "max", "n"}`` of the values that are not None (None if there are none)."""
    v = np.array([x for x in values if x is not None], dtype=float)
    if not v.size:
        return None
    return {"min": float(v.min()), "median": float(np.median(v)), "max": float(v.max()), "n": int(v.size)}


#: the per-run quantities whose spread over the runs of a study is reported
SPREAD_KEYS = ("detection_time_s", "min_true_gap_m", "margin_m", "max_switch_jump_v")


def spreads(runs: list[dict]) -> dict:
    """Min/median/max over runs of :data:`SPREAD_KEYS` (each None when no run has it)."""
    return {k: spread(r.get(k) for r in runs) for k in SPREAD_KEYS}


def summarize(
    res: RunResult, settling_spec_s: dict[str, float] | None = None, sim=None, touch_gap_m: float | None = None
) -> dict:
    """The ``summary.json`` of one run.

    ``sim`` (the :class:`~afm.simulation.engine.Simulator` that ran it) gives the
    smallest true gap of every sample (the record may be decimated), the touch
    gap of its probe and the end state; without it the record's gaps and
    ``touch_gap_m`` (default: the bundled probe's) are used and there is no end state.
    """
    settling_spec_s = settling_spec_s or {"c1": 0.15, "c2": 0.006, "force": 0.5}
    r = res.records
    segs = phase_segments(res)
    phases = []
    for i, sg in enumerate(segs):
        a, b = sg["start"], sg["end"]
        ctrl = CONTROLLER_NAMES.get(int(r[a, kn.C_CTRL]), "none")
        entry = {
            "phase": sg["phase"],
            "controller": ctrl,
            "start_s": float(r[a, kn.C_T]),
            "end_s": float(r[b - 1, kn.C_T]),
        }
        before = r[a - 1, kn.C_REF] if i > 0 else 0.0
        entry.update(step_metrics(r, a, b, float(before), settling_spec_s.get(ctrl, 0.1)))
        phases.append(entry)
    df = r[:, kn.C_DF] if r.size else np.zeros(1)
    flags = r[:, kn.C_FLAGS].astype(int) if r.size else np.zeros(1, dtype=int)
    landing = next((e["time_s"] for e in res.events if e["kind"] == "contact_threshold"), None)
    detection = next((e["time_s"] for e in res.events if e["kind"] == "contact_detected"), None)
    rec_min_gap = float(r[:, kn.C_GAP].min()) if r.size else None
    if sim is not None:
        touch = float(sim.probe.periodic_contact_gap_m)
        true_min = float(sim.min_gap_m)
        if rec_min_gap is not None:
            true_min = min(true_min, rec_min_gap)
    else:
        if touch_gap_m is None:
            from afm.simulation.probe import load_probe

            touch_gap_m = load_probe().periodic_contact_gap_m
        touch, true_min = float(touch_gap_m), rec_min_gap
    end = sim.retract_state() if sim is not None else None
    # how close the estimate came to the guard's trip level (both read without the drift allowance): a landing's
    # room against a false trip, in Hz (None: no simulator, or the guard never estimated)
    room = None
    if sim is not None and np.isfinite(sim.delta_f_estimate_min_hz):
        room = float(sim.delta_f_estimate_min_hz - sim.guard.guard_hz)
    return {
        "protocol": res.protocol,
        "final_state": res.state,
        "message": res.message,
        "duration_s": float(r[-1, kn.C_T]) if r.size else 0.0,
        "switches": [
            {"time_s": s["time_s"], "from": s["from"], "to": s["to"], "jump_v": s["jump_v"]} for s in res.switches
        ],
        "max_switch_jump_v": max((s["jump_v"] for s in res.switches), default=0.0),
        "phases": phases,
        "min_delta_f_hz": float(df.min()),
        "min_gap_m": rec_min_gap,
        **margins(true_min, touch),
        "guard_room_hz": room,
        "crash_limit_crossed": bool(np.any(flags & kn.F_CRASH)),
        "saturated": bool(np.any(flags & kn.F_SAT)),
        "detection_z_m": res.detection_z_m,
        "threshold_z_m": res.threshold_z_m,
        "landing_time_s": landing,
        "detection_time_s": detection,
        "pid": res.pid,
        "events": [{"time_s": e["time_s"], "kind": e["kind"], "message": e["message"]} for e in res.events],
        "end_state": end,
        "retracted": None if end is None else end["fine_retracted"],
    }
