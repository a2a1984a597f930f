"""The loop's telemetry ring is in memory from its construction, before the loop writes to it."""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest

from afm.targets.target import TelemetryRing

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="reads the resident set from /proc/self/statm")


def _resident_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def test_the_ring_is_resident_before_the_loop_writes_it():
    # an allocation only promised by the system is backed page by page (or 2 MB huge page by huge page) at
    # its first write: in the loop's tick, that stalled a live loop by up to 9 ms about once a second until
    # the ring had been filled once. Larger than glibc's largest mmap threshold (32 MB), so that the ring is
    # a fresh mapping, never memory a freed array left resident.
    before = _resident_bytes()
    ring = TelemetryRing(1 << 20)
    grown = _resident_bytes() - before
    assert ring._data.nbytes > 32 << 20
    assert grown >= 0.9 * ring._data.nbytes, f"{grown / 2**20:.1f} MiB resident of {ring._data.nbytes / 2**20:.0f}"
    assert not np.any(ring._data)  # and it reads as zeros, as before
