"""Commission an instrument through the service: from its identified stage to a tip landed with its own design.

The instrument behind the service (``afm serve --target tcp://HOST:PORT``, or
the simulated one) and its stage identified first (``afm identify --target
tcp://HOST:PORT --out identified.json``, README "Commissioning"), then::

    python examples/commissioning.py identified.json [--url http://127.0.0.1:8000] [--token-file FILE]

It takes control, starts a design job on the identified model (the paper
preset's specifications and searches, both controllers on the model's own
nominal; the model travels inline: the service reads no file a client
names), waits for it, loads the design into the live loop only if it meets
every specification, lands the tip with it, prints where, and retracts.
Exit status 1 when the design misses a specification (nothing is loaded).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import httpx

from afm.design.spec import load_preset, on_actuator_model
from afm.model.actuator import load_actuator
from afm_shared.paths import operator_token_file


def token_of(path: Path | None) -> str:
    if os.environ.get("AFM_OPERATOR_TOKEN"):
        return os.environ["AFM_OPERATOR_TOKEN"]
    p = path or operator_token_file(os.environ)  # where the service keeps it
    return p.read_text().strip()


def check(r: httpx.Response) -> httpx.Response:
    """The response, or SystemExit with what the service said."""
    if r.is_error:
        raise SystemExit(f"{r.request.method} {r.request.url.path}: {r.status_code} {r.text}")
    return r


def wait(what: str, poll, done, timeout_s: float) -> dict:
    """Poll until ``done(answer)``; SystemExit naming ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not done(answer := poll()):
        if time.monotonic() > deadline:
            raise SystemExit(f"{what}: still {answer} after {timeout_s:g} s")
        time.sleep(0.2)
    return answer


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("identified", type=Path, help="the stage's actuator model (afm identify --out)")
    ap.add_argument("--url", default="http://127.0.0.1:8000")
    ap.add_argument("--token-file", type=Path)
    args = ap.parse_args()
    spec = on_actuator_model(load_preset("paper"), load_actuator(args.identified))  # a bad file: exit 2, named
    headers = {"Authorization": f"Bearer {token_of(args.token_file)}", "X-AFM-Client": "commissioning"}
    with httpx.Client(base_url=args.url, headers=headers, timeout=30) as api:
        api.headers["X-AFM-Lease"] = check(api.post("/api/lease")).json()["lease_id"]
        try:
            job_id = check(api.post("/api/designs", json={"spec": spec.model_dump(mode="json")})).json()["job_id"]
            print(f"design job {job_id} on {spec.actuator_model['name']!r} ...")
            renewed = [time.monotonic()]

            def job() -> dict:
                # keep control while the design runs (a lease lasts 30 s unless the holder sends something)
                if time.monotonic() - renewed[0] > 10:
                    check(api.post("/api/lease"))
                    renewed[0] = time.monotonic()
                return api.get(f"/api/jobs/{job_id}").json()

            job = wait("the design job", job, lambda j: j["state"] in ("done", "failed", "cancelled"), 900)
            if job["state"] != "done":
                raise SystemExit(f"the design job {job['state']}: {job.get('message')}")
            design_id = job["result_id"]
            design = next(d for d in api.get("/api/designs").json() if d["design_id"] == design_id)
            for line in design["summary"]:
                print(f"  {line}")
            if not design["meets_specs"]:
                print(f"design {design_id} misses a specification: not loaded", file=sys.stderr)
                return 1
            check(api.post("/api/loop/design", json={"design_id": design_id}))
            print(f"design {design_id} loaded; landing ...")
            check(api.post("/api/loop/land", json={"protocol": "protocol-iii"}))
            st = wait(
                "the landing", lambda: api.get("/api/loop").json(),
                lambda s: s["mode"] in ("in_contact_region", "fault"), 300,
            )  # fmt: skip
            if st["mode"] == "fault":
                raise SystemExit(f"the landing ended in a fault: {st['last_fault']}")
            print(
                f"landed with {st['design_id']}: force detected at z = {st['detection_z_m'] * 1e9:.0f} nm, "
                f"contact threshold at {st['threshold_z_m'] * 1e9:.0f} nm, Delta-f {st['delta_f_hz']:+.3f} Hz"
            )
            check(api.post("/api/loop/retract", json={"reason": "commissioning done"}))
            wait("the retract", lambda: api.get("/api/loop").json()["mode"], lambda m: m == "retracted", 60)
            print("retracted")
        finally:
            api.delete("/api/lease")
    return 0


if __name__ == "__main__":
    sys.exit(main())
