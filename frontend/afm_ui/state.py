"""The UI's model of the live loop: the backend's last word and the recent telemetry.

One :class:`LoopModel` is shared by every browser tab. The telemetry task
writes it and the render loop reads it, both on the UI's asyncio loop, so
it needs no lock; viser's callback threads never touch it (they hand their
work to the loop, see :mod:`afm_ui.commands`).

Everything here is plain data and pure functions (no viser, no network):
force regions, plot decimation, force-distance curves, what a tab may do,
which events deserve a notification. ``tests/ui`` checks them directly.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from afm_shared.schemas import (
    EventMsg,
    HealthResponse,
    LoopState,
    SafetyLimits,
    StateMsg,
    SwitchInfo,
    TelemetryFrame,
    TelemetryHello,
    split_binary_frame,
)
from afm_shared.schemas.loop import FLAG_RECORDING, TELEMETRY_COLUMNS
from afm_shared.sweep_csv import RETRACT, read_sweep_csv

from .display import ForceRegion, length, region_label

#: Delta-f levels at which the shipped protocols declare an attractive force
#: (their "contact_detected" exit) and the contact (their "contact_threshold"
#: exit), Hz. LoopState does not carry them (only the crash limit, in its
#: SafetyLimits), so the UI uses the protocols' levels.
DETECTION_HZ = -0.1
CONTACT_HZ = -0.4

#: telemetry columns as stored in the ring (one float64 row per sample): the stream's own
COLUMNS = TELEMETRY_COLUMNS
T, Z, ZREF, DF, U, CTRL, PHASE, FLAGS = range(len(COLUMNS))


@dataclass(frozen=True)
class SampleRows:
    """One telemetry frame's samples as rows (one per sample, :data:`COLUMNS` order), and what was lost before it."""

    rows: np.ndarray
    dropped: int = 0

    @classmethod
    def of_frame(cls, frame: TelemetryFrame) -> SampleRows:
        """From a JSON frame (lists of numbers per column)."""
        cols = [frame.t_s, frame.z_m, frame.z_ref_m, frame.delta_f_hz, frame.u_v, frame.controller, frame.phase]
        rows = np.column_stack([*cols, frame.flags]).astype(float).reshape(-1, len(COLUMNS))
        return cls(rows, frame.dropped)

    @classmethod
    def of_binary(cls, data: bytes) -> SampleRows:
        """From a binary frame (:class:`afm_shared.schemas.TelemetryBinaryHeader`): no number is parsed.

        Raises
        ------
        ValueError
            A malformed frame, or one without a column this UI shows.
        """
        header, body = split_binary_frame(data)
        missing = [c for c in COLUMNS if c not in header.columns]
        if missing:
            raise ValueError(f"the binary frame has no column {', '.join(missing)}")
        cols = np.frombuffer(body, dtype="<f8").reshape(len(header.columns), header.n)
        order = [header.columns.index(c) for c in COLUMNS]
        return cls(np.ascontiguousarray(cols[order].T, dtype=float), header.dropped)


def force_region(
    delta_f_hz: float,
    limits: SafetyLimits | None = None,
    detection_hz: float = DETECTION_HZ,
    contact_hz: float = CONTACT_HZ,
) -> ForceRegion:
    """Where the tip is, read from Delta-f: free space, attractive region, contact, crash limit.

    The frequency shift falls (becomes negative) as the tip enters the
    attractive region; past the contact threshold the tip touches; at the
    loop's crash limit the loop retracts by itself.

    >>> force_region(0.02), force_region(-0.2), force_region(-0.5)
    ('free', 'attractive', 'contact')
    """
    if limits is not None and delta_f_hz <= limits.crash_delta_f_hz:
        return "crash"
    if delta_f_hz <= contact_hz:
        return "contact"
    if delta_f_hz <= detection_hz:
        return "attractive"
    return "free"


# --- the tip, as every panel says it ------------------------------------------------------------


