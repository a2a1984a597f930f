"""Real services for the tests: uvicorn on a free port, in a thread or as ``afm serve``.

Every service gets its own data folder (``tmp_path``) and port 0, so the
tests run in parallel (``pytest -n 2``) without sharing anything.
"""

from __future__ import annotations

import contextlib
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest
import uvicorn
from fastapi import FastAPI

from afm.design import load_preset
from afm.service.app import create_app
from afm.service.settings import Settings
from tests.processes import children

TERMINAL = {"done", "failed", "cancelled"}
#: pace of the simulated AFM in the tests' services (``--sim-speed``): the same physics, plans and records in
#: simulated time, a landing in a quarter of the wall time (the suite runs about 25 of them). Tests of the
#: loop's real time (deadline misses) run it at 1.
SIM_SPEED = 4.0


@dataclass
class Service:
    url: str
    token: str
    data_dir: Path
    app: FastAPI | None = None  # in-thread services only
    process: subprocess.Popen | None = None  # ``afm serve`` services only
    lease_ids: dict[str, str] = field(default_factory=dict)  # the lease id each client name was granted

    def client(self, name: str = "tests", token: str | None = None) -> httpx.Client:
        """An HTTP client of this service, authorised as operator ``name`` (``token=""``: no token).

        Like a well-behaved operator client it keeps the lease id that control
        responses carry (``X-AFM-Lease``) and sends it with its next requests;
        clients of the same name share it (one operator, several connections).
        """
        token = self.token if token is None else token
        headers = {"X-AFM-Client": name}
        if token:
            headers["Authorization"] = f"Bearer {token}"
        if name in self.lease_ids:
            headers["X-AFM-Lease"] = self.lease_ids[name]
        client = httpx.Client(base_url=self.url, headers=headers, timeout=30)
        client.event_hooks["response"].append(lambda r: keep_lease_id(client, r, self.lease_ids, name))
        return client


def keep_lease_id(
    client: httpx.Client | httpx.AsyncClient,
    response: httpx.Response,
    known: dict[str, str] | None = None,
    name: str = "",
) -> None:
    """Send the lease id a control response granted with ``client``'s next requests (and remember it in ``known``)."""
    if lease_id := response.headers.get("X-AFM-Lease"):
        client.headers["X-AFM-Lease"] = lease_id
        if known is not None:
            known[name] = lease_id


