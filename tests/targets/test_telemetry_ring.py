"""The loop's telemetry ring is in memory from its construction, before the loop writes to it."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="asks the kernel which pages are resident (mincore)")

# In a process of its own: a fresh mapping for the ring, as a service's start gives it. In a test process that
# has run other tests, the allocator may hand out memory earlier arrays left resident (once measured: the
# process grew by 0 of the ring's 64 MiB), and the ring would be resident without having been written.
_RESIDENT = """
import ctypes, json, os
import numpy as np
from afm.targets.target import TelemetryRing

ring = TelemetryRing(1 << 20)  # 64 MiB: beyond glibc's largest mmap threshold (32 MB), a mapping of its own
page = os.sysconf("SC_PAGE_SIZE")
start = ring._data.ctypes.data // page * page
length = ring._data.ctypes.data + ring._data.nbytes - start
pages = (length + page - 1) // page
vec = (ctypes.c_ubyte * pages)()
libc = ctypes.CDLL(None, use_errno=True)
libc.mincore.argtypes = (ctypes.c_void_p, ctypes.c_size_t, ctypes.c_void_p)
if libc.mincore(start, length, vec) != 0:
    raise OSError(ctypes.get_errno(), "mincore")
print(json.dumps({"pages": pages, "resident": sum(b & 1 for b in vec), "zeros": not np.any(ring._data)}))
"""


def test_the_ring_is_resident_before_the_loop_writes_it():
    # memory the system only promised is backed page by page (or 2 MB huge page by huge page) at its first
    # write: in the loop's tick, that stalled a live loop by up to 9 ms about once a second until the ring had
    # been filled once
    out = subprocess.run([sys.executable, "-c", _RESIDENT], capture_output=True, text=True, timeout=120, check=True)
    got = json.loads(out.stdout)
    assert got["resident"] == got["pages"], f"{got['resident']} of the ring's {got['pages']} pages resident"
    assert got["zeros"]  # and it reads as zeros, as before
