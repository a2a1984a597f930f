"""Service benchmarks: telemetry to 1, 10 and 50 WebSocket clients, loop deadline misses while a
paper-preset synthesis job runs, and the backend's resident memory.

Everything runs on loopback against a real ``afm serve`` process (simulated AFM). The latency is
that of the oldest sample of each frame: its arrival at the client minus the time the loop
produced it (the frame's ``sample_wall_time`` stamps the newest sample; the loop is paced to
real time, so the oldest is older by the frame's span).
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import websockets
from common import write

from afm.service.settings import default_design_workers
from afm_shared.schemas import split_binary_frame


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _serve(data: Path, max_telemetry_clients: int, loop_process: bool = False) -> None:
    """``afm serve`` with another telemetry client cap (not an option of the command: a setting)."""
    import uvicorn

    from afm.cli.serve import _listen
    from afm.service.app import create_app
    from afm.service.settings import Settings

    settings = Settings.from_env(
        host="127.0.0.1", port=0, data_dir=data, max_telemetry_clients=max_telemetry_clients, loop_process=loop_process
    )
    sock = _listen(settings.host, settings.port)
    app = create_app(settings, live_loop=True)
    print(f"afm serve: http://127.0.0.1:{sock.getsockname()[1]} (API docs at /docs)", flush=True)
    config = uvicorn.Config(app, ws_per_message_deflate=False, ws_max_size=65536, log_level="warning")
    uvicorn.Server(config).run(sockets=[sock])


class Backend:
    def __init__(
        self,
        data: Path,
        max_telemetry_clients: int | None = None,
        loop_process: bool = False,
        sim_speed: float = 1.0,
        design_workers: int | None = None,
    ):
        env = {k: v for k, v in os.environ.items() if not k.startswith("AFM_")}
        args = [sys.executable, "-m", "afm.cli", "serve", "--port", "0", "--data", str(data)]
        args += ["--loop-process"] if loop_process else []
        args += ["--sim-speed", f"{sim_speed:g}"] if sim_speed != 1.0 else []
        args += ["--design-workers", str(design_workers)] if design_workers is not None else []
        self.design_workers = default_design_workers() if design_workers is None else design_workers
        if max_telemetry_clients is not None:
            args = [sys.executable, __file__, "--serve", str(data), str(max_telemetry_clients), str(int(loop_process))]
        self.proc = subprocess.Popen(
            args,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=env,
        )
        for line in self.proc.stdout:
            if m := re.match(r"afm serve: (http://\S+)", line):
                self.url = m[1]
                break
        while True:
            try:
                h = httpx.get(f"{self.url}/api/health", timeout=2)
                if h.status_code == 200 and h.json().get("target_online", True):
                    break
            except httpx.TransportError:
                time.sleep(0.1)
        self.token = (data / "operator-token").read_text().strip()
        threading.Thread(target=lambda: [None for _ in self.proc.stdout], daemon=True).start()

    def health(self) -> dict:
        return httpx.get(f"{self.url}/api/health", timeout=10).json()

    def stop(self) -> None:
        self.proc.terminate()
        self.proc.wait(20)


async def _connect(url: str, rate_hz: float, encoding: str = "json", max_queue: int = 16):
    """A telemetry connection; while the previous run's clients are still counted (the cap: 503), try again.

    ``max_queue``: messages the client library takes off the socket before its reader asks (then TCP pushes back).
    """
    deadline = time.monotonic() + 30
    stream = url.replace("http", "ws") + f"/ws/telemetry?rate_hz={rate_hz}&encoding={encoding}"
    while True:
        try:
            return await websockets.connect(stream, compression=None, max_size=2**24, max_queue=max_queue)
        except websockets.InvalidStatus as exc:
            if exc.response.status_code != 503 or time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.5)


def _samples(data: str | bytes) -> dict | None:
    """A samples frame's ``t_s`` (first and last), ``sample_wall_time`` and ``overflow``, either encoding."""
    if isinstance(data, bytes):
        header, body = split_binary_frame(data)
        t = np.frombuffer(body, "<f8", count=header.n)  # t_s is the first column
        return {"t_s": t[[0, -1]].tolist() if header.n else [], **header.model_dump()}
    m = json.loads(data)
    return m if m["type"] == "samples" else None


