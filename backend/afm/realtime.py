"""Real-time scheduling for the live loop's thread, where the system grants it.

A 1 ms loop on a shared machine is late whenever another busy process holds
its core when it wakes: on the 2-core VM a paper-preset synthesis job (its
worker at nice 10) cost the loop 6-8 deadline misses in 60 s, worst 7-10 ms
late, and none with the loop's thread on ``SCHED_RR`` priority 1
(``python bench/bench_service.py --synthesis``, README). The thread
sleeps at every tick and never spins (:class:`afm.targets.sim.SimTarget`),
so it takes from the other threads only the CPU it computes with; Linux also
keeps 5 % of every period for normal threads (``sched_rt_runtime_us``).

Real-time scheduling needs ``CAP_SYS_NICE`` (root outside a container; a
container needs ``cap_add: [SYS_NICE]``, as ``docker-compose.yml`` gives
the service) or an ``RLIMIT_RTPRIO`` of at least the priority (``ulimit -r``,
``/etc/security/limits.conf``). Without it the loop runs at normal priority
and says why (``GET /api/health``, ``loop_scheduling``).
"""

from __future__ import annotations

import contextlib
import os

#: the lowest real-time priority: above every normal thread, below the kernel's own real-time threads
LOOP_PRIORITY = 1


def request_real_time(priority: int = LOOP_PRIORITY) -> str:
    """Put the calling thread on ``SCHED_RR`` at ``priority``; returns what it runs at, in words.

    Threads the calling thread starts afterwards inherit its policy: start
    them with :func:`normal_scheduling` (e.g. as a pool's initializer).

    Examples
    --------
    In a thread of its own (never the caller's: it would keep the policy):

    >>> import threading
    >>> got = []
    >>> t = threading.Thread(target=lambda: got.append(request_real_time()))
    >>> t.start(); t.join()
    >>> got[0].startswith(("SCHED_RR", "normal"))
    True
    """
    try:
        os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(priority))  # 0: this thread (Linux)
    except (OSError, AttributeError) as exc:  # no permission, or not Linux
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else type(exc).__name__
        return f"normal (real-time scheduling refused: {reason}; see README, The service)"
    return f"SCHED_RR priority {priority}"


def normal_scheduling() -> None:
    """Put the calling thread back on normal scheduling (always allowed): for threads a real-time one starts."""
    with contextlib.suppress(OSError, AttributeError):  # not Linux: it never left normal scheduling
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
