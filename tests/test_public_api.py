"""The short public API (``afm.synthesise``, ``analyse``, ``simulate``, ``sweep``): objects in, objects out."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace

import pytest

import afm
from afm.design import controller_from_doc, load_design
from afm.errors import SpecError


def test_import_afm_stays_light():
    # the heavy sub-packages load when a function is called, not on ``import afm``; only the BLAS thread
    # setting does (os.environ alone: it must come before numpy)
    code = "import sys, afm; print(sorted(m for m in sys.modules if m.startswith(('afm.', 'numba', 'scipy', 'numpy'))))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "['afm.blas_threads']"


@pytest.mark.parametrize("package", ["afm.analysis", "afm.synthesis", "afm.simulation", "afm.model"])
def test_each_package_exports_what_it_lists(package):
    # a notebook reaches the sub-packages' main names in one import; every listed name is there
    code = f"import {package} as p; print(len(p.__all__), [n for n in p.__all__ if getattr(p, n, None) is None])"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split(" ", 1)
    assert int(out[0]) >= 4 and out[1].strip() == "[]"


def test_the_simulation_settings_load_without_compiling_the_loop():
    # the exports of afm.simulation are imported on first use: reading a settings file stays light
    code = "import sys, afm.simulation.config; print(sorted(m for m in sys.modules if m.startswith(('afm.', 'numba'))))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "afm.simulation.kernel" not in out and "numba" not in out, out
    assert "afm.simulation.engine" not in out and "afm.simulation.config" in out


def test_analyse_takes_a_design_controller_or_ones_own():
    doc = load_design()
    a = afm.analyse("c2", doc)
    assert (a.n_models, a.n_stable) == (90, 90)
    soft = replace(controller_from_doc(doc.c2), name="c2, a tenth of the gain")
    soft = replace(soft, Cc=0.1 * soft.Cc, Dcy=0.1 * soft.Dcy, Dcr=0.1 * soft.Dcr)
    b = afm.analyse(soft, doc)
    # a tenth of the feedback: slower than the spec on some model, and the analysis says so
    assert b.n_models == 90 and max(b.settling_time_s) > max(a.settling_time_s)
    with pytest.raises(ValueError, match="no controller 'c3'"):
        afm.analyse("c3", doc)


def test_simulate_runs_a_bundled_plan_with_a_controller_of_ones_own():
    doc = load_design()
    res, summary = afm.simulate("protocol-i", doc, controllers={"c2": controller_from_doc(doc.c2)})
    assert summary["final_state"] == "done" and not summary["touched"]
    assert res.records.shape[0] > 1000


def test_sweep_lands_and_records_both_branches():
    csv, figures = afm.sweep(0.5, 40e-9, 1)
    header = next(line for line in csv.splitlines() if not line.startswith("#")).split(",")
    assert {"z_m", "delta_f_hz", "branch"} <= set(header)
    rows = [line.split(",") for line in csv.splitlines() if line and not line.startswith("#")][1:]
    branches = {row[header.index("branch")] for row in rows}
    assert branches == {"approach", "retract"} and figures["n_samples"] == len(rows)


def test_synthesise_refuses_an_unknown_spec(tmp_path):
    with pytest.raises(SpecError):
        afm.synthesise(str(tmp_path / "no-such-spec.json"))
