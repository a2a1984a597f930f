"""Issue 10, items 5, 6 and 7: no server-side paths from clients, limits on work, a schema that tells the truth.

Each item as the issue found it, against a real service (uvicorn: ``afm
serve``, or ``create_app`` on a thread where a test needs small limits),
and the behaviour that replaced it:

5. a spec's ``actuator_file`` no longer reaches the file system: every path
   (missing, a file, a folder, ``/dev/zero``, a FIFO) gets the same 422 at
   once; the model comes inline or by name; ``afm design --spec`` still
   reads files (beside the spec);
6. sweeps are bounded in length and samples, the CSV streams, a spec's
   search budget is bounded, a job has a wall-time limit, a client a queue
   cap (429) and telemetry a client cap (503 before the upgrade);
7. the schema holds the setpoint range, the preset names and the actuator
   model names, every 405 lists all the methods of its path, and created
   ids link to their reads.

No assertion is on time: every wait polls a condition up to a deadline.
"""

from __future__ import annotations

import concurrent.futures
import copy
import gc
import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import websockets.sync.client as ws_client
from websockets.exceptions import InvalidStatus

from afm.design import load_preset, load_spec, preset_names
from afm.design.build import spec_actuator
from afm.errors import ModelFileError
from afm.model.actuator import actuator_names, default_actuator_path, parse_actuator
from afm.plans.sweep import DRIFT_METHOD, detrend
from afm.simulation.probe import load_probe
from afm.store import Store
from afm_shared.schemas import SWEEP_CSV_COLUMNS, ActuatorName, PresetName
from afm_shared.schemas.design_spec import MAX_ANALYSIS_STEPS, MAX_MAXITER, MAX_POPSIZE
from afm_shared.sweep_csv import read_sweep_csv, write_sweep_csv
from tests.service.conftest import clean_env, serve_cli, serve_in_thread, small_spec, spawned_workers, wait_job

pytestmark = [pytest.mark.xdist_group("work-limits"), pytest.mark.slow]

CLIENT = "limits"


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    """A real ``afm serve`` (simulated loop) with the default limits."""
    with serve_cli(tmp_path_factory.mktemp("limits") / "data") as svc:
        _wait_online(svc)
        yield svc
        with svc.client(CLIENT) as c:  # what a test left queued or running
            for job in c.get("/api/jobs", params={"limit": 1000}).json():
                if job["state"] in ("queued", "running"):
                    c.delete(f"/api/jobs/{job['job_id']}")


@pytest.fixture
def api(service):
    with service.client(CLIENT) as c:
        yield c


def _wait_online(svc, timeout_s: float = 60) -> None:
    deadline = time.monotonic() + timeout_s
    while not httpx.get(f"{svc.url}/api/health", timeout=10).json()["target_online"]:
        assert time.monotonic() < deadline, "the loop did not come online"
        time.sleep(0.1)


def _spec_with(**top) -> dict:
    spec = small_spec()
    spec.update(top)
    return spec


def _big_budget_spec() -> dict:
    """The paper spec at the largest search budget the schema allows: minutes of synthesis, at least."""
    spec = load_preset("paper").model_dump(mode="json")
    for name in ("c1", "c2"):
        spec[name]["search"].update(popsize=MAX_POPSIZE, maxiter=MAX_MAXITER)
    spec["analysis_steps"] = MAX_ANALYSIS_STEPS
    return spec


# --- 5. no server-side file paths -------------------------------------------------------------------


def test_a_spec_naming_a_server_path_is_refused_alike_whatever_the_path(service, api, tmp_path):
    """Before: 'does not exist' / 'Is a directory' / a parse error told what exists; a FIFO hung a worker thread."""
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    paths = ["/etc/passwd", "/root", "/dev/zero", str(fifo), "/nonexistent/act.json", str(service.data_dir)]
    answers = []
    for path in paths:
        r = api.post("/api/designs", json={"spec": _spec_with(actuator_file=path)}, timeout=20)
        assert r.status_code == 422, (path, r.text)
        answers.append(r.json())
    assert all(a == answers[0] for a in answers), answers  # nothing tells one path from another
    (problem,) = answers[0]["detail"]
    assert problem["loc"] == ["body", "spec", "actuator_file"]
    assert "send the actuator model inline as actuator_model" in problem["msg"]
    assert "actuator_name" in problem["msg"]
    assert not api.get("/api/jobs").json()  # nothing queued


