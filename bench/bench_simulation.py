"""Simulation benchmarks: the nonlinear hybrid loop against real time, Protocol I on 90 models,
the same linear closed loop with python-control's ``input_output_response``, and the per-sample
cost against the arithmetic lower bound of the state update.
"""

from __future__ import annotations

import os
import subprocess
import sys

import control
import numba
import numpy as np
from common import timed, timed_in_turn, write

from afm.blas_threads import THREAD_VARIABLES
from afm.design import controller_from_doc, load_design, model_from_doc, models_from_doc
from afm.model.controller import closed_loop
from afm.plans import load_plan
from afm.plans.runs import run_plan
from afm.simulation import kernel as kn
from afm.simulation.config import load_sim_config
from afm.simulation.engine import Simulator

#: a large matrix product timed in a child whose BLAS runs one thread (the product's peak on one core)
_ONE_CORE_PRODUCT = """
import time, numpy as np
n = 768
a, b = np.random.default_rng(0).standard_normal((2, n, n))
a @ b
best = float("inf")
for _ in range(5):
    t = time.perf_counter(); a @ b; best = min(best, time.perf_counter() - t)
print(n**3 / best)
"""


def fma_rate() -> float:
    """Peak multiply-adds per second of one core (a large matrix product), the unit of the bound.

    Timed in a child process started with one BLAS thread: here BLAS spreads a product over every
    core (3.86e10 against 2.05e10 multiply-adds per second on the 2-core VM, 2026-12-22), which
    would halve the bound of a loop that runs on one.
    """
    one = dict.fromkeys(THREAD_VARIABLES, "1")  # whatever this process's environment says
    out = subprocess.run(
        [sys.executable, "-c", _ONE_CORE_PRODUCT], env={**os.environ, **one}, capture_output=True, text=True, check=True
    )
    return float(out.stdout)


def state_update_macs(sim: Simulator) -> int:
    """Multiply-adds of one sample's linear state updates (plant + both controllers).

    At the core's peak rate this is the arithmetic lower bound of a sample: everything else the loop
    does (hysteresis, delay line, probe table, PLL, supervision checks, recording) comes on top.
    """
    n_p = sim.plant.Phi.shape[0]
    macs = n_p * (n_p + 1) + n_p  # plant update and output
    for d in sim.discrete:
        macs += d.order * (d.order + 3) + (d.order + 1) * (d.order + 4) + d.order + 2  # on, off, output
    return macs


@numba.njit(nogil=True)
def _core_loop(n, Phi, Gam, Cm, gain, Phi_on, Gam_on, Cc, dcy, dcr, r, x, xc):  # pragma: no cover - compiled
    """The loop's linear core alone, written as the kernel writes it: the online controller's output from its
    state and the reading, its observer update, the plant's update, the reading of the next sample."""
    n_p, n_c = x.size, xc.size
    xn, xcn = np.empty(n_p), np.empty(n_c)
    y = 0.0
    for _ in range(n):
        u = dcy * y + dcr * r
        for i in range(n_c):
            u += Cc[i] * xc[i]
        for i in range(n_c):
            acc = Gam_on[i, 0] * y + Gam_on[i, 1] * r + Gam_on[i, 2] * u
            for m in range(n_c):
                acc += Phi_on[i, m] * xc[m]
            xcn[i] = acc
        for i in range(n_c):
            xc[i] = xcn[i]
        zd = gain * u
        for i in range(n_p):
            acc = Gam[i] * zd
            for m in range(n_p):
                acc += Phi[i, m] * x[m]
            xn[i] = acc
        y = 0.0
        for i in range(n_p):
            x[i] = xn[i]
            y += Cm[i] * x[i]
    return y


def floors(sim: Simulator, n: int, repeat: int) -> dict[str, float]:
    """Seconds per sample of what no rewrite of the kernel's logic takes away (the fastest of ``repeat``).

    ``noise``: the engine's draw of the sample's two normal deviates (numpy's generator; the seeded stream
    is part of the results). ``linear_core``: the online controller and the plant closing the loop through
    the reading, alone (:func:`_core_loop`, the simulator's own matrices): every sample's state depends on the
    last one's, so this chain's latency, not the count of multiply-adds, bounds a sample.
    """
    rng = np.random.default_rng(0)
    noise = timed(lambda: rng.standard_normal((n, 2)), repeat=repeat)["min_s"] / n
    d, p = sim.discrete[1], sim.plant
    args = (p.Phi, p.Gam, p.Cm, float(sim.fs[kn.GAIN]), d.Phi_on, d.Gam_on, d.Cc, float(d.Dcy), float(d.Dcr), 1e-7)
    _core_loop(10, *args, np.zeros(p.Phi.shape[0]), np.zeros(d.order))  # compile
    core = timed(lambda: _core_loop(n, *args, np.zeros(p.Phi.shape[0]), np.zeros(d.order)), repeat=repeat)
    return {"noise": noise, "linear_core": core["min_s"] / n}


