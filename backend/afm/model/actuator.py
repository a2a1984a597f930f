"""The actuator model file (format ``afm-actuator/1``) and its validation.

One JSON file holds everything physical about the Z actuator: the
fundamental frequency of each actuator of the batch (uncertainty Delta(1)),
the modal shape shared by all of them (frequency ratios, damping,
participation), the ranges of static gain (Delta(2)) and measurement delay
(Delta(3)), the nominal model and the hard limits. Users replace the bundled
reconstruction with their own identified actuator; everything is validated
on load and every problem is named.
"""

from __future__ import annotations

import math
from importlib import resources
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, model_validator

from afm.documents import read_json, validate_document
from afm.errors import ModelFileError

ACTUATOR_FORMAT = "afm-actuator/1"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ActuatorEntry(_Strict):
    name: str = Field(min_length=1)
    fundamental_hz: float = Field(gt=0, le=1e6)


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
        if not g.min <= self.nominal.static_gain_m_per_v <= g.max:
            raise ValueError("nominal.static_gain_m_per_v lies outside static_gain_m_per_v [min, max]")
        if not d.min <= self.nominal.delay_s <= d.max:
            raise ValueError("nominal.delay_s lies outside delay_s [min, max]")
        if d.max > 0.1:
            raise ValueError(f"delay_s.max = {d.max} s is implausible for an encoder (is it in ms?)")
        if g.max > 1e-5:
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


def default_actuator_path() -> Path:
    """Path of the bundled SLC-1720 reconstruction."""
    return Path(str(resources.files("afm") / "data" / "actuators" / "slc1720.json"))


def actuator_names() -> list[str]:
    """Names of the models the tool ships (``slc1720``): what a spec's ``actuator_name`` may say."""
    folder = resources.files("afm") / "data" / "actuators"
    return sorted(p.name.removesuffix(".json") for p in folder.iterdir() if p.name.endswith(".json"))


def load_named_actuator(name: str) -> ActuatorFile:
    """A shipped model by name (see :func:`actuator_names`); only those files are ever read."""
    if name not in actuator_names():
        raise ModelFileError(f"unknown actuator model {name!r}; available: {', '.join(actuator_names())}")
    return load_actuator(Path(str(resources.files("afm") / "data" / "actuators" / f"{name}.json")))


def load_actuator(path: str | Path | None = None) -> ActuatorFile:
    """Read and validate an actuator model file.

    Parameters
    ----------
    path : str or Path, optional
        An ``afm-actuator/1`` JSON file. Default: the bundled reconstruction
        of the paper's SLC-1720 actuators.

    Returns
    -------
    ActuatorFile

    Raises
    ------
    ModelFileError
        The file is missing, not JSON, or inconsistent; the message names the
        offending field.
    """
    p = Path(path) if path is not None else default_actuator_path()
    return parse_actuator(read_json(p, "actuator model file", ModelFileError), source=str(p))


def parse_actuator(raw: object, source: str = "<data>") -> ActuatorFile:
    """Validate an already-parsed actuator document (see :func:`load_actuator`)."""
    return validate_document(raw, ActuatorFile, ModelFileError, source, "an actuator model file")
