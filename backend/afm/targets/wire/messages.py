"""The messages of ``afm-target/1`` and their validation.

Both sides build what they send from these models and validate everything
they receive with them (:func:`parse`); numbers are SI, arrays are packed by
:mod:`afm.targets.wire.framing`. ``docs/target-protocol.md`` is the reference.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from afm.documents import plain_data
from afm.simulation.discrete import DiscreteController
from afm.targets.target import TELEMETRY_COLUMNS
from afm.targets.wire import framing
from afm_shared.schemas import SWEEP_RECORDED_COLUMNS, LoopState, SweepRequest
from afm_shared.schemas.loop import SelectorPosition

Id = Annotated[int, Field(ge=1, le=2**53)]
Name = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.:-]+$")]
Text = Annotated[str, Field(max_length=2000)]


def parse(obj: Mapping[str, Any], kinds: Mapping[str, type[BaseModel]]) -> BaseModel:
    """Validate a decoded map as one of ``kinds`` (by its ``type``).

    Raises
    ------
    WireError
        Unknown type (``unknown_type``) or invalid fields (``invalid``), naming the first problem;
        ``request_id`` carries the message's id when it had a valid one, so that the refusal can be matched.
    """
    kind = obj.get("type")
    model = kinds.get(kind) if isinstance(kind, str) else None
    if model is None:
        raise framing.WireError(
            f"unknown message type {kind!r} (expected one of {', '.join(sorted(kinds))})",
            "unknown_type",
            framing.request_id(obj),
        )
    try:
        return model.model_validate(obj)
    except ValidationError as exc:
        raise framing.WireError(
            f"invalid {kind!r} message: {_first_problem(exc)}", "invalid", framing.request_id(obj)
        ) from None


def _first_problem(exc: ValidationError) -> str:
    errs = exc.errors()
    e = errs[0]
    loc = ".".join(str(x) for x in e.get("loc", ())) or "message"
    more = f" (and {len(errs) - 1} more)" if len(errs) > 1 else ""
    return f"{loc}: {str(e.get('msg', 'invalid')).removeprefix('Value error, ')}{more}"


# --- message models ------------------------------------------------------------------------------


class _Msg(BaseModel):
    # strict: msgpack gives exact types (no "1" for 1); no NaN or infinity anywhere in a float field
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True)


class Matrix(_Msg):
    """A real matrix: ``shape`` [rows, cols], ``data`` rows*cols float64, row-major."""

    shape: list[Annotated[int, Field(ge=1, le=framing.MAX_ORDER + 1)]] = Field(min_length=2, max_length=2)
    data: bytes

    @model_validator(mode="after")
    def _check(self) -> Matrix:
        r, c = self.shape
        if len(self.data) != r * c * framing.WIRE_DTYPE.itemsize:
            raise ValueError(f"{r}x{c} matrix needs {r * c * framing.WIRE_DTYPE.itemsize} bytes, got {len(self.data)}")
        if not np.isfinite(np.frombuffer(self.data, dtype=framing.WIRE_DTYPE)).all():
            raise ValueError("matrix holds non-finite values")
        return self

    @classmethod
    def of(cls, a: np.ndarray) -> Matrix:
        a = np.atleast_2d(np.asarray(a, dtype=float))
        return cls(shape=list(a.shape), data=framing.pack_array(a))

    def array(self) -> np.ndarray:
        return framing.unpack_array(self.data).reshape(self.shape)


class ControllerUpload(_Msg):
    """One controller in both discrete forms at the target's rate (:class:`afm.simulation.discrete.DiscreteController`).

    Online (observer form with the applied voltage): ``xc <- Phi_on xc + Gam_on [y, r, u_applied]``;
    offline (with the bumpless compensator): ``[xc; xi] <- Phi_off [xc; xi] + Gam_off [y, r, u_applied]``;
    ``u = Cc xc + Dcy y + Dcr r``. ``ky`` (m/V), ``ki`` (m/(V s)): the compensator that drives it offline.
    """

    name: Literal["c1", "c2"]
    order: int = Field(ge=1, le=framing.MAX_ORDER)
    Phi_on: Matrix
    Gam_on: Matrix
    Phi_off: Matrix
    Gam_off: Matrix
    Cc: Matrix
    Dcy: float
    Dcr: float
    ky: float
    ki: float
    integrator: int = Field(ge=-1, le=framing.MAX_ORDER - 1)

    @model_validator(mode="after")
    def _shapes(self) -> ControllerUpload:
        n = self.order
        want = {"Phi_on": [n, n], "Gam_on": [n, 3], "Phi_off": [n + 1, n + 1], "Gam_off": [n + 1, 3], "Cc": [1, n]}
        for name, shape in want.items():
            got = getattr(self, name).shape
            if got != shape:
                raise ValueError(f"{name} of a controller of order {n} must be {shape[0]}x{shape[1]}, got {got}")
        if self.integrator >= n:
            raise ValueError(f"integrator index {self.integrator} outside the order {n}")
        return self

    @classmethod
    def of(cls, d: DiscreteController) -> ControllerUpload:
        return cls(
            name=d.name, order=d.order, Phi_on=Matrix.of(d.Phi_on), Gam_on=Matrix.of(d.Gam_on),
            Phi_off=Matrix.of(d.Phi_off), Gam_off=Matrix.of(d.Gam_off), Cc=Matrix.of(d.Cc[None, :]),
            Dcy=float(d.Dcy), Dcr=float(d.Dcr), ky=float(d.ky), ki=float(d.ki), integrator=int(d.integrator),
        )  # fmt: skip

    def discrete(self) -> DiscreteController:
        return DiscreteController(
            self.name, self.order, self.Phi_on.array(), self.Gam_on.array(), self.Phi_off.array(),
            self.Gam_off.array(), self.Cc.array()[0], self.Dcy, self.Dcr, self.ky, self.ki, self.integrator,
        )  # fmt: skip


class ForcePidUpload(_Msg):
    """Force PID of Fig. 20a: ``ref = memory + kp e + ki int(e) + kd de/dt`` with ``e = df_ref - df`` (Hz)."""

    kp_m_per_hz: float
    ki_m_per_hz_s: float
    kd_m_s_per_hz: float
    slope_hz_per_m: float = Field(description="Delta-f slope the gains were tuned on")

    @field_validator("slope_hz_per_m")
    @classmethod
    def _nonzero(cls, v: float) -> float:
        if v == 0:
            raise ValueError("the tuning slope cannot be 0")
        return v


class SafetyUpload(_Msg):
    """Plant-independent safety rules the target applies in every sample, whatever runs."""

    crash_delta_f_hz: float = Field(lt=0, description="Delta-f at or below which the tip is retracted at once")
    abort_abs_delta_f_hz: float = Field(gt=0, description="|Delta-f| above which everything aborts")
    fine_travel_m: float = Field(gt=0, le=1e-3)
    u_min_v: float = Field(ge=-1000, le=1000)
    u_max_v: float = Field(ge=-1000, le=1000)

    @model_validator(mode="after")
    def _order(self) -> SafetyUpload:
        if not self.u_min_v < self.u_max_v:
            raise ValueError(f"u_min_v {self.u_min_v} must be below u_max_v {self.u_max_v}")
        if not -self.abort_abs_delta_f_hz < self.crash_delta_f_hz:
            raise ValueError("the crash limit must lie inside the global abort band")
        return self


class SupervisorUpload(_Msg):
    """The supervisor's parameters: protocols as data (``afm-protocol/1`` maps, by name)."""

    protocols: dict[Name, dict[str, Any]] = Field(min_length=1, max_length=32)
    stop_before_force: Literal[True] = Field(
        default=True, description="force control is entered by the operator's selector, never by a script"
    )


