"""The actuator model (format ``afm-actuator/1``): the schema a model file and a design document share.

One JSON object holds everything physical about the Z actuator: the
fundamental frequency of each actuator of the batch (uncertainty Delta(1)),
the modal shape shared by all of them (frequency ratios, damping,
participation), the ranges of static gain (Delta(2)) and measurement delay
(Delta(3)), the nominal model and the hard limits. A design document carries
the one its grid was built from (:class:`DesignDocument.actuator`), typed:
``doc.actuator.limits.fine_travel_m``. Reading and validating a file is
``afm.model.actuator.load_actuator``.
"""

from __future__ import annotations

import math

from pydantic import ConfigDict, Field, model_validator

from .inputs import InputModel

ACTUATOR_FORMAT = "afm-actuator/1"
#: models of the grid (actuators x gains x delays) at most: the paper's is 90; every candidate of a
#: design is analysed on all of them, and 50 x 100 x 100 would be half a million
MAX_GRID_MODELS = 1000
#: plausibility bounds of a piezo Z stage and its encoder, for a file's values and a spec's model points:
#: a value beyond one is almost always a unit slip (ms for s, nm/V for m/V)
MAX_FUNDAMENTAL_HZ = 1e6
MAX_STATIC_GAIN_M_PER_V = 1e-5
MAX_DELAY_S = 0.1


class _Strict(InputModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ActuatorEntry(_Strict):
    name: str = Field(min_length=1)
    fundamental_hz: float = Field(gt=0, le=MAX_FUNDAMENTAL_HZ)


class Mode(_Strict):
    """One lightly damped eigenmode, relative to the actuator's fundamental."""

    frequency_ratio: float = Field(gt=0, le=100)
    damping_ratio: float = Field(gt=0, lt=1)
    participation: float = Field(description="share of the static gain carried by this mode")


class Range(_Strict):
    """``count`` values equally spaced in [min, max] (the grid) and the box bounds."""

    min: float = Field(gt=0)
    max: float = Field(gt=0)
    count: int = Field(ge=1, le=100)

    @model_validator(mode="after")
    def _ordered(self) -> Range:
        if not (math.isfinite(self.min) and math.isfinite(self.max)):
            raise ValueError("min and max must be finite")
        if self.min > self.max or (self.count > 1 and self.min == self.max):
            raise ValueError(f"need min < max for {self.count} values, got min={self.min}, max={self.max}")
        return self


class Nominal(_Strict):
    actuator: int = Field(ge=1, description="1-based index into 'actuators'")
    static_gain_m_per_v: float = Field(gt=0)
    delay_s: float = Field(gt=0)


class Limits(_Strict):
    u_min_v: float
    u_max_v: float
    fine_travel_m: float = Field(gt=0)
    coarse_travel_m: float = Field(gt=0)
    encoder_resolution_m: float = Field(ge=0)

    @model_validator(mode="after")
    def _order(self) -> Limits:
        if not self.u_min_v < self.u_max_v:
            raise ValueError("u_min_v must be below u_max_v")
        return self


class ActuatorFile(_Strict):
    """Validated content of an ``afm-actuator/1`` file."""

    format: str
    name: str = Field(min_length=1)
    notes: str = ""
    actuators: list[ActuatorEntry] = Field(min_length=1, max_length=50)
    modes: list[Mode] = Field(min_length=1, max_length=10)
    static_gain_m_per_v: Range
    delay_s: Range
    nominal: Nominal
    limits: Limits

    @model_validator(mode="after")
    def _consistent(self) -> ActuatorFile:
        if self.format != ACTUATOR_FORMAT:
            raise ValueError(f"format must be {ACTUATOR_FORMAT!r}, got {self.format!r}")
        total = sum(m.participation for m in self.modes)
        if not math.isclose(total, 1.0, rel_tol=0, abs_tol=1e-6):
            raise ValueError(f"mode participations must sum to 1 (they split the static gain), got {total:.6g}")
        if self.modes[0].frequency_ratio != 1.0:
            raise ValueError("the first mode is the fundamental: its frequency_ratio must be 1.0")
        ratios = [m.frequency_ratio for m in self.modes]
        if sorted(ratios) != ratios or len(set(ratios)) != len(ratios):
            raise ValueError("mode frequency ratios must be strictly increasing")
        if self.nominal.actuator > len(self.actuators):
            raise ValueError(
                f"nominal.actuator is {self.nominal.actuator} but only {len(self.actuators)} actuators are listed"
            )
        g, d = self.static_gain_m_per_v, self.delay_s
        n_grid = len(self.actuators) * g.count * d.count
        if n_grid > MAX_GRID_MODELS:
            raise ValueError(
                f"the grid would hold {n_grid} models ({len(self.actuators)} actuators x {g.count} gains x "
                f"{d.count} delays); at most {MAX_GRID_MODELS}"
            )
        if not g.min <= self.nominal.static_gain_m_per_v <= g.max:
            raise ValueError("nominal.static_gain_m_per_v lies outside static_gain_m_per_v [min, max]")
        if not d.min <= self.nominal.delay_s <= d.max:
            raise ValueError("nominal.delay_s lies outside delay_s [min, max]")
        if d.max > MAX_DELAY_S:
            raise ValueError(f"delay_s.max = {d.max} s is implausible for an encoder (is it in ms?)")
        if g.max > MAX_STATIC_GAIN_M_PER_V:
            raise ValueError(f"static_gain_m_per_v.max = {g.max} m/V is implausible (is it in nm/V?)")
        return self

    @property
    def n_states(self) -> int:
        """Two states per mode plus one for the Pade approximation of the delay."""
        return 2 * len(self.modes) + 1

    @property
    def fundamental_range_hz(self) -> tuple[float, float]:
        f = [a.fundamental_hz for a in self.actuators]
        return min(f), max(f)