@contextlib.contextmanager
def serve_in_thread(data_dir: Path, *, live_loop: bool = False, **settings) -> Iterator[Service]:
    """``create_app`` run by uvicorn on a thread of the test process (fast to start and restart).

    ``live_loop``: with the simulated loop (started by the app's lifespan), as ``afm serve`` runs it.
    """
    if settings.get("target", "sim") == "sim":
        settings.setdefault("sim_speed", SIM_SPEED)
    app = create_app(Settings(data_dir=data_dir, port=0, **settings), live_loop=live_loop)
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    server = uvicorn.Server(uvicorn.Config(app, ws_per_message_deflate=False, log_level="warning"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started:
        assert thread.is_alive() and time.monotonic() < deadline, "the service did not start"
        time.sleep(0.02)
    try:
        yield Service(f"http://127.0.0.1:{sock.getsockname()[1]}", app.state.operator_token, data_dir, app=app)
    finally:
        server.should_exit = True
        thread.join(20)
        sock.close()
        assert not thread.is_alive(), "the service did not stop"


def clean_env(**extra: str) -> dict[str, str]:
    """The test environment without AFM_* settings a developer may have exported."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("AFM_")}
    env.update(extra)
    return env


@contextlib.contextmanager
def serve_cli(data_dir: Path, *args: str, env: dict[str, str] | None = None) -> Iterator[Service]:
    """``afm serve --port 0`` as a separate process; stopped with SIGTERM (or killed by the test).

    The simulated AFM runs at :data:`SIM_SPEED` unless ``args`` say otherwise.
    """
    if "--sim-speed" not in args and "--target" not in args:
        args = ("--sim-speed", f"{SIM_SPEED:g}", *args)
    proc = subprocess.Popen(
        [sys.executable, "-m", "afm.cli", "serve", "--port", "0", "--data", str(data_dir), *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env or clean_env(),
    )
    lines: queue.Queue[str] = queue.Queue()
    # drain the output continuously: a full pipe would block the service
    threading.Thread(target=lambda: [lines.put(line) for line in proc.stdout], daemon=True).start()
    try:
        url, seen = None, []
        deadline = time.monotonic() + 30
        while url is None:
            try:
                seen.append(lines.get(timeout=max(deadline - time.monotonic(), 0.01)))
            except queue.Empty:
                pytest.fail(f"afm serve printed no URL: {''.join(seen)}")
            if m := re.match(r"afm serve: (http://\S+)", seen[-1]):
                url = m[1]
        _wait_healthy(url, deadline, proc)
        token_file = data_dir / "operator-token"
        token = (env or {}).get("AFM_OPERATOR_TOKEN") or token_file.read_text().strip()
        yield Service(url, token, data_dir, process=proc)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _wait_healthy(url: str, deadline: float, proc: subprocess.Popen) -> None:
    while True:
        assert proc.poll() is None, f"afm serve exited with {proc.returncode}"
        with contextlib.suppress(httpx.TransportError):
            if httpx.get(f"{url}/api/health", timeout=2).status_code == 200:
                return
        assert time.monotonic() < deadline, "afm serve did not answer"
        time.sleep(0.05)


def wait_loop(client: httpx.Client, until, timeout_s: float = 60.0) -> dict:
    """Poll ``GET /api/loop`` until ``until(state)``; returns that state."""
    deadline = time.monotonic() + timeout_s
    while True:
        st = client.get("/api/loop").json()
        if until(st):
            return st
        assert time.monotonic() < deadline, f"loop still {st.get('mode')} / {st.get('phase')}: {st}"
        time.sleep(0.1)


def post_once_online(client: httpx.Client, path: str, json: dict, timeout_s: float = 60.0) -> httpx.Response:
    """``POST path``, again once the target is back each time it answers that the target is offline (503).

    A loop process's link drops when the backend is silent for 0.5 s (the emulator then holds its tip
    retracted) and comes back by itself: on a loaded machine that may happen at any moment, and the 503 naming
    the offline target is then the right answer, not the one the test is about.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        r = client.post(path, json=json)
        if r.status_code != 503 or "offline" not in r.text or time.monotonic() > deadline:
            return r
        wait_loop(client, lambda s: s.get("target_online"), max(deadline - time.monotonic(), 1.0))


def wait_job(client: httpx.Client, job_id: str, timeout_s: float = 120, until=TERMINAL.__contains__) -> list[dict]:
    """Poll a job until ``until(state)``; returns every answer seen (the last one satisfies it)."""
    seen = []
    deadline = time.monotonic() + timeout_s
    while True:
        r = client.get(f"/api/jobs/{job_id}")
        assert r.status_code == 200, r.text
        seen.append(r.json())
        if until(seen[-1]["state"]):
            return seen
        assert time.monotonic() < deadline, f"job {job_id} still {seen[-1]} after {timeout_s} s"
        time.sleep(0.05)


def small_spec(
    name: str = "small", maxiter: int = 1, popsize: int = 4, max_iterations: int = 1, hinf: bool = False
) -> dict:
    """The paper spec with a small search budget (the H-infinity baseline only if ``hinf``): with the defaults a
    complete design job in about a second of synthesis."""
    paper = load_preset("paper")
    budget = {"maxiter": maxiter, "popsize": popsize}

    def reduced(c):
        return c.model_copy(update={"max_iterations": max_iterations, "search": c.search.model_copy(update=budget)})

    return paper.model_copy(
        update={
            "name": name,
            "c1": reduced(paper.c1),
            "c2": reduced(paper.c2),
            "hinf": paper.hinf.model_copy(update={"enabled": hinf}),
            "analysis_steps": 400,
        }
    ).model_dump(mode="json")


def scoring_workers_of(worker: int, timeout_s: float = 120.0) -> set[int]:
    """The processes a design job's worker forked to score a search's candidates, once it has."""
    deadline = time.monotonic() + timeout_s
    while not (found := spawned_workers(worker)):  # forked from a spawned worker: its command line too
        assert time.monotonic() < deadline, "the job's worker forked no scoring workers"
        time.sleep(0.02)
    return found


def spawned_workers(pid: int) -> set[int]:
    """Live multiprocessing worker processes (not the resource tracker) whose parent is ``pid``."""
    return {child for child, cmdline in children(pid) if "spawn_main" in cmdline}