@dataclass(frozen=True)
class TipView:
    """What the UI says about the tip, all of it from one loop state message.

    The status line, the readouts' region badge, the landing progress and the
    3D scene read this and nothing else, so they cannot contradict each other
    (issue 11: after a sweep the header said "in contact region" while the
    scene said "free space"; during a landing the scene said "not felt yet"
    after the detection). Build it with :func:`tip_view`.

    Attributes
    ----------
    z_m, delta_f_hz : float
        Fine-stage position and frequency shift of the state message.
    region : ForceRegion
        :func:`force_region` of that ``delta_f_hz``.
    detection_z_m, contact_z_m : float or None
        Where the landing detected the force and reached the contact threshold.
    surface_m : float
        Where the sample is drawn: the contact point, else the detection
        point, else the end of the fine travel (the sample is at least there).
    felt : bool
        Whether the sample was felt (``surface_m`` is a measured point).
    """

    z_m: float
    delta_f_hz: float
    region: ForceRegion
    detection_z_m: float | None
    contact_z_m: float | None
    surface_m: float
    felt: bool

    @property
    def to_surface_m(self) -> float:
        """Fine-stage travel left to the drawn sample point (m); negative: beyond it."""
        return self.surface_m - self.z_m

    def where(self) -> str:
        """``"free space, 135 nm before the contact point"``: the region and the distance, as one phrase."""
        if not self.felt:
            return f"{region_label(self.region)}; sample not felt yet (beyond the fine travel)"
        point = "contact point" if self.contact_z_m is not None else "detection point"
        gap = self.to_surface_m
        side = "before" if gap >= 0 else "past"
        return f"{region_label(self.region)}, {length(abs(gap))} {side} the {point}"


def tip_view(state: LoopState | None) -> TipView | None:
    """The :class:`TipView` of a loop state (None before the first state).

    >>> from afm_shared.schemas import SafetyLimits
    >>> lim = SafetyLimits(crash_delta_f_hz=-1.0, abort_abs_delta_f_hz=5.0, u_min_v=0.0, u_max_v=100.0,
    ...                    fine_travel_m=1.5e-6, setpoint_min_hz=-0.4, setpoint_max_hz=-0.1)
    >>> st = LoopState(target_kind="sim", target_online=True, mode="in_contact_region", online_controller="c2",
    ...                selector="controller2", time_s=1.0, z_m=8.4e-7, z_ref_m=8.4e-7, delta_f_hz=-0.01, u_v=60.0,
    ...                coarse_position_m=0.0, force_setpoint_hz=-0.2, contact_detected=True,
    ...                detection_z_m=8.55e-7, threshold_z_m=9.75e-7, limits=lim)
    >>> v = tip_view(st)
    >>> v.region, round(v.to_surface_m * 1e9)
    ('free', 135)
    """
    if state is None:
        return None
    det, contact = state.detection_z_m, state.threshold_z_m
    if contact is not None:
        surface, felt = contact, True
    elif det is not None:
        surface, felt = det, True
    else:
        surface, felt = state.limits.fine_travel_m, False
    return TipView(
        z_m=state.z_m,
        delta_f_hz=state.delta_f_hz,
        region=force_region(state.delta_f_hz, state.limits),
        detection_z_m=det,
        contact_z_m=contact,
        surface_m=surface,
        felt=felt,
    )


# --- telemetry window ---------------------------------------------------------------------------


class Ring:
    """Fixed-capacity ring of rows: the newest ``capacity`` samples, oldest first on read."""

    def __init__(self, capacity: int, width: int):
        if capacity < 1:
            raise ValueError("capacity must be at least 1")
        self._buf = np.zeros((capacity, width))
        self._next = 0  # index of the next write
        self._size = 0

    @property
    def capacity(self) -> int:
        return self._buf.shape[0]

    def __len__(self) -> int:
        return self._size

    def clear(self) -> None:
        self._next = self._size = 0

    def extend(self, rows: np.ndarray) -> None:
        """Append rows (n, width); a block longer than the ring keeps its newest rows."""
        n, cap = rows.shape[0], self.capacity
        if n >= cap:
            self._buf[:] = rows[-cap:]
            self._next, self._size = 0, cap
            return
        end = self._next + n
        if end <= cap:
            self._buf[self._next : end] = rows
        else:
            first = cap - self._next
            self._buf[self._next :] = rows[:first]
            self._buf[: n - first] = rows[first:]
        self._next = end % cap
        self._size = min(self._size + n, cap)

    def last(self) -> np.ndarray | None:
        return None if self._size == 0 else self._buf[self._next - 1].copy()

    def snapshot(self) -> np.ndarray:
        """The stored rows in time order (a copy)."""
        if self._size < self.capacity:
            return self._buf[: self._size].copy()
        return np.concatenate((self._buf[self._next :], self._buf[: self._next]))


