"""LoopProcessTarget (``afm serve --loop-process``): the emulator child it starts, watches and starts again."""

from __future__ import annotations

import os
import signal
import threading
import time

from afm.design import load_design
from afm.targets.loop_process import LoopProcessTarget
from tests.processes import alive


def test_a_child_that_ends_takes_the_target_offline_before_its_end_is_said_and_comes_back():
    """The keeper closes the link before it says the process ended: whoever reads that event then reads an
    offline target, never the dead process's last state (the link thread may not have read the socket's end)."""
    target = LoopProcessTarget(load_design(), "paper-default")
    said: list[tuple[str, str, bool]] = []
    back = threading.Event()

    def on_event(ev: dict) -> None:
        said.append((ev["kind"], ev["message"], target.online))
        if ev["kind"] == "target_online":
            back.set()

    target.subscribe(on_event)
    try:
        target.start()
        assert back.wait(60), said
        back.clear()
        first = target.child.pid
        os.kill(first, signal.SIGKILL)
        assert back.wait(60), said  # started again, and the link reconnected to it
        # the keeper's event, and the link's when its thread tears the link down (the keeper's reason)
        ended = [(msg, online) for kind, msg, online in said if kind == "target_offline" and "by SIGKILL" in msg]
        assert any("starting it again" in msg for msg, _ in ended), said
        assert all(online is False for _, online in ended), said  # offline whenever its end was said
        assert target.online and target.state().mode == "retracted"
        assert target.child.pid != first and not alive(first)
    finally:
        target.stop()
    deadline = time.monotonic() + 10
    while alive(target.child.pid):
        assert time.monotonic() < deadline, "stop() left the loop's process running"
        time.sleep(0.05)
