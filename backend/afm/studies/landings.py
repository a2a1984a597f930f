"""Live-like landings: how close they bring the crash guard's estimate to its trip level, where they detect the force.

The guard (:mod:`afm.simulation.guard`) trips on the *estimated* true
Delta-f, a filter of the noisy PLL output (0.03 Hz rms for the bundled
probe, correlated over milliseconds). A normal landing ends near the freeze
level, so the estimate's noise sometimes reaches further: a false trip
(the tip retracted, the landing to be redone). This study lands many times,
as the live loop does (the loop idles a while, then Protocol III from the
retracted state, each landing with its own noise), and records each
landing's deepest estimate less its drift allowance
(:attr:`afm.simulation.engine.Simulator.delta_f_estimate_min_hz`). Counting
those beyond a level gives the false-trip rate a guard at that level would
have had, for any level, from one set of landings.

It also records where each landing detected the force (the gap at its
``contact_detected`` event): the probe's noise spreads it around the
curve's detection gap; and how close each came to touching (its margin:
the closest true gap less the touch gap).

Usage::

    python -m afm.studies.landings --n 2000 --seed 5000
    python -m afm.studies.landings --n 40 --seed 0 --protocol protocol-ii
    python -m afm.studies.landings --n 2000 --seed 5000 --detection-hold-s 0.005   # the plans' former hold
"""

from __future__ import annotations

import argparse
import json
import math
from collections import Counter
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from afm.design.document import load_design
from afm.plans.plan import Plan, load_plan, with_exit_hold
from afm.plans.supervisor import Supervisor
from afm.simulation.config import SimConfig, load_sim_config
from afm.simulation.engine import Simulator
from afm_shared.schemas import DesignDocument

#: the loop idles ``(seed % 7) x`` this long before each landing (s): landings start at other drift phases
IDLE_STEP_S = 3.1


def land_once(design: DesignDocument, config: SimConfig, seed: int, protocol: str | Plan = "protocol-iii") -> dict:
    """One live-like landing (idle, then land from retracted); its end, deepest estimate and detection gap."""
    sim = Simulator(design, None, config.model_copy(update={"seed": seed}))
    sim.advance(round((seed % 7) * IDLE_STEP_S / sim.dt) + 10)
    sim.reset_min_gap()
    plan = load_plan(protocol) if isinstance(protocol, str) else protocol
    sup = Supervisor(sim, plan, stop_before_force=True, keep_records=False)
    run = sup.run(400.0)
    detected = [e["detail"]["sim_gap_m"] for e in run.events if e["kind"] == "contact_detected"]
    return {
        "seed": seed,
        "state": sup.state,
        "trip": sim.trip,
        "min_gap_m": sim.min_gap_m,
        "delta_f_estimate_min_hz": sim.delta_f_estimate_min_hz,
        "detection_gap_m": detected[0] if detected else None,
    }


def detection_spread(landings: Sequence[dict], curve_detection_gap_m: float) -> dict:
    """Where the landings detected the force, against the gap where the curve reaches the detection level.

    Examples
    --------
    >>> detection_spread([{"detection_gap_m": g} for g in (100e-9, 120e-9, None)], 108e-9)["detected"]
    2
    """
    gaps = np.array([r["detection_gap_m"] for r in landings if r["detection_gap_m"] is not None])
    out = {"n": len(landings), "detected": int(gaps.size), "curve_detection_gap_m": curve_detection_gap_m}
    if gaps.size:
        out |= {"min_m": float(gaps.min()), "median_m": float(np.median(gaps)),
                "p99_m": float(np.percentile(gaps, 99)), "max_m": float(gaps.max()),
                "farther_than_1p2_curve_gap": int((gaps > 1.2 * curve_detection_gap_m).sum())}  # fmt: skip
    return out


