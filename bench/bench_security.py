"""The retract under attack, and the loop with the telemetry client cap reached.

One ``afm serve`` (simulated AFM); the attacker is a second process
(``tests/security/attack.py``), the victim's retracts are sent at 20 Hz
from this one. Scenarios:

* ``idle``: no attacker (the baseline);
* ``client_cap``: as many telemetry clients at 1 kHz as the service serves
  (``max_telemetry_clients``), plus as many again refused and retrying;
* ``full_attack``: issue 10's attack at once: 4 connections posting 30 MB
  bodies with a length and 4 streaming them chunked, 200 telemetry
  WebSocket clients at 1 kHz, 50 slowloris connections.

On a 2-core machine the attacker's own CPU load competes with the service:
the figures are an upper bound of what a remote attacker can do.
"""

from __future__ import annotations

import json
import sys
import tempfile
from dataclasses import fields
from pathlib import Path

import numpy as np
from bench_service import Backend
from common import write

from afm.service.settings import Settings

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the attacker lives with the security tests
from tests.security.attack import retract_latency_under_attack


def _summary(res: dict) -> dict:
    lat = np.array(res["latencies_s"]) * 1e3
    return {
        "retracts": len(lat),
        "answered_200": sum(s == 200 for s, _ in res["answers"]),
        "audit": {k: sum(a["audit"] == k for _, a in res["answers"]) for k in ("written", "pending", "failed")},
        "latency_p50_ms": float(np.percentile(lat, 50)),
        "latency_p99_ms": float(np.percentile(lat, 99)),
        "latency_max_ms": float(lat.max()),
        "deadline_misses": res["deadline_misses"],
        "attacker": res["attacker"],
    }


def main(quick: bool = False) -> dict:
    seconds = 5.0 if quick else 20.0
    with tempfile.TemporaryDirectory() as d:
        b = Backend(Path(d))
        try:
            cap = next(f.default for f in fields(Settings) if f.name == "max_telemetry_clients")
            scenarios = {
                "idle": {"bodies": 0, "ws": 0, "slow": 0},
                "client_cap": {"bodies": 0, "ws": 2 * cap, "slow": 0},
                "full_attack": {"bodies": 4, "body_mb": 30, "ws": 200, "slow": 50},
            }
            res = {name: _summary(retract_latency_under_attack(b.url, seconds, **kw)) for name, kw in scenarios.items()}
        finally:
            b.stop()
    res["window_s"] = seconds
    write("security", res)
    return res


if __name__ == "__main__":
    print(json.dumps(main(quick="--quick" in sys.argv), indent=1))
