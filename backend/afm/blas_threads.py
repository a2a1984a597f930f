"""One BLAS thread per process, unless the environment says otherwise (import before numpy).

Every matrix the product computes with is small (at most 90 stacked 12 x 12
closed loops, 12 x 12 eigenvalue problems): a BLAS thread pool cannot split
that work, its threads only spin between calls, and on the two-core
instrument PC they take the core that the real-time loop, the service and the
design workers need. Measured on the 2-core development VM, ``afm design
--preset paper``: 31.4 s of CPU for 19.2 s of wall time with OpenBLAS's
default two threads, 16.4 s of CPU for 16.9 s with one (the same design).

``import afm`` imports this module first, so every process of the product
(service, design workers, emulator, UI), everything they start and a script
that imports ``afm`` before numpy inherit it; the test suite does the same. A
library user who imports numpy first keeps their own setting;
``OPENBLAS_NUM_THREADS`` and the others set in the environment always win.
"""

from __future__ import annotations

import os

#: the thread-count variables of the BLAS builds numpy and scipy ship with (OpenBLAS) or may use
THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")

for _name in THREAD_VARIABLES:
    os.environ.setdefault(_name, "1")