def test_many_fifo_specs_at_once_leave_the_retract_answering(service, tmp_path):
    """Before: 45 requests naming a FIFO took every worker thread; a retract went unanswered for 15 s."""
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    body = {"spec": _spec_with(actuator_file=str(fifo))}

    def post(_):
        with service.client(CLIENT) as c:
            return c.post("/api/designs", json=body, timeout=30).status_code

    with concurrent.futures.ThreadPoolExecutor(45) as pool:
        codes = list(pool.map(post, range(45)))
    assert codes == [422] * 45
    with service.client("someone") as c:
        r = c.post("/api/loop/retract", json={"reason": "after the FIFO flood"}, timeout=20)
    assert r.status_code == 200 and r.json()["accepted"], r.text


def test_the_model_inline_is_validated_as_a_file_is(api):
    raw = json.loads(default_actuator_path().read_text())
    del raw["modes"][0]["damping_ratio"]
    raw["delay_s"]["max"] = 5.0
    with pytest.raises(ModelFileError) as cli:
        parse_actuator(raw, source="actuator_model")  # what load_actuator runs on a file's content
    r = api.post("/api/designs", json={"spec": _spec_with(actuator_model=raw)})
    assert r.status_code == 422, r.text
    assert r.json()["message"] == "body.spec.actuator_model: " + str(cli.value).removeprefix("actuator_model: ")
    assert "modes.0.damping_ratio: Field required" in r.json()["message"]


def test_a_model_too_big_to_check_is_refused_at_submission(api):
    """Before: a 10 ms delay at 500 kHz was queued, and its worker asked for 16.8 GiB once the check was built."""
    model = json.loads(default_actuator_path().read_text())
    model["delay_s"]["max"] = model["nominal"]["delay_s"] = 0.01
    before = len(api.get("/api/jobs", params={"limit": 1000}).json())
    spec = _spec_with(actuator_model=model, implementation={"sample_rate_hz": 500000.0})
    r = api.post("/api/designs", json={"spec": spec})
    assert r.status_code == 422, r.text
    (problem,) = r.json()["detail"]
    assert problem["loc"] == ["body", "spec", "implementation", "sample_rate_hz"]
    # the preset's stability margin (10 % of the delay range) widens 10 ms to 10.995 ms: ceil(5497.5) + 1 samples
    assert problem["msg"].startswith("c1: a delay of 10.995 ms at 500000 Hz needs a delay line of 5499 samples")
    assert "at most 256" in problem["msg"] and "widens the box's 10 ms" in problem["msg"]
    model["delay_s"]["max"] = model["nominal"]["delay_s"] = 0.25e-3
    model["static_gain_m_per_v"]["count"] = 100  # 3 x 100 x 5 models
    r = api.post("/api/designs", json={"spec": _spec_with(actuator_model=model)})
    assert r.status_code == 422, r.text
    assert "the grid would hold 1500 models" in r.json()["message"]
    assert len(api.get("/api/jobs", params={"limit": 1000}).json()) == before  # nothing queued


@pytest.mark.parametrize("how", ["inline", "by name", "default"])
def test_a_spec_with_the_model_inline_or_by_name_is_designed(api, how):
    model = json.loads(default_actuator_path().read_text())
    extra = {"inline": {"actuator_model": model}, "by name": {"actuator_name": "slc1720"}, "default": {}}[how]
    r = api.post("/api/designs", json={"spec": _spec_with(**extra)})
    assert r.status_code == 202, r.text
    job = wait_job(api, r.json()["job_id"])[-1]
    assert job["state"] == "done", job
    doc = api.get(f"/api/designs/{job['result_id']}").json()
    assert doc["actuator"]["name"] == model["name"]


