"""Real processes for the target tests: ``afm target-emulator`` and ``afm serve --target tcp://...``.

Nothing is mocked: each helper starts the real command as a subprocess on a
free port with its own data folder, reads what it prints, and kills it at
teardown whatever happened (SIGKILL if it does not stop). :class:`RawClient`
speaks ``afm-target/1`` directly to an emulator, with the protocol module's
own encoder, for the tests that play a misbehaving or vanishing backend.
:func:`wrong_sign_design` is a design no target may load.
"""

from __future__ import annotations

import contextlib
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
import pytest

from afm.design import load_design
from afm.targets.wire import PROTOCOL_VERSION, BackendHello, FrameDecoder, Ping, decode, encode
from afm_shared.schemas import DesignDocument
from tests.service.conftest import SIM_SPEED, keep_lease_id

#: process start-up is seconds on a quiet machine; CI machines are not always quiet
START_TIMEOUT_S = 90.0

#: how a target refuses :func:`wrong_sign_design` at the suite's simulation rate
WRONG_SIGN_REFUSAL = (
    r"design wrong-sign: c1 is unstable as implemented at 50000 Hz on 90 of its 90 models \(spectral radius"
)


def wrong_sign_design() -> DesignDocument:
    """The paper design with c1's sign flipped: positive feedback around its integrator, unstable on every model
    at every rate (so that no assertion depends on how a search came out on this CPU)."""
    doc = load_design()
    flipped = {k: (-np.array(getattr(doc.c1, k))).tolist() for k in ("Cc", "Dcy", "Dcr")}
    return doc.model_copy(update={"c1": doc.c1.model_copy(update=flipped)})


def wide_limits_design() -> DesignDocument:
    """The paper design with its actuator model's limits widened to +-1000 V and 1 mm of fine travel, as an inline
    ``actuator_model`` of a design request can make it: the stage's are 0..100 V and 1.5 um."""
    doc = load_design()
    limits = doc.actuator.limits.model_copy(update={"u_min_v": -1000.0, "u_max_v": 1000.0, "fine_travel_m": 1e-3})
    return doc.model_copy(update={"actuator": doc.actuator.model_copy(update={"limits": limits})})


#: how a target refuses :func:`wide_limits_design`
WIDE_LIMITS_REFUSAL = (
    r"would let the loop drive the stage beyond its limits: u_min_v -1000 V below the instrument's 0 V; "
    r"u_max_v 1000 V above the instrument's 100 V; fine_travel_m 0\.001 m beyond the instrument's 1\.5e-06 m$"
)


def clean_env() -> dict[str, str]:
    """The environment without AFM_* settings a developer may have exported."""
    return {k: v for k, v in os.environ.items() if not k.startswith("AFM_")}


def free_port() -> int:
    """A TCP port nobody listens on right now (the emulator binds it with SO_REUSEADDR)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Proc:
    """A started command: its process and everything it printed (drained continuously)."""

    process: subprocess.Popen
    lines: queue.Queue = field(default_factory=queue.Queue)
    seen: list[str] = field(default_factory=list)

    def wait_line(self, pattern: str, timeout_s: float = START_TIMEOUT_S) -> re.Match:
        deadline = time.monotonic() + timeout_s
        rx = re.compile(pattern)
        while True:
            for line in self.seen:
                if m := rx.search(line):
                    return m
            try:
                self.seen.append(self.lines.get(timeout=max(0.01, min(0.5, deadline - time.monotonic()))))
            except queue.Empty:
                assert self.process.poll() is None, f"exited with {self.process.returncode}: {''.join(self.seen)}"
                assert time.monotonic() < deadline, f"no line matching {pattern!r} in: {''.join(self.seen)}"

    def output(self) -> str:
        while True:
            try:
                self.seen.append(self.lines.get_nowait())
            except queue.Empty:
                return "".join(self.seen)

    def kill(self) -> None:
        """SIGKILL now (a power cut, a crash) and reap."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGKILL)
        self.process.wait(10)