async def _client(url: str, seconds: float, rate_hz: float, encoding: str = "json") -> tuple[int, list[float], bool]:
    n, lat, overflow = 0, [], False
    async with await _connect(url, rate_hz, encoding) as ws:
        await ws.recv()
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            m = _samples(await ws.recv())
            if m is not None and m["t_s"]:
                n += m["n"] if "n" in m else len(m["t_s"])
                newest = time.time() - m["sample_wall_time"]
                # the loop is paced to real time: the oldest sample of the frame is older by the frame's span
                lat.append(newest + m["t_s"][-1] - m["t_s"][0])
                overflow |= m["overflow"]
    return n, lat, overflow


async def _clients(url: str, k: int, seconds: float, rate_hz: float, encoding: str = "json") -> list:
    return await asyncio.gather(*[_client(url, seconds, rate_hz, encoding) for _ in range(k)])


def telemetry(url: str, k: int, seconds: float = 10.0, rate_hz: float = 1000.0, repeat: int = 3) -> dict:
    """Rate of the slowest client and latency percentiles: median of ``repeat`` runs, with min and max."""
    runs = []
    for _ in range(repeat):
        res = asyncio.run(_clients(url, k, seconds, rate_hz))
        lat = np.concatenate([np.array(x) for _, x, _ in res])
        runs.append({"rate_hz_min": min(n / seconds for n, _, _ in res),
                     "latency_p50_ms": float(np.percentile(lat, 50) * 1e3),
                     "latency_p95_ms": float(np.percentile(lat, 95) * 1e3),
                     "latency_p99_ms": float(np.percentile(lat, 99) * 1e3),
                     "overflow": any(o for _, _, o in res)})  # fmt: skip
    out = {"clients": k, "rate_hz_requested": rate_hz, "runs": repeat, "any_overflow": any(r["overflow"] for r in runs)}
    for key in ("rate_hz_min", "latency_p50_ms", "latency_p95_ms", "latency_p99_ms"):
        vals = [r[key] for r in runs]
        out[key] = {"median": float(np.median(vals)), "min": min(vals), "max": max(vals)}
    return out


#: the telemetry clients the scaling rows connect (the cap raised out of the way)
SCALING_CLIENTS = (1, 10, 16, 32, 50, 200)
#: the same with the loop in its own process (60 s a row)
PROCESS_CLIENTS = (1, 10, 50, 200)


def scaling(clients: tuple[int, ...], seconds: float, encoding: str = "json", loop: str = "thread") -> list[dict]:
    """Telemetry to k clients at 1 kHz with the cap out of the way: age of the oldest sample, loop misses.

    ``loop``: ``"thread"``, the simulated loop in the service's process (``afm serve``); ``"process"``, in a
    process of its own (``afm serve --loop-process``): it shares no GIL with the service's clients.
    """
    rows = []
    with tempfile.TemporaryDirectory() as d:
        b = Backend(Path(d), max_telemetry_clients=max(clients) + 8, loop_process=loop == "process")
        try:
            time.sleep(2.0)
            for k in clients:
                before = b.health()["deadline_misses"]
                res = asyncio.run(_clients(b.url, k, seconds, 1000.0, encoding))
                lat = np.concatenate([np.array(x) for _, x, _ in res])
                rows.append({
                    "clients": k, "encoding": encoding, "loop": loop, "seconds": seconds,
                    "rate_hz_min": min(n / seconds for n, _, _ in res),
                    "age_p50_ms": float(np.percentile(lat, 50) * 1e3),
                    "age_p95_ms": float(np.percentile(lat, 95) * 1e3),
                    "age_p99_ms": float(np.percentile(lat, 99) * 1e3),
                    "deadline_misses": b.health()["deadline_misses"] - before,
                })  # fmt: skip
                time.sleep(1.0)
        finally:
            b.stop()
    return rows


def _steal_jiffies() -> list[int]:
    """Per CPU, the time the hypervisor ran something else while this VM's CPU wanted to run (``/proc/stat``)."""
    with open("/proc/stat") as f:
        return [int(line.split()[8]) for line in f if line.startswith("cpu") and not line.startswith("cpu ")]


def _major_faults(pid: int) -> int:
    """Page faults that read from disk, of ``pid`` and every process under it (``/proc/PID/stat``, field 12)."""
    try:
        total = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[9])
        children = [int(c) for t in Path(f"/proc/{pid}/task").iterdir() for c in (t / "children").read_text().split()]
    except (FileNotFoundError, ProcessLookupError):  # it ended meanwhile
        return 0
    return total + sum(_major_faults(c) for c in children)