class Upload(_Msg):
    """``upload``: everything the target needs to run the loop (a new upload = ``load_design``).

    ``mode`` ``sync`` (sent after every handshake) keeps a running loop when the
    target already runs exactly this upload; ``install`` always installs (only
    with the tip retracted).
    """

    type: Literal["upload"] = "upload"
    id: Id
    mode: Literal["sync", "install"]
    design_id: Name
    design_json: str = Field(max_length=12 * 1024 * 1024, description="the afm-design/1 document, for reference")
    sample_rate_hz: float = Field(gt=0, le=10e6, description="rate the controllers were discretised at")
    controllers: dict[Literal["c1", "c2"], ControllerUpload]
    force_pid: ForcePidUpload
    safety: SafetyUpload
    supervisor: SupervisorUpload

    @model_validator(mode="after")
    def _both(self) -> Upload:
        if set(self.controllers) != {"c1", "c2"}:
            raise ValueError("controllers must hold exactly c1 and c2")
        for key, c in self.controllers.items():
            if c.name != key:
                raise ValueError(f"controllers.{key} is named {c.name!r}")
        return self


# backend -> target ---------------------------------------------------------------------------


class BackendHello(_Msg):
    type: Literal["hello"] = "hello"
    protocol: str = Field(max_length=64)
    client: Text = "afm-backend"


