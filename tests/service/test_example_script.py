"""The documented script client works against the real service (plain HTTP + WebSocket)."""

import subprocess
import sys
from pathlib import Path

import pytest

from tests.service.conftest import clean_env, serve_cli

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "script_client.py"


@pytest.mark.slow
def test_the_example_script_lands_sweeps_downloads_and_retracts(tmp_path):
    with serve_cli(tmp_path / "data") as svc:
        r = subprocess.run(
            [sys.executable, str(EXAMPLE), "--url", svc.url, "--token-file", str(svc.data_dir / "operator-token")],
            capture_output=True, text=True, timeout=240, cwd=tmp_path, env=clean_env(),
        )  # fmt: skip
        assert r.returncode == 0, r.stdout + r.stderr
        assert "event contact_detected" in r.stdout and "retracted" in r.stdout
        assert " nm  df=" in r.stdout  # the telemetry lines, read from binary frames
        csv = next(tmp_path.glob("sw-*.csv")).read_text()
        assert "# design_id: paper-default" in csv and ",approach," in csv and ",retract," in csv
