"""Shared fixtures: the bundled model, its grid, and the shipped paper design; the workers' priorities."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

import afm.blas_threads  # noqa: F401  (first: one BLAS thread per process, as the product runs)
from afm.design import load_design
from afm.model import load_actuator, model_grid, nominal_model


@pytest.fixture(scope="session")
def actuator():
    return load_actuator()


@pytest.fixture(scope="session")
def grid(actuator):
    return model_grid(actuator)


@pytest.fixture(scope="session")
def nominal(actuator):
    return nominal_model(actuator)


@pytest.fixture(scope="session")
def paper_design():
    """The design the product ships (tests/design/test_cli.py proves the paper preset regenerates it)."""
    return load_design()


#: suites that only compute (no browser, no real-time loop to watch): their worker yields the CPU to the
#: other's browser tests, whose software-rendered pages otherwise wait seconds for a slice of the two cores
COMPUTE_SUITES = ("analysis", "design", "model", "simulation", "synthesis", "studies")
COMPUTE_NICENESS = 5


def pytest_runtest_setup(item: pytest.Item) -> None:
    """A pytest-xdist worker about to run a compute suite's test lowers its own priority (once; never back)."""
    if not hasattr(item.config, "workerinput"):
        return  # one process runs everything: nobody to yield to
    path, tests = Path(item.path).resolve(), Path(__file__).resolve().parent
    suite = path.relative_to(tests).parts[0] if path.is_relative_to(tests) else None  # doctests: elsewhere
    if suite in COMPUTE_SUITES and os.nice(0) < COMPUTE_NICENESS:
        os.nice(COMPUTE_NICENESS - os.nice(0))
