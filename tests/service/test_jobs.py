"""Design jobs end to end: submitted over HTTP, synthesised in a worker process, stored."""

from __future__ import annotations

import copy
import json
import os
import signal
import time
from pathlib import Path

import pytest

from afm.design import dumps_design, parse_design
from afm.service.jobs import DESIGN_WORKER_NICENESS, DESIGN_WORKER_OOM_SCORE_ADJ
from tests.processes import alive

from .conftest import scoring_workers_of, serve_in_thread, small_spec, spawned_workers, wait_job

#: processes a job's worker forks to score its candidates (whatever the machine's cores): with 3, c2 is
#: synthesised in a process of its own (scoring its candidates itself) beside c1, which forks 2 per search
SCORING_WORKERS = 3


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    with serve_in_thread(tmp_path_factory.mktemp("jobs") / "data", design_workers=SCORING_WORKERS) as svc:
        yield svc


@pytest.fixture
def api(service):
    with service.client("jobs-tests") as c:
        yield c
        c.delete("/api/lease")


def test_small_design_job_runs_to_done_and_its_design_is_stored(service, api):
    calls = []
    service.app.state.jobs.add_progress_listener(lambda *a: calls.append(a))
    r = api.post("/api/designs", json={"spec": small_spec()})
    assert r.status_code == 202, r.text
    job_id = r.json()["job_id"]
    assert r.headers["location"] == f"/api/jobs/{job_id}"
    seen = wait_job(api, job_id)
    job = seen[-1]
    assert (job["state"], job["progress"], job["message"], job["kind"]) == ("done", 1.0, "done", "design")
    assert job["finished_at"] >= job["created_at"]
    progress = [s["progress"] for s in seen]
    assert progress == sorted(progress)

    text = api.get(f"/api/designs/{job['result_id']}").text
    doc = parse_design(json.loads(text))
    assert dumps_design(doc) == text  # exactly the `afm design --out` format
    assert doc.name == "small" and doc.hinf is None
    listed = {d["design_id"]: d for d in api.get("/api/designs").json()}
    assert listed[job["result_id"]]["source"] == "job" and listed[job["result_id"]]["name"] == "small"
    assert api.get("/api/jobs").json()[0]["job_id"] == job_id  # newest first

    # the hook the telemetry stream will use saw this job progress and finish
    mine = [c for c in calls if c[0] == job_id]
    assert mine[-1] == (job_id, 1.0, "done")
    assert any(0 < c[1] < 1 for c in mine)


def test_a_spec_that_fails_in_the_synthesis_gives_a_failed_job_with_the_reason(api):
    spec = small_spec()
    # valid (within the spec's 1e9 rad/s), but no admissible gain solve
    spec["c1"]["blocks"][0]["poles"] = [-1e8, -2e8, -3e8, -4e8]
    job_id = api.post("/api/designs", json={"spec": spec}).json()["job_id"]
    job = wait_job(api, job_id)[-1]
    assert job["state"] == "failed" and job["result_id"] is None
    assert "c1 iteration 1: no admissible design" in job["message"]
    r = api.delete(f"/api/jobs/{job_id}")
    assert r.status_code == 409 and "already failed" in r.json()["detail"]


def test_cancelling_a_running_job_terminates_its_worker(service, api):
    before = spawned_workers(os.getpid())
    job_id = api.post("/api/designs", json={"preset": "paper"}).json()["job_id"]
    wait_job(api, job_id, until=lambda s: s != "queued")
    workers = spawned_workers(os.getpid()) - before
    assert len(workers) == 1
    scoring = scoring_workers_of(next(iter(workers)))
    assert 1 <= len(scoring) <= SCORING_WORKERS
    r = api.delete(f"/api/jobs/{job_id}")
    assert r.status_code == 200, r.text
    assert r.json()["state"] == "cancelled" and r.json()["message"] == "cancelled by jobs-tests"
    deadline = time.monotonic() + 10
    while workers & spawned_workers(os.getpid()) or any(alive(pid) for pid in scoring):
        assert time.monotonic() < deadline, "the worker process or one of its scoring workers is still alive"
        time.sleep(0.05)
    time.sleep(0.3)  # the runner has settled the job by now: it must stay cancelled
    assert api.get(f"/api/jobs/{job_id}").json()["state"] == "cancelled"
    r = api.delete(f"/api/jobs/{job_id}")
    assert r.status_code == 409 and "already cancelled" in r.json()["detail"]
    kinds = [e.kind for e in service.app.state.store.events.list()]
    assert "job_cancelled" in kinds


def _comm(pid: int) -> str | None:
    """The name of the process (``ps``), or None if it has ended."""
    try:
        return (Path("/proc") / str(pid) / "comm").read_text().strip()
    except OSError:
        return None