class Ping(_Msg):
    """Heartbeat and round-trip probe; ``t`` is the sender's unix time, echoed in the ack."""

    type: Literal["ping"] = "ping"
    id: Id
    t: float


class Land(_Msg):
    type: Literal["land"] = "land"
    id: Id
    protocol: Name = "protocol-iii"


class Retract(_Msg):
    type: Literal["retract"] = "retract"
    id: Id
    origin: Text = "operator"


class Selector(_Msg):
    type: Literal["selector"] = "selector"
    id: Id
    position: SelectorPosition


class ForceSetpoint(_Msg):
    type: Literal["force_setpoint"] = "force_setpoint"
    id: Id
    delta_f_hz: float


class StartSweep(_Msg):
    type: Literal["start_sweep"] = "start_sweep"
    id: Id
    sweep_id: Name
    request: SweepRequest

    @field_validator("request", mode="before")
    @classmethod
    def _lax(cls, v: object) -> object:
        # the request is the service's own schema (lax ints/floats): validate it with its rules, not strictly
        return SweepRequest.model_validate(v) if isinstance(v, dict) else v


class Bye(_Msg):
    """The backend leaves on purpose: the target retracts (an orderly retract, not a fault) and closes."""

    type: Literal["bye"] = "bye"


#: what a target accepts, by ``type``
TO_TARGET: dict[str, type[_Msg]] = {
    m.model_fields["type"].default: m for m in (BackendHello, Ping, Upload, Land, Retract, Selector, ForceSetpoint,
                                                StartSweep, Bye)
}  # fmt: skip
#: the commands that are acknowledged (``ack`` or ``refused`` with their ``id``)
COMMANDS = frozenset({"ping", "upload", "land", "retract", "selector", "force_setpoint", "start_sweep"})

# target -> backend ---------------------------------------------------------------------------


class TargetHello(_Msg):
    type: Literal["hello"] = "hello"
    protocol: str = Field(max_length=64)
    target: Text = Field(description="what the target is (board, firmware, emulator)")
    version: Text
    sample_rate_hz: float = Field(gt=0, le=10e6)
    capabilities: list[Name] = Field(max_length=64)
    telemetry_columns: list[Name] = Field(max_length=64)
    heartbeat_s: float = Field(gt=0, le=10)
    watchdog_s: float = Field(gt=0, le=60)
    max_frame_bytes: int = Field(ge=1024, le=2**31)
    design_id: Name | None = None
    last_fault: Text | None = None

    @field_validator("telemetry_columns")
    @classmethod
    def _columns(cls, v: list[str]) -> list[str]:
        if tuple(v) != TELEMETRY_COLUMNS:
            raise ValueError(f"telemetry columns must be {list(TELEMETRY_COLUMNS)}")
        return v


class Ack(_Msg):
    type: Literal["ack"] = "ack"
    id: Id
    result: dict[str, Any] = {}


class Refused(_Msg):
    """The command was understood but cannot be carried out now; the loop keeps running."""

    type: Literal["refused"] = "refused"
    id: Id
    message: Text


class Error(_Msg):
    """A frame or message the receiver could not use (``id`` when it belonged to a command)."""

    type: Literal["error"] = "error"
    id: Id | None = None
    code: Literal["malformed", "invalid", "unknown_type", "too_large", "version_mismatch", "handshake", "busy",
                  "overflow"]  # fmt: skip
    message: Text