#: the simulation settings' effects, switched off one at a time by :func:`per_effect`
EFFECTS = ("hysteresis", "true_delay", "quantisation", "sensor_noise", "drift", "saturation", "probe")


def per_effect(design, cfg, repeat: int) -> dict[str, float]:
    """Seconds per sample (the fastest of ``repeat`` rounds) with every effect on, each one off in turn, all off.

    Where a sample's time goes: ``probe`` off also takes the PLL, the crash guard's estimator and the
    sensor supervision of Delta-f out of the loop. The variants run in turn within each round (as
    ``bench/kernel_ab.py`` does): this VM's speed changes by up to 2x within minutes, which timing one variant
    after the other showed as an effect (every effect on: 391 ns beside 208-215 with one off, 2026-12-24).
    """
    variants = {"all": cfg, "linear": cfg.linear()}
    for name in EFFECTS:
        variants[f"without {name}"] = cfg.model_copy(
            update={name: getattr(cfg, name).model_copy(update={"enabled": False})}
        )
    sims = {}
    for label, c in variants.items():
        sims[label] = sim = Simulator(design, config=c, decimation=50)
        sim.set_reference("hold", value=0.5e-6)
        sim.advance(2000)
    rounds = timed_in_turn({label: (lambda sim=sim: sim.advance(50_000)) for label, sim in sims.items()}, repeat)
    return {label: r["min_s"] / 50_000 for label, r in rounds.items()}  # the least disturbed round


def main(quick: bool = False) -> dict:
    design = load_design()
    cfg = load_sim_config()
    sim = Simulator(design, config=cfg, decimation=50)
    sim.set_reference("hold", value=0.5e-6)
    sim.advance(1000)
    one_second = timed(lambda: sim.advance(50_000), repeat=3 if quick else 10)
    grid = list(models_from_doc(design))
    proto = load_plan("protocol-i")
    protocol_i = timed(
        lambda: [run_plan(design, proto, m, cfg.linear(), decimation=10) for m in grid], repeat=1 if quick else 3
    )
    # the same linear closed loop (c1 on the nominal model, 0.1 s step): our loop vs python-control
    horizon = 0.1
    n = int(horizon * cfg.sample_rate_hz)
    lin = Simulator(design, config=cfg.linear(), decimation=1)
    lin.set_reference("hold", value=1e-6)
    ours = timed(lambda: lin.advance(n), repeat=3 if quick else 10)
    cl = closed_loop(model_from_doc(design.c2.nominal), controller_from_doc(design.c1))
    t = np.linspace(0, horizon, n + 1)
    peer = timed(lambda: control.input_output_response(cl, t, np.full((1, t.size), 1e-6)), repeat=1 if quick else 3)
    macs = state_update_macs(sim)
    rate = fma_rate()
    per_sample = one_second["median_s"] / 50_000
    res = {
        "one_simulated_second_all_effects": one_second,
        "real_time_factor": 1.0 / one_second["median_s"],
        "protocol_i_90_models": protocol_i,
        "linear_loop_0p1s_ours": ours,
        "linear_loop_0p1s_python_control_input_output_response": peer,
        "speedup_vs_python_control": peer["median_s"] / ours["median_s"],
        "per_sample_s": per_sample,
        "state_update_macs_per_sample": macs,
        "core_fma_per_s": rate,
        "lower_bound_per_sample_s": macs / rate,
        "ratio_to_lower_bound": per_sample / (macs / rate),
        "per_sample_s_by_effect": per_effect(design, cfg, repeat=3 if quick else 7),
        "per_sample_s_floors": floors(sim, 50_000, repeat=3 if quick else 7),
    }
    write("simulation", res)
    return res


if __name__ == "__main__":
    import json

    print(json.dumps(main(quick="--quick" in sys.argv), indent=1))
