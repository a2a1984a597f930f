"""The live loop: its state, the operator's commands, telemetry frames and events.

Shared by the backend (which serves them), the browser UI and scripts.
Every quantity is SI: metres, volts, seconds, hertz, rad/s.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

ControllerName = Literal["c1", "c2", "force", "none"]
SelectorPosition = Literal["controller2", "force"]
LoopMode = Literal[
    "retracted",  # fine stage at 0 under controller 1, no protocol running
    "approaching",  # coarse/fine approach or the landing step, no force detected yet
    "landing",  # force detected, controller 2 characterising towards the contact threshold
    "in_contact_region",  # landed: controller 2 holds the tip inside the force region
    "force_control",  # the selector is on force control: constant Delta-f regulation
    "sweeping",  # a force-distance characterisation sweep is running
    "retracting",  # retract in progress (operator, protocol or safety)
    "fault",  # a safety rule tripped; the tip was retracted; see last_fault
    "offline",  # hardware target not reachable
]

#: controller codes used in telemetry arrays
CONTROLLER_CODES: dict[str, int] = {"none": 0, "c1": 1, "c2": 2, "force": 3}


class _Msg(BaseModel):
    model_config = ConfigDict(extra="forbid")


def _finite(name: str, v: float) -> float:
    if not math.isfinite(v):
        raise ValueError(f"{name} must be a finite number")
    return v


class SelectorRequest(_Msg):
    """Paper Fig. 20a selector: controller 2 (position 2) or force control (position 1)."""

    position: SelectorPosition


#: the safe setpoint range of the shipped probe (``data/probe/akiyama.json``): from its contact threshold
#: (-0.4 Hz, the deepest the landing characterises) to its detection level (-0.1 Hz), the range the targets
#: enforce (``GET /api/loop`` -> limits.setpoint_min_hz/max_hz; a test keeps these equal to the shipped probe's)
SETPOINT_MIN_HZ = -0.4
SETPOINT_MAX_HZ = -0.1


class ForceSetpointRequest(_Msg):
    """Delta-f setpoint of the force controller, Hz (negative: attractive region).

    The schema bounds are the shipped probe's safe range; a loop running
    another probe checks its own limits too (422 outside them).
    """

    delta_f_hz: float = Field(
        ge=SETPOINT_MIN_HZ,
        le=SETPOINT_MAX_HZ,
        description="between the crash limit (with a 20 % margin) and the detection level of the probe, Hz",
    )

    @field_validator("delta_f_hz")
    @classmethod
    def _f(cls, v: float) -> float:
        return _finite("delta_f_hz", v)


class LoadDesignRequest(_Msg):
    design_id: str = Field(min_length=1, max_length=64)


class LandRequest(_Msg):
    """Run the landing (Protocol II, or Protocol III steps 1-2 with the coarse approach)."""

    protocol: Literal["protocol-ii", "protocol-iii"] = "protocol-iii"


class RetractRequest(_Msg):
    """What a client should send with a retract: nothing at all is fine too.

    The service never refuses a retract for its body: a reason that is not a
    string, longer than 200 characters or null, extra fields or a body that
    is no JSON are sanitised, and the response's ``warnings`` say how.
    """

    reason: str = Field(default="operator", max_length=200)


class RetractResponse(_Msg):
    """``POST /api/loop/retract``: what happened to the tip and to the audit record."""

    accepted: bool = Field(description="always true: the retract is never refused")
    origin: str = Field(description="client name (sanitised) @ address, as logged")
    delivered: bool = Field(description="the target took the retract; false: offline, its link watchdog retracts")
    audit: Literal["written", "pending", "failed"] = Field(
        description="the audit record: on disk, still queued behind a slow disk, or not written (see warnings)"
    )
    warnings: list[str] = Field(default=[], description="what was sanitised or went wrong; the retract ran anyway")


class SwitchInfo(_Msg):
    time_s: float
    from_controller: ControllerName
    to_controller: ControllerName
    jump_v: float = Field(description="|U_incoming - U_outgoing| at the switch sample, V")


class SafetyLimits(_Msg):
    crash_delta_f_hz: float = Field(description="Delta-f at or below which the tip is retracted at once")
    abort_abs_delta_f_hz: float = Field(description="|Delta-f| above which everything aborts (global guard)")
    u_min_v: float
    u_max_v: float
    fine_travel_m: float
    setpoint_min_hz: float
    setpoint_max_hz: float


class LoopState(_Msg):
    """``GET /api/loop``: everything an operator needs to see at a glance."""

    target_kind: Literal["sim", "tcp"]
    target_online: bool
    mode: LoopMode
    online_controller: ControllerName
    selector: SelectorPosition
    protocol: str | None = None
    phase: str | None = None
    design_id: str | None = None
    design_name: str | None = None
    time_s: float
    z_m: float
    z_ref_m: float
    delta_f_hz: float
    u_v: float
    coarse_position_m: float
    force_setpoint_hz: float
    contact_detected: bool
    detection_z_m: float | None = Field(default=None, description="fine-stage position of the landing's detection (m)")
    threshold_z_m: float | None = Field(
        default=None, description="fine-stage position where the landing reached the contact threshold (m)"
    )
    last_switch: SwitchInfo | None = None
    last_fault: str | None = None
    sweep_id: str | None = None
    limits: SafetyLimits
    pid_slope_hz_per_m: float | None = None
    phase_names: list[str] = Field(default=[], description="names of the protocol's phases: telemetry 'phase' codes")
    lease_holder: str | None = Field(default=None, description="client holding operator control, if any")


class EventMsg(_Msg):
    """A discrete event of the loop or the service (streamed and logged)."""

    type: Literal["event"] = "event"
    kind: Literal[
        "contact_detected",
        "contact_threshold",
        "switch",
        "limit_hit",
        "retract",
        "fault",
        "protocol_phase",
        "protocol_done",
        "sweep_started",
        "sweep_done",
        "job_progress",
        "design_loaded",
        "target_offline",
        "target_online",
        "selector",
        "setpoint",
        "storage_fault",
    ]
    time_s: float = Field(description="loop time of the event (s)")
    wall_time: float = Field(description="unix time when the service saw it")
    message: str
    detail: dict = {}


class TelemetryFrame(_Msg):
    """A batch of consecutive (possibly decimated) samples, columnar.

    ``seq`` counts frames per connection; ``first_sample`` is the loop's
    sample index of the first entry; ``overflow`` is true when samples were
    lost for this client (it was too slow) since the previous frame, and
    ``dropped`` says how many.
    """

    type: Literal["samples"] = "samples"
    seq: int
    first_sample: int
    dt_s: float = Field(description="time between two entries after decimation")
    send_time: float = Field(description="unix time the frame left the service")
    sample_wall_time: float = Field(description="unix time at which the newest sample of the frame was produced")
    overflow: bool
    dropped: int
    t_s: list[float]
    z_m: list[float]
    z_ref_m: list[float]
    delta_f_hz: list[float]
    u_v: list[float]
    controller: list[int] = Field(description="codes of CONTROLLER_CODES")
    phase: list[int] = Field(description="index into the protocol's phase names (state message), -1 none")
    flags: list[int] = Field(
        description="bit 0 saturation, 1 safety trip (crash limit, abort, travel, saturation watchdog), 2 contact, "
        "3 retracting, 4 sweep recording, 5 sensor fault (the reading shown is the last valid one; open-loop "
        "withdraw until the loop is re-armed), 6 reference held back by the crash guard (approach speed or depth "
        "beyond what the tip has explored, docs/crash-guard.md)"
    )


#: the bits of ``flags``, as the compiled loop sets them (afm.simulation.kernel reads these)
FLAG_SATURATED, FLAG_CRASH, FLAG_CONTACT, FLAG_RETRACTING, FLAG_RECORDING, FLAG_SENSOR_FAULT = 1, 2, 4, 8, 16, 32
FLAG_GUARD_LIMITED = 64

#: the telemetry columns, in this order, in every ring (one float64 row per sample) and every frame
TELEMETRY_COLUMNS = ("t_s", "z_m", "z_ref_m", "delta_f_hz", "u_v", "controller", "phase", "flags")


class TelemetryHello(_Msg):
    """First message on ``/ws/telemetry``: what the stream carries."""

    type: Literal["hello"] = "hello"
    loop_rate_hz: float
    rate_hz: float = Field(description="entries per second after decimation, as the client asked")
    decimation: int
    state: LoopState


class StateMsg(_Msg):
    """Periodic loop state on ``/ws/telemetry`` (about 10 per second)."""

    type: Literal["state"] = "state"
    state: LoopState


class TelemetryConfig(_Msg):
    """Client -> server on ``/ws/telemetry``: change the rate (entries per second)."""

    type: Literal["config"] = "config"
    rate_hz: float = Field(gt=0, le=50000)