def test_a_spec_without_nominals_designs_on_the_models_own(api):
    # an identified stage of two actuators: the preset's nominal (actuator 3) does not exist in it
    model = json.loads(default_actuator_path().read_text())
    model["name"], model["actuators"] = "two stages", model["actuators"][:2]
    model["nominal"] = {"actuator": 1, "static_gain_m_per_v": 2e-8, "delay_s": 1e-4}
    r = api.post("/api/designs", json={"spec": _spec_with(actuator_model=model)})
    assert r.status_code == 422 and r.json()["message"].startswith("body.spec.c1.nominal: actuator 3 does not exist")
    spec = _spec_with(actuator_model=model)
    for name in ("c1", "c2"):
        del spec[name]["nominal"]  # no nominal: the model's own
    r = api.post("/api/designs", json={"spec": spec})
    assert r.status_code == 202, r.text
    job = wait_job(api, r.json()["job_id"])[-1]
    assert job["state"] == "done", job
    doc = api.get(f"/api/designs/{job['result_id']}").json()
    for name in ("c1", "c2"):
        nominal = doc[name]["nominal"]
        assert (nominal["actuator"], nominal["static_gain_m_per_v"], nominal["delay_s"]) == (1, 2e-8, 1e-4), nominal


def test_the_command_line_still_reads_model_files_beside_the_spec(tmp_path):
    folder = tmp_path / "specs"
    folder.mkdir()
    model = json.loads(default_actuator_path().read_text())
    model["name"] = "my actuator"
    (folder / "act.json").write_text(json.dumps(model))
    (folder / "spec.json").write_text(json.dumps(_spec_with(actuator_file="act.json")))
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    spec = load_spec(folder / "spec.json")
    assert Path(spec.actuator_file) == folder / "act.json"
    assert spec_actuator(spec).name == "my actuator"
    out = tmp_path / "design.json"
    r = subprocess.run(
        [sys.executable, "-m", "afm.cli", "design", "--spec", str(folder / "spec.json"), "--out", str(out), "--quiet"],
        cwd=elsewhere, capture_output=True, text=True, env=clean_env(), timeout=600,
    )  # fmt: skip
    assert r.returncode in (0, 1), r.stdout + r.stderr  # 1: designed, but the tiny budget misses a spec
    assert json.loads(out.read_text())["actuator"]["name"] == "my actuator"


def test_the_registered_model_names_are_the_shipped_files():
    assert list(ActuatorName.__args__) == actuator_names()


# --- 6. limits on work ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("sweep", "field", "message"),
    [
        # before: a 500 (the sweep's duration overflowed)
        ({"omega_rad_s": 1e-300, "amplitude_m": 1e-7, "cycles": 1}, "omega_rad_s", "max_sweep_duration_s"),
        ({"omega_rad_s": 5e-324, "amplitude_m": 1e-7, "cycles": 1}, "omega_rad_s", "max_sweep_duration_s"),
        # before: accepted, ~86 000 s of recording
        ({"omega_rad_s": 0.0037, "amplitude_m": 1e-7, "cycles": 50}, "omega_rad_s", "use omega_rad_s >= 0.5236"),
        # 62.8 s at 50 kHz: 3.1 million samples
        (
            {"omega_rad_s": 0.5, "amplitude_m": 1e-7, "cycles": 5, "record_rate_hz": 50000},
            "record_rate_hz",
            "max_sweep_samples",
        ),
    ],
    ids=["omega-1e-300", "omega-denormal", "86000-s", "3M-samples"],
)
def test_a_sweep_beyond_the_limits_is_a_422_naming_the_field(api, sweep, field, message):
    r = api.post("/api/sweeps", json=sweep)
    assert r.status_code == 422, r.text
    assert r.json()["message"].startswith(f"body.{field}: "), r.json()
    assert message in r.json()["message"]


def test_a_sweep_within_the_limits_passes_them(api):
    # the paper's 0.5 rad/s, 5 cycles at the default 5 kHz record rate: refused only because the tip is not landed
    r = api.post("/api/sweeps", json={"omega_rad_s": 0.5, "amplitude_m": 1e-7, "cycles": 5})
    assert r.status_code == 409 and "land first" in r.json()["detail"], r.text


