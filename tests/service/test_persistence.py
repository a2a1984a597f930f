"""What survives a restart of the service: designs, jobs, the token; and what a crash leaves."""

from __future__ import annotations

import time

from tests.processes import alive

from .conftest import scoring_workers_of, serve_cli, serve_in_thread, small_spec, spawned_workers, wait_job


def test_designs_jobs_and_token_survive_a_restart(tmp_path):
    data = tmp_path / "data"
    with serve_in_thread(data) as first, first.client("alice") as api:
        job_id = api.post("/api/designs", json={"spec": small_spec()}).json()["job_id"]
        job = wait_job(api, job_id)[-1]
        assert job["state"] == "done"
        document = api.get(f"/api/designs/{job['result_id']}").text
        designs = api.get("/api/designs").json()
        token = first.token

    with serve_in_thread(data) as second, second.client("alice", token=token) as api:
        assert second.token == token  # the token file was reused, so clients keep working
        assert api.get(f"/api/jobs/{job_id}").json() == job
        assert api.get("/api/designs").json() == designs  # the bundled design was not inserted twice
        assert [d["source"] for d in designs] == ["bundled", "job"]
        assert api.get(f"/api/designs/{job['result_id']}").text == document
        assert api.post("/api/lease").status_code == 200


def test_stopping_the_service_fails_its_running_job_as_interrupted(tmp_path):
    data = tmp_path / "data"
    with serve_in_thread(data) as svc, svc.client() as api:
        job_id = api.post("/api/designs", json={"preset": "paper"}).json()["job_id"]
        wait_job(api, job_id, until=lambda s: s == "running")
    with serve_in_thread(data) as svc, svc.client() as api:
        job = api.get(f"/api/jobs/{job_id}").json()
    assert (job["state"], job["message"]) == ("failed", "interrupted by a service shutdown")


def test_a_killed_service_takes_its_worker_along_and_the_job_is_failed_at_restart(tmp_path):
    data = tmp_path / "data"
    with serve_cli(data, "--design-workers", "2") as svc, svc.client() as api:
        job_id = api.post("/api/designs", json={"preset": "paper"}).json()["job_id"]
        wait_job(api, job_id, until=lambda s: s == "running")
        workers = spawned_workers(svc.process.pid)
        assert len(workers) == 1
        workers |= scoring_workers_of(next(iter(workers)))  # and the processes it forked
        svc.process.kill()  # no shutdown at all: as in a crash or a power cut of the PC
        svc.process.wait()
    deadline = time.monotonic() + 10
    while any(alive(pid) for pid in workers):
        assert time.monotonic() < deadline, "the orphaned worker or one of its scoring workers still runs"
        time.sleep(0.05)

    with serve_cli(data) as svc, svc.client() as api:
        job = api.get(f"/api/jobs/{job_id}").json()
        assert (job["state"], job["message"]) == ("failed", "interrupted by a service restart")
        assert job["finished_at"] is not None
