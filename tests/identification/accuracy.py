"""The identification's errors on the hidden actuators of its tests: ``python -m tests.identification.accuracy``."""

from __future__ import annotations

import tempfile
from pathlib import Path

from afm.identification import identify, read_records
from afm.model.actuator import load_actuator
from tests.identification.test_identify import HIDDEN, _records


def main() -> None:
    for name, h in HIDDEN.items():
        with tempfile.TemporaryDirectory() as d:
            res = identify(read_records(_records(Path(d), h, seed=7)), load_actuator())
        a = res.actuator
        truth_f = [h.fundamentals_hz[int(x.name.split()[-1]) - 1] for x in a.actuators]
        errors = {
            "fundamental": max(abs(x.fundamental_hz / f - 1) for x, f in zip(a.actuators, truth_f, strict=True)),
            "mode ratios": max(abs(m.frequency_ratio / r - 1) for m, r in zip(a.modes, h.ratios, strict=True)),
            "damping": max(abs(m.damping_ratio / z - 1) for m, z in zip(a.modes, h.damping, strict=True)),
            "gain range": max(
                abs(a.static_gain_m_per_v.min / h.slope_min_m_per_v - 1),
                abs(a.static_gain_m_per_v.max / h.slope_max_m_per_v - 1),
            ),
        }
        delay_us = max(abs(x.delay_s - h.delay_s) for x in res.dynamics) * 1e6
        print(f"{name}: " + ", ".join(f"{k} {v:.2%}" for k, v in errors.items()) + f", delay {delay_us:.2f} us")


if __name__ == "__main__":
    main()
