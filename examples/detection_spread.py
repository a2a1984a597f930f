"""How far from the sample does Protocol III detect it? N landings from 1 um, each its own noise seed.

    python examples/detection_spread.py [--runs 300] [--seed 1]

Prints the static gap at each detection event (the simulator's true gap, which
no controller sees) and the outcome, then min / median / p99 / max. The
detection threshold (-0.1 Hz) is 5x the Delta-f noise, but on the
electrostatic tail the curve is within 3 sigma of it 200 nm out: the spread
is what the plan's growing sine (200 nm beyond the detection) and its retry
phase must absorb. Each run takes about 1 s on one core.
"""

from __future__ import annotations

import argparse

import numpy as np

from afm.design.document import load_design
from afm.plans.plan import Scenario, load_plan
from afm.plans.runs import config_for_run, run_plan
from afm.simulation.config import load_sim_config


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=300)
    ap.add_argument("--seed", type=int, default=1, help="base seed (run i uses afm.plans.runs.run_seed)")
    args = ap.parse_args()
    if args.runs < 1:
        raise SystemExit("--runs must be at least 1")
    design = load_design()
    protocol = load_plan("protocol-iii")
    protocol = protocol.model_copy(update={"scenario": Scenario(initial_gap_m=1e-6, probe=True)})
    config = load_sim_config().model_copy(update={"seed": args.seed})
    first_gaps, retried = [], 0
    for i in range(args.runs):
        res, _ = run_plan(design, protocol, None, config_for_run(config, i), max_time_s=200)
        gaps = [e["detail"]["sim_gap_m"] for e in res.events if e["kind"] == "contact_detected"]
        retried += len(gaps) > 1
        first_gaps.append(gaps[0] if gaps else np.nan)
        print(f"run {i}: {res.state}, detections at {', '.join(f'{g * 1e9:.1f}' for g in gaps)} nm", flush=True)
    g = np.array(first_gaps) * 1e9
    print(
        f"first detection gap over {args.runs} runs: min {np.nanmin(g):.0f}, median {np.nanmedian(g):.0f}, "
        f"p99 {np.nanpercentile(g, 99):.0f}, max {np.nanmax(g):.0f} nm; {retried} landings retried"
    )


if __name__ == "__main__":
    main()
