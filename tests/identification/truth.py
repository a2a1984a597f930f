"""Records of a hidden actuator: what a lab's stage would give, from a truth the identification does not see.

The truth is the product's own physics with other numbers: the modal
dynamics of :func:`afm.model.plant.actuator_model` (its mechanical part,
discretised exactly with a zero-order hold at the record's rate), a true
measurement delay of whole samples, the Prandtl-Ishlinskii hysteresis of
:mod:`afm.simulation.hysteresis` for the quasi-static sweeps, the encoder's
quantisation and a position noise.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import signal

from afm.identification.records import write_record
from afm.model.actuator import ActuatorFile, load_actuator
from afm.model.plant import actuator_model, modal_part
from afm.simulation.hysteresis import prandtl_ishlinskii, static_curve

ENCODER_M = 5e-9
NOISE_M = 1e-9


@dataclass(frozen=True)
class HiddenActuator:
    """A stage family the identification must find: its modes, gains and delay."""

    fundamentals_hz: tuple[float, ...]
    ratios: tuple[float, ...]
    damping: tuple[float, ...]
    participation: tuple[float, ...]
    slope_min_m_per_v: float
    slope_max_m_per_v: float
    delay_s: float

    def params(self) -> ActuatorFile:
        raw = load_actuator().model_dump()
        raw["modes"] = [
            {"frequency_ratio": r, "damping_ratio": z, "participation": p}
            for r, z, p in zip(self.ratios, self.damping, self.participation, strict=True)
        ]
        return ActuatorFile.model_validate(raw)


def dynamics_record(
    path: Path,
    hidden: HiddenActuator,
    stage: int,
    *,
    seed: int,
    fs_hz: float = 50_000.0,
    seconds: float = 2.0,
    rms_v: float = 1.0,
    offset_v: float = 20.0,
) -> Path:
    """A random-phase multisine (10 Hz lines, 20 Hz..22 kHz) around ``offset_v``, the stage's response read."""
    rng = np.random.default_rng(seed)
    n = round(seconds * fs_hz)
    t = np.arange(n) / fs_hz
    period = round(0.1 * fs_hz)  # one period of the multisine: 0.1 s, lines every 10 Hz
    spectrum = np.zeros(period // 2 + 1, complex)
    lines = np.arange(2, round(22_000.0 * period / fs_hz) + 1)
    spectrum[lines] = np.exp(1j * rng.uniform(0, 2 * np.pi, lines.size))
    one = np.fft.irfft(spectrum, period)
    u = np.tile(one, n // period + 1)[:n]
    u = offset_v + u * rms_v / u.std()
    m = actuator_model(hidden.params(), hidden.fundamentals_hz[stage], hidden.slope_min_m_per_v, hidden.delay_s)
    a, b, c = modal_part(m)
    ad, bd, cd, dd, _ = signal.cont2discrete((a, b, c, np.zeros((1, 1))), 1 / fs_hz, method="zoh")
    num, den = signal.ss2tf(ad, bd, cd, dd)
    y = signal.lfilter(num[0], den, u - offset_v)[:, None]
    z = y[:, 0] + hidden.slope_min_m_per_v * offset_v
    k = round(hidden.delay_s * fs_hz)
    z = np.concatenate([np.full(k, z[0]), z[: n - k]])  # the measurement delay, whole samples
    z = np.round((z + rng.normal(0, NOISE_M, n)) / ENCODER_M) * ENCODER_M
    return write_record(path, "dynamics", f"stage {stage + 1}", t, u, z)


def hysteresis_record(
    path: Path, hidden: HiddenActuator, stage: int, *, seed: int, fs_hz: float = 2000.0, u_noise_v: float = 0.0
) -> Path:
    """Quasi-static triangles at 10 V/s: 0 -> 60 -> 0 V, then 20 <-> 45 V twice (``u_noise_v``: a measured voltage)."""
    rng = np.random.default_rng(seed)
    rate = 10.0 / fs_hz
    legs = [(0.0, 60.0), (60.0, 0.0), (0.0, 20.0), (20.0, 45.0), (45.0, 20.0), (20.0, 45.0), (45.0, 20.0)]
    u = np.concatenate([np.arange(a, b, rate if b > a else -rate) for a, b in legs])
    h = prandtl_ishlinskii(hidden.slope_min_m_per_v, hidden.slope_max_m_per_v, 8, 10.0)
    z = static_curve(h, u)
    z = np.round((z + rng.normal(0, NOISE_M, u.size)) / ENCODER_M) * ENCODER_M
    u = u + rng.normal(0, u_noise_v, u.size) if u_noise_v else u
    return write_record(path, "hysteresis", f"stage {stage + 1}", np.arange(u.size) / fs_hz, u, z)
