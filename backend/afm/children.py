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

import ctypes
import os
import signal
import subprocess
import sys

_PR_SET_PDEATHSIG = 1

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
