"""The loop's thread runs real-time where the system grants it, says what it got, and starts no real-time helper."""

from __future__ import annotations

import ctypes
import os
import resource
import subprocess
import sys
import time

from afm.design import load_design
from afm.realtime import LOOP_PRIORITY
from afm.targets.sim import SimTarget

PR_CAPBSET_DROP, CAP_SYS_NICE = 24, 23  # <linux/prctl.h>, <linux/capability.h>
#: looked up here, in the parent: the child between fork and exec must not enter the dynamic loader (another
#: thread of this process may hold its lock at the fork)
_prctl = ctypes.CDLL(None, use_errno=True).prctl


def _started(target: SimTarget) -> int:
    deadline = time.monotonic() + 30
    while target.loop_thread_id is None:
        assert time.monotonic() < deadline, "the loop thread did not start"
        time.sleep(0.01)
    return target.loop_thread_id


def test_the_loop_thread_is_scheduled_as_its_health_says():
    target = SimTarget(load_design(), "paper-default")
    target.start()
    try:
        tid = _started(target)
        said = target.health()["loop_scheduling"]
        policy = os.sched_getscheduler(tid)  # what the kernel runs that thread with
        if policy == os.SCHED_RR:
            assert said == f"SCHED_RR priority {LOOP_PRIORITY}"
            assert os.sched_getparam(tid).sched_priority == LOOP_PRIORITY
        else:  # e.g. a container without CAP_SYS_NICE
            assert policy == os.SCHED_OTHER and said.startswith("normal (real-time scheduling refused"), said
        # this test's thread, and the process's others, keep normal scheduling: only the loop's thread asked
        assert os.sched_getscheduler(0) == os.SCHED_OTHER
    finally:
        target.stop()


def test_a_loop_not_asked_to_stays_normal():
    target = SimTarget(load_design(), "paper-default", real_time=False)
    target.start()
    try:
        assert os.sched_getscheduler(_started(target)) == os.SCHED_OTHER
        assert target.health()["loop_scheduling"] == "normal (not asked)"
    finally:
        target.stop()


def _without_real_time_permission() -> None:
    """In the child before exec: no real-time rlimit, and (as root) no CAP_SYS_NICE after the exec."""
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
    _prctl(PR_CAPBSET_DROP, CAP_SYS_NICE, 0, 0, 0)  # fails harmlessly when not root


def test_without_the_permission_the_loop_runs_normal_and_says_why():
    code = (
        "from afm.design import load_design\n"
        "from tests.targets.test_scheduling import _started\n"
        "from afm.targets.sim import SimTarget\n"
        "import os\n"
        "t = SimTarget(load_design(), 'paper-default'); t.start(); tid = _started(t)\n"
        "print(os.sched_getscheduler(tid) == os.SCHED_OTHER, t.health()['loop_scheduling']); t.stop()\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=120,
        preexec_fn=_without_real_time_permission,
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("True normal (real-time scheduling refused: Operation not permitted"), r.stdout
    assert "the loop's tick failed" not in r.stderr