class Telemetry(_Msg):
    """A block of consecutive loop samples, columnar (:data:`afm.targets.target.TELEMETRY_COLUMNS`).

    ``first_sample`` is the loop's index of the first row: a jump from the
    previous block's end is a gap, and ``dropped`` says how many samples the
    target itself left out for a slow link since the previous block.
    """

    type: Literal["telemetry"] = "telemetry"
    first_sample: int = Field(ge=0, le=2**62)
    dropped: int = Field(default=0, ge=0, le=2**62)
    send_time: float = Field(description="unix time the block left the target")
    columns: dict[str, bytes]

    @field_validator("columns")
    @classmethod
    def _cols(cls, v: dict[str, bytes]) -> dict[str, bytes]:
        framing.unpack_columns(v, TELEMETRY_COLUMNS)
        return v

    @property
    def n(self) -> int:
        return len(self.columns[TELEMETRY_COLUMNS[0]]) // framing.WIRE_DTYPE.itemsize

    def rows(self) -> np.ndarray:
        """``(n, len(TELEMETRY_COLUMNS))`` rows, for :class:`afm.targets.target.TelemetryRing`."""
        return np.column_stack([framing.unpack_array(self.columns[c]) for c in TELEMETRY_COLUMNS])

    @classmethod
    def of(cls, rows: np.ndarray, first_sample: int, dropped: int = 0) -> Telemetry:
        cols = {c: framing.pack_array(rows[:, i]) for i, c in enumerate(TELEMETRY_COLUMNS)}
        return cls(first_sample=first_sample, dropped=dropped, send_time=time.time(), columns=cols)


class LoopStatsMsg(_Msg):
    loop_rate_hz: float = Field(gt=0)
    deadline_misses: int = Field(ge=0)
    worst_lateness_s: float = Field(ge=0)
    samples: int = Field(ge=0)


class State(_Msg):
    """Snapshot of the loop (``GET /api/loop`` fields) and its timing, at least 10 per second."""

    type: Literal["state"] = "state"
    state: LoopState
    stats: LoopStatsMsg

    @field_validator("state", mode="before")
    @classmethod
    def _lax(cls, v: object) -> object:
        return LoopState.model_validate(v) if isinstance(v, dict) else v


class EventBody(_Msg):
    kind: Name
    time_s: float = Field(description="loop time of the event")
    wall_time: float = Field(description="unix time at the target")
    message: Text
    detail: dict[str, Any] = {}

    @field_validator("detail")
    @classmethod
    def _finite(cls, v: dict[str, Any]) -> dict[str, Any]:
        return finite_detail(v)


class Event(_Msg):
    """A discrete event of the loop; ``backlog`` ones happened while no backend was connected."""

    type: Literal["event"] = "event"
    event: EventBody
    backlog: bool = False


class SweepBlock(_Msg):
    """Recorded samples of a running sweep (:data:`afm_shared.schemas.SWEEP_RECORDED_COLUMNS`, float64)."""

    type: Literal["sweep_block"] = "sweep_block"
    sweep_id: Name
    columns: dict[str, bytes]

    @field_validator("columns")
    @classmethod
    def _cols(cls, v: dict[str, bytes]) -> dict[str, bytes]:
        framing.unpack_columns(v, SWEEP_RECORDED_COLUMNS)
        return v

    def arrays(self) -> dict[str, np.ndarray]:
        """The columns; ``branch`` and ``cycle`` back as integers."""
        cols = {c: framing.unpack_array(self.columns[c]) for c in SWEEP_RECORDED_COLUMNS}
        for c in ("branch", "cycle"):
            cols[c] = cols[c].astype(np.int64)
        return cols


class SweepDone(_Msg):
    type: Literal["sweep_done"] = "sweep_done"
    sweep_id: Name
    state: Literal["done", "failed", "interrupted"]
    message: Text
    summary: dict[str, Any] = {}


#: what a backend accepts, by ``type``
TO_BACKEND: dict[str, type[_Msg]] = {
    m.model_fields["type"].default: m for m in (TargetHello, Ack, Refused, Error, Telemetry, State, Event,
                                                SweepBlock, SweepDone)
}  # fmt: skip


def finite_detail(v: Any) -> Any:
    """A copy of an event's detail as plain data, non-finite floats None (JSON clients refuse NaN), other objects
    as text, at most 8 levels deep.

    >>> finite_detail({"a": float("nan"), "b": [1.0, float("inf")]})
    {'a': None, 'b': [1.0, None]}
    """
    return plain_data(v, unknown=str, max_depth=8)