def _proc_value(pid: int, name: str) -> int | None:
    try:
        if name == "nice":
            return int((Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[16])
        return int((Path("/proc") / str(pid) / name).read_text())
    except (OSError, ValueError):
        return None  # the process ended while we looked


def test_a_worker_killed_as_memory_runs_out_fails_its_job_saying_so(service, api):
    """The worker is the first the out-of-memory killer takes, at low priority; its SIGKILL fails the job by name."""
    before = spawned_workers(os.getpid())
    job_id = api.post("/api/designs", json={"preset": "paper"}).json()["job_id"]
    wait_job(api, job_id, until=lambda s: s != "queued")
    (worker,) = spawned_workers(os.getpid()) - before
    deadline = time.monotonic() + 60
    while _proc_value(worker, "oom_score_adj") != DESIGN_WORKER_OOM_SCORE_ADJ:  # set once the worker has started
        assert time.monotonic() < deadline, f"oom_score_adj {_proc_value(worker, 'oom_score_adj')}"
        time.sleep(0.05)
    assert _proc_value(worker, "nice") == min(os.nice(0) + DESIGN_WORKER_NICENESS, 19)  # 19: the lowest there is
    scoring = scoring_workers_of(worker)
    for pid in scoring:  # they share the worker's place: low priority, first to go
        assert _proc_value(pid, "nice") in (None, _proc_value(worker, "nice"))
        assert _proc_value(pid, "oom_score_adj") in (None, DESIGN_WORKER_OOM_SCORE_ADJ)
    os.kill(worker, signal.SIGKILL)  # what the kernel does when the machine runs out of memory
    job = wait_job(api, job_id)[-1]
    deadline = time.monotonic() + 10
    while any(alive(pid) for pid in scoring):  # a worker that cannot clean up still takes them along
        assert time.monotonic() < deadline, "a scoring worker outlived its job's worker"
        time.sleep(0.05)
    assert job["state"] == "failed" and job["result_id"] is None
    assert (
        job["message"]
        == "the worker process was killed by SIGKILL (the machine ran out of memory, or someone killed it)"
    )
    next_job = api.post("/api/designs", json={"spec": small_spec()}).json()["job_id"]
    assert wait_job(api, next_job)[-1]["state"] == "done"  # the runner goes on with the queue


def test_a_scoring_worker_killed_fails_its_job_saying_so_instead_of_leaving_it_waiting(service, api):
    """The out-of-memory killer may take one of the processes scoring a search's candidates instead of the job's
    worker: the search must fail then (the old pool waited for that process's scores until the job's time limit)."""
    before = spawned_workers(os.getpid())
    job_id = api.post("/api/designs", json={"preset": "paper"}).json()["job_id"]
    wait_job(api, job_id, until=lambda s: s != "queued")
    (worker,) = spawned_workers(os.getpid()) - before
    seen, killed = scoring_workers_of(worker), set()
    deadline = time.monotonic() + 300
    while (job := api.get(f"/api/jobs/{job_id}").json())["state"] == "running":
        # a search forks its own scoring workers: one killed as its search ends takes no scores with it, so kill
        # the next search's until one dies holding scores
        assert time.monotonic() < deadline, "the job went on running with its scoring workers killed"
        forked = spawned_workers(worker)
        seen |= forked
        scoring = {pid for pid in forked - killed if _comm(pid) not in (None, "afm-design-c2")}  # c1's scoring
        if scoring:
            pid = min(scoring)
            os.kill(pid, signal.SIGKILL)
            killed.add(pid)
        time.sleep(0.5)
    assert job["state"] == "failed" and job["result_id"] is None, job
    assert "a process scoring the search's candidates ended abruptly" in job["message"], job["message"]
    deadline = time.monotonic() + 10
    while any(alive(pid) for pid in seen | {worker}):  # the worker and its other scoring workers ended too
        assert time.monotonic() < deadline, "a worker outlived its failed job"
        time.sleep(0.05)


def test_jobs_run_one_at_a_time_and_a_queued_one_can_be_cancelled(api):
    first = api.post("/api/designs", json={"spec": small_spec()}).json()["job_id"]
    spec = copy.deepcopy(small_spec())
    spec["name"] = "second"
    second = api.post("/api/designs", json={"spec": spec}).json()["job_id"]
    third = api.post("/api/designs", json={"spec": small_spec()}).json()["job_id"]
    assert api.get(f"/api/jobs/{second}").json()["state"] == "queued"
    assert api.delete(f"/api/jobs/{second}").json()["state"] == "cancelled"
    assert wait_job(api, first)[-1]["state"] == "done"
    assert wait_job(api, third)[-1]["state"] == "done"
    assert api.get(f"/api/jobs/{second}").json()["state"] == "cancelled"  # never started
    assert all(d["name"] != "second" for d in api.get("/api/designs").json())


def test_a_design_job_reports_its_search_progress_until_done(service, api):
    # the paper's structure with a few search generations per iteration (the paper preset itself is
    # synthesised and checked by tests/design/test_cli.py; through the service it takes minutes while
    # the suite loads the machine, its worker being at low priority)
    reports = []
    service.app.state.jobs.add_progress_listener(lambda *a: reports.append(a))
    spec = small_spec("searching", maxiter=4, popsize=6, max_iterations=2)
    job_id = api.post("/api/designs", json={"spec": spec}).json()["job_id"]
    seen = wait_job(api, job_id, timeout_s=300)
    assert seen[-1]["state"] == "done", seen[-1]
    polled = [s["progress"] for s in seen if s["state"] == "running"]
    assert polled == sorted(polled)
    mine = [(progress, message) for jid, progress, message in reports if jid == job_id]
    progress = [p for p, _ in mine]
    assert progress == sorted(progress) and progress[-1] == 1.0
    assert len({p for p in progress if 0 < p < 1}) >= 5  # it moved while running, not only at the end
    assert any("c1 iteration" in m for _, m in mine) and any("c2 iteration" in m for _, m in mine)
    d = next(d for d in api.get("/api/designs").json() if d["design_id"] == seen[-1]["result_id"])
    assert (d["name"], d["c1_order"], d["c2_order"]) == ("searching", 5, 5)
