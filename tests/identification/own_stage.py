"""The identification experiments' hidden stage: what the simulated instrument runs, never shown to ``afm identify``.

Its modes moved, damped and weighted otherwise than the bundled, the file's
stiffest stage replaced by its softest as the nominal (the simulated one),
another gain box and delay. ``python -m tests.identification.own_stage DIR``
writes the file into DIR and prints the truth the tests compare with (what
the simulator does with the file: its hysteresis rule gives the gain range).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from afm.model.actuator import default_actuator_path, load_actuator
from afm.simulation.config import load_sim_config
from afm.simulation.hysteresis import hysteresis_for_gain

GAIN = 20e-9  # m/V: the stage's own static gain (bundled nominal: 12.4 nm/V)
BOX = (18e-9, 26e-9)
DELAY_S = 0.1e-3
MODES = ((1.0, 0.03, 0.80), (2.5, 0.02, 0.14), (5.0, 0.012, 0.06))  # ratio, damping, participation


def own_stage(folder: Path) -> Path:
    """The hidden stage's ``afm-actuator/1`` file: the simulated stage is its actuator 1, at 2.64 kHz."""
    raw = json.loads(default_actuator_path().read_text())
    for a in raw["actuators"]:
        a["fundamental_hz"] *= 1.2
    raw["modes"] = [{"frequency_ratio": r, "damping_ratio": z, "participation": p} for r, z, p in MODES]
    raw["static_gain_m_per_v"] = {"min": BOX[0], "max": BOX[1], "count": 3}
    raw["nominal"] = {"actuator": 1, "static_gain_m_per_v": GAIN, "delay_s": DELAY_S}
    path = folder / "own-stage.json"
    path.write_text(json.dumps(raw))
    return path


def truth(stage_file: Path) -> dict:
    """What the simulated instrument does with that file: its fundamental, modes, gain range and delay."""
    params = load_actuator(stage_file)
    hc = load_sim_config().hysteresis
    h = hysteresis_for_gain(GAIN, hc.slope_spread, *BOX, hc.n_operators, hc.max_threshold_v, hc.reference_excursion_m)
    return {
        "fundamental_hz": params.actuators[0].fundamental_hz,
        "slopes": (h.slope_min, h.slope_max),
        "delay_s": DELAY_S,
        "params": params,
    }


if __name__ == "__main__":
    folder = Path(sys.argv[1] if len(sys.argv) > 1 else ".")
    folder.mkdir(parents=True, exist_ok=True)
    path = own_stage(folder)
    t = truth(path)
    modes = ", ".join(f"({r}, {z})" for r, z, _ in MODES)
    lo, hi = t["slopes"]
    print(f"wrote {path}")
    print(f"truth: fundamental {t['fundamental_hz']:.1f} Hz; modes (ratio, damping) {modes}; static gain "
          f"{lo * 1e9:.2f} .. {hi * 1e9:.2f} nm/V; delay {DELAY_S * 1e6:.1f} us")  # fmt: skip
