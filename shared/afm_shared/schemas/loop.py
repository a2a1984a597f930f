"""The live loop: its state, the operator's commands, telemetry frames and events.

Shared by the backend (which serves them), the browser UI and scripts.
Every quantity is SI: metres, volts, seconds, hertz, rad/s.
"""

from __future__ import annotations

import json
import math
import struct
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from .inputs import InputModel

ControllerName = Literal["c1", "c2", "force", "none"]
SelectorPosition = Literal["controller2", "force"]
LoopMode = Literal[
    "retracted",  # fine stage at 0 under controller 1, no protocol running
    "approaching",  # coarse/fine approach or the landing step, no force detected yet
    "landing",  # force detected, controller 2 characterising towards the contact threshold
    "in_contact_region",  # landed: controller 2 holds the tip inside the force region
    "force_control",  # the selector is on force control: constant Delta-f regulation
    "sweeping",  # a force-distance characterisation sweep is running
    "identifying",  # the identification experiments: the fine stage extended far from the sample, excited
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


class SelectorRequest(_Msg, InputModel):
    """Paper Fig. 20a selector: controller 2 (position 2) or force control (position 1)."""

    position: SelectorPosition


#: the safe setpoint range of the shipped probe (``data/probe/akiyama.json``): from its contact threshold
#: (-0.4 Hz, the deepest the landing characterises) to its detection level (-0.1 Hz), the range the targets
#: enforce (``GET /api/loop`` -> limits.setpoint_min_hz/max_hz; a test keeps these equal to the shipped probe's)
SETPOINT_MIN_HZ = -0.4
SETPOINT_MAX_HZ = -0.1


class ForceSetpointRequest(_Msg, InputModel):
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


class LoadDesignRequest(_Msg, InputModel):
    design_id: str = Field(min_length=1, max_length=64)


class LandRequest(_Msg, InputModel):
    """Run the landing (Protocol II, or Protocol III steps 1-2 with the coarse approach)."""

    protocol: Literal["protocol-ii", "protocol-iii"] = "protocol-iii"


class RetractRequest(_Msg, InputModel):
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


#: the unit of the API's wall-clock times (``created_at``, ``send_time``, ...; the loop's own time is ``time_s``)
UNIX_TIME = "unix time, s since 1970-01-01 UTC"

#: ``target_kind`` of the loop's state and of the health: what the loop runs on
TARGET_KIND = (
    "what the loop runs on: 'sim' the simulated AFM (in the service's process, or in one of its own with "
    "afm serve --loop-process), 'tcp' an instrument reached over the target protocol (docs/target-protocol.md)"
)


class LoopState(_Msg):
    """``GET /api/loop``: everything an operator needs to see at a glance."""

    target_kind: Literal["sim", "tcp"] = Field(description=TARGET_KIND)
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
        "design_refused",
        "identification_done",
        "identification_failed",
        "target_offline",
        "target_online",
        "selector",
        "setpoint",
        "storage_fault",
    ]
    time_s: float = Field(description="loop time of the event (s)")
    wall_time: float = Field(description="when the service saw it: " + UNIX_TIME)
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
    send_time: float = Field(description="when the frame left the service: " + UNIX_TIME)
    sample_wall_time: float = Field(description="when the newest sample of the frame was produced: " + UNIX_TIME)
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


class TelemetryBinaryHeader(_Msg):
    """The JSON header of a *binary* telemetry frame (``/ws/telemetry?encoding=binary``).

    A binary frame carries what a :class:`TelemetryFrame` carries, as one
    WebSocket binary message: a 4-byte little-endian unsigned length ``H``
    (:data:`BINARY_PREFIX`), ``H`` bytes of this header as UTF-8 JSON, then
    for each name of ``columns`` in order ``n`` little-endian IEEE-754
    float64 (:data:`BINARY_DTYPE`; the codes of ``controller``, ``phase`` and
    ``flags`` are exact in it). 64 bytes a sample instead of ~150 of JSON
    text, and a client reads the columns without parsing a number
    (``numpy.frombuffer(body, "<f8").reshape(len(columns), n)``).
    :func:`split_binary_frame` checks a frame and splits it.
    """

    type: Literal["samples"] = "samples"
    seq: int
    first_sample: int
    dt_s: float
    send_time: float = Field(description="when the frame left the service: " + UNIX_TIME)
    sample_wall_time: float = Field(description="when the newest sample of the frame was produced: " + UNIX_TIME)
    overflow: bool
    dropped: int
    n: int = Field(ge=0, description="samples in every column")
    columns: list[str] = Field(description="the columns that follow, in order (TELEMETRY_COLUMNS)")


#: a binary telemetry frame starts with the length of its JSON header: 4 bytes, little-endian unsigned
BINARY_PREFIX = struct.Struct("<I")
#: every column of a binary telemetry frame: little-endian IEEE-754 float64
BINARY_DTYPE = "<f8"
_F8 = 8


def split_binary_frame(data: bytes | bytearray | memoryview) -> tuple[TelemetryBinaryHeader, memoryview]:
    """The header of a binary telemetry frame and its column bytes (``len(columns) * n`` float64).

    Raises
    ------
    ValueError
        Too short, a header that is not the documented JSON, or column bytes
        of another length than the header announces (the message names which).

    Examples
    --------
    >>> head = b'{"type":"samples","seq":1,"first_sample":0,"dt_s":0.001,"send_time":0.0,'
    >>> head += b'"sample_wall_time":0.0,"overflow":false,"dropped":0,"n":1,"columns":["t_s"]}'
    >>> header, body = split_binary_frame(BINARY_PREFIX.pack(len(head)) + head + struct.pack("<d", 0.25))
    >>> header.n, struct.unpack("<d", body)
    (1, (0.25,))
    """
    view = memoryview(data)
    if len(view) < BINARY_PREFIX.size:
        raise ValueError(f"a binary telemetry frame of {len(view)} bytes has no header length")
    (h,) = BINARY_PREFIX.unpack_from(view)
    end = BINARY_PREFIX.size + h
    if end > len(view):
        raise ValueError(f"the header announces {h} bytes, the frame holds {len(view) - BINARY_PREFIX.size}")
    try:
        header = TelemetryBinaryHeader.model_validate(json.loads(bytes(view[BINARY_PREFIX.size : end])))
    except ValueError as exc:  # JSON or validation: both name the problem
        raise ValueError(f"not a binary telemetry header: {exc}") from None
    body = view[end:]
    want = len(header.columns) * header.n * _F8
    if len(body) != want:
        raise ValueError(
            f"{len(header.columns)} columns of {header.n} float64 need {want} bytes after the header, got {len(body)}"
        )
    return header, body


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
    encoding: Literal["json", "binary"] = Field(
        "json", description="how the samples frames come: JSON text (TelemetryFrame) or binary (TelemetryBinaryHeader)"
    )
    state: LoopState


class StateMsg(_Msg):
    """Periodic loop state on ``/ws/telemetry`` (about 10 per second)."""

    type: Literal["state"] = "state"
    state: LoopState


#: the telemetry rates a client may ask for (samples per second): from one sample every 1000 s to the loop's own
TELEMETRY_RATE_MIN_HZ = 1e-3
TELEMETRY_RATE_MAX_HZ = 50_000.0


class TelemetryConfig(_Msg, InputModel):
    """Client -> server on ``/ws/telemetry``: change the rate (entries per second)."""

    type: Literal["config"] = "config"
    rate_hz: float = Field(ge=TELEMETRY_RATE_MIN_HZ, le=TELEMETRY_RATE_MAX_HZ)
