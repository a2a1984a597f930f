"""The target emulator: ``afm-target/1`` served on the simulated AFM, in its own process.

It stands in for the real-time board. The loop is :class:`afm.targets.sim.SimTarget`
(the reference implementation: same supervisor, same safety rules, paced to
real time in its own thread), composed to run what the backend *uploaded*
(its ``adapt``, :func:`apply_upload`): the simulator is built from the uploaded design, then its discrete
controllers are compared with the uploaded ones (a difference is reported)
and replaced by them, as are the force PID, the safety limits and the
protocols. Before the first upload there is no loop: the tip is held
retracted (power-on state) and only ``upload``, ``retract`` and ``ping`` are
accepted.

One backend at a time. Per connection three threads: the *reader* (frames
in, validated; pings answered at once; commands queued), the *commands*
thread (carries them out on the loop, in order, and queues the ack or
refusal) and the *writer* (acks, events and sweep blocks from a bounded
queue; telemetry read from the loop's ring with its own cursor; state
snapshots). The loop thread never waits for any of them: it only appends to
its ring and to bounded queues. A backend that does not read loses
telemetry first (flagged ``dropped``, at most :data:`MAX_TELEMETRY_LAG_S`
behind), then, when even acknowledgements pile up, the connection.

The watchdog (its own thread): when nothing arrived from the backend for
:data:`afm.targets.wire.WATCHDOG_S` (it sends a ping every 0.1 s), or the
connection breaks, the link is lost: the supervisor's retract sequence
starts at once (a fault "link lost"), the connection is closed, and the
fault is reported to the next backend that connects (events that happened
while nobody was connected are replayed after its handshake).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import json
import logging
import queue
import select
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import msgpack
import numpy as np

import afm
from afm.design import load_design, parse_design
from afm.documents import plain_data
from afm.errors import AFMError
from afm.plans.plan import Plan, PlanError, parse_plan
from afm.realtime import request_real_time
from afm.simulation.config import SimConfig, stage_limits
from afm.simulation.discrete import DiscreteController
from afm.simulation.engine import Simulator
from afm.simulation.probe import load_probe
from afm.targets import wire
from afm.targets.sim import SimTarget
from afm.targets.target import TELEMETRY_COLUMNS, CommandRefused, check_runs_at, check_within_limits
from afm_shared.schemas import SWEEP_RECORDED_COLUMNS, DesignDocument
from afm_shared.schemas.actuator import Limits

log = logging.getLogger("afm.emulator")

EMULATOR_NAME = "afm-target-emulator"
#: reliable messages (acks, events, sweep blocks) a backend may leave unread before the link is dropped
OUTBOX_LIMIT = 4096
#: commands waiting for the loop before new ones are refused
COMMAND_LIMIT = 256
TELEMETRY_PERIOD_S = 0.01
STATE_PERIOD_S = 0.05
#: telemetry never lags the loop by more than this: older samples are dropped (and counted) for a slow backend
MAX_TELEMETRY_LAG_S = 0.25
MAX_TELEMETRY_ROWS = 5000
SEND_BUFFER_BYTES = 256 * 1024
#: how long a new backend waits for the previous connection to end before it is told "busy"
BUSY_GRACE_S = 1.0
#: how long the "busy" answer to a second backend may take to send before its socket is closed anyway
BUSY_REPLY_TIMEOUT_S = 1.0
SWEEP_BLOCK_SAMPLES = 2500
BACKLOG_LIMIT = 256
#: relative difference above which an uploaded matrix is reported as differing from the target's own
MISMATCH_RTOL = 1e-9
WATCHDOG_POLL_S = 0.02


# --- uploads ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Installed:
    """A validated upload, ready for the loop."""

    design_id: str
    design: DesignDocument
    controllers: tuple[DiscreteController, DiscreteController]
    force_pid: wire.ForcePidUpload
    safety: wire.SafetyUpload
    protocols: dict[str, Plan]
    digest: str


def prepare_upload(
    upload: wire.Upload, sample_rate_hz: float, setpoint_range_hz: tuple[float, float], stage: Limits
) -> Installed:
    """Check an upload against this target before the loop is touched.

    ``setpoint_range_hz``: the force setpoints this target's probe allows (a protocol's force phase must keep to it);
    ``stage``: the limits of its stage (the upload's safety limits may be narrower, not wider).

    Raises
    ------
    CommandRefused
        Discretised at another rate, an unreadable design, or a protocol that
        cannot run (unknown phases, references outside the fine travel, a force
        setpoint outside the probe's safe range...).
    """
    if abs(upload.sample_rate_hz - sample_rate_hz) > 1e-9 * sample_rate_hz:
        raise CommandRefused(
            f"the controllers were discretised at {upload.sample_rate_hz:g} Hz but this target runs at "
            f"{sample_rate_hz:g} Hz: discretise them at the rate its hello announces"
        )
    check_within_limits(upload.safety, stage, upload.design_id, "the upload's safety limits")
    try:
        design = parse_design(json.loads(upload.design_json), f"uploaded design {upload.design_id}")
    except ValueError as exc:  # JSONDecodeError, and DesignFileError is an AFMError
        raise CommandRefused(f"uploaded design {upload.design_id} is not valid JSON: {exc}") from None
    except AFMError as exc:
        raise CommandRefused(str(exc)) from None
    protocols = {}
    for name, raw in upload.supervisor.protocols.items():
        try:
            p = parse_plan(raw, f"uploaded protocol {name!r}")
            p.check_travel(upload.safety.fine_travel_m)
            p.check_setpoints(setpoint_range_hz)
        except PlanError as exc:
            raise CommandRefused(str(exc)) from None
        protocols[name] = p
    ctl = (upload.controllers["c1"].discrete(), upload.controllers["c2"].discrete())
    # what the loop would run: the same digest means the same loop (a reconnect need not reinstall it)
    body = upload.model_dump(exclude={"id", "mode", "type"})
    digest = hashlib.sha256(msgpack.packb(body, use_bin_type=True)).hexdigest()
    return Installed(upload.design_id, design, ctl, upload.force_pid, upload.safety, protocols, digest)


def apply_upload(sim: Simulator, inst: Installed) -> dict[str, float]:
    """Make ``sim`` run the uploaded controllers, PID and safety limits; returns the differences per controller.

    The simulator was built from the uploaded design, so its own
    discretisation is the reference the uploaded matrices are compared with;
    the uploaded ones are what runs either way (that is the point of the
    upload: a board runs what it was given).
    """
    report = {d.name: mine.relative_difference(d) for mine, d in zip(sim.discrete, inst.controllers)}
    sim.load_controllers(list(inst.controllers))
    p = inst.force_pid
    sim.pid[:] = (p.kp_m_per_hz, p.ki_m_per_hz_s, p.kd_m_s_per_hz)
    sim.pid_slope_hz_per_m = p.slope_hz_per_m
    s = inst.safety
    sim.set_safety(s.crash_delta_f_hz, s.abort_abs_delta_f_hz)
    sim.fine_travel, sim.u_min, sim.u_max = s.fine_travel_m, s.u_min_v, s.u_max_v
    return report


# --- one backend connection ---------------------------------------------------------------------


class _Outbox:
    """Reliable messages of one connection; ``put`` never blocks (the loop calls it)."""

    def __init__(self, limit: int = OUTBOX_LIMIT):
        self.limit = limit
        self.overflowed = False
        self._items: deque = deque()
        self._cond = threading.Condition()
        self._closed = False

    def put(self, item: object) -> bool:
        """Queue a message (or a callable building it in the writer); False when closed or full."""
        with self._cond:
            if self._closed:
                return False
            if len(self._items) >= self.limit:
                self.overflowed = True
                return False
            self._items.append(item)
            self._cond.notify()
            return True

    def take(self, timeout: float) -> list:
        with self._cond:
            if not self._items and not self._closed:
                self._cond.wait(timeout)
            items = list(self._items)
            self._items.clear()
            return items

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()


class _SweepForwarder:
    """The :class:`afm.targets.target.SweepSink` of a sweep the backend started: batches blocks to its connection."""

    def __init__(self, session: _Session, sweep_id: str):
        self.session, self.sweep_id = session, sweep_id
        self._buf: list[dict[str, np.ndarray]] = []
        self._n = 0

    def block(self, columns: dict[str, np.ndarray]) -> None:
        # called by the loop once per chunk (about 1 ms): batch to a few messages per second
        self._buf.append(columns)
        self._n += len(columns["time_s"])
        if self._n >= SWEEP_BLOCK_SAMPLES:
            self._flush()

    def _flush(self) -> None:
        if not self._buf:
            return
        buf, self._buf, self._n = self._buf, [], 0
        sweep_id = self.sweep_id

        def build() -> wire.SweepBlock:  # concatenation and packing in the writer thread, not the loop's
            cols = {c: wire.pack_array(np.concatenate([b[c] for b in buf])) for c in SWEEP_RECORDED_COLUMNS}
            return wire.SweepBlock(sweep_id=sweep_id, columns=cols)

        self.session.outbox.put(build)

    def done(self, state: str, message: str, summary: dict) -> None:
        self._flush()
        self.session.outbox.put(
            wire.SweepDone(sweep_id=self.sweep_id, state=state, message=message[:2000], summary=plain_data(summary))
        )


class _Session(wire.Connection):
    """One backend connection: handshake, reader, commands and writer threads."""

    peer_closed = "the backend closed the connection without 'bye'"

    def __init__(self, emulator: Emulator, sock: socket.socket, address: str):
        super().__init__(sock, "the backend")
        self.em, self.address = emulator, address
        self.outbox = _Outbox()
        self.commands: queue.Queue = queue.Queue(COMMAND_LIMIT)
        self.established = False
        self._close_lock = threading.Lock()
        self._cmd_lock = threading.RLock()
        self._cursor: int | None = None
        self._dropped = 0
        self._closed = threading.Event()

    def start(self) -> None:
        for fn, name in ((self._read_loop, "reader"), (self._write_loop, "writer"), (self._exec_loop, "commands")):
            threading.Thread(target=fn, name=f"afm-emulator-{name}", daemon=True).start()

    def error(self, exc: wire.WireError) -> None:
        """Tell the backend what was wrong with its frame (reliable queue once established)."""
        msg = wire.Error(id=exc.request_id, code=exc.code, message=str(exc)[:2000])
        if self.established:
            self.outbox.put(msg)
        else:
            self.send(msg)

    # --- reading -------------------------------------------------------------------------------
    def _read_loop(self) -> None:
        try:
            if self._handshake():
                reason = self.receive(self._handle, on_frame_too_large=self._too_large)
                if reason is not None:
                    self.close(reason)
        except Exception as exc:  # a bug must end this connection, never the emulator or the loop
            log.exception("connection from %s failed", self.address)
            self.close(f"internal error of the target: {exc}")
        finally:
            self.close("the connection ended")
            self.free_socket()

    def _handshake(self) -> bool:
        try:
            obj, pipelined = wire.read_hello(self.sock, self.decoder, self.peer)
            hello = wire.parse(obj, {"hello": wire.BackendHello})
        except wire.WireError as exc:
            self.send(wire.Error(id=None, code=exc.code, message=str(exc)[:2000]))
            log.warning("handshake with %s refused: %s", self.address, exc)
            return False
        except (TimeoutError, OSError) as exc:
            log.warning("handshake with %s failed: %s", self.address, exc)
            return False
        self.sock.setblocking(True)
        self.last_rx = time.monotonic()
        if not self.send(self.em.hello()):
            return False
        log.info("backend %s connected from %s", hello.client, self.address)
        self.em.on_established(self)
        for p in pipelined:  # whatever the backend pipelined after its hello
            self._handle(p)
        return True

    def _too_large(self, exc: wire.FrameTooLarge) -> None:
        self.send(wire.Error(code=exc.code, message=str(exc)))

    def _handle(self, payload: bytes) -> None:
        try:
            msg = wire.parse(wire.decode(payload), wire.TO_TARGET)
        except wire.WireError as exc:
            self.bad_messages += 1  # past MAX_BAD_MESSAGES the receive loop ends the connection
            log.warning("invalid message from %s: %s", self.address, exc)
            self.error(exc)
            return
        if isinstance(msg, wire.Ping):
            self.outbox.put(wire.Ack(id=msg.id, result=self.em.ping_result(msg)))
        elif isinstance(msg, wire.Bye):
            self.close("the backend left ('bye')", orderly=True)
        elif isinstance(msg, wire.BackendHello):
            self.error(wire.WireError("'hello' was already exchanged on this connection", "handshake"))
        else:
            try:
                self.commands.put_nowait(msg)
            except queue.Full:
                self.outbox.put(wire.Refused(id=msg.id, message=f"more than {COMMAND_LIMIT} commands waiting"))

    # --- commands ------------------------------------------------------------------------------
    def _exec_loop(self) -> None:
        while True:
            msg = self.commands.get()
            if msg is None:
                return
            # under the lock: a command either completes before a link loss is handled, or never runs
            with self._cmd_lock:
                if not self.alive:
                    continue
                try:
                    reply: object = wire.Ack(id=msg.id, result=plain_data(self.em.execute(msg, self)))
                    state = self.em.state_message()
                    if state is not None:  # before the ack: its effect is visible once the ack arrives
                        self.outbox.put(state)
                except CommandRefused as exc:
                    reply = wire.Refused(id=msg.id, message=str(exc)[:2000])
                except TimeoutError:
                    reply = wire.Refused(id=msg.id, message="the loop did not take the command within its time limit")
                except Exception as exc:  # a bug: the backend gets a refusal naming it, the loop goes on
                    log.exception("command %s failed", msg.type)
                    reply = wire.Refused(id=msg.id, message=f"internal error of the target: {exc}"[:2000])
            self.outbox.put(reply)

    # --- writing -------------------------------------------------------------------------------
    def _write_loop(self) -> None:
        next_tel = next_state = 0.0
        while self.alive:
            for item in self.outbox.take(TELEMETRY_PERIOD_S):
                if not self.send(item):
                    return
            if not self.established:
                continue
            now = time.monotonic()
            if now >= next_tel:
                next_tel = now + TELEMETRY_PERIOD_S
                if not self._send_telemetry():
                    return
            if now >= next_state:
                next_state = now + STATE_PERIOD_S
                st = self.em.state_message()
                if st is not None and not self.send(st):
                    return

    def _send_telemetry(self) -> bool:
        loop = self.em.loop
        if loop is None:
            return True
        ring = loop.telemetry
        if self._cursor is None:
            self._cursor = ring.head
        lag_limit = int(MAX_TELEMETRY_LAG_S * loop.config.sample_rate_hz * loop.speed)  # wall-clock seconds
        while True:
            # before every block (a send to a slow backend may have taken long): skip to recent samples rather
            # than fall further behind
            behind = ring.head - self._cursor
            if behind > lag_limit:
                skip = behind - lag_limit // 5
                self._cursor += skip
                self._dropped += skip
            rows, self._cursor, dropped = ring.read(self._cursor, MAX_TELEMETRY_ROWS)
            self._dropped += dropped
            if not rows.shape[0]:
                return True
            first = self._cursor - rows.shape[0]
            if not self.send(wire.Telemetry.of(rows, first, self._dropped)):
                return False
            self._dropped = 0
            if rows.shape[0] < MAX_TELEMETRY_ROWS:
                return True

    # --- end -----------------------------------------------------------------------------------
    def close(self, reason: str, orderly: bool = False) -> None:
        """End the connection (idempotent); an established one that ends is a lost link for the loop."""
        with self._close_lock:
            if not self.alive:
                return
            self.alive = False
        with self._cmd_lock:  # the command in progress, if any, completes first
            pass
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)
        self.outbox.close()
        with contextlib.suppress(queue.Full):
            self.commands.put_nowait(None)
        self.em.on_session_end(self, reason, orderly)
        self._closed.set()

    def wait_closed(self, timeout: float) -> bool:
        return self._closed.wait(timeout)


# --- the emulator -------------------------------------------------------------------------------


class Emulator:
    """The server: one listening socket, at most one backend, one loop created by the first upload.

    Parameters
    ----------
    config : SimConfig
        The simulated instrument (its ``sample_rate_hz`` is the target's rate).
    watchdog_s : float
        Link watchdog time.
    speed : float
        Pace of the emulated instrument, simulated seconds per wall-clock
        second (1: real time); the link's timing stays in wall-clock time.
    """

    def __init__(self, config: SimConfig, *, watchdog_s: float = wire.WATCHDOG_S, speed: float = 1.0):
        self.config = config
        self.stage = stage_limits(config)  # what an upload is checked against: read once, not at every upload
        self.setpoint_range_hz = load_probe(config.probe.file).setpoint_range_hz
        self.speed = speed
        self.watchdog_s = watchdog_s
        self.loop: SimTarget | None = None
        self.installed: Installed | None = None  # what the loop runs
        self.session: _Session | None = None
        self._backlog: deque[wire.Event] = deque(maxlen=BACKLOG_LIMIT)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._listener: socket.socket | None = None
        self._watchdog: threading.Thread | None = None
        self._warm: threading.Thread | None = None

    # --- setup -----------------------------------------------------------------------------------
    def warm_up(self) -> None:
        """In the background: build and run a throwaway simulator (Delta-f table, compiled loop).

        The first upload waits for it instead of doing the same work itself; the
        address is announced without waiting (connections queue meanwhile).
        """

        def work() -> None:
            try:
                Simulator(load_design(), config=self.config).advance(10)
            except Exception:  # the first upload will meet the same problem and report it
                log.exception("warm-up failed")

        self._warm = threading.Thread(target=work, name="afm-emulator-warm-up", daemon=True)
        self._warm.start()

    def bind(self, host: str, port: int) -> tuple[str, int]:
        """Listen on ``host:port`` (0: a free port); returns the address actually bound.

        Raises
        ------
        AFMError
            The address cannot be used (busy port, unknown host).
        """
        try:
            family, _, _, _, addr = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
            # with SO_REUSEADDR (create_server's own on POSIX): a restarted emulator gets its port back at once,
            # whatever TIME_WAIT the old one left
            self._listener = socket.create_server(addr, family=family, backlog=4)
        except OSError as exc:
            raise AFMError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
        bound = self._listener.getsockname()
        return bound[0], bound[1]

    def serve_forever(self) -> None:
        """Accept backends until :meth:`shutdown` (call :meth:`bind` first)."""
        assert self._listener is not None, "bind() first"
        # the threads that serve a backend (started from here: they inherit it) on real-time priority as the loop
        # is: at normal priority one descheduled by a busy machine while it holds the GIL would stall the loop's
        # thread waiting for it (200 telemetry clients on the service: 6-8 deadline misses in 20-30 s; none so)
        log.info("connection threads: %s", request_real_time())
        self._watchdog = threading.Thread(target=self._watch, name="afm-emulator-watchdog", daemon=True)
        self._watchdog.start()
        self._listener.settimeout(0.2)
        while not self._stop.is_set():
            try:
                sock, addr = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                if self._stop.is_set():
                    break
                raise
            self._accept(sock, f"{addr[0]}:{addr[1]}")

    def shutdown(self) -> None:
        self._stop.set()
        s = self.session
        if s is not None:
            s.close("the target is shutting down")
        if self._listener is not None:
            self._listener.close()
        if self.loop is not None:
            self.loop.stop()

    def _accept(self, sock: socket.socket, peer: str) -> None:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        # a bounded kernel buffer (~80 ms of telemetry): otherwise megabytes of stale samples could queue there,
        # out of reach of the lag limit that keeps a slow backend's telemetry recent
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_BYTES)
        old = self.session
        if old is not None and old.alive and _peer_gone(old.sock):
            # the previous backend closed its end and this one is faster than our reader: not "busy", gone
            old.close("the backend closed the connection without 'bye'")
        elif old is not None and old.alive:
            # its reader may not have seen the end yet (data still queued before it): a moment's grace
            old.wait_closed(BUSY_GRACE_S)
        if old is not None and not old.alive:
            # a connection being torn down (its link-lost retract in progress): the next backend waits for it,
            # so that nothing it commands can race the retract
            old.wait_closed(5.0)
        with self._lock:
            busy = self.session is not None
            if not busy:
                self.session = _Session(self, sock, peer)
                self.session.start()
        if busy:  # one backend at a time: a second one is told why and dropped
            log.warning("refused a second backend from %s", peer)
            busy_msg = wire.Error(code="busy", message=f"this target already serves a backend ({self.session_peer})")
            with contextlib.suppress(OSError):
                sock.settimeout(BUSY_REPLY_TIMEOUT_S)
                sock.sendall(wire.encode(busy_msg))
            sock.close()

    @property
    def session_peer(self) -> str:
        s = self.session
        return s.address if s is not None else "none"

    # --- what sessions ask -------------------------------------------------------------------
    def hello(self) -> wire.TargetHello:
        loop = self.loop
        return wire.TargetHello(
            protocol=wire.PROTOCOL_VERSION, target=EMULATOR_NAME, version=afm.__version__,
            sample_rate_hz=self.config.sample_rate_hz, capabilities=list(wire.CAPABILITIES),
            telemetry_columns=list(TELEMETRY_COLUMNS), heartbeat_s=wire.HEARTBEAT_S, watchdog_s=self.watchdog_s,
            max_frame_bytes=wire.MAX_FRAME_BYTES, design_id=loop.design_id if loop is not None else None,
            last_fault=loop.last_fault[:2000] if loop is not None and loop.last_fault else None,
        )  # fmt: skip

    def ping_result(self, msg: wire.Ping) -> dict:
        loop = self.loop
        return {"t": msg.t, "wall_time": time.time(), "loop_time_s": loop.sim.time_s if loop is not None else 0.0}

    def state_message(self) -> wire.State | None:
        loop = self.loop
        if loop is None:
            return None
        st = loop.state().model_copy(update={"target_kind": "tcp"})
        s = loop.stats()
        return wire.State(state=st, stats=wire.LoopStatsMsg(**dataclasses.asdict(s)))

    def execute(self, msg: object, session: _Session) -> dict:
        """Carry out one command on the loop (the commands thread of ``session``); the ack's result."""
        if isinstance(msg, wire.Upload):
            return self._upload(msg)
        loop = self.loop
        if isinstance(msg, wire.Retract):
            if loop is None:
                return {"retracted": True, "note": "no design uploaded: the tip is held retracted"}
            loop.retract(msg.origin)
            return {"retracted": True}
        if loop is None:
            raise CommandRefused(
                "no design uploaded: the target holds the tip retracted until the backend uploads its controllers"
            )
        if isinstance(msg, wire.Land):
            loop.land(msg.protocol)
            return {"protocol": msg.protocol}
        if isinstance(msg, wire.Selector):
            info = loop.set_selector(msg.position)
            return {"switch": info.model_dump(mode="json") if info is not None else None}
        if isinstance(msg, wire.ForceSetpoint):
            return {"delta_f_hz": loop.set_force_setpoint(msg.delta_f_hz)}
        if isinstance(msg, wire.StartSweep):
            center = loop.start_sweep(msg.request, msg.sweep_id, _SweepForwarder(session, msg.sweep_id))
            return {"center_m": center}
        raise CommandRefused(f"command {getattr(msg, 'type', '?')!r} is not supported by this target")

    def _upload(self, msg: wire.Upload) -> dict:
        inst = prepare_upload(msg, self.config.sample_rate_hz, self.setpoint_range_hz, self.stage)
        if self._warm is not None:
            self._warm.join()
        loop = self.loop
        installed = True
        # every simulator the loop builds for this design runs the uploaded controllers, PID and limits
        adapt = functools.partial(apply_upload, inst=inst)
        if loop is None:  # a loaded design is checked by load_design; the first one here, before a loop runs it
            check_runs_at(inst.design, inst.design_id, self.config.sample_rate_hz)
            loop = SimTarget(
                inst.design, inst.design_id, self.config, adapt=adapt, protocols=inst.protocols, speed=self.speed
            )
            loop.subscribe(self._on_event)
            loop.start()
            self.loop, self.installed = loop, inst
            log.info("design %s uploaded: loop running at %g Hz", inst.design_id, self.config.sample_rate_hz)
        elif msg.mode == "sync" and self.installed.digest == inst.digest:
            installed = False  # a reconnecting backend: the loop goes on as it is
        else:  # only with the tip retracted (refused otherwise)
            loop.load_design(inst.design, inst.design_id, adapt=adapt, protocols=inst.protocols, where="the target")
            self.installed = inst
            log.info("design %s uploaded", inst.design_id)
        mismatch = loop.adaptation
        worst = max(mismatch.values(), default=0.0)
        if installed and worst > MISMATCH_RTOL:
            log.warning("uploaded controllers differ from this target's discretisation: %s", mismatch)
            self._on_event({
                "kind": "limit_hit", "time_s": loop.sim.time_s, "wall_time": time.time(),
                "message": "the uploaded controllers differ from the target's own discretisation of the design "
                f"(relative {worst:.3g}); the target runs the uploaded ones",
                "detail": {"mismatch": mismatch},
            })  # fmt: skip
        return {
            "design_id": inst.design_id, "installed": installed, "digest": inst.digest,
            "mismatch": {k: (v if np.isfinite(v) else None) for k, v in mismatch.items()},
            "mismatch_detected": worst > MISMATCH_RTOL,
            "description": {**loop.model_description(), "target": "emulator", "design_id": loop.design_id},
        }  # fmt: skip

    # --- events, links, watchdog ---------------------------------------------------------------
    def _on_event(self, ev: dict) -> None:
        """From the loop thread: to the connected backend, or into the backlog for the next one."""
        try:
            body = wire.EventBody(
                kind=str(ev["kind"])[:64], time_s=float(ev.get("time_s", 0.0)),
                wall_time=float(ev.get("wall_time", time.time())), message=str(ev.get("message", ""))[:2000],
                detail=ev.get("detail") or {},
            )  # fmt: skip
        except (KeyError, TypeError, ValueError) as exc:
            log.error("event not forwarded: %s (%s)", ev, exc)
            return
        with self._lock:
            s = self.session
            if s is not None and s.established and s.alive:
                s.outbox.put(wire.Event(event=body))
            else:
                self._backlog.append(wire.Event(event=body, backlog=True))

    def on_established(self, session: _Session) -> None:
        """After the hello: the backlog first, then live events (under the lock the loop's events take)."""
        with self._lock:
            for ev in self._backlog:
                session.outbox.put(ev)
            self._backlog.clear()
            session.established = True

    def on_session_end(self, session: _Session, reason: str, orderly: bool) -> None:
        """A connection ended: an established link lost means the tip retracts now."""
        loop = self.loop
        try:
            if session.established and loop is not None:
                if orderly:
                    if not (loop.mode in ("retracted", "fault") and loop.sim.fine_retracted):
                        loop.retract("backend disconnected")
                    log.info("backend left: %s", reason)
                elif loop.retract_as_fault(f"link lost: {reason}", "the target's watchdog", "link_lost"):
                    log.warning("link lost (%s): tip retracted", reason)
                else:
                    log.warning("link lost (%s); the tip was already retracted", reason)
            elif session.established:
                log.log(logging.INFO if orderly else logging.WARNING, "%s (no design loaded: tip retracted)", reason)
        finally:
            with self._lock:
                if self.session is session:
                    self.session = None

    def _watch(self) -> None:
        """The link watchdog: silence, a stalled send or a full queue ends the connection (and retracts)."""
        while not self._stop.wait(WATCHDOG_POLL_S):
            s = self.session
            if s is None or not s.alive:
                continue
            now = time.monotonic()
            reason = s.silence(now, self.watchdog_s) if s.established else None
            if reason is not None and _readable(s.sock):
                reason = None  # bytes waiting in our own socket: the backend did send, we were slow
            reason = reason or s.stalled_send(now)
            if reason is None and s.outbox.overflowed:
                reason = f"the backend left {OUTBOX_LIMIT} messages unread"
            if reason is not None:
                # closing from here (not the loop, not the stuck thread): the retract is queued to the loop
                threading.Thread(target=s.close, args=(reason,), name="afm-emulator-link-lost", daemon=True).start()


def _readable(sock: socket.socket) -> bool:
    """Data (or the end of the stream) is waiting to be read on ``sock``."""
    try:
        return bool(select.select([sock], [], [], 0)[0])
    except (OSError, ValueError):
        return True


def _peer_gone(sock: socket.socket) -> bool:
    """Whether the peer of ``sock`` has closed its end (readable, and nothing but end-of-stream to read)."""
    try:
        return _readable(sock) and sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT) == b""
    except BlockingIOError:
        return False
    except (OSError, ValueError):  # reset, or already closed
        return True


def run_emulator(
    host: str, port: int, config: SimConfig, *, on_ready: Callable[[str, int], None], speed: float = 1.0
) -> None:
    """Bind, start warming up, announce (``on_ready``), serve until interrupted.

    Raises
    ------
    AFMError
        The address cannot be used.
    """
    em = Emulator(config, speed=speed)
    bound = em.bind(host, port)
    try:
        em.warm_up()
        on_ready(*bound)
        em.serve_forever()
    finally:
        em.shutdown()
