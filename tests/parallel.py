"""Many independent simulations of one test on the machine's cores."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor


def map_runs(run: Callable[[int, object], object], items: Iterable) -> list:
    """``[run(i, item) for i, item in enumerate(items)]`` on as many threads as there are cores (two at most).

    The compiled loop releases the GIL, so the runs of a 90-model study also
    use the core the other test worker leaves idle while it waits on a browser
    page or a real-time landing. Each run has its own simulator and noise seed:
    the results, in the order of ``items``, do not depend on the threads.
    """
    items = list(items)
    with ThreadPoolExecutor(max_workers=min(2, os.cpu_count() or 1), thread_name_prefix="test-run") as pool:
        return list(pool.map(run, range(len(items)), items))
