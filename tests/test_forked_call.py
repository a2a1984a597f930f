"""A task forked beside this process (c2's synthesis beside c1's): its progress, its result, its end."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest

from afm.children import forked_call
from afm.errors import SpecError, SynthesisError
from tests.processes import alive, children


def _named(name: str) -> list[int]:
    return [pid for pid, _ in children(os.getpid()) if Path(f"/proc/{pid}/comm").read_text().strip() == name]


def test_its_progress_is_relayed_in_order_and_its_result_returned():
    seen = []

    def task(report):
        for i in range(200):  # more than a pipe holds unread would block it: relayed as it goes
            report(i / 200, f"step {i} " + "x" * 400)
        return {"pid": os.getpid(), "value": 42.0}

    with forked_call(task, lambda f, m: seen.append((f, m.split()[1])), "counting", "afm-test-task") as call:
        out = call.result()
    assert out["value"] == 42.0 and out["pid"] != os.getpid()
    assert [int(m) for _, m in seen] == list(range(200)) and [f for f, _ in seen] == sorted(f for f, _ in seen)
    assert not alive(out["pid"])


def test_its_exception_is_raised_here():
    def task(report):
        raise SpecError("pole -1 equals a plant pole")

    refused = pytest.raises(SpecError, match="equals a plant pole")
    with refused, forked_call(task, None, "failing", "afm-test-task") as call:
        call.result()


def test_a_child_killed_fails_the_wait_saying_so():
    def task(report):
        time.sleep(60)

    killed = pytest.raises(SynthesisError, match="the process sleeping ended abruptly")
    with killed, forked_call(task, None, "sleeping", "afm-test-task") as call:
        deadline = time.monotonic() + 30
        while not (pids := _named("afm-test-task")):  # the name ps shows
            assert time.monotonic() < deadline
            time.sleep(0.01)
        os.kill(pids[0], signal.SIGKILL)
        call.result()


def test_the_child_is_ended_when_this_process_gives_up():
    def task(report):
        time.sleep(60)

    gave_up = pytest.raises(RuntimeError, match="c1 failed")
    with gave_up, forked_call(task, None, "sleeping", "afm-test-task"):
        deadline = time.monotonic() + 30
        while not (pids := _named("afm-test-task")):
            assert time.monotonic() < deadline
            time.sleep(0.01)
        raise RuntimeError("c1 failed")
    assert not alive(pids[0])
