"""A stage the design does not know: the bundled actuator with other resonances, gain box and delay.

The truth behind ``actuator_file`` (``afm-sim/1``) and ``afm target-emulator --actuator`` in the tests.
"""

from __future__ import annotations

import json
from pathlib import Path

from afm.model.actuator import default_actuator_path

HIDDEN_GAIN = 20e-9  # m/V: the bundled nominal is 12.4 nm/V
HIDDEN_BOX = (18e-9, 26e-9)  # m/V: the bundled box is 12.4-32.4 nm/V
HIDDEN_DELAY_S = 0.1e-3  # the bundled nominal: 0.25 ms
FREQ_FACTOR = 1.2  # every resonance of every stage


def hidden_actuator(folder: Path) -> Path:
    """Write the hidden stage's ``afm-actuator/1`` file into ``folder``; returns its path."""
    raw = json.loads(default_actuator_path().read_text())
    for a in raw["actuators"]:
        a["fundamental_hz"] *= FREQ_FACTOR
    raw["static_gain_m_per_v"] = {"min": HIDDEN_BOX[0], "max": HIDDEN_BOX[1], "count": 3}
    nominal = raw["nominal"]["actuator"]
    raw["nominal"] = {"actuator": nominal, "static_gain_m_per_v": HIDDEN_GAIN, "delay_s": HIDDEN_DELAY_S}
    path = folder / "hidden.json"
    path.write_text(json.dumps(raw))
    return path
