"""Simulation settings (format ``afm-sim/1``): rate, nonlinear effects, sample placement, injected faults.

The bundled ``data/simulation/default.json`` switches every effect on. The
controller rate is 50 kHz: the compensator loops run at 4-5e4 rad/s (8 kHz),
the fundamental modes go up to 5.95 kHz (Nyquist 25 kHz), and peers run Z
loops at 20-150 kHz; the plant is discretised exactly for the zero-order
hold, so modes above Nyquist are sampled, not approximated.
"""

from __future__ import annotations

import math
from importlib import resources
from pathlib import Path
from typing import Literal

from pydantic import ConfigDict, Field, model_validator

from afm.documents import read_json, validate_document
from afm.errors import ModelFileError
from afm_shared.schemas.actuator import Limits
from afm_shared.schemas.inputs import InputModel

SIM_FORMAT = "afm-sim/1"


class _Strict(InputModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Toggle(_Strict):
    enabled: bool = True


class HysteresisCfg(_Strict):
    """Prandtl-Ishlinskii hysteresis, one per actuator model (:func:`afm.simulation.hysteresis.hysteresis_for_gain`).

    Each model keeps its static gain: its local slopes span ``slope_spread``
    times its gain, placed so that the average slope from rest over
    ``reference_excursion_m`` is the gain, clipped to the design's gain box.
    """

    enabled: bool = True
    n_operators: int = Field(default=8, ge=2, le=64)
    max_threshold_v: float = Field(default=10.0, gt=0, le=100)
    slope_spread: float = Field(
        default=0.4, gt=0, le=1.0, description="width of a model's span of local slopes, as a fraction of its gain"
    )
    reference_excursion_m: float = Field(
        default=1e-6, gt=0, le=1e-4, description="excursion from rest over which the average slope is the model's gain"
    )


class NoiseCfg(_Strict):
    enabled: bool = True
    rms_m: float = Field(default=1e-9, ge=0, le=1e-7)


class DriftCfg(_Strict):
    """Slow drifts, each a sine of period ``period_s`` whose steepest slope is the given rate.

    Bounded on purpose: the live loop runs for hours. The Delta-f drift of the
    probe file uses the same period.
    """

    enabled: bool = True
    gap_drift_m_per_s: float = Field(default=5e-11, ge=0, le=1e-7, description="thermal drift of the gap")
    gain_aging_per_s: float = Field(default=1e-5, ge=0, le=1e-2, description="relative gain change per second")
    period_s: float = Field(default=1800.0, gt=1, le=1e6)


class CoarseCfg(_Strict):
    enabled: bool = True
    step_m: float = Field(default=0.8e-6, gt=0, le=1.5e-6, description="stick-slip step (below the fine travel)")
    step_jitter: float = Field(default=0.05, ge=0, lt=0.5, description="relative spread of the step size")
    step_duration_s: float = Field(default=2e-3, gt=0, le=0.1)


class ProbeCfg(_Strict):
    enabled: bool = True
    noise: bool = True
    drift: bool = True
    file: str | None = Field(default=None, description="probe file (afm-probe/1); default: the bundled Akiyama probe")


class SampleCfg(_Strict):
    initial_gap_m: float = Field(default=1.0e-6, gt=0, le=1e-2, description="tip-sample gap with the fine stage at 0")
    initial_coarse_m: float = Field(default=0.0, ge=0, le=12e-3)


FaultKind = Literal[
    "position_nan",
    "position_stuck",
    "position_spike",
    "delta_f_nan",
    "delta_f_stuck",
    "delta_f_spike",
    "dust_particle",
    "amplifier_clamp",
    "actuator_gain",
]
#: what ``magnitude`` means for each kind, and its bounds (None: the kind takes no magnitude)
FAULT_MAGNITUDES: dict[str, tuple[str, float, float] | None] = {
    "position_nan": None,  # the position reading is not a number
    "position_stuck": None,  # the position reading keeps its last value
    "position_spike": ("m added to one reading", -2e-6, 2e-6),
    "delta_f_nan": None,
    "delta_f_stuck": None,
    "delta_f_spike": ("Hz added to one reading", -1e3, 1e3),
    "dust_particle": ("m: height of a particle under the tip (the true gap shrinks by it)", 0.0, 1e-6),
    "amplifier_clamp": ("V: the amplifier's output cannot exceed it", -1e3, 1e3),
    "actuator_gain": ("factor on the actuator's static gain (0: the stage does not move)", 0.0, 2.0),
}
SPIKES = ("position_spike", "delta_f_spike")


class FaultCfg(_Strict):
    """One injected fault, on the simulated clock: from ``start_s`` for ``duration_s``.

    A spike lasts one sample (``duration_s`` 0). A dust particle makes the
    *true* gap shrink by ``magnitude`` (the physics and the PLL then produce
    the jump of Delta-f); the sensor kinds replace what the loop reads; the
    amplifier and gain kinds act on the drive. See :data:`FAULT_MAGNITUDES`.
    """

    kind: FaultKind
    start_s: float = Field(ge=0, le=1e6)
    duration_s: float = Field(default=0.0, ge=0, le=1e6)
    magnitude: float = 0.0

    @model_validator(mode="after")
    def _check(self) -> FaultCfg:
        if not all(math.isfinite(v) for v in (self.start_s, self.duration_s, self.magnitude)):
            raise ValueError("start_s, duration_s and magnitude must be finite")
        spec = FAULT_MAGNITUDES[self.kind]
        if spec is None and self.magnitude != 0:
            raise ValueError(f"a {self.kind} fault takes no magnitude")
        if spec is not None:
            what, lo, hi = spec
            if not lo <= self.magnitude <= hi:
                raise ValueError(f"a {self.kind} fault's magnitude ({what}) must lie in [{lo:g}, {hi:g}]")
        if self.kind in SPIKES:
            if self.duration_s != 0:
                raise ValueError(f"a {self.kind} lasts one sample: duration_s must be 0")
            if self.magnitude == 0:
                raise ValueError(f"a {self.kind} needs a non-zero magnitude")
        elif self.duration_s == 0:
            raise ValueError(f"a {self.kind} fault needs duration_s > 0")
        return self


class SimConfig(_Strict):
    """Validated ``afm-sim/1`` settings."""

    format: str = SIM_FORMAT
    notes: str = ""
    sample_rate_hz: float = Field(default=50000.0, ge=5000.0, le=500000.0)
    saturation: Toggle = Toggle()
    hysteresis: HysteresisCfg = HysteresisCfg()
    true_delay: Toggle = Toggle()
    quantisation: Toggle = Toggle()
    sensor_noise: NoiseCfg = NoiseCfg()
    drift: DriftCfg = DriftCfg()
    coarse: CoarseCfg = CoarseCfg()
    probe: ProbeCfg = ProbeCfg()
    sample: SampleCfg = SampleCfg()
    seed: int = Field(default=1, ge=0)
    faults: list[FaultCfg] = Field(default=[], max_length=64, description="injected faults (tests, training)")
    actuator_file: str | None = Field(
        default=None,
        description="the simulated stage, hidden from the design (afm-actuator/1, read as given like probe.file): its "
        "nominal model is the plant when no model is given and its gain range bounds the hysteresis' slopes; "
        "default: the design's own nominal model and box",
    )

    @model_validator(mode="after")
    def _check(self) -> SimConfig:
        if self.format != SIM_FORMAT:
            raise ValueError(f"format must be {SIM_FORMAT!r}, got {self.format!r}")
        if not math.isfinite(self.sample_rate_hz):
            raise ValueError("sample_rate_hz must be finite")
        return self

    @property
    def dt_s(self) -> float:
        return 1.0 / self.sample_rate_hz

    def linear(self) -> SimConfig:
        """The same settings with every nonlinear effect off (the linear grid models)."""
        return self.model_copy(
            update={
                "saturation": Toggle(enabled=False),
                "hysteresis": self.hysteresis.model_copy(update={"enabled": False}),
                "true_delay": Toggle(enabled=False),
                "quantisation": Toggle(enabled=False),
                "sensor_noise": self.sensor_noise.model_copy(update={"enabled": False}),
                "drift": self.drift.model_copy(update={"enabled": False}),
                "probe": self.probe.model_copy(update={"noise": False, "drift": False}),
            }
        )


def default_sim_path() -> Path:
    return Path(str(resources.files("afm") / "data" / "simulation" / "default.json"))


def load_sim_config(path: str | Path | None = None) -> SimConfig:
    """Read and validate simulation settings (default: every effect on), and the actuator file they name."""
    p = Path(path) if path is not None else default_sim_path()
    cfg = parse_sim_config(read_json(p, "simulation settings file", ModelFileError), str(p))
    if cfg.actuator_file is not None:
        from afm.model.actuator import load_actuator

        try:  # now, not when a simulator is first built: a bad file is refused where it is named
            load_actuator(cfg.actuator_file)
        except ModelFileError as exc:
            raise ModelFileError(f"{p}: actuator_file: {exc}") from None
    return cfg


def stage_limits(cfg: SimConfig) -> Limits:
    """The simulated stage's own limits: its hidden actuator file's, else the bundled model's.

    A design's may be narrower, never wider (``afm.targets.target.check_within_limits``).
    """
    from afm.model.actuator import load_actuator

    return load_actuator(cfg.actuator_file).limits


def parse_sim_config(raw: object, source: str = "simulation settings") -> SimConfig:
    return validate_document(raw, SimConfig, ModelFileError, source, "simulation settings")
