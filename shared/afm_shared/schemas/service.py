"""Request and response bodies of the service's REST API (jobs, designs, sweeps, health)."""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from .design_spec import DesignSpec
from .inputs import InputModel
from .loop import TARGET_KIND, UNIX_TIME

#: the bundled design presets (``afm/data/presets/<name>.json``; a test keeps the two lists equal)
PresetName = Literal["paper"]

#: why the service refuses ``actuator_file`` (it reads no file a client names)
ACTUATOR_FILE_REFUSED = (
    "the service reads no files named by clients: send the actuator model inline as actuator_model "
    "(the JSON object of an afm-actuator/1 file) or name a model the service ships with actuator_name (slc1720)"
)

JobStateName = Literal["queued", "running", "done", "failed", "cancelled"]
SweepStateName = Literal["running", "done", "failed", "interrupted"]

#: columns of every approach/retract CSV (``afm sweep`` and ``GET /api/sweeps/{id}.csv``)
SWEEP_CSV_COLUMNS = (
    "time_s",
    "z_ref_m",
    "z_m",
    "delta_f_hz",
    "delta_f_detrended_hz",
    "u_v",
    "branch",
    "cycle",
)
#: the columns a sweep records and the store keeps; the detrended Delta-f is derived from the whole record
SWEEP_RECORDED_COLUMNS = tuple(c for c in SWEEP_CSV_COLUMNS if c != "delta_f_detrended_hz")


class _Msg(BaseModel):
    model_config = ConfigDict(extra="forbid")


class HealthResponse(_Msg):
    status: Literal["ok", "degraded"]
    version: str
    target_kind: Literal["sim", "tcp"] = Field(description=TARGET_KIND)
    target_address: str | None = None
    loop_process: bool = Field(
        default=False,
        description="the simulated instrument runs in a process of its own, reached at target_address "
        "(afm serve --loop-process)",
    )
    target_online: bool
    loop_mode: str
    loop_rate_hz: float
    deadline_misses: int
    worst_lateness_s: float
    sim_speed: float | None = Field(
        default=None,
        description="simulated seconds per wall-clock second of the simulated target (1: real time); "
        "None for a hardware target",
    )
    loop_scheduling: str | None = Field(
        default=None,
        description="how the simulated loop's thread is scheduled: 'SCHED_RR priority 1' where the system grants "
        "real-time scheduling, else 'normal (...)' with the reason; None for a hardware target",
    )
    uptime_s: float


class ServiceDesignSpec(DesignSpec):
    """A design spec as the service takes it: the actuator model inline or by name, never a file path."""

    actuator_file: None = Field(
        default=None, description="not accepted by the service: " + ACTUATOR_FILE_REFUSED.split(": ", 1)[1]
    )

    @field_validator("actuator_file", mode="before")
    @classmethod
    def _no_path(cls, v: object) -> None:
        if v is not None:
            raise ValueError(ACTUATOR_FILE_REFUSED)
        return None


class DesignRequest(_Msg, InputModel):
    """``POST /api/designs``: a bundled preset by name, or a full spec."""

    preset: PresetName | None = Field(default=None, description="a bundled spec by name")
    spec: ServiceDesignSpec | None = None

    @model_validator(mode="after")
    def _one(self) -> DesignRequest:
        if (self.preset is None) == (self.spec is None):
            raise ValueError("give exactly one of 'preset' or 'spec'")
        return self


class JobCreated(_Msg):
    job_id: str


class JobResponse(_Msg):
    job_id: str
    kind: Literal["design"]
    state: JobStateName
    progress: float = Field(ge=0, le=1)
    message: str
    result_id: str | None = None
    created_at: float = Field(description=UNIX_TIME)
    finished_at: float | None = Field(default=None, description=UNIX_TIME)


class DesignSummary(_Msg):
    design_id: str
    name: str
    created_at: float = Field(description=UNIX_TIME)
    source: Literal["bundled", "job"]
    meets_specs: bool
    c1_order: int
    c2_order: int
    summary: list[str]


class SweepRequest(_Msg, InputModel):
    """A force-distance characterisation sweep (controller 2, sine reference).

    The size of the sine is given either as its amplitude ``amplitude_m``
    (A: the reference is ``center + A sin(omega t)``) or as its peak-to-peak
    range ``range_m`` (2A, the distance the reference travels, the paper's
    "range displacement" of Fig. 19), never both. After validation
    ``amplitude_m`` always holds A; ``range_m`` keeps the range when that is
    what was given (it is not serialised: the dump carries ``amplitude_m``
    only, so that a dumped request validates again).

    The sine is centred so that its top reaches the contact threshold the
    landing found (``center_m`` = None) or on a given fine-stage position,
    and must stay inside the fine travel.
    """

    omega_rad_s: float = Field(gt=0, le=100, description="angular frequency of the sine reference, rad/s")
    amplitude_m: float | None = Field(
        default=None,
        gt=0,
        le=0.75e-6,
        description="sine amplitude A, m (the reference spans 2A peak to peak, at most the 1.5 um fine travel); "
        "give amplitude_m or range_m",
    )
    range_m: float | None = Field(
        default=None,
        gt=0,
        le=1.5e-6,
        exclude=True,
        description="peak-to-peak range 2A of the sine, m (the paper's 'range displacement'; at most the 1.5 um "
        "fine travel); give amplitude_m or range_m",
    )
    cycles: int = Field(ge=1, le=50)
    center_m: float | None = Field(
        default=None, ge=0, le=1.5e-6, description="default: the top of the sine at the landing's contact threshold"
    )
    detrend: bool = True
    record_rate_hz: float = Field(
        default=5000.0, ge=1.0, le=50000.0, description="samples per second kept in the record (the loop runs faster)"
    )

    @model_validator(mode="before")
    @classmethod
    def _one_size(cls, data: object) -> object:
        if isinstance(data, dict):
            has_a = data.get("amplitude_m") is not None
            has_r = data.get("range_m") is not None
            if has_a and has_r:
                raise ValueError(
                    "give either amplitude_m (the sine amplitude A) or range_m (the peak-to-peak range 2A), not both"
                )
            if not has_a and not has_r:
                raise ValueError("give the size of the sine: amplitude_m (amplitude A) or range_m (peak-to-peak 2A)")
        return data

    @model_validator(mode="after")
    def _finite(self) -> SweepRequest:
        for name in ("omega_rad_s", "amplitude_m", "range_m", "center_m", "record_rate_hz"):
            v = getattr(self, name)
            if v is not None and not math.isfinite(v):
                raise ValueError(f"{name} must be finite")
        if self.amplitude_m is None:
            self.amplitude_m = 0.5 * self.range_m
        return self

    @property
    def peak_to_peak_m(self) -> float:
        """The distance the reference travels from the bottom to the top of the sine, 2A, m."""
        return 2.0 * self.amplitude_m

    @property
    def size_given_as(self) -> Literal["amplitude_m", "range_m"]:
        return "range_m" if self.range_m is not None else "amplitude_m"


