"""Helpers shared by the benchmarks: repeated timing and the result file."""

from __future__ import annotations

import functools
import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def timed(fn: Callable[[], object], repeat: int) -> dict:
    """Median, min and max wall time of ``repeat`` calls (s)."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return _summary(times)


def timed_in_turn(fns: dict[str, Callable[[], object]], repeat: int) -> dict[str, dict]:
    """:func:`timed` of each of ``fns``, called in turn within each of ``repeat`` rounds.

    For figures that are compared with each other: this VM's speed changes by up to 2x within minutes, which
    timings taken one after the other would report as a difference between the functions.
    """
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeat):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return {name: _summary(t) for name, t in times.items()}


def _summary(times: list[float]) -> dict:
    return {"median_s": statistics.median(times), "min_s": min(times), "max_s": max(times), "runs": len(times)}


def counting(fn: Callable, label, seconds: dict, calls: dict) -> Callable:
    """``fn``, adding its wall time to ``seconds[key]`` and one to ``calls[key]`` at every call.

    ``key`` is ``label(*args)`` when ``label`` is callable (e.g. the shape of an argument), else ``label``;
    ``seconds`` and ``calls`` are counters (``collections.Counter``).
    """

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            key = label(*args) if callable(label) else label
            seconds[key] += time.perf_counter() - t0
            calls[key] += 1

    return wrapper


def machine() -> dict:
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(), "system": platform.platform()}


def write(name: str, results: dict) -> Path:
    RESULTS.mkdir(exist_ok=True)
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps({"machine": machine(), "date": time.strftime("%Y-%m-%d"), **results}, indent=1))
    return path
