"""Every process of the product computes with one BLAS thread unless its environment says otherwise."""

from __future__ import annotations

import os
import subprocess
import sys

from afm.blas_threads import THREAD_VARIABLES

# a process that imports the command line, then numpy, multiplies two matrices large enough for OpenBLAS to use
# its pool, and reports its own threads and the variables it saw
PROBE = (
    "import os, {module}, numpy as np; a = np.ones((400, 400)); a @ a; "
    "print(len(os.listdir('/proc/self/task')), os.environ['OPENBLAS_NUM_THREADS'])"
)


def _run(env: dict[str, str], module: str = "afm.cli") -> tuple[int, str]:
    probe = PROBE.format(module=module)
    out = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    threads, value = out.stdout.split()
    return int(threads), value


def _clean_env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if k not in THREAD_VARIABLES}


def test_the_command_line_runs_numpy_on_one_thread():
    threads, value = _run(_clean_env())
    assert value == "1"
    assert threads == 1  # no BLAS pool beside the main thread


def test_a_script_that_imports_afm_first_runs_numpy_on_one_thread_too():
    """``afm.synthesise`` from a user's script: 7.7 s with OpenBLAS's own pool, 7.0 s on one thread (one run
    each, 2026-12-24)."""
    threads, value = _run(_clean_env(), module="afm")
    assert (threads, value) == (1, "1")


def test_a_thread_count_set_in_the_environment_wins():
    _, value = _run({**_clean_env(), "OPENBLAS_NUM_THREADS": "2"})
    assert value == "2"
