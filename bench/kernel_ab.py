"""A change of the compiled loop measured against the loop as it is: both in one process, interleaved.

    python bench/kernel_ab.py CHANGED_KERNEL.py [--rounds N] [--linear]

``CHANGED_KERNEL.py`` is a copy of ``afm/simulation/kernel.py`` with the change. Two simulators with the same
seed run the same reference; each round advances one by 50,000 samples through the loop as it is (A), the other
through the changed one (B). Printed: whether the records of their first 20,000 samples are identical (or how far
apart, relative to each column's largest value), then ns per sample of each, and B/A of the fastest round and of
the first quartile.

Why one process, interleaved: this VM's speed changes by up to 2x within minutes (a copy of the loop measured
against itself in separate processes, in turn: 5-10 % apart either way), which hides the few per cent a change
of the loop makes; within one process, round after round, a copy measured 1.002 / 1.007 against itself.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time

import numpy as np

import afm.simulation.engine as engine
import afm.simulation.kernel as kernel_a
from afm.design import load_design
from afm.simulation.config import load_sim_config

SAMPLES_PER_ROUND = 50_000


def load_kernel(path: str):
    """The changed loop as a module of its own (its compiled code cached beside the file)."""
    spec = importlib.util.spec_from_file_location("afm.simulation.kernel_b", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def compare(kernel_b, rounds: int, linear: bool) -> dict:
    cfg = load_sim_config()
    cfg = cfg.linear() if linear else cfg
    design = load_design()

    def simulator() -> engine.Simulator:
        sim = engine.Simulator(design, config=cfg, decimation=50)
        sim.set_reference("hold", value=0.5e-6)
        return sim

    sims = {"A": (simulator(), kernel_a), "B": (simulator(), kernel_b)}
    records = {}
    for name, (sim, k) in sims.items():  # the engine calls its module's ``kn.run``: pointed at each in turn
        engine.kn = k
        records[name] = sim.advance(20_000)[2].data
    engine.kn = kernel_a
    a, b = records["A"], records["B"]
    scale = np.maximum(np.abs(a).max(axis=0), 1e-300)
    ns = {"A": [], "B": []}
    try:
        for _ in range(rounds):
            for name, (sim, k) in sims.items():
                engine.kn = k
                t = time.perf_counter()
                sim.advance(SAMPLES_PER_ROUND)
                ns[name].append((time.perf_counter() - t) / SAMPLES_PER_ROUND * 1e9)
    finally:
        engine.kn = kernel_a
    return {
        "records_identical": bool(np.array_equal(a, b)),
        "records_max_relative_difference": float(np.max(np.abs(a - b) / scale)),
        **{f"{k}_ns_min": float(np.min(v)) for k, v in ns.items()},
        **{f"{k}_ns_p25": float(np.percentile(v, 25)) for k, v in ns.items()},
        "B_over_A_min": float(np.min(ns["B"]) / np.min(ns["A"])),
        "B_over_A_p25": float(np.percentile(ns["B"], 25) / np.percentile(ns["A"], 25)),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("kernel", help="a copy of afm/simulation/kernel.py with the change")
    p.add_argument("--rounds", type=int, default=20)
    p.add_argument("--linear", action="store_true", help="every nonlinear effect off (the loop's own cost)")
    args = p.parse_args(argv)
    res = compare(load_kernel(args.kernel), args.rounds, args.linear)
    for key, value in res.items():
        print(f"{key}: {value:.4g}" if isinstance(value, float) else f"{key}: {value}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