class SweepCreated(_Msg):
    sweep_id: str


class SweepSummary(_Msg):
    sweep_id: str
    state: SweepStateName
    created_at: float = Field(description=UNIX_TIME)
    design_id: str | None
    omega_rad_s: float
    amplitude_m: float
    cycles: int
    center_m: float | None = Field(
        description="centre of the sine: as asked, or where the landing put it (null: a record from before it was kept)"
    )
    n_samples: int
    message: str = ""
    max_slope_hz_per_m: float | None = Field(default=None, description="steepest slope of the approach branch")
    loop_area_hz_m: float | None = Field(
        default=None, description="area between the approach and retract branches (the hysteresis of Fig. 19)"
    )
    separation_hz: float | None = Field(
        default=None, description="largest difference of the branches' mean Delta-f at one position (detrended)"
    )
    separation_sigma: float | None = Field(
        default=None, description="that separation in standard deviations of the free-space noise"
    )
    margin_m: float | None = Field(
        default=None,
        description="simulated target only: the smallest true tip-sample gap less the touch gap (> 0: never touched)",
    )


class LeaseInfo(_Msg):
    """``GET/POST/DELETE /api/lease``: who holds operator control, and until when.

    One client at a time holds control. Every control request renews the
    lease; it lapses ``duration_s`` after the last one unless released.
    """

    held: bool
    holder: str | None = Field(default=None, description="X-AFM-Client name of the holder")
    expires_at: float | None = Field(default=None, description="when the lease lapses: " + UNIX_TIME)
    expires_in_s: float | None = Field(default=None, description="seconds left on the lease")
    duration_s: float = Field(description="lease length granted by each control request")


class LeaseGrant(LeaseInfo):
    """``POST /api/lease``: the lease, and the secret id its holder sends as ``X-AFM-Lease``."""

    lease_id: str = Field(description="send it as the X-AFM-Lease header of the next control requests; keep it secret")


class EventEntry(_Msg):
    """One entry of the audit log: what happened, when, and on whose command."""

    event_id: int = Field(description="increases with every event logged")
    time: float = Field(description="unix time of the event")
    kind: str = Field(description="e.g. fault, limit_hit, retract, sweep_started, recovery, lease_acquired")
    origin: str = Field(description="who caused it: the loop, an operator's client, the service, safety")
    message: str
    detail: dict = Field(default={}, description="kind-specific values (SI units); undefined numbers are null")


class EventPage(_Msg):
    """``GET /api/events``: a page of the audit log, newest first."""

    events: list[EventEntry]
    next_before_id: int | None = Field(
        default=None, description="pass as before_id to get the next (older) page; null: this is the last page"
    )


class ErrorResponse(_Msg):
    """Body of every 4xx answer except 422: what went wrong, in one sentence."""

    detail: str


class ValidationProblem(_Msg):
    loc: list[str | int] = Field(description="where the problem is, e.g. ['body', 'spec', 'c1', 'blocks', 0]")
    msg: str
    type: str


class ValidationErrorResponse(_Msg):
    """Body of a 422 answer: each problem with its location, plus a one-line summary."""

    detail: list[ValidationProblem]
    message: str = Field(description="all problems on one line, each prefixed by its dotted location")


IdentificationStateName = Literal["idle", "running", "done", "failed"]


class IdentificationRequest(_Msg, InputModel):
    """``POST /api/identification``: run the identification experiments on the instrument and fit their records."""

    stage: str = Field(
        default="stage 1", min_length=1, max_length=64, pattern=r"^[ -~]+$", description="the stage's name in the model"
    )
    modes: int = Field(default=3, ge=1, le=10, description="modes to fit")


class IdentificationStatus(_Msg):
    """The service's identification run: what runs, and once done the identified model with its evidence."""

    state: IdentificationStateName
    run_id: str | None = None
    stage: str | None = None
    message: str = ""
    started_at: float | None = Field(default=None, description=UNIX_TIME)
    finished_at: float | None = Field(default=None, description=UNIX_TIME)
    instrument_s: float | None = Field(default=None, description="the experiments' time on the instrument")
    actuator: dict | None = Field(default=None, description="the identified afm-actuator/1 model (state done)")
    summary: list[str] = Field(default=[], description="the fit in a few lines: stage, modes, gain range, delay")
    notes: list[str] = Field(default=[], description="what the fit left out and why")
