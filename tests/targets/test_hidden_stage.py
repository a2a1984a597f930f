"""The emulator takes a hidden stage (``afm target-emulator --actuator``), which the backend does not see.

The landing over TCP in tests/targets/test_remote_e2e.py runs on such a stage.
"""

from __future__ import annotations

import subprocess
import sys

from tests.targets.conftest import clean_env


def test_the_emulator_refuses_a_bad_actuator_file_with_exit_2(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "afm.cli", "target-emulator", "--port", "0", "--actuator", str(tmp_path / "nope.json")],
        env=clean_env(),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2, r.stderr
    assert "nope.json" in r.stderr and "Traceback" not in r.stderr
