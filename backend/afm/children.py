"""Child processes that never outlive the process that started them.

A parent killed by SIGKILL cannot stop its children. An orphaned UI (``afm
ui``, ``afm dashboard``) would go on serving and holding its port, so that
the next ``afm ui`` on that port fails; an orphaned synthesis worker would
hold a core for nothing. On Linux the kernel delivers SIGTERM to the child
when its parent dies (``PR_SET_PDEATHSIG``); the child then shuts down as on
any SIGTERM (the service retracts the tip first). Linux ties the signal to
the *thread* that started the child: start children from a thread that
lives as long as the parent does.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing
import os
import signal
import subprocess
import sys
from collections.abc import Callable, Iterator
from typing import Any

from afm.errors import SynthesisError

_PR_SET_PDEATHSIG = 1
_PR_SET_NAME = 15

#: the most worker processes one task may start (a design's scoring workers, a robustness study's Dask workers)
MAX_WORKERS = 256


def die_with_parent(parent_pid: int) -> None:
    """Called in the child: SIGTERM when ``parent_pid`` dies; exit at once if it already has."""
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    if os.getppid() != parent_pid:  # the parent died before the request took effect
        os._exit(1)


def usable_cores() -> int:
    """The CPU cores this process may run on (its affinity on Linux, else the machine's count).

    >>> usable_cores() >= 1
    True
    """
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def start_child(args: list[str], **popen) -> subprocess.Popen:
    """``subprocess.Popen(args, **popen)``, ended with SIGTERM if this process dies (Linux)."""
    parent = os.getpid()
    return subprocess.Popen(args, preexec_fn=lambda: die_with_parent(parent), **popen)


#: progress of a task: ``(fraction, message)``
Progress = Callable[[float, str], None]


def ended_abruptly(who: str) -> SynthesisError:
    """The error of a design whose process ``who`` died without its result (SIGKILL: the out-of-memory
    killer takes the largest of a design job's processes first)."""
    return SynthesisError(f"{who} ended abruptly (killed, e.g. by the out-of-memory killer); the design was stopped")


def can_fork() -> bool:
    """Whether this platform forks processes (POSIX): a forked child inherits the parent's memory."""
    return "fork" in multiprocessing.get_all_start_methods()


class ForkedCall:
    """A task running in a forked child process: see :func:`forked_call`."""

    def __init__(self, process, conn, progress: Progress | None, what: str):
        self._process, self._conn, self._progress, self._what = process, conn, progress, what
        self._outcome: tuple[str, Any] | None = None

    def _take(self) -> None:
        try:
            msg = self._conn.recv()
        except (EOFError, OSError):  # the child died before it said how it ended, or while it said it
            self._outcome = ("error", self._died())
            return
        if msg[0] == "progress":
            if self._progress:
                self._progress(msg[1], msg[2])
        else:
            self._outcome = msg

    def _died(self) -> SynthesisError:
        return ended_abruptly(f"the process {self._what}")

    def relay(self) -> None:
        """Pass on the progress the child has reported so far (call it often: the child waits on a full pipe)."""
        while self._outcome is None and self._conn.poll():
            self._take()

    def result(self) -> Any:
        """Wait for the child's return value, relaying its progress; its exception is raised here."""
        while self._outcome is None:
            if self._conn.poll(0.2):
                self._take()
            elif not self._process.is_alive() and not self._conn.poll():
                self._outcome = ("error", self._died())
        kind, value = self._outcome
        if kind == "error":
            raise value
        return value


def _run_forked(task, conn, parent: int, name: str) -> None:
    die_with_parent(parent)
    if sys.platform.startswith("linux"):  # the name ps and top show (at most 15 bytes)
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_NAME, name.encode()[:15])
    try:
        outcome = ("done", task(lambda fraction, message: conn.send(("progress", fraction, message))))
    except Exception as exc:  # the parent raises it
        outcome = ("error", exc)
    try:
        conn.send(outcome)
    except Exception as exc:  # a value or an exception that does not pickle
        conn.send(("error", SynthesisError(f"{outcome[0]}, but it could not be returned: {exc}")))
    conn.close()


@contextlib.contextmanager
def forked_call(
    task: Callable[[Progress], Any], progress: Progress | None, what: str, name: str
) -> Iterator[ForkedCall]:
    """Run ``task(progress)`` in a child process forked from this one, while this one goes on.

    The child has this process's memory as it is now (nothing is pickled to it, only its progress
    and its result back), its priority and out-of-memory score; it dies with this process. On
    leaving the context it is killed if it is still running (this process's own work failed).
    ``what`` names its task in the error raised when it dies without a result (e.g. "synthesising c2"),
    ``name`` the process (``/proc/PID/comm``, what ``ps`` shows; e.g. "afm-design-c2").
    """
    ctx = multiprocessing.get_context("fork")
    receive, send = ctx.Pipe(duplex=False)
    process = ctx.Process(target=_run_forked, args=(task, send, os.getpid(), name), name=name)
    process.start()
    send.close()
    try:
        yield ForkedCall(process, receive, progress, what)
    finally:
        if process.is_alive():
            process.kill()
        process.join()
        receive.close()
