"""The notebook example runs whole, as a user would run it, and shows what it says it shows."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_notebook_designs_analyses_changes_c2_simulates_and_plots(tmp_path):
    r = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "notebook.py"), str(tmp_path / "out"), "--synthesise"],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr
    out = r.stdout
    assert "design 'paper' (synthesised)" in out, out  # from the preset, as a notebook user would design
    assert "90/90 stable" in out
    settling = [float(x) for x in re.findall(r"worst settling ([0-9.]+) ms", out)]
    assert len(settling) == 2 and settling[1] > settling[0]  # half the gain: a slower loop, by the analysis
    landings = re.findall(r"^(c2 [^:]+): (\w+), detection at [0-9.]+ s, margin to touching ([0-9.]+) nm$", out, re.M)
    assert [(name, state) for name, state, _ in landings] == [("c2 as designed", "done"), ("c2 at half gain", "done")]
    assert all(float(m) > 5.0 for *_, m in landings)
    png = tmp_path / "out" / "landings.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
