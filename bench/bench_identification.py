"""Identification time of the default experiment set: on the instrument and computing.

Three figures for the bundled ``identification`` plan (README, Benchmarks):

- the experiments' time on the instrument (simulated seconds of the plan:
  what a board spends on them at its real rate);
- the same run on the simulator as fast as it computes, and the fit of its
  records (``afm identify --target sim``: simulation, records, fit);
- the whole ``afm identify --target tcp://`` against ``afm target-emulator``
  at real time (``--sim-speed 1``): connection, upload, experiments, fit.

The instrument is the bundled stage: two modes are fitted (its third lies
beyond what the 50 kHz loop excites).

Usage: ``python bench/bench_identification.py [--quick]``.
"""

from __future__ import annotations

import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import timed, write


def _emulator_run(folder: Path) -> dict:
    """``afm identify --target tcp://`` against a real-time emulator in its own process."""
    cmd = [sys.executable, "-m", "afm.cli", "target-emulator", "--port", "0", "--sim-speed", "1"]
    em = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        line = em.stdout.readline()
        port = re.search(r"tcp://127\.0\.0\.1:(\d+)", line)[1]
        t0 = time.perf_counter()
        r = subprocess.run(
            [sys.executable, "-m", "afm.cli", "identify", "--target", f"tcp://127.0.0.1:{port}",
             "--modes", "2", "--out", str(folder / "tcp.json")],
            capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        wall = time.perf_counter() - t0
    finally:
        em.terminate()
        em.wait(10)
    if r.returncode != 0:
        raise RuntimeError(r.stdout + r.stderr)
    return {"wall_s": wall, "output": r.stdout}


def main(quick: bool = False) -> dict:
    from afm.design import load_design
    from afm.identification import identify
    from afm.identification.experiments import run_on_simulator
    from afm.model.actuator import load_actuator
    from afm.simulation.config import load_sim_config

    config, design, base = load_sim_config(), load_design(), load_actuator()
    folder = Path(tempfile.mkdtemp(prefix="afm-bench-identify-"))
    run_on_simulator(config, design, folder)  # compiles the loop once
    holder: dict = {}

    def experiments() -> None:
        holder["records"], holder["instrument_s"] = run_on_simulator(config, design, folder)

    sim = timed(experiments, 1 if quick else 3)
    # two modes: the bundled stage's third (31.5 kHz) lies beyond the 50 kHz loop's band (docs/identification.md)
    fit = timed(lambda: identify(holder["records"], base, n_modes=2), 1 if quick else 3)
    tcp = _emulator_run(folder)
    results = {
        "experiments_on_the_instrument_s": holder["instrument_s"],
        "experiments_on_the_simulator": sim,
        "fit": fit,
        "identify_over_tcp_real_time_wall_s": tcp["wall_s"],
        "identify_over_tcp_output": tcp["output"],
    }
    write("identification", results)
    return results


if __name__ == "__main__":
    r = main("--quick" in sys.argv)
    print(f"experiments on the instrument: {r['experiments_on_the_instrument_s']:.2f} s (plan time)")
    print(f"the same on the simulator: {r['experiments_on_the_simulator']['median_s']:.2f} s; fit "
          f"{r['fit']['median_s']:.2f} s")  # fmt: skip
    tcp = r["identify_over_tcp_real_time_wall_s"]
    print(f"afm identify --target tcp:// against the emulator at real time: {tcp:.1f} s")
