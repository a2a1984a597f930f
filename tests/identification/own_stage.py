"""The identification experiments' hidden stages: what the simulated instrument runs, never shown to ``afm identify``.

Each is the bundled file with its resonances scaled, its modes moved, damped and
weighted otherwise, its softest stage as the nominal (the simulated one), another
gain box and delay. ``python -m tests.identification.own_stage DIR [A|B]`` writes
the file into DIR and prints the truth the tests compare with (what the simulator
does with the file: its hysteresis rule gives the gain range).
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

from afm.model.actuator import default_actuator_path, load_actuator
from afm.simulation.config import load_sim_config
from afm.simulation.hysteresis import hysteresis_for_gain


@dataclass(frozen=True)
class OwnStage:
    freq_factor: float  # on every resonance of the bundled file
    modes: tuple[tuple[float, float, float], ...]  # ratio, damping, participation
    gain_m_per_v: float  # the stage's own static gain
    box_m_per_v: tuple[float, float]
    delay_s: float


STAGES = {
    "A": OwnStage(1.2, ((1.0, 0.03, 0.80), (2.5, 0.02, 0.14), (5.0, 0.012, 0.06)), 20e-9, (18e-9, 26e-9), 0.1e-3),
    "B": OwnStage(0.9, ((1.0, 0.015, 0.75), (2.8, 0.012, 0.17), (5.6, 0.008, 0.08)), 28e-9, (24e-9, 34e-9), 0.18e-3),
}


def own_stage(folder: Path, which: str = "A") -> Path:
    """The hidden stage's ``afm-actuator/1`` file: the simulated stage is its actuator 1 (the softest)."""
    st = STAGES[which]
    raw = json.loads(default_actuator_path().read_text())
    for a in raw["actuators"]:
        a["fundamental_hz"] *= st.freq_factor
    raw["modes"] = [{"frequency_ratio": r, "damping_ratio": z, "participation": p} for r, z, p in st.modes]
    raw["static_gain_m_per_v"] = {"min": st.box_m_per_v[0], "max": st.box_m_per_v[1], "count": 3}
    raw["nominal"] = {"actuator": 1, "static_gain_m_per_v": st.gain_m_per_v, "delay_s": st.delay_s}
    path = folder / f"own-stage-{which}.json"
    path.write_text(json.dumps(raw))
    return path


def truth(stage_file: Path, which: str = "A") -> dict:
    """What the simulated instrument does with that file: its fundamental, modes, gain range and delay."""
    st = STAGES[which]
    params = load_actuator(stage_file)
    hc = load_sim_config().hysteresis
    h = hysteresis_for_gain(
        st.gain_m_per_v, hc.slope_spread, *st.box_m_per_v, hc.n_operators, hc.max_threshold_v, hc.reference_excursion_m
    )
    return {
        "fundamental_hz": params.actuators[0].fundamental_hz,
        "modes": st.modes,
        "slopes": (h.slope_min, h.slope_max),
        "delay_s": st.delay_s,
        "params": params,
    }


if __name__ == "__main__":
    folder = Path(sys.argv[1] if len(sys.argv) > 1 else ".")
    which = sys.argv[2] if len(sys.argv) > 2 else "A"
    folder.mkdir(parents=True, exist_ok=True)
    path = own_stage(folder, which)
    t = truth(path, which)
    modes = ", ".join(f"({r}, {z})" for r, z, _ in t["modes"])
    lo, hi = t["slopes"]
    print(f"wrote {path}")
    print(f"truth: fundamental {t['fundamental_hz']:.1f} Hz; modes (ratio, damping) {modes}; static gain "
          f"{lo * 1e9:.2f} .. {hi * 1e9:.2f} nm/V; delay {t['delay_s'] * 1e6:.1f} us")  # fmt: skip