def misses_and_steal(seconds: float, clients: int = 1, window_s: float = 0.15) -> dict:
    """The loop in its own process, ``clients`` at 1 kHz: when its misses come, and when the hypervisor steals.

    Health and ``/proc/stat`` polled every 20 ms; a miss counts as near a steal when one of the CPUs lost time
    within ``window_s`` of it; ``chance`` is the fraction of random instants as near one. ``major_faults``: the
    service's and the loop process's page faults that waited for the disk meanwhile (memory paged out, which
    would stall the loop as a steal does).
    """
    with tempfile.TemporaryDirectory() as d:
        b = Backend(Path(d), max_telemetry_clients=clients + 8, loop_process=True)
        try:
            misses, steals = [], []
            last_m, last_s = b.health()["deadline_misses"], _steal_jiffies()
            faults_before = _major_faults(b.proc.pid)
            done = threading.Event()

            def watch() -> None:
                nonlocal last_m, last_s
                while not done.is_set():
                    now = time.monotonic()
                    m, s = b.health()["deadline_misses"], _steal_jiffies()
                    misses.extend([now] * (m - last_m))
                    if s != last_s:
                        steals.append(now)
                    last_m, last_s = m, s
                    time.sleep(0.02)

            w = threading.Thread(target=watch, daemon=True)
            w.start()
            asyncio.run(_clients(b.url, clients, seconds, 1000.0))
            done.set()
            w.join()
            major_faults = _major_faults(b.proc.pid) - faults_before
        finally:
            b.stop()
    near = sum(any(abs(m - s) <= window_s for s in steals) for m in misses)
    rng = np.random.default_rng(0)
    t0, t1 = (min(misses + steals), max(misses + steals)) if misses and steals else (0.0, 1.0)
    chance = float(np.mean([any(abs(r - s) <= window_s for s in steals) for r in rng.uniform(t0, t1, 1000)]))
    return {"seconds": seconds, "clients": clients, "misses": len(misses), "steal_events": len(steals),
            "misses_near_steal": near, "chance": chance, "major_faults": major_faults}  # fmt: skip


async def _slow_client(url: str, stop: asyncio.Event) -> None:
    async with await _connect(url, 50_000.0, max_queue=4) as ws:  # the loop's full rate; TCP pushes back soon
        while not stop.is_set():
            await ws.recv()
            await asyncio.sleep(0.1)  # 10 messages a second, a quarter of the frames: always 80 waiting


def slow_clients_rss(k: int, seconds: float, sim_speed: float = 4.0) -> dict:
    """The backend's resident memory while ``k`` clients of the loop's full rate read a quarter of their frames.

    At ``sim_speed`` 4 the simulated loop gives 200 kHz of samples, frames of 5000 samples (a board that fast
    would): what a slow client keeps waiting is largest there.
    """
    with tempfile.TemporaryDirectory() as d:
        b = Backend(Path(d), max_telemetry_clients=k + 8, sim_speed=sim_speed)
        try:
            time.sleep(2.0)
            idle = _rss_mb(b.proc.pid)
            samples: list[float] = []

            async def run() -> None:
                stop = asyncio.Event()
                tasks = [asyncio.create_task(_slow_client(b.url, stop)) for _ in range(k)]
                end = time.monotonic() + seconds
                while time.monotonic() < end:
                    await asyncio.sleep(1.0)
                    samples.append(_rss_mb(b.proc.pid))
                stop.set()
                await asyncio.gather(*tasks, return_exceptions=True)

            asyncio.run(run())
        finally:
            b.stop()
    return {"clients": k, "seconds": seconds, "sim_speed": sim_speed, "idle_rss_mb": idle,
            "peak_rss_mb": max(samples), "last_rss_mb": samples[-1]}  # fmt: skip