def envelope(x: np.ndarray, ys: Iterable[np.ndarray], max_points: int) -> tuple[np.ndarray, list[np.ndarray]]:
    """Decimate for display by min/max per bucket, so that short spikes stay visible.

    Plain striding would hide a Delta-f dip of a few samples, exactly what
    trips the crash limit. Each bucket contributes its minimum and maximum
    (placed at the bucket's first and middle x: at most one bucket of time
    error, a few ms at 1 kHz), giving at most ``max_points`` points.
    """
    ys = list(ys)
    n = x.shape[0]
    if n <= max_points:
        return x, ys
    per = math.ceil(n / (max_points // 2))
    nb = n // per
    start = n - nb * per  # drop the oldest partial bucket: the newest samples always show
    xb = x[start:].reshape(nb, per)
    x_out = np.empty(2 * nb)
    x_out[0::2], x_out[1::2] = xb[:, 0], xb[:, per // 2]
    out = []
    for y in ys:
        yb = y[start:].reshape(nb, per)
        y_out = np.empty(2 * nb)
        y_out[0::2], y_out[1::2] = yb.min(axis=1), yb.max(axis=1)
        out.append(y_out)
    return x_out, out


# --- force-distance curves -------------------------------------------------------------------------


def approach_retract_curves(
    z_m: np.ndarray, delta_f_hz: np.ndarray, retract: np.ndarray, n_bins: int = 200
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Delta-f(z) of each branch, averaged in ``n_bins`` bins of z.

    uPlot draws series over one shared, sorted x: the two branches (and the
    cycles) of a sweep are therefore binned on a common z grid, the mean per
    bin, NaN where a branch has no sample (drawn as nothing).

    Returns
    -------
    z_nm, approach_hz, retract_hz : ndarray
        Bin centres (nm) and the mean Delta-f of each branch there.
    """
    if z_m.size == 0:
        empty = np.zeros(0)
        return empty, empty, empty
    lo, hi = float(z_m.min()), float(z_m.max())
    if hi - lo < 1e-12:
        n_bins, hi = 1, lo + 1e-12
    edges = np.linspace(lo, hi, n_bins + 1)
    idx = np.clip(np.searchsorted(edges, z_m, side="right") - 1, 0, n_bins - 1)
    centres = 0.5 * (edges[:-1] + edges[1:])
    curves = []
    for mask in (~retract, retract):
        count = np.bincount(idx[mask], minlength=n_bins)
        total = np.bincount(idx[mask], weights=delta_f_hz[mask], minlength=n_bins)
        with np.errstate(invalid="ignore", divide="ignore"):
            curves.append(np.where(count > 0, total / np.maximum(count, 1), np.nan))
    return centres / 1e-9, curves[0], curves[1]


def retract_branch(z_ref_m: np.ndarray) -> np.ndarray:
    """True where the reference falls (retract), as the backend labels its CSV rows."""
    if z_ref_m.size < 2:
        return np.zeros(z_ref_m.shape, dtype=bool)
    return np.gradient(z_ref_m) < 0


@dataclass
class SweepTrace:
    """The recorded samples of the current characterisation (a sweep, or the landing's)."""

    label: str = ""
    sweep_id: str | None = None
    _blocks: list[np.ndarray] = field(default_factory=list)
    version: int = 0  # bumped at every change: the plot redraws only when it moved
    generation: int = 0  # bumped at every new recording
    _cached: tuple[int, tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None

    def start(self, label: str, sweep_id: str | None = None) -> None:
        self.label, self.sweep_id = label, sweep_id
        self._blocks.clear()
        self.version += 1
        self.generation += 1

    def add(self, rows: np.ndarray) -> None:
        rec = rows[(rows[:, FLAGS].astype(np.int64) & FLAG_RECORDING) != 0]
        if rec.shape[0]:
            self._blocks.append(rec[:, [Z, ZREF, DF]])
            self.version += 1

    @property
    def n_samples(self) -> int:
        return sum(b.shape[0] for b in self._blocks)

    def curves(self, n_bins: int = 200) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The binned approach/retract curves (cached: every tab asks at every tick)."""
        if self._cached is not None and self._cached[0] == self.version:
            return self._cached[1]
        if not self._blocks:
            result = approach_retract_curves(np.zeros(0), np.zeros(0), np.zeros(0, dtype=bool))
        else:
            data = np.concatenate(self._blocks)
            self._blocks[:] = [data]  # keep one block: the next call does not concatenate again
            result = approach_retract_curves(data[:, 0], data[:, 2], retract_branch(data[:, 1]), n_bins)
        self._cached = (self.version, result)
        return result


def recorded_curves(csv_text: str, n_bins: int = 200) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The binned approach/retract curves of a recorded sweep's CSV (``GET /api/sweeps/{id}.csv``).

    Drawn on the detrended Delta-f (the recorded curve's title says so; the live curve shows the raw reading).

    Raises
    ------
    SweepCSVError
        The text is not an approach/retract CSV (:func:`afm_shared.sweep_csv.read_sweep_csv`).
    """
    _, cols = read_sweep_csv(csv_text)
    return approach_retract_curves(cols["z_m"], cols["delta_f_detrended_hz"], cols["branch"] == RETRACT, n_bins)


# --- the model ------------------------------------------------------------------------------------


@dataclass
class Connection:
    """The telemetry link to the backend, as the operator must see it at once."""

    connected: bool = False
    message: str = "connecting to the backend"
    attempts: int = 0
    retry_in_s: float | None = None
    changed_at: float = field(default_factory=time.monotonic)


@dataclass(frozen=True)
class LiveView:
    """What the live plots draw at one render tick: the window, decimated."""

    t_s: np.ndarray
    z_nm: np.ndarray
    z_ref_nm: np.ndarray
    delta_f_hz: np.ndarray
    u_v: np.ndarray
    latest: np.ndarray | None  # the newest sample (a row of COLUMNS)


class LoopModel:
    """The UI's picture of the loop, fed by telemetry messages.

    Parameters
    ----------
    window_s : float
        Length of the rolling window kept for the live plots.
    rate_hz : float
        Telemetry rate asked of the backend (entries per second); the ring
        is resized to the rate the backend grants (``TelemetryHello``).
    """

    def __init__(self, window_s: float = 10.0, rate_hz: float = 1000.0):
        self.window_s = window_s
        self.rate_hz = rate_hz
        self.state: LoopState | None = None
        self.hello: TelemetryHello | None = None
        self.connection = Connection()
        self.samples = Ring(self._capacity(rate_hz), len(COLUMNS))
        self.events: deque[EventMsg] = deque(maxlen=100)
        self.trace = SweepTrace()
        self.last_switch: SwitchInfo | None = None
        self.frames = 0
        self.dropped = 0
        self.last_frame_at: float | None = None  # monotonic time of the last frame
        #: what the loop runs on, as the backend's health says (the simulator and its pace, or a target's address)
        self.health: HealthResponse | None = None

    def _capacity(self, rate_hz: float) -> int:
        return max(2, round(self.window_s * rate_hz))

    # --- messages from the backend ---
    def on_hello(self, hello: TelemetryHello) -> None:
        self.hello = hello
        if self._capacity(hello.rate_hz) != self.samples.capacity:
            self.samples = Ring(self._capacity(hello.rate_hz), len(COLUMNS))
        self._take_state(hello.state)
        self.connection = Connection(connected=True, message="connected")

    def on_state(self, msg: StateMsg) -> None:
        self._take_state(msg.state)

    def _take_state(self, st: LoopState) -> None:
        self.state = st
        if st.last_switch is not None:
            self.last_switch = st.last_switch
        if st.sweep_id is not None and st.sweep_id != self.trace.sweep_id and st.mode == "sweeping":
            self.trace.start(f"sweep {st.sweep_id}", st.sweep_id)  # the sweep_started event was missed

    def on_frame(self, frame: TelemetryFrame | SampleRows) -> None:
        block = frame if isinstance(frame, SampleRows) else SampleRows.of_frame(frame)
        rows = block.rows
        if rows.shape[0] == 0:
            return
        last = self.samples.last()
        if last is not None and rows[0, T] < last[T]:
            self.samples.clear()  # the loop's clock went back: a restarted backend, a new window
        self.samples.extend(rows)
        self.trace.add(rows)
        self.frames += 1
        self.dropped += block.dropped
        self.last_frame_at = time.monotonic()

    def on_event(self, ev: EventMsg) -> None:
        self.events.append(ev)
        d = ev.detail
        if ev.kind == "sweep_started":
            sid = d.get("sweep_id")
            self.trace.start(f"sweep {sid}" if sid else "sweep", sid)
        elif ev.kind == "protocol_phase" and d.get("protocol") and d.get("protocol") != "sweep":
            self.trace.start("landing characterisation")
        elif ev.kind == "switch" and {"time_s", "from", "to", "jump_v"} <= d.keys():
            self.last_switch = SwitchInfo(
                time_s=d["time_s"], from_controller=d["from"], to_controller=d["to"], jump_v=d["jump_v"]
            )

    def on_disconnected(self, reason: str, attempts: int, retry_in_s: float) -> None:
        self.connection = Connection(
            connected=False, message=reason, attempts=attempts, retry_in_s=retry_in_s, changed_at=time.monotonic()
        )

    def set_lease_holder(self, holder: str | None) -> None:
        """The backend's answer to a lease request, shown before the next state message confirms it."""
        if self.state is not None:
            self.state = self.state.model_copy(update={"lease_holder": holder})

    def set_force_setpoint(self, delta_f_hz: float) -> None:
        if self.state is not None:
            self.state = self.state.model_copy(update={"force_setpoint_hz": delta_f_hz})

    # --- what the panels read ---
    @property
    def lease_holder(self) -> str | None:
        return self.state.lease_holder if self.state else None

    def live_view(self, max_points: int = 2000) -> LiveView:
        rows = self.samples.snapshot()
        x, (z, zr, df, u) = envelope(
            rows[:, T], (rows[:, Z] / 1e-9, rows[:, ZREF] / 1e-9, rows[:, DF], rows[:, U]), max_points
        )
        return LiveView(x, z, zr, df, u, rows[-1] if rows.shape[0] else None)

    def tip(self) -> TipView | None:
        """The tip as every panel shows it: from the loop state message only (see :class:`TipView`)."""
        return tip_view(self.state)


# --- what a tab may do ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Availability:
    """Which controls a tab enables now, and why the others are off (shown to the operator)."""

    in_control: bool = False
    take: bool = False
    release: bool = False
    land: bool = False
    selector: bool = False
    setpoint: bool = False
    sweep: bool = False
    load_design: bool = False
    synthesise: bool = False
    reason: str = ""


def availability(state: LoopState | None, me: str, *, has_token: bool, connected: bool) -> Availability:
    """What ``me`` (a tab's X-AFM-Client name) may do in ``state``.

    The backend has the last word (it answers 409 with a reason); these
    rules only keep the operator from clicking what cannot work now.
    Retract is not here: it is always enabled, for everyone.
    """
    if not connected or state is None:
        return Availability(reason="The backend is not reachable: only Retract is available.")
    if not has_token:
        return Availability(reason="This tab is not logged in: watching only (Retract still works).")
    holder = state.lease_holder
    if holder is not None and holder != me:
        return Availability(reason=f"Watching: control is held by {holder}.")
    if holder is None:
        return Availability(take=True, reason="Take control to operate the instrument.")
    if not state.target_online or state.mode == "offline":
        return Availability(in_control=True, release=True, reason="The instrument is offline.")
    mode = state.mode
    return Availability(
        in_control=True,
        release=True,
        land=mode in ("retracted", "fault"),
        selector=mode in ("in_contact_region", "force_control"),
        setpoint=True,
        sweep=mode == "in_contact_region",
        load_design=mode in ("retracted", "fault"),
        synthesise=True,
    )


#: events that deserve a notification: title and colour (others go to the event log only)
NOTIFIED_EVENTS: dict[str, tuple[str, str]] = {
    "contact_detected": ("Force detected", "yellow"),
    "contact_threshold": ("Contact threshold reached", "orange"),
    "switch": ("Bumpless switch", "blue"),
    "selector": ("Selector moved", "violet"),
    "limit_hit": ("Limit reached", "red"),
    "fault": ("Fault: tip retracted", "red"),
    "retract": ("Retract", "blue"),
    "sweep_done": ("Sweep finished", "green"),
    "protocol_done": ("Protocol finished", "green"),
    "design_loaded": ("Design loaded", "green"),
    "target_offline": ("Instrument offline", "red"),
    "target_online": ("Instrument back online", "green"),
    "storage_fault": ("Storage fault: not recorded", "red"),
}


def notification_for(ev: EventMsg) -> tuple[str, str, str] | None:
    """Title, body and colour of the notification an event raises, or None."""
    style = NOTIFIED_EVENTS.get(ev.kind)
    if style is None:
        return None
    title, colour = style
    return title, ev.message, colour
