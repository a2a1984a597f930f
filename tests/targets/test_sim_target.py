"""The simulated target's loop thread does the loop and nothing slow: the PID tuning runs beside it."""

from __future__ import annotations

import threading
import time

import afm.protocols.supervisor as supervisor_module
from afm.design import load_design
from afm.targets.sim import SimTarget

#: how long the wrapped tuning sleeps before the real one: long enough that a loop blocked by it would stand still
SLOW_S = 0.5


def test_the_pid_tuning_runs_off_the_loop_thread_and_the_loop_advances_meanwhile(monkeypatch):
    target = SimTarget(load_design(), "paper-default")
    real_tune = supervisor_module._tune
    seen: dict = {}
    events: list[dict] = []

    def slow_tune(*args):
        # the real tuning, made slower: the loop's own time must go on while it runs
        seen["thread"] = threading.current_thread().name
        seen["loop_t0"] = target.state().time_s
        time.sleep(SLOW_S)
        seen["loop_t1"] = target.state().time_s
        return real_tune(*args)

    monkeypatch.setattr(supervisor_module, "_tune", slow_tune)
    target.subscribe(events.append)
    target.start()
    try:
        target.land()
        deadline = time.monotonic() + 120
        while not any("PID tuned" in e.get("message", "") for e in events):
            assert time.monotonic() < deadline, f"no tuning in 120 s; mode {target.state().mode}"
            time.sleep(0.05)
        assert seen["thread"].startswith("afm-sim-tuning"), seen["thread"]
        # a loop that waited on the tuning would not have moved at all in those 0.5 s of wall time
        assert seen["loop_t1"] - seen["loop_t0"] > 0.2 * SLOW_S, seen
        assert target.state().mode == "in_contact_region"
    finally:
        target.stop()