def misses_during_synthesis(b: Backend, seconds: float) -> dict:
    """The loop's deadline misses while paper-preset design jobs run back to back for ``seconds``.

    A job takes a fraction of the window: the next one is submitted as soon as one has finished, so that the
    whole window is under a synthesis's load. ``design_workers``: the processes each job scored with (the
    service's default unless the backend was started with another).
    """
    before = b.health()["deadline_misses"]
    h = {"Authorization": f"Bearer {b.token}", "X-AFM-Client": "bench"}

    def submit() -> str:
        r = httpx.post(f"{b.url}/api/designs", json={"preset": "paper"}, headers=h)
        assert r.status_code == 202, r.text
        h["X-AFM-Lease"] = r.headers["X-AFM-Lease"]  # the control lease the first submission was granted
        return r.json()["job_id"]

    t0 = time.monotonic()
    job, done, state = submit(), 0, "queued"
    while time.monotonic() - t0 < seconds:
        state = httpx.get(f"{b.url}/api/jobs/{job}").json()["state"]
        if state in ("done", "failed", "cancelled"):
            done += state == "done"
            job, state = submit(), "queued"
        time.sleep(0.2)
    after = b.health()
    httpx.delete(f"{b.url}/api/jobs/{job}", headers=h)  # the one still running when the window ends
    return {
        "window_s": seconds,
        "design_workers": b.design_workers,
        "jobs_done": done,
        "job_state_at_end": state,
        "deadline_misses": after["deadline_misses"] - before,
        "worst_lateness_s": after["worst_lateness_s"],
    }


def main(quick: bool = False) -> dict:
    with tempfile.TemporaryDirectory() as d:
        b = Backend(Path(d))
        try:
            time.sleep(2.0)
            idle_rss = _rss_mb(b.proc.pid)
            tele = [
                telemetry(b.url, k, seconds=4.0 if quick else 10.0, repeat=1 if quick else 3) for k in (1, 8, 16)
            ]  # 16: the cap
            synth = misses_during_synthesis(b, 20.0 if quick else 60.0)
        finally:
            b.stop()
    grow = [row for enc in ("json", "binary") for row in scaling(SCALING_CLIENTS, 4.0 if quick else 8.0, enc)]
    # issue 14's table: the loop in a process of its own (afm target-emulator), 60 s a row
    grow += [
        row
        for enc in ("json", "binary")
        for row in scaling(PROCESS_CLIENTS, 4.0 if quick else 60.0, enc, loop="process")
    ]
    slow = [slow_clients_rss(k, 10.0 if quick else 30.0) for k in (16, 100)]
    res = {
        "backend_idle_rss_mb": idle_rss, "telemetry": tele, "synthesis": synth, "telemetry_scaling": grow,
        "slow_clients_rss": slow,
    }  # fmt: skip
    write("service", res)
    return res


if __name__ == "__main__":
    if sys.argv[1:2] == ["--serve"]:
        _serve(Path(sys.argv[2]), int(sys.argv[3]), sys.argv[4] == "1")
    elif sys.argv[1:2] == ["--synthesis"]:  # only the deadline misses during paper-preset jobs, 60 s
        # [--loop-process] [--design-workers N]
        workers = int(sys.argv[sys.argv.index("--design-workers") + 1]) if "--design-workers" in sys.argv else None
        with tempfile.TemporaryDirectory() as d:
            backend = Backend(Path(d), loop_process="--loop-process" in sys.argv, design_workers=workers)
            try:
                time.sleep(2.0)
                print(json.dumps(misses_during_synthesis(backend, 60.0) | {"health": backend.health()}, indent=1))
            finally:
                backend.stop()
    elif sys.argv[1:2] == ["--scaling"]:
        print(json.dumps([r for enc in ("json", "binary") for r in scaling(SCALING_CLIENTS, 8.0, enc)], indent=1))
    elif sys.argv[1:2] == ["--steal"]:  # the loop process's misses against the hypervisor's steal time, 90 s
        print(json.dumps(misses_and_steal(90.0, clients=int(sys.argv[2]) if len(sys.argv) > 2 else 1), indent=1))
    elif sys.argv[1:2] == ["--slow-clients"]:  # the backend's memory with 16 and 100 slow full-rate clients, 30 s
        print(json.dumps([slow_clients_rss(k, 30.0) for k in (16, 100)], indent=1))
    elif sys.argv[1:2] == ["--scaling-process"]:  # issue 14's table: the loop in its own process, 60 s a row
        rows = [r for enc in ("json", "binary") for r in scaling(PROCESS_CLIENTS, 60.0, enc, loop="process")]
        print(json.dumps(rows, indent=1))
    else:
        print(json.dumps(main(quick="--quick" in sys.argv), indent=1))