def margin_spread(landings: Sequence[dict], touch_gap_m: float, levels_m: Sequence[float] = (5e-9, 4e-9)) -> dict:
    """How close the landings came to touching: the margin (closest true gap less the touch gap), its tail.

    Examples
    --------
    >>> m = margin_spread([{"min_gap_m": g} for g in (24.5e-9, 27e-9, 30e-9)], 20e-9)
    >>> m["below"], round(m["min_m"] * 1e9, 3)
    ({'5e-09': 1, '4e-09': 0}, 4.5)
    """
    margin = np.array([r["min_gap_m"] for r in landings]) - touch_gap_m
    return {
        "touch_gap_m": touch_gap_m,
        "min_m": float(margin.min()),
        "p1_m": float(np.percentile(margin, 1)),
        "median_m": float(np.median(margin)),
        "touched": int((margin < 0).sum()),
        "below": {f"{lvl:g}": int((margin < lvl).sum()) for lvl in levels_m},
    }


def false_trips(landings: Sequence[dict], levels_hz: Sequence[float], guard_hz: float, noise_hz: float) -> dict:
    """How many landings' deepest estimate reached each level (a guard there would have tripped them).

    Examples
    --------
    >>> runs = [{"state": "landed", "delta_f_estimate_min_hz": v} for v in (-0.45, -0.5, -0.56)]
    >>> false_trips(runs, [-0.55], guard_hz=-0.57, noise_hz=0.03)["levels"]
    [{'level_hz': -0.55, 'sigmas_beyond_threshold': None, 'reached': 1, 'fraction': 0.3333333333333333}]
    """
    est = np.array([r["delta_f_estimate_min_hz"] for r in landings])
    room = est - guard_hz
    return {
        "n": len(landings),
        "final_states": dict(Counter(r["state"] for r in landings)),  # Protocol III ends "landed", Protocol II "done"
        "guard_hz": guard_hz,
        "estimate_noise_hz": noise_hz,
        "deepest_estimate_hz": {"min": float(est.min()), "median": float(np.median(est)), "max": float(est.max())},
        "room_to_guard_hz": {
            "min": float(room.min()),
            "p1": float(np.percentile(room, 1)),
            "median": float(np.median(room)),
        },
        "levels": [
            {
                "level_hz": lvl,
                "sigmas_beyond_threshold": None,
                "reached": int((est <= lvl).sum()),
                "fraction": float((est <= lvl).mean()),
            }
            for lvl in levels_hz
        ],
    }


def main(argv: Sequence[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m afm.studies.landings", description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2000, help="number of landings")
    ap.add_argument("--seed", type=int, default=5000, help="seed of the first landing (one seed per landing)")
    ap.add_argument("--threads", type=int, default=2, help="landings run side by side (the loop releases the GIL)")
    ap.add_argument("--protocol", choices=("protocol-iii", "protocol-ii"), default="protocol-iii",
                    help="the landing's plan (default protocol-iii)")  # fmt: skip
    ap.add_argument("--detection-hold-s", type=float, default=None,
                    help="hold the plan's detection exit this long instead (s; the plan's own by default)")  # fmt: skip
    a = ap.parse_args(argv)
    if a.n < 1 or a.threads < 1:
        ap.error("--n and --threads must be at least 1")
    if a.detection_hold_s is not None and not (a.detection_hold_s >= 0 and math.isfinite(a.detection_hold_s)):
        ap.error(f"--detection-hold-s must be a finite number of seconds >= 0, got {a.detection_hold_s}")
    plan = load_plan(a.protocol)
    if a.detection_hold_s is not None:
        plan = with_exit_hold(plan, a.detection_hold_s, lambda ph, e: e.event == "contact_detected")
    design, config = load_design(), load_sim_config()
    sim = Simulator(design, config=config)
    g = sim.guard
    with ThreadPoolExecutor(a.threads) as ex:
        landings = list(ex.map(lambda s: land_once(design, config, s, plan), range(a.seed, a.seed + a.n)))
    sigma = g.estimator.noise_hz
    levels = [g.threshold_hz - k * sigma for k in (4.0, 4.5, 5.0)] + [g.guard_hz]
    out = false_trips(landings, levels, g.guard_hz, sigma)
    for row in out["levels"]:
        row["sigmas_beyond_threshold"] = round((g.threshold_hz - row["level_hz"]) / sigma, 2)
    out["detection"] = detection_spread(landings, g.detection_gap_m)
    out["margin"] = margin_spread(landings, g.touch_gap_m)
    print(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