def _spawn(*args: str) -> Proc:
    p = subprocess.Popen(
        [sys.executable, "-m", "afm.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=clean_env(),
    )
    proc = Proc(p)
    # drain the output continuously: a full pipe would block the process
    threading.Thread(target=lambda: [proc.lines.put(line) for line in p.stdout], daemon=True).start()
    return proc


def _stop(proc: Proc) -> None:
    if proc.process.poll() is None:
        proc.process.send_signal(signal.SIGTERM)
        try:
            proc.process.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()


@dataclass
class Emulator:
    proc: Proc
    port: int

    @property
    def address(self) -> str:
        return f"127.0.0.1:{self.port}"

    def wait_ready(self) -> Emulator:
        """Until it prints its address (the port it really listens on)."""
        self.port = int(self.proc.wait_line(r"listening on tcp://127\.0\.0\.1:(\d+)")[1])
        return self


@contextlib.contextmanager
def emulator(
    port: int = 0,
    sim: Path | None = None,
    *,
    wait: bool = True,
    actuator: Path | None = None,
    speed: float = SIM_SPEED,
) -> Iterator[Emulator]:
    """``afm target-emulator --port PORT`` (0: a free one, read back from what it prints).

    ``wait=False`` returns at once (with a known ``port``), so that a service can start alongside;
    ``actuator`` is the emulated stage, hidden from the backend (``--actuator``); ``speed`` its pace
    (``--sim-speed``, the suite's by default).
    """
    args = ["target-emulator", "--port", str(port), "--sim-speed", f"{speed:g}"] + (["--sim", str(sim)] if sim else [])
    args += ["--actuator", str(actuator)] if actuator else []
    proc = _spawn(*args)
    try:
        em = Emulator(proc, port)
        if wait:
            em.wait_ready()
        yield em
    except BaseException:
        print(f"--- afm target-emulator output ---\n{proc.output()}")  # shown by pytest with the failure
        raise
    finally:
        proc.kill()


@dataclass
class Service:
    proc: Proc
    data_dir: Path
    url: str = ""
    token: str = ""

    def client(self, name: str = "tests") -> httpx.Client:
        """An HTTP client authorised as operator ``name``."""
        headers = {"X-AFM-Client": name, "Authorization": f"Bearer {self.token}"}
        client = httpx.Client(base_url=self.url, headers=headers, timeout=30)
        client.event_hooks["response"].append(lambda r: keep_lease_id(client, r))
        return client

    def wait_ready(self) -> Service:
        self.url = self.proc.wait_line(r"afm serve: (http://\S+)")[1]
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            assert self.proc.process.poll() is None, f"afm serve exited: {self.proc.output()}"
            with contextlib.suppress(httpx.TransportError):
                if httpx.get(f"{self.url}/api/health", timeout=5).status_code == 200:
                    break
            assert time.monotonic() < deadline, "afm serve does not answer"
            time.sleep(0.1)
        self.token = (self.data_dir / "operator-token").read_text().strip()
        return self


@contextlib.contextmanager
def service(data_dir: Path, target: str) -> Iterator[Service]:
    """``afm serve --port 0 --target TARGET`` with its own data folder; call ``wait_ready()``.

    The simulated target runs at the suite's pace (:data:`tests.service.conftest.SIM_SPEED`).
    """
    pace = ("--sim-speed", f"{SIM_SPEED:g}") if target == "sim" else ()
    proc = _spawn("serve", "--port", "0", "--data", str(data_dir), "--target", target, *pace)
    try:
        yield Service(proc, data_dir)
    except BaseException:
        print(f"--- afm serve output ---\n{proc.output()[-20000:]}")
        raise
    finally:
        _stop(proc)


@contextlib.contextmanager
def emulator_and_service(
    data_dir: Path, sim: Path | None = None, actuator: Path | None = None
) -> Iterator[tuple[Emulator, Service]]:
    """Both processes, started side by side (the backend keeps trying until the emulator listens)."""
    port = free_port()
    with (
        emulator(port, sim, wait=False, actuator=actuator) as em,
        service(data_dir, f"tcp://127.0.0.1:{port}") as svc,
    ):
        em.wait_ready()
        svc.wait_ready()
        yield em, svc


def wait_for(what: str, fn: Callable[[], object], timeout_s: float, period_s: float = 0.02):
    """Poll ``fn`` until it returns something true; that value."""
    deadline = time.monotonic() + timeout_s
    while True:
        v = fn()
        if v:
            return v
        assert time.monotonic() < deadline, f"{what}: not within {timeout_s:g} s (last: {v!r})"
        time.sleep(period_s)


class RawClient:
    """A bare ``afm-target/1`` client: frames in and out, optional heartbeat, nothing else.

    Parameters
    ----------
    port : int
    hello : bool
        Send the backend hello and wait for the target's (``self.hello``).
    heartbeat : bool
        Ping every 0.1 s from a thread (what keeps the target's watchdog quiet).
    rcvbuf : int, optional
        A small receive buffer, to play a backend that cannot keep up.
    """

    def __init__(self, port: int, *, hello: bool = True, heartbeat: bool = True, rcvbuf: int | None = None):
        self.sock = socket.socket()
        if rcvbuf is not None:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.connect(("127.0.0.1", port))
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.decoder = FrameDecoder()
        self.inbox: list[dict] = []
        self.seen: list[dict] = []
        self._ids = iter(range(1_000_000, 2_000_000))
        self._send_lock = threading.Lock()
        self._beat = threading.Event()
        self.hello: dict | None = None
        if hello:
            self.send(BackendHello(protocol=PROTOCOL_VERSION, client="tests"))
            self.hello = self.recv_until(lambda m: m["type"] in ("hello", "error"), 10)
        if heartbeat:
            self.start_heartbeat()

    def next_id(self) -> int:
        return next(self._ids)

    def send(self, msg) -> None:
        self.send_raw(encode(msg))

    def send_raw(self, data: bytes) -> None:
        with self._send_lock:
            self.sock.sendall(data)

    def start_heartbeat(self) -> None:
        self._beat.set()

        def beat() -> None:
            while self._beat.is_set():
                with contextlib.suppress(OSError):
                    self.send(Ping(id=self.next_id(), t=time.time()))
                time.sleep(0.1)

        threading.Thread(target=beat, daemon=True).start()

    def stop_heartbeat(self) -> None:
        self._beat.clear()

    def recv(self, timeout_s: float) -> dict | None:
        """The next message, or None at end of stream (the target closed the connection)."""
        deadline = time.monotonic() + timeout_s
        while not self.inbox:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError("no message")
            self.sock.settimeout(left)
            try:
                data = self.sock.recv(1 << 16)
            except TimeoutError:
                continue
            except ConnectionResetError:
                data = b""
            if not data:
                return None
            self.inbox.extend(decode(p) for p in self.decoder.feed(data))
        msg = self.inbox.pop(0)
        self.seen.append(msg)
        return msg

    def recv_until(self, pred: Callable[[dict], bool], timeout_s: float) -> dict:
        deadline = time.monotonic() + timeout_s
        while True:
            msg = self.recv(max(0.0, deadline - time.monotonic()))
            assert msg is not None, "the target closed the connection"
            if pred(msg):
                return msg

    def request(self, build: Callable[[int], object], timeout_s: float = 30) -> dict:
        """Send a command and return its answer (ack, refused, or error with its id)."""
        rid = self.next_id()
        self.send(build(rid))
        return self.recv_until(lambda m: m["type"] in ("ack", "refused", "error") and m.get("id") == rid, timeout_s)

    def wait_retracted_after_fault(self, timeout_s: float = 10) -> dict:
        """The first state showing the retract sequence done after a fault, the tip back (at most 0.2 um).

        At 0, or as far back as the amplifier goes: with hysteresis the stage can
        keep a remanent extension of ~0.1 um at the lowest voltage.
        """
        return self.recv_until(
            lambda m: (
                m["type"] == "state"
                and (s := m["state"])["mode"] == "fault"
                and s["phase"] == "retracted"
                and s["online_controller"] == "c1"
                and s["z_m"] < 0.2e-6
            ),
            timeout_s,
        )["state"]

    def wait_closed(self, timeout_s: float) -> float:
        """Read until the target closes the connection; seconds it took."""
        t0 = time.monotonic()
        while self.recv(max(0.0, timeout_s - (time.monotonic() - t0))) is not None:
            pass
        return time.monotonic() - t0

    def close(self) -> None:
        self.stop_heartbeat()
        with contextlib.suppress(OSError):
            self.sock.close()


@pytest.fixture
def raw_clients() -> Iterator[Callable[..., RawClient]]:
    """Open raw clients (``raw_clients(port, ...)``), all closed at teardown."""
    opened: list[RawClient] = []

    def make(port: int, **kw) -> RawClient:
        c = RawClient(port, **kw)
        opened.append(c)
        return c

    yield make
    for c in opened:
        c.close()
