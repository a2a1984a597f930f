"""What the service needs from a loop target, whatever runs the loop.

Two implementations: :class:`afm.targets.sim.SimTarget` (the simulated AFM,
paced to real time in a thread of the service) and
:class:`afm.targets.remote.RemoteTarget` (a real-time board, or the
emulator, over the documented TCP protocol). The service only talks to this
protocol, as bluesky plans only talk to ``Movable``/``Readable``.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from afm.analysis.implementation import implemented_loop_radius
from afm.design import controller_from_doc, models_from_doc
from afm.errors import AFMError, SpecError
from afm.plans.sweep import SweepSink
from afm.simulation.probe import ProbeParams
from afm_shared.schemas import DesignDocument, LoopState, SweepRequest, SwitchInfo
from afm_shared.schemas.loop import TELEMETRY_COLUMNS


class CommandRefused(AFMError):
    """A command the loop cannot carry out now (the message says why); the loop keeps running."""


class TargetOffline(AFMError):
    """The hardware target does not answer."""


def check_runs_at(design: DesignDocument, design_id: str, sample_rate_hz: float) -> None:
    """Refuse a design whose controllers the loop could not hold at this rate.

    A design is checked as implemented at its spec's
    ``implementation.sample_rate_hz``; a target running at another rate
    discretises its controllers at its own. Both controllers, as the target
    would run them (observer form, zero-order hold, the true delay), must be
    stable on every model of the design's grid: an unstable controller 1
    would swing the retracted tip through its whole travel.

    Raises
    ------
    CommandRefused
        Naming the controller, how many models, the worst one and the rate.
    """
    grid = models_from_doc(design)
    for name in ("c1", "c2"):
        try:
            radius = implemented_loop_radius(grid, controller_from_doc(getattr(design, name)), 1.0 / sample_rate_hz)
        except SpecError as exc:
            raise CommandRefused(f"design {design_id} cannot be checked at {sample_rate_hz:g} Hz: {exc}") from None
        unstable = radius >= 1.0
        if unstable.any():
            worst = int(np.argmax(radius))
            raise CommandRefused(
                f"design {design_id}: {name} is unstable as implemented at {sample_rate_hz:g} Hz on "
                f"{int(unstable.sum())} of its {len(grid)} models (spectral radius up to {radius[worst]:.4g}, on "
                f"{grid[worst].label()}): a design job checks this at its spec's implementation.sample_rate_hz, "
                f"which must be {sample_rate_hz:g} Hz for this target"
            )


def check_within_limits(
    limits: LimitsLike, instrument: LimitsLike, design_id: str, what: str = "its actuator model"
) -> None:
    """Refuse a design that would drive the stage beyond the instrument's own limits.

    The loop clips its voltage to the design's ``u_min_v``..``u_max_v`` and
    trips at its ``fine_travel_m``: a design whose actuator model (sent
    inline with a design request) widens them would have the loop enforce
    limits the stage does not have. Narrower limits are fine.

    Raises
    ------
    CommandRefused
        Naming each limit beyond the instrument's.
    """
    beyond = []
    if limits.u_min_v < instrument.u_min_v:
        beyond.append(f"u_min_v {limits.u_min_v:g} V below the instrument's {instrument.u_min_v:g} V")
    if limits.u_max_v > instrument.u_max_v:
        beyond.append(f"u_max_v {limits.u_max_v:g} V above the instrument's {instrument.u_max_v:g} V")
    if limits.fine_travel_m > instrument.fine_travel_m:
        beyond.append(
            f"fine_travel_m {limits.fine_travel_m:g} m beyond the instrument's {instrument.fine_travel_m:g} m"
        )
    if beyond:
        raise CommandRefused(
            f"design {design_id}: {what} would let the loop drive the stage beyond its limits: {'; '.join(beyond)}"
        )


class LimitsLike(Protocol):
    """The safety limits of a stage (``afm_shared.schemas.actuator.Limits``, or an upload's ``safety``)."""

    u_min_v: float
    u_max_v: float
    fine_travel_m: float


@dataclass(frozen=True)
class LoopStats:
    loop_rate_hz: float
    deadline_misses: int
    worst_lateness_s: float
    samples: int

    def health(self, online: bool, mode: str) -> dict:
        """The loop's fields of ``GET /api/health``."""
        return {"target_online": online, "loop_mode": mode, "loop_rate_hz": self.loop_rate_hz,
                "deadline_misses": self.deadline_misses, "worst_lateness_s": self.worst_lateness_s}  # fmt: skip


class EventSource:
    """The loop's events to any number of subscribers, none of which can stop the loop (or the link)."""

    def __init__(self) -> None:
        self._subscribers: list[Callable[[dict], None]] = []

    def subscribe(self, callback: Callable[[dict], None]) -> Callable[[], None]:
        """Call ``callback(event)`` from the loop's (or the link's) thread for every event; returns the unsubscribe."""
        self._subscribers.append(callback)

        def unsubscribe() -> None:
            with contextlib.suppress(ValueError):
                self._subscribers.remove(callback)

        return unsubscribe

    def _publish(self, ev: dict) -> None:
        for cb in list(self._subscribers):
            with contextlib.suppress(Exception):  # a subscriber's failure is its own
                cb(ev)


class Target(Protocol):
    kind: str
    address: str | None
    telemetry: TelemetryRing

    def start(self) -> None: ...

    def stop(self) -> None: ...

    @property
    def online(self) -> bool: ...

    def state(self) -> LoopState: ...

    def stats(self) -> LoopStats: ...

    @property
    def probe(self) -> ProbeParams: ...

    def subscribe(self, callback: Callable[[dict], None]) -> Callable[[], None]: ...

    def land(self, protocol: str = "protocol-iii") -> None: ...

    def retract(self, origin: str) -> None: ...

    def set_selector(self, position: str) -> SwitchInfo | None: ...

    def set_force_setpoint(self, delta_f_hz: float) -> float: ...

    def load_design(self, design: DesignDocument, design_id: str) -> None: ...

    def start_sweep(self, req: SweepRequest, sweep_id: str, sink: SweepSink) -> float: ...


class TelemetryRing:
    """Fixed-size ring of the loop's samples; any number of readers, each with its own cursor.

    The writer (the loop) never waits for a reader: a reader that falls more
    than ``capacity`` samples behind loses the oldest ones and is told how
    many (``dropped``), which the service turns into the frame's overflow
    flag.
    """

    def __init__(self, capacity: int = 1 << 18, columns: tuple[str, ...] = TELEMETRY_COLUMNS):
        self.capacity = capacity
        self.columns = columns
        # written once here, not only allocated: memory the system only promised is backed page by page at its
        # first write (on the development VM most likely 2 MB huge pages, which numpy asks for on large arrays),
        # and those writes in the loop's tick stalled it by up to 9 ms about once a second until it had filled
        # the ring once (some 10 s at 50 kHz)
        self._data = np.empty((capacity, len(columns)))
        self._data.fill(0.0)
        self._head = 0  # samples written since start
        self._head_wall = time.time()  # when the newest sample was written (latency measurements)
        self._lock = threading.Lock()

    @property
    def head(self) -> int:
        return self._head

    @property
    def head_wall_time(self) -> float:
        """Unix time at which the newest sample entered the ring."""
        return self._head_wall

    def append(self, rows: np.ndarray) -> None:
        n = rows.shape[0]
        if n == 0:
            return
        if n > self.capacity:
            rows = rows[-self.capacity :]
            n = self.capacity
        with self._lock:
            i = self._head % self.capacity
            first = min(n, self.capacity - i)
            self._data[i : i + first] = rows[:first]
            if first < n:
                self._data[: n - first] = rows[first:]
            self._head += n
            self._head_wall = time.time()

    def read(self, cursor: int, max_n: int | None = None) -> tuple[np.ndarray, int, int]:
        """Samples from ``cursor`` on: ``(rows, new_cursor, dropped)``."""
        with self._lock:
            head = self._head
            oldest = max(0, head - self.capacity)
            dropped = max(0, oldest - cursor)
            start = max(cursor, oldest)
            end = head if max_n is None else min(head, start + max_n)
            n = end - start
            out = np.empty((n, len(self.columns)))
            i = start % self.capacity
            first = min(n, self.capacity - i)
            out[:first] = self._data[i : i + first]
            if first < n:
                out[first:] = self._data[: n - first]
        return out, end, dropped
