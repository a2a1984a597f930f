"""A loop target over TCP: the backend's side of ``afm-target/1`` (a real-time board, or the emulator).

:class:`RemoteTarget` gives the service the same :class:`afm.targets.target.Target`
protocol as :class:`afm.targets.sim.SimTarget`; the loop itself runs on the
target, at the target's rate. One background thread (the *link* thread)
keeps the connection: connect, handshake, upload the design (discretised at
the rate the target announced), then receive: telemetry blocks into the
ring, state snapshots, events to the subscribers, sweep blocks to their
sinks, acknowledgements to the waiting commands. A second thread per
connection sends: commands from a bounded queue and a ping every
:data:`~afm.targets.wire.HEARTBEAT_S` (the target's watchdog retracts the
tip when they stop).

On link loss (the connection breaks, the target is silent for
:data:`~afm.targets.wire.LINK_TIMEOUT_S`, a send stalls): ``online``
turns False (the service then answers 503 for control and reports the
target offline), waiting commands fail with :class:`TargetOffline`, running
sweeps end "interrupted", a ``target_offline`` event is emitted, and the link
thread reconnects with a backoff, uploads again and emits ``target_online``.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import queue
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future

from pydantic import BaseModel, ValidationError

import afm
from afm.design import compensators_from_doc, controller_from_doc, dumps_design
from afm.plans.plan import preset_plan_documents
from afm.plans.supervisor import RETRACT_PHASES
from afm.simulation.discrete import discretise_controller
from afm.simulation.probe import ProbeParams, load_probe
from afm.targets import wire
from afm.targets.target import (
    CommandRefused,
    EventSource,
    LoopStats,
    SweepSink,
    TargetOffline,
    TelemetryRing,
    check_runs_at,
)
from afm_shared.schemas import DesignDocument, LoopState, SafetyLimits, SweepRequest, SwitchInfo

log = logging.getLogger("afm.remote")

#: loop rate assumed until a target's hello says (the telemetry route divides by it)
DEFAULT_RATE_HZ = 50000.0
CONNECT_TIMEOUT_S = 1.0
REPLY_TIMEOUT_S = 5.0
UPLOAD_TIMEOUT_S = 30.0
#: a retract not acknowledged within this time drops the link, so that the target's watchdog retracts
RETRACT_TIMEOUT_S = 1.0
#: reconnection delays: first, and the cap of the doubling
BACKOFF_S = (0.1, 1.0)
SEND_QUEUE_LIMIT = 1024
#: samples of round-trip time and telemetry latency kept for the link statistics
STATS_WINDOW = 200

_STOP = object()


def build_upload(
    design: DesignDocument,
    design_id: str,
    sample_rate_hz: float,
    *,
    mode: str = "sync",
    request_id: int = 1,
    probe: ProbeParams | None = None,
    protocols: dict[str, dict] | None = None,
    design_json: str | None = None,
) -> wire.Upload:
    """The ``upload`` of a design for a target running at ``sample_rate_hz``.

    The controllers are discretised exactly as the simulator does
    (:func:`afm.simulation.discrete.discretise_controller` of
    :func:`afm.design.document.controller_from_doc`, observer form included, with
    the compensator that drives each one offline; the target compares and
    reports any difference); the crash and abort limits come from the
    probe file (default: the bundled one), the travel and voltage limits from
    the design's actuator. ``design_json`` saves serialising the design again
    (about 0.2 s for the paper's) when the caller has it.
    """
    dt = 1.0 / sample_rate_hz
    comps = compensators_from_doc(design)
    controllers = {
        c: wire.ControllerUpload.of(discretise_controller(controller_from_doc(getattr(design, c)), comps[c], dt))
        for c in ("c1", "c2")
    }
    probe = probe or load_probe()
    limits = design.actuator.limits
    pid = design.force_pid
    return wire.Upload(
        id=request_id, mode=mode, design_id=design_id,
        design_json=design_json or dumps_design(design, compact=True), sample_rate_hz=float(sample_rate_hz),
        controllers=controllers,
        force_pid=wire.ForcePidUpload(kp_m_per_hz=pid.kp_m_per_hz, ki_m_per_hz_s=pid.ki_m_per_hz_s,
                                 kd_m_s_per_hz=pid.kd_m_s_per_hz, slope_hz_per_m=pid.slope_hz_per_m),
        safety=wire.SafetyUpload(crash_delta_f_hz=probe.crash_limit_hz, abort_abs_delta_f_hz=probe.abort_abs_hz,
                            fine_travel_m=limits.fine_travel_m, u_min_v=limits.u_min_v, u_max_v=limits.u_max_v),
        supervisor=wire.SupervisorUpload(protocols=protocols if protocols is not None else preset_plan_documents()),
    )  # fmt: skip


def _summary(recent: deque[float] | None) -> dict[str, float | None]:
    """Last, mean and max of the recent values of a measurement (round trip, latency)."""
    v = list(recent or ())
    return {"last": v[-1], "mean": sum(v) / len(v), "max": max(v)} if v else dict.fromkeys(("last", "mean", "max"))


class _Link(wire.Connection):
    """One established connection to the target: the send queue, the writer thread, the waiting commands."""

    peer_closed = "the target closed the connection"

    def __init__(self, sock: socket.socket, hello: wire.TargetHello, decoder: wire.FrameDecoder, early: list[bytes]):
        super().__init__(sock, "the target", decoder)
        self.hello, self.early = hello, early
        self.reason: str | None = None
        self.started = self.last_rx
        self.upload_answered = False
        self.got_state = False
        self.sync_note: str | None = None
        self.went_online = False
        self.expected_sample: int | None = None
        self.sweeps: dict[str, SweepSink] = {}
        self.rtt: deque[float] = deque(maxlen=STATS_WINDOW)
        self._queue: queue.Queue = queue.Queue(SEND_QUEUE_LIMIT)
        self._pending: dict[int, Future] = {}
        self._pings: dict[int, float] = {}
        self._ids = itertools.count(1)
        self._lock = threading.Lock()
        self._writer: threading.Thread | None = None

    # --- requests ----------------------------------------------------------------------------
    def request(self, build: Callable[[int], BaseModel]) -> tuple[int, Future]:
        """Queue a command built for a fresh id; its future gets the ack's result, or the refusal."""
        with self._lock:
            if not self.alive:
                raise TargetOffline(f"the link to the target is down ({self.reason})")
            rid = next(self._ids)
            fut: Future = Future()
            self._pending[rid] = fut
        try:
            self._queue.put_nowait(build(rid))
        except queue.Full:
            self.forget(rid)
            raise TargetOffline(f"{SEND_QUEUE_LIMIT} messages wait for the target: the link is stalled") from None
        return rid, fut

    def forget(self, rid: int) -> None:
        with self._lock:
            self._pending.pop(rid, None)

    def resolve(self, msg: wire.Ack | wire.Refused | wire.Error) -> None:
        """An answer to the command (or ping) with ``msg.id``; unknown ids (late answers) are ignored."""
        with self._lock:
            sent = self._pings.pop(msg.id, None)
            fut = self._pending.pop(msg.id, None)
        if sent is not None:
            self.rtt.append(time.monotonic() - sent)
            return
        if fut is None:
            return
        if isinstance(msg, wire.Ack):
            fut.set_result(msg.result)
        elif isinstance(msg, wire.Refused):
            fut.set_exception(CommandRefused(msg.message))
        else:
            fut.set_exception(CommandRefused(f"the target could not read the command ({msg.code}): {msg.message}"))

    # --- writer ------------------------------------------------------------------------------
    def start_writer(self, heartbeat_s: float) -> None:
        self._writer = threading.Thread(target=self._write_loop, args=(heartbeat_s,), name="afm-remote-send")
        self._writer.daemon = True
        self._writer.start()

    def _write_loop(self, heartbeat_s: float) -> None:
        next_ping = time.monotonic()
        while self.alive:
            try:
                item = self._queue.get(timeout=max(0.0, next_ping - time.monotonic()))
            except queue.Empty:
                item = None
            if item is _STOP:
                return
            if item is not None and (not self.send(item) or isinstance(item, wire.Bye)):
                return
            now = time.monotonic()
            if now >= next_ping:  # checked after every item too: a burst of commands never starves the heartbeat
                next_ping = now + heartbeat_s
                with self._lock:
                    rid = next(self._ids)
                    self._pings[rid] = now
                    if len(self._pings) > STATS_WINDOW:  # unanswered pings: keep the table small
                        self._pings.pop(next(iter(self._pings)))
                if not self.send(wire.Ping(id=rid, t=time.time())):
                    return

    # --- end ---------------------------------------------------------------------------------
    def say_bye(self, timeout: float = 1.0) -> None:
        """Leave on purpose: the target retracts the tip in order (no fault) and closes."""
        with contextlib.suppress(queue.Full):
            self._queue.put_nowait(wire.Bye())
        if self._writer is not None:
            self._writer.join(timeout)

    def close(self, reason: str) -> None:
        """Mark the link down (idempotent) and wake everything blocked on it."""
        with self._lock:
            if not self.alive:
                return
            self.alive = False
            self.reason = reason
            pending, self._pending = self._pending, {}
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)
        with contextlib.suppress(queue.Full):
            self._queue.put_nowait(_STOP)
        for fut in pending.values():
            fut.set_exception(TargetOffline(f"the link to the target was lost before it answered ({reason})"))

    def release(self) -> None:
        """After :meth:`close`: wait for the writer, then free the socket."""
        if self._writer is not None:
            self._writer.join(wire.SEND_TIMEOUT_S)
        self.free_socket()