def _vm_kb(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise AssertionError(field)


def _store_sweep(data_dir: Path, n_samples: int, sweep_id: str = "sw-big") -> None:
    """A finished sweep of ``n_samples`` written straight into the store (blocks of 5000, as the loop writes)."""
    rng = np.random.default_rng(1)
    data_dir.mkdir(parents=True, exist_ok=True)
    store = Store.open(data_dir / "afm.sqlite3")
    try:
        store.sweeps.create(sweep_id, {"omega_rad_s": 5.0, "amplitude_m": 1e-7, "cycles": 2}, None, "test")
        for i, start in enumerate(range(0, n_samples, 5000)):
            t = np.arange(start, min(start + 5000, n_samples)) / 50000.0
            z = 1e-7 * np.sin(5.0 * t)
            store.sweeps.append_block(sweep_id, i, {
                "time_s": t, "z_ref_m": z, "z_m": z + 1e-10 * rng.standard_normal(t.size),
                "delta_f_hz": -0.3 + 0.01 * rng.standard_normal(t.size) + 0.002 * t, "u_v": 10 * z / 1e-7,
                "branch": (np.cos(5.0 * t) < 0).astype(int), "cycle": (5.0 * t / (2 * np.pi)).astype(int),
            })  # fmt: skip
        store.sweeps.finish(sweep_id, "done", "ran to its end", {"max_slope_hz_per_m": -2e7})
    finally:
        store.close()


def test_the_sweep_csv_streams_the_same_bytes(tmp_path):
    data = tmp_path / "data"
    _store_sweep(data, 23_456)
    store = Store.open(data / "afm.sqlite3")
    try:
        cols = store.sweeps.read_columns("sw-big")
    finally:
        store.close()
    with serve_in_thread(data) as svc, httpx.Client(base_url=svc.url) as c:
        r = c.get("/api/sweeps/sw-big.csv")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    assert "content-length" not in r.headers and r.headers["transfer-encoding"] == "chunked"  # streamed
    meta, got = read_sweep_csv(r.text)
    # the bytes the in-memory writer gives for the same record and header
    cols["delta_f_detrended_hz"], drift = detrend(cols["time_s"], cols["z_m"], cols["delta_f_hz"])
    assert float(meta["drift_removed_hz_per_s"]) == drift and meta["drift_removed"] == DRIFT_METHOD  # as afm sweep's
    head = {k: v for k, v in meta.items() if k not in ("units",)}
    assert r.text == write_sweep_csv(cols, head)
    assert list(got) == list(SWEEP_CSV_COLUMNS) and got["time_s"].size == 23_456


def test_a_large_sweep_csv_does_not_sit_in_memory(tmp_path):
    """Before: 1.26 M samples made a 95 MB string and +400 MB RSS per download."""
    data = tmp_path / "data"
    n = 1_260_000
    _store_sweep(data, n)
    with serve_in_thread(data) as svc, httpx.Client(base_url=svc.url, timeout=300) as c:
        gc.collect()
        base_kb = _vm_kb("VmRSS")
        Path("/proc/self/clear_refs").write_text("5")  # reset the peak (VmHWM) to the current RSS
        digest, size, rows = hashlib.sha256(), 0, 0
        with c.stream("GET", "/api/sweeps/sw-big.csv") as r:
            assert r.status_code == 200
            for chunk in r.iter_bytes():
                digest.update(chunk)
                size += len(chunk)
                rows += chunk.count(b"\n")
        peak_kb = _vm_kb("VmHWM")
    grew_mb = (peak_kb - base_kb) / 1024
    print(f"\nCSV of {n} samples: {size / 1e6:.0f} MB streamed; peak RSS grew by {grew_mb:.0f} MB")
    assert size > 80e6 and rows > n
    assert grew_mb < 150  # the three columns of the drift fit (30 MB) and a batch of blocks, not the whole text


@pytest.mark.parametrize(
    ("path", "value", "where"),
    [
        (("c1", "search", "popsize"), 100, "body.spec.c1.search.popsize"),  # the spec: popsize 100 ...
        (("c2", "search", "maxiter"), 1000, "body.spec.c2.search.maxiter"),  # ... and maxiter 1000
        (("c1", "max_iterations"), 11, "body.spec.c1.max_iterations"),
        (("analysis_steps",), 100000, "body.spec.analysis_steps"),
    ],
)
def test_a_search_budget_beyond_the_bounds_is_a_422(api, path, value, where):
    spec = small_spec()
    node = spec
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    r = api.post("/api/designs", json={"spec": spec})
    assert r.status_code == 422, r.text
    assert r.json()["message"].startswith(f"{where}: Input should be less than or equal to"), r.json()


def test_the_paper_preset_is_within_the_bounds(api):
    paper = load_preset("paper")
    for c in (paper.c1, paper.c2):
        assert c.search.popsize <= MAX_POPSIZE and c.search.maxiter <= MAX_MAXITER
    assert paper.analysis_steps <= MAX_ANALYSIS_STEPS
    r = api.post("/api/designs", json={"spec": paper.model_dump(mode="json")})
    assert r.status_code == 202, r.text
    assert api.delete(f"/api/jobs/{r.json()['job_id']}").json()["state"] == "cancelled"


@pytest.fixture
def limited(tmp_path):
    """A service in this process with small limits: 6 s of job time, 2 jobs per client, 2 telemetry clients.

    6 s: more than a worker takes to start, usually, so that the limit strikes while the search reports progress.
    """
    with serve_in_thread(
        tmp_path / "data", live_loop=True, job_time_limit_s=6.0, max_jobs_per_client=2, max_telemetry_clients=2
    ) as svc:
        _wait_online(svc)
        yield svc


def test_a_job_past_its_wall_time_is_stopped_and_failed(limited):
    """Before: popsize 100 x maxiter 1000 ran without a time limit."""
    before = spawned_workers(os.getpid())
    with limited.client("alice") as c:
        job_id = c.post("/api/designs", json={"spec": _big_budget_spec()}).json()["job_id"]
        seen = wait_job(c, job_id, timeout_s=120)
    job = seen[-1]
    print(f"\nlast progress before the limit: {seen[-2]['message']!r} ({seen[-2]['progress']:.2g})")
    assert job["state"] == "failed", job
    assert job["message"].startswith("stopped after 6 s, the time limit of a design job (service setting "
                                     "job_time_limit_s)"), job  # fmt: skip
    deadline = time.monotonic() + 20
    while spawned_workers(os.getpid()) - before:
        assert time.monotonic() < deadline, "the worker process is still alive"
        time.sleep(0.05)


def test_a_client_past_its_queue_cap_gets_429_with_retry_after(limited):
    """Before: 200 design jobs queued in 2 s."""
    with limited.client("alice") as c:
        ids = [c.post("/api/designs", json={"spec": _big_budget_spec()}).json()["job_id"] for _ in range(2)]
        r = c.post("/api/designs", json={"preset": "paper"})
        assert r.status_code == 429, r.text
        assert int(r.headers["Retry-After"]) > 0
        assert r.json()["detail"] == (
            "client 'alice' has 2 design jobs queued or running, the most a client may have (2): "
            "wait for one to finish or cancel one"
        )
        assert len(c.get("/api/jobs").json()) == 2  # the refused one was never recorded
        assert c.delete(f"/api/jobs/{ids[1]}").json()["state"] == "cancelled"  # a free place ...
        third = c.post("/api/designs", json={"preset": "paper"})
        assert third.status_code == 202, third.text  # ... is taken again
        for job_id in (ids[0], third.json()["job_id"]):
            c.delete(f"/api/jobs/{job_id}")


def test_a_telemetry_client_past_the_cap_is_refused_before_the_upgrade(limited):
    """Before: 200 clients at 1 kHz cost 1113 deadline misses in 20 s. Now: HTTP 503, no WebSocket."""
    url = limited.url.replace("http", "ws", 1) + "/ws/telemetry?rate_hz=100"
    first, second = ws_client.connect(url, compression=None), ws_client.connect(url, compression=None)
    try:
        for ws in (first, second):
            assert json.loads(ws.recv(timeout=20))["type"] == "hello"
        with pytest.raises(InvalidStatus) as refused:
            ws_client.connect(url, compression=None, open_timeout=20)
        response = refused.value.response
        assert response.status_code == 503
        assert int(response.headers["Retry-After"]) > 0
        assert "max_telemetry_clients = 2" in json.loads(response.body)["detail"]
        assert json.loads(second.recv(timeout=20))  # the served clients go on
    finally:
        first.close()
    deadline = time.monotonic() + 20  # the place is free once the server has seen the close
    while True:
        try:
            third = ws_client.connect(url, compression=None, open_timeout=20)
            break
        except InvalidStatus:
            assert time.monotonic() < deadline, "the freed place was not given to a new client"
            time.sleep(0.05)
    with third:
        assert json.loads(third.recv(timeout=20))["type"] == "hello"
    second.close()


# --- 7. the schema tells the truth -------------------------------------------------------------------


@pytest.fixture(scope="module")
def openapi(service):
    return httpx.get(f"{service.url}/openapi.json", timeout=20).json()


def test_the_setpoint_range_is_in_the_schema_and_is_the_loops(service, api, openapi):
    field = openapi["components"]["schemas"]["ForceSetpointRequest"]["properties"]["delta_f_hz"]
    probe = load_probe()
    # the characterised region: deeper than the contact threshold the crash guard holds the tip back
    assert (field["minimum"], field["maximum"]) == (probe.contact_threshold_hz, probe.detection_hz)
    limits = api.get("/api/loop").json()["limits"]
    assert (field["minimum"], field["maximum"]) == (limits["setpoint_min_hz"], limits["setpoint_max_hz"])
    # before: 0.0 was schema-valid and a 422; now the schema says what the loop takes
    for value in (field["minimum"], -0.25, field["maximum"]):
        r = api.post("/api/loop/force-setpoint", json={"delta_f_hz": value})
        assert r.status_code == 200 and r.json() == {"delta_f_hz": value}, r.text
    for value in (0.0, field["maximum"] + 1e-9, field["minimum"] - 1e-9):
        r = api.post("/api/loop/force-setpoint", json={"delta_f_hz": value})
        assert r.status_code == 422 and r.json()["message"].startswith("body.delta_f_hz: "), r.text


def test_the_preset_names_are_an_enum_of_the_schema(api, openapi):
    prop = openapi["components"]["schemas"]["DesignRequest"]["properties"]["preset"]
    names = [a["const"] for a in prop["anyOf"] if "const" in a] + [v for a in prop["anyOf"] for v in a.get("enum", [])]
    assert sorted(names) == preset_names() == list(PresetName.__args__)
    r = api.post("/api/designs", json={"preset": "0"})  # before: schema-valid, and a 422
    assert r.status_code == 422 and "Input should be 'paper'" in r.json()["message"]
    spec = openapi["components"]["schemas"]["ServiceDesignSpec"]["properties"]
    assert spec["actuator_file"]["type"] == "null"  # the service takes no path, and says so
    assert [v for a in spec["actuator_name"]["anyOf"] for v in [a.get("const")] if v] == actuator_names()


def _concrete(path: str) -> str:
    return path.replace("{sweep_id}", "sw-x").replace("{job_id}", "j-x").replace("{design_id}", "d-x")


def test_every_405_lists_every_method_of_its_path(service, openapi):
    """Before: /api/lease, /api/sweeps and /api/jobs/{job_id} listed only the first route's methods."""
    with httpx.Client(base_url=service.url, timeout=20) as c:
        for path, ops in openapi["paths"].items():
            documented = {m.upper() for m in ops}
            for method in {"GET", "POST", "PUT", "PATCH", "DELETE"} - documented:
                r = c.request(method, _concrete(path))
                assert r.status_code == 405, (method, path, r.status_code)
                assert set(r.headers["Allow"].split(", ")) == documented, (method, path, r.headers["Allow"])


def test_created_ids_link_to_their_reads(openapi):
    ops = {op["operationId"]: (path, m) for path, item in openapi["paths"].items() for m, op in item.items()}
    for path, read in (("/api/designs", "/api/jobs/{job_id}"), ("/api/sweeps", "/api/sweeps/{sweep_id}")):
        links = openapi["paths"][path]["post"]["responses"]["202"]["links"]
        targets = {ops[link["operationId"]] for link in links.values()}
        assert (read, "get") in targets, links
        for link in links.values():
            (param, expr), = link["parameters"].items()  # fmt: skip
            assert expr == f"$response.body#/{param}" and f"{{{param}}}" in ops[link["operationId"]][0]


def test_the_limits_are_in_the_descriptions(openapi):
    assert "max_sweep_duration_s" in openapi["paths"]["/api/sweeps"]["post"]["description"]
    design = openapi["paths"]["/api/designs"]["post"]
    assert "max_jobs_per_client" in design["description"] and "429" in design["responses"]
    assert copy.deepcopy(design["responses"]["429"]["headers"])["Retry-After"]
