"""The simulated AFM in a process of its own: ``afm target-emulator`` as the service's child, over loopback.

In the service's process the simulated loop shares the GIL with every
request, WebSocket client and encoder: a thread at normal priority that is
descheduled while it holds the GIL (the machine busy) stalls the loop's
real-time thread waiting for it. With 200 telemetry clients at 1 kHz that
cost 7-15 deadline misses in 30 s on the 2-core VM. A child process running
the emulator (its loop and its few connection threads all on real-time
priority, :mod:`afm.targets.emulator`) shares nothing with the service but
the loopback link of ``afm-target/1``: 0, 1 and 0 misses in 60 s with the
same 200 clients (``python bench/bench_service.py --scaling-process``, README
"Benchmarks", which also shows what is left: a few misses at low load,
most of them when the hypervisor takes the CPU away, ``--steal``).
The service reaches it as any target, through :class:`RemoteTarget`: the
same retract, watchdog, upload and telemetry paths as a real-time board.
A child that ends by itself (a crash, a kill) is started again on its port,
where the link reconnects and installs the design: the simulated instrument
starts over, its tip retracted, and the event log says why it went offline.
If another process took that port meanwhile, the child starts on a free one
and the link follows it there (the online event gives the new address).
"""

from __future__ import annotations

import logging
import re
import select
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

from afm.children import start_child
from afm.errors import AFMError
from afm.targets.remote import RemoteTarget
from afm_shared.schemas import DesignDocument

#: how long the child may take to import, bind and announce its address
START_TIMEOUT_S = 60.0
#: waits before starting an ended child again (s): at once, then longer for each end in a row that came
#: within STABLE_S of its start (a child that cannot run must not be started in a tight loop)
RESTART_BACKOFF_S = (0.0, 1.0, 5.0, 30.0)
STABLE_S = 60.0
log = logging.getLogger(__name__)
_READY = re.compile(r"listening on tcp://(?:\[(?P<ip6>[^\]]+)\]|(?P<host>[^:\s]+)):(?P<port>\d+)")


def start_emulator_child(
    sim_file: Path | None = None, speed: float = 1.0, port: int = 0
) -> tuple[subprocess.Popen, str, int]:
    """Start ``afm target-emulator`` on a loopback port (0: a free one); returns the process and where it listens.

    The child ends with this process (:func:`afm.children.start_child`).

    Raises
    ------
    AFMError
        The child exited, or announced no address within :data:`START_TIMEOUT_S`.
    """
    args = [sys.executable, "-m", "afm.cli", "target-emulator", "--host", "127.0.0.1", "--port", str(port), "--quiet"]
    if sim_file is not None:
        args += ["--sim", str(sim_file)]
    if speed != 1:
        args += ["--sim-speed", f"{speed:g}"]
    proc = start_child(args, stdout=subprocess.PIPE, text=True)
    deadline = time.monotonic() + START_TIMEOUT_S
    seen = []
    while time.monotonic() < deadline:
        if not select.select([proc.stdout], [], [], max(deadline - time.monotonic(), 0.0))[0]:
            break
        line = proc.stdout.readline()
        if not line:  # the child exited (its reason is on the shared stderr)
            proc.wait()
            raise AFMError(f"the simulated loop's process exited with {proc.returncode}: {''.join(seen).strip()}")
        seen.append(line)
        if m := _READY.search(line):
            return proc, m["ip6"] or m["host"], int(m["port"])
    proc.kill()
    proc.wait()
    raise AFMError(f"the simulated loop's process announced no address within {START_TIMEOUT_S:g} s")


class LoopProcessTarget(RemoteTarget):
    """:class:`RemoteTarget` of an emulator this object started, and stops (``afm serve --loop-process``).

    Parameters
    ----------
    design : DesignDocument
    design_id : str
    sim_file : Path, optional
        Simulation settings of the child (``afm target-emulator --sim``).
    speed : float
        Its pace (``--sim-speed``).
    fallback : callable, optional
        The design to run instead of one the child's rate could not hold (:class:`RemoteTarget`).
    """

    #: what the loop runs on, as ``GET /api/loop`` and ``GET /api/health`` say it: the simulated AFM, reached over
    #: the target protocol (the operator is not at an instrument's controls)
    kind = "sim"

    def __init__(
        self,
        design: DesignDocument,
        design_id: str,
        *,
        sim_file: Path | None = None,
        speed: float = 1.0,
        fallback: Callable[[], tuple[DesignDocument, str]] | None = None,
    ):
        self._sim_file, self._speed = sim_file, speed
        self.child, host, port = start_emulator_child(sim_file, speed)
        super().__init__(host, port, design, design_id, fallback=fallback)
        self._keeper: threading.Thread | None = None

    def start(self) -> None:
        super().start()
        if self._keeper is None:
            self._keeper = threading.Thread(target=self._keep_child, name="afm-loop-process", daemon=True)
            self._keeper.start()

    def stop(self) -> None:
        """Leave the emulator in order (it retracts the tip), then end its process."""
        try:
            super().stop()  # sets the stop event first: the keeper lets the child go
        finally:
            self.child.terminate()
            try:
                self.child.wait(10)
            except subprocess.TimeoutExpired:
                self.child.kill()
                self.child.wait()

    def health(self) -> dict:
        """The link's fields, and the pace this object gave its child (``--sim-speed``)."""
        return {**super().health(), "sim_speed": self._speed}

    def _keep_child(self) -> None:
        """Start the child again, on its port, whenever it ends without :meth:`stop` (the link then reconnects).

        When it cannot start there (another process has taken the port), the next try is on a free port, and the
        link is pointed at it.
        """
        quick = 0  # ends in a row, each soon after its start: the next start waits longer
        while not self._stop.is_set():
            born = time.monotonic()
            code = self.child.wait()
            if self._stop.is_set():
                return
            quick = quick + 1 if time.monotonic() - born < STABLE_S else 0
            how = _how(code)
            link = self._link
            if link is not None:  # offline now: the link thread may still be reading what the process last sent
                link.close(f"the simulated loop's process ended ({how})")
            self._emit(
                "target_offline",
                f"the simulated loop's process ended ({how}): starting it again; the simulated instrument "
                "starts over, its tip retracted",
                {"exit_status": code},
            )
            child = None
            port = self._port  # where the link is reconnecting
            while child is None:
                if self._stop.wait(RESTART_BACKOFF_S[min(quick, len(RESTART_BACKOFF_S) - 1)]):
                    return
                try:
                    child, host, port = start_emulator_child(self._sim_file, self._speed, port)
                except AFMError as exc:
                    quick += 1
                    self.last_error = f"the simulated loop's process did not start again on port {port}: {exc}"
                    log.warning("%s", self.last_error)
                    port = 0  # its port may have been taken meanwhile (it is not reserved): a free one next
            if port != self._port:
                self._set_address(host, port)  # the link's next attempt goes there
            self.child = child
            if self._stop.is_set():  # stopped while it started: stop() may have ended the previous one only
                child.terminate()
                return


def _how(code: int) -> str:
    """A child's end in words: ``killed by SIGKILL``, ``exit status 3``."""
    if code >= 0:
        return f"exit status {code}"
    try:
        return f"killed by {signal.Signals(-code).name}"
    except ValueError:
        return f"killed by signal {-code}"