class RemoteTarget(EventSource):
    """A loop target reached over ``afm-target/1`` at ``host:port``.

    Parameters
    ----------
    host, port : str, int
        Where the target listens (``afm.service.settings.parse_target`` reads them from ``tcp://HOST:PORT``).
    design : DesignDocument
        The design uploaded at every connection (a ``load_design`` replaces it).
    design_id : str
    heartbeat_s, link_timeout_s : float
        Ping period, and the silence after which the link is declared lost.
    ring_capacity : int
        Samples of the telemetry ring.
    probe : ProbeParams, optional
        Where the uploaded crash and abort limits come from (default: the bundled probe file).
    fallback : callable, optional
        The design (and its id) to upload instead when ``design`` could not run at the target's rate
        (:func:`check_runs_at`, at each handshake), e.g. the bundled one; called only then. Without one, or
        when it could not run either, nothing is uploaded: a target that runs a loop keeps it, one that runs
        none holds its tip retracted and the link retries.
    """

    kind = "tcp"

    def __init__(
        self,
        host: str,
        port: int,
        design: DesignDocument,
        design_id: str,
        *,
        heartbeat_s: float = wire.HEARTBEAT_S,
        link_timeout_s: float = wire.LINK_TIMEOUT_S,
        ring_capacity: int = 1 << 19,
        probe: ProbeParams | None = None,
        fallback: Callable[[], tuple[DesignDocument, str]] | None = None,
    ):
        self._set_address(host, port)
        self._fallback = fallback
        self._runs_at: set[tuple[str, float]] = set()  # (design id, rate) pairs check_runs_at passed
        self.design, self.design_id = design, design_id
        self.heartbeat_s, self.link_timeout_s = heartbeat_s, link_timeout_s
        self.telemetry = TelemetryRing(ring_capacity)
        self._probe = probe or load_probe()
        self._protocols = preset_plan_documents()
        super().__init__()
        self._lock = threading.Lock()
        self._online = False
        self._link: _Link | None = None
        self._snapshot = self._offline_state()
        self._stats = LoopStats(DEFAULT_RATE_HZ, 0, 0.0, 0)
        self._description: dict = {}
        self._templates: dict[tuple[str, float], wire.Upload] = {}
        self._json: dict[str, str] = {}
        self._offline_announced = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        # link statistics (read by link_stats(); written by the link thread only)
        self._latency: deque[float] = deque(maxlen=STATS_WINDOW)
        self._counts = {"connections": 0, "blocks": 0, "samples": 0, "gap_samples": 0, "dropped_by_target": 0,
                        "bad_messages": 0}  # fmt: skip
        self.last_error: str | None = None

    # --- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        """Start the link thread (it connects, and keeps reconnecting, by itself); returns at once."""
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="afm-remote-link", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        """Leave the target in order (it retracts the tip) and stop the link thread."""
        self._stop.set()
        link = self._link
        if link is not None:
            link.say_bye()
            link.close("the backend stopped")
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None

    @property
    def online(self) -> bool:
        """Connected, the design answered for, a state received on this connection, and the link not closed."""
        with self._lock:
            return self._is_online()

    def _is_online(self) -> bool:
        # a link closed by another thread (a stalled send, a child process seen ending) is offline at once, not
        # when the link thread next wakes up and tears it down
        link = self._link
        return self._online and link is not None and link.alive

    # --- reading -----------------------------------------------------------------------------
    def state(self) -> LoopState:
        """The target's latest snapshot; while offline, the last one known with ``mode`` "offline"."""
        with self._lock:
            st, online = self._snapshot, self._is_online()
        return st if online else st.model_copy(update={"target_online": False, "mode": "offline"})

    def stats(self) -> LoopStats:
        """Loop rate, deadline misses and worst lateness as the target last reported them."""
        with self._lock:
            return self._stats

    def health(self) -> dict:
        """The target fields of ``GET /api/health``."""
        return self.stats().health(self.online, self.state().mode)

    @property
    def probe(self) -> ProbeParams:
        """The probe the uploaded safety limits come from, and the service's analysis of a sweep."""
        return self._probe

    def model_description(self) -> dict:
        """What runs the loop (stored with every sweep): this address and the target's own description."""
        return {"target": "tcp", "address": self.address, "remote": dict(self._description)}

    def link_stats(self) -> dict:
        """Round trip of the pings, telemetry latency (target send -> backend receive, s), counters."""
        link = self._link
        return {
            "online": self.online,
            "rtt_s": _summary(link.rtt if link is not None else None),
            "telemetry_latency_s": _summary(self._latency),
            **self._counts,
            "last_error": self.last_error,
        }

    # --- events ------------------------------------------------------------------------------
    def _emit(self, kind: str, message: str, detail: dict | None = None, time_s: float | None = None) -> None:
        t = self._snapshot.time_s if time_s is None else time_s
        ev = {"kind": kind, "time_s": t, "message": message, "detail": detail or {}, "wall_time": time.time()}
        self._publish(ev)

    # --- commands ----------------------------------------------------------------------------
    def _online_link(self) -> _Link:
        link = self._link
        if link is None or not self._online:
            raise TargetOffline(f"the target at {self.address} is offline")
        return link

    def _command(self, build: Callable[[int], BaseModel], what: str, timeout: float) -> dict:
        """Send a command and wait for its answer.

        Raises
        ------
        CommandRefused
            The target refused it (its message).
        TargetOffline
            Offline, or no answer within ``timeout``.
        """
        link = self._online_link()
        rid, fut = link.request(build)
        try:
            return fut.result(timeout)
        except TimeoutError:
            link.forget(rid)
            raise TargetOffline(f"the target at {self.address} did not answer {what!r} within {timeout:g} s") from None

    def land(self, protocol: str = "protocol-iii") -> None:
        """Run an uploaded protocol's landing; raises CommandRefused (tip not retracted) or TargetOffline."""
        self._command(lambda i: wire.Land(id=i, protocol=protocol), "land", REPLY_TIMEOUT_S)

    def retract(self, origin: str) -> None:
        """The safety stop: never raises for a link problem (the target's watchdog retracts by itself).

        A retract the target does not acknowledge in time drops the link on
        purpose: the heartbeats stop, so the watchdog retracts.
        """
        try:
            self._command(lambda i: wire.Retract(id=i, origin=origin[:2000]), "retract", RETRACT_TIMEOUT_S)
        except CommandRefused as exc:  # a target must always take it; report, never hide
            log.error("the target refused a retract: %s", exc)
            self._emit("fault", f"the target refused a retract: {exc}")
        except TargetOffline as exc:
            link = self._link
            if link is not None:
                link.close(f"retract not acknowledged: {exc}")
            log.warning("retract not delivered (%s): the target's watchdog retracts the tip", exc)

    def set_selector(self, position: str) -> SwitchInfo | None:
        """Fig. 20a's selector on the target; the measured voltage step, None when it was there already."""
        r = self._command(lambda i: wire.Selector(id=i, position=position), "selector", REPLY_TIMEOUT_S)
        try:
            return SwitchInfo.model_validate(r["switch"]) if r.get("switch") is not None else None
        except (KeyError, ValidationError) as exc:
            raise wire.WireError(f"the target's answer to 'selector' is malformed: {exc}") from None

    def set_force_setpoint(self, delta_f_hz: float) -> float:
        """The force-control setpoint (Hz), as the target accepted it."""
        r = self._command(
            lambda i: wire.ForceSetpoint(id=i, delta_f_hz=float(delta_f_hz)), "force_setpoint", REPLY_TIMEOUT_S
        )
        return _number(r, "delta_f_hz", "force_setpoint")

    def load_design(self, design: DesignDocument, design_id: str) -> None:
        """Upload a new design (``install``): refused by the target unless the tip is retracted.

        Refused here first when a controller would be unstable at the target's rate (:func:`check_runs_at`).
        """
        link = self._online_link()
        self._check_runs_at(design, design_id, link.hello.sample_rate_hz)
        template = self._template(design, design_id, link.hello.sample_rate_hz)
        build = lambda i: template.model_copy(update={"id": i, "mode": "install"})  # noqa: E731
        r = self._command(build, "upload", UPLOAD_TIMEOUT_S)
        self.design, self.design_id = design, design_id
        self._description = dict(r.get("description") or {})
        self._report_mismatch(r)

    def start_sweep(self, req: SweepRequest, sweep_id: str, sink: SweepSink) -> float:
        """Start a sweep on the target; its blocks go to ``sink`` as they arrive. Returns the sine's centre (m)."""
        link = self._online_link()
        link.sweeps[sweep_id] = sink  # before the command: blocks may follow the ack at once
        try:
            r = self._command(
                lambda i: wire.StartSweep(id=i, sweep_id=sweep_id, request=req), "start_sweep", REPLY_TIMEOUT_S
            )
        except BaseException:
            link.sweeps.pop(sweep_id, None)
            raise
        return _number(r, "center_m", "start_sweep")

    # --- the link thread -----------------------------------------------------------------------
    def _run(self) -> None:
        delay = BACKOFF_S[0]
        # the design's JSON (~0.2 s) now, not between a handshake and the first heartbeat
        self._json = {self.design_id: dumps_design(self.design, compact=True)}
        while not self._stop.is_set():
            try:
                link = self._open()
            except (OSError, wire.WireError) as exc:
                self._unreachable(exc)
                self._stop.wait(delay)
                delay = min(2 * delay, BACKOFF_S[1])
                continue
            with self._lock:
                self._link = link
            self._counts["connections"] += 1
            try:
                reason = self._serve(link)
            except Exception as exc:  # a bug must cost a reconnection, never the link thread
                log.exception("link to %s failed", self.address)
                reason = f"internal error of the backend: {exc}"
            link.close(reason)  # idempotent: when another thread closed it first, its reason is the one kept
            link.release()
            self._down(link, link.reason or reason)
            if link.went_online:  # a working link that broke: back at once; one that never worked: back off
                delay = BACKOFF_S[0]
            else:
                self._stop.wait(delay)
                delay = min(2 * delay, BACKOFF_S[1])

    def _set_address(self, host: str, port: int) -> None:
        """Where the link connects from its next attempt on (a target that moved; the first one at construction)."""
        self._host, self._port = host, port
        self.address = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"

    def _open(self) -> _Link:
        """Connect and handshake.

        Raises
        ------
        OSError
            Unreachable, refused, reset or silent target.
        WireError
            The target refused the connection (busy, version mismatch) or answered something else than a hello.
        """
        sock = socket.create_connection((self._host, self._port), timeout=CONNECT_TIMEOUT_S)
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sock.settimeout(wire.HANDSHAKE_TIMEOUT_S)
            sock.sendall(
                wire.encode(wire.BackendHello(protocol=wire.PROTOCOL_VERSION, client=f"afm-backend {afm.__version__}"))
            )
            decoder = wire.FrameDecoder(wire.MAX_FRAME_BYTES)
            obj, pipelined = wire.read_hello(sock, decoder, "the target")
            hello = wire.parse(obj, {"hello": wire.TargetHello})
            sock.settimeout(None)
        except BaseException:
            sock.close()
            raise
        return _Link(sock, hello, decoder, pipelined)

    def _serve(self, link: _Link) -> str:
        """Run one connection until it ends; returns why it ended."""
        link.start_writer(self.heartbeat_s)  # first: the watchdog counts from the handshake
        rate = link.hello.sample_rate_hz
        with self._lock:
            self._stats = LoopStats(rate, self._stats.deadline_misses, self._stats.worst_lateness_s, 0)
        refusal = self._runnable_design(rate)
        if refusal is None:
            template = self._template(self.design, self.design_id, rate)
            try:
                _, fut = link.request(lambda i: template.model_copy(update={"id": i, "mode": "sync"}))
            except TargetOffline as exc:
                return str(exc)
            fut.add_done_callback(lambda f: self._synced(link, f))
        elif link.hello.design_id is None:  # nothing runs there, and nothing may: it holds the tip retracted
            return f"nothing uploaded: {refusal}"
        else:
            log.warning("design %s not uploaded: %s", self.design_id, refusal)
            link.sync_note = f"the target kept its loop: {refusal}"
            link.upload_answered = True
        for p in link.early:
            self._dispatch(link, p)
        reason = link.receive(
            lambda p: self._dispatch(link, p), on_idle=lambda now: self._idle_exit(link, now), stop=self._stop
        )
        return reason or link.reason or "the backend stopped"

    def _runnable_design(self, rate: float) -> str | None:
        """Make sure the design to upload runs at the target's ``rate``; if none can, why (link thread).

        The design a service starts with was checked when it was loaded, but perhaps at another target's
        rate. One this target could not hold is replaced by the fallback, with a ``design_refused`` event.
        """
        try:
            self._check_runs_at(self.design, self.design_id, rate)
            return None
        except CommandRefused as exc:
            refusal = str(exc)
        if self._fallback is None:
            return refusal
        design, design_id = self._fallback()
        if design_id == self.design_id:
            return refusal
        try:
            self._check_runs_at(design, design_id, rate)
        except CommandRefused as exc:
            return f"{refusal}; nor can design {design_id}: {exc}"
        refused_id = self.design_id
        self.design, self.design_id = design, design_id  # not online yet: no command reads them meanwhile
        with self._lock:
            if self._snapshot.mode == "offline":  # no state received yet: the one shown names what will run
                self._snapshot = self._offline_state()
        message = f"{refusal}; the live loop starts with design {design_id} instead"
        log.warning("%s", message)
        self._emit("design_refused", message, {"design_id": refused_id, "instead": design_id})
        return None

    def _check_runs_at(self, design: DesignDocument, design_id: str, rate: float) -> None:
        """:func:`check_runs_at`, once per design and rate (a reconnection does not pay it again)."""
        if (design_id, rate) not in self._runs_at:
            check_runs_at(design, design_id, rate)
            self._runs_at.add((design_id, rate))

    def _idle_exit(self, link: _Link, now: float) -> str | None:
        """Why a quiet link is dropped: a silent target, a send that stalls, an upload never answered."""
        reason = link.silence(now, self.link_timeout_s) or link.stalled_send(now)
        if reason is None and not link.upload_answered and now - link.started > UPLOAD_TIMEOUT_S:
            reason = f"the target did not answer the upload within {UPLOAD_TIMEOUT_S:g} s"
        return reason

    def _dispatch(self, link: _Link, payload: bytes) -> None:
        try:
            msg = wire.parse(wire.decode(payload), wire.TO_BACKEND)
        except wire.WireError as exc:
            link.bad_messages += 1
            self._counts["bad_messages"] += 1
            log.warning("invalid message from the target: %s", exc)
            return
        if isinstance(msg, wire.Telemetry):
            self._on_telemetry(link, msg)
        elif isinstance(msg, wire.State):
            self._on_state(link, msg)
        elif isinstance(msg, wire.Ack | wire.Refused):
            link.resolve(msg)
        elif isinstance(msg, wire.Error):
            log.warning("the target reports an error (%s): %s", msg.code, msg.message)
            if msg.id is not None:
                link.resolve(msg)
        elif isinstance(msg, wire.Event):
            self._on_event(msg)
        elif isinstance(msg, wire.SweepBlock | wire.SweepDone):
            self._on_sweep(link, msg)
        else:  # a second hello: harmless
            log.warning("unexpected %r from the target", msg.type)

    def _on_telemetry(self, link: _Link, msg: wire.Telemetry) -> None:
        rows = msg.rows()
        if link.expected_sample is not None and msg.first_sample != link.expected_sample:
            gap = msg.first_sample - link.expected_sample
            if gap > 0:
                self._counts["gap_samples"] += gap
            else:
                log.warning("telemetry went back %d samples (target restarted its loop?)", -gap)
        link.expected_sample = msg.first_sample + rows.shape[0]
        self._counts["blocks"] += 1
        self._counts["samples"] += rows.shape[0]
        self._counts["dropped_by_target"] += msg.dropped
        self._latency.append(time.time() - msg.send_time)
        self.telemetry.append(rows)

    def _on_state(self, link: _Link, msg: wire.State) -> None:
        st = msg.state.model_copy(update={"target_kind": self.kind, "target_online": True})
        s = msg.stats
        with self._lock:
            self._snapshot = st
            self._stats = LoopStats(s.loop_rate_hz, s.deadline_misses, s.worst_lateness_s, s.samples)
        link.got_state = True
        self._maybe_online(link)

    def _on_event(self, msg: wire.Event) -> None:
        e = msg.event
        detail = dict(e.detail)
        if msg.backlog:  # it happened while no backend was connected (e.g. the watchdog's retract)
            detail.update(replayed=True, target_wall_time=e.wall_time)
        self._emit(e.kind, e.message, detail, e.time_s)

    def _on_sweep(self, link: _Link, msg: wire.SweepBlock | wire.SweepDone) -> None:
        sink = link.sweeps.get(msg.sweep_id)
        if sink is None:
            log.warning("%s of an unknown sweep %s", msg.type, msg.sweep_id)
            return
        try:
            if isinstance(msg, wire.SweepBlock):
                sink.block(msg.arrays())
            else:
                link.sweeps.pop(msg.sweep_id, None)
                sink.done(msg.state, msg.message, msg.summary)
        except Exception:  # the recording's problem, not the link's
            log.exception("sweep %s: the sink failed", msg.sweep_id)

    def _synced(self, link: _Link, fut: Future) -> None:
        """The answer to the upload sent after the handshake (called in the link thread)."""
        exc = fut.exception()
        if isinstance(exc, TargetOffline):
            return
        if exc is not None:
            log.warning("upload of design %s refused: %s", self.design_id, exc)
            if link.hello.design_id is None:  # nothing runs there: no use staying; retry on a new connection
                link.close(f"the target refused the design {self.design_id}: {exc}")
                return
            link.sync_note = f"the target kept its loop: {exc}"
        else:
            r = fut.result()
            self._description = dict(r.get("description") or {})
            self._report_mismatch(r)
        link.upload_answered = True
        self._maybe_online(link)

    def _maybe_online(self, link: _Link) -> None:
        if not (link.upload_answered and link.got_state and link.alive):
            return
        with self._lock:
            if self._online or self._link is not link:
                return
            self._online = True
        link.went_online = True
        self._offline_announced = False
        self.last_error = None
        h = link.hello
        note = f"; {link.sync_note}" if link.sync_note else ""
        self._emit(
            "target_online",
            f"target {self.address} online ({h.target} {h.version}, {h.sample_rate_hz:g} Hz){note}",
            {"address": self.address, "sample_rate_hz": h.sample_rate_hz},
        )
        log.info("target %s online", self.address)

    def _down(self, link: _Link, reason: str) -> None:
        with self._lock:
            was_online = self._online
            self._online = False
            if self._link is link:
                self._link = None
        for sweep_id, sink in list(link.sweeps.items()):
            with contextlib.suppress(Exception):
                sink.done("interrupted", f"the link to the target was lost ({reason})", {})
            link.sweeps.pop(sweep_id, None)
        if not self._stop.is_set():
            log.warning("target %s offline: %s", self.address, reason)
        self._offline(reason, "reconnecting", again=was_online)

    def _unreachable(self, exc: Exception) -> None:
        reason = f"cannot connect to {self.address}: {exc}"
        if reason != self.last_error:
            log.warning("%s", reason)
        self._offline(reason, "retrying")

    def _offline(self, reason: str, next_step: str, again: bool = False) -> None:
        """Keep why the link is down; one ``target_offline`` event per outage (``again``: a new one)."""
        self.last_error = reason
        if (again or not self._offline_announced) and not self._stop.is_set():
            self._offline_announced = True
            self._emit("target_offline", f"target {self.address} offline: {reason}; {next_step}", {"reason": reason})

    # --- helpers -------------------------------------------------------------------------------
    def _template(self, design: DesignDocument, design_id: str, rate: float) -> wire.Upload:
        """The upload of ``design`` at ``rate``, cached per design and rate."""
        key = (design_id, rate)
        if key not in self._templates:
            text = self._json.get(design_id) or dumps_design(design, compact=True)
            self._json = {design_id: text}
            self._templates = {k: v for k, v in self._templates.items() if k[0] == design_id}
            self._templates[key] = build_upload(
                design, design_id, rate, probe=self._probe, protocols=self._protocols, design_json=text
            )
        return self._templates[key]

    def _report_mismatch(self, r: dict) -> None:
        if r.get("mismatch_detected"):
            self._emit(
                "limit_hit",
                f"the target reports that the uploaded controllers differ from its own discretisation: "
                f"{r.get('mismatch')}",
                {"mismatch": r.get("mismatch")},
            )

    def _offline_state(self) -> LoopState:
        """What ``state()`` says before the target ever answered."""
        p, lim, d = self._probe, self.design.actuator.limits, self.design
        lo, hi = p.setpoint_range_hz
        return LoopState(
            target_kind=self.kind, target_online=False, mode="offline", online_controller="none",
            selector="controller2", design_id=self.design_id, design_name=d.name,
            time_s=0.0, z_m=0.0, z_ref_m=0.0, delta_f_hz=0.0, u_v=0.0,
            coarse_position_m=0.0, force_setpoint_hz=p.contact_threshold_hz, contact_detected=False,
            limits=SafetyLimits(crash_delta_f_hz=p.crash_limit_hz, abort_abs_delta_f_hz=p.abort_abs_hz,
                                u_min_v=lim.u_min_v, u_max_v=lim.u_max_v, fine_travel_m=lim.fine_travel_m,
                                setpoint_min_hz=lo, setpoint_max_hz=hi),
            pid_slope_hz_per_m=d.force_pid.slope_hz_per_m, phase_names=[ph.name for ph in RETRACT_PHASES],
        )  # fmt: skip


def _number(r: dict, key: str, what: str) -> float:
    v = r.get(key)
    if not isinstance(v, int | float) or isinstance(v, bool):
        raise wire.WireError(f"the target's answer to {what!r} lacks a number {key!r}: {r}")
    return float(v)
