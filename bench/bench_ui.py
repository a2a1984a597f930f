"""Operator UI benchmark: update rate in the browser, click-to-command latency, UI memory.

The real thing, end to end: ``afm serve`` (simulated AFM) and ``afm-ui``
as separate processes, Debian's Chromium driven by Playwright (headless,
software-rendered 3D, as on the development machines). Targets:

- UI update rate >= 20 Hz with a full 10 s window of 1 kHz telemetry:
  distinct data pushes the browser's position chart receives per second,
  counted in the page at every animation frame.
- click-to-backend-command latency < 100 ms: the browser's click on
  "Take control" (timestamped in the page, capture phase) to the backend
  granting the lease to that tab (``GET /api/lease`` polled every ~2 ms).
- frontend RSS < 300 MB: the UI process, sampled through the whole run.

Usage: ``python bench/bench_ui.py [--quick]``; writes ``bench/results/ui.json``.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
from common import write

BIN = Path(sys.executable).parent
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
TARGETS = {"update_rate_hz_min": 20.0, "click_latency_ms_max": 100.0, "frontend_rss_mb_max": 300.0}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(args: list[str], ready: str, timeout_s: float = 90) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if not k.startswith("AFM_")}
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    seen: list[str] = []
    found = threading.Event()

    def drain() -> None:  # keep reading: a full pipe would block the process
        for line in proc.stdout:
            seen.append(line)
            if re.search(ready, line):
                found.set()

    threading.Thread(target=drain, daemon=True).start()
    if not found.wait(timeout_s):
        proc.kill()
        raise RuntimeError(f"{args[0]} did not start:\n{''.join(seen[-30:])}")
    return proc


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()


def wait_http(url: str, timeout_s: float = 60) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if httpx.get(url, timeout=2).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.1)
    raise RuntimeError(f"{url} did not answer")


class Memory:
    """Peak and last RSS of a process, sampled every 0.25 s in a thread."""

    def __init__(self, pid: int):
        self.pid, self.samples_mb = pid, []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(0.25):
            try:
                text = Path(f"/proc/{self.pid}/status").read_text()
            except OSError:
                return
            self.samples_mb.append(int(re.search(r"VmRSS:\s+(\d+)", text)[1]) / 1024)

    def close(self) -> dict:
        self._stop.set()
        self._thread.join()
        return {"peak_mb": max(self.samples_mb), "last_mb": self.samples_mb[-1], "samples": len(self.samples_mb)}


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


# counts, at every animation frame, whether the position chart holds new data
_COUNT_UPDATES = """async (seconds) => {
    const find = () => {
        const reg = (window.__viserTestpoints || {}).uplots || {};
        for (const {chart} of Object.values(reg))
            if (chart.root.querySelector('.u-title')?.textContent === 'Position') return chart;
        return null;
    };
    let chart = null;
    while (!(chart = find())) await new Promise(r => requestAnimationFrame(r));
    let updates = 0, frames = 0, last = chart.data[0];
    const t0 = performance.now();
    while (performance.now() - t0 < seconds * 1000) {
        await new Promise(r => requestAnimationFrame(r));
        frames++;
        const c = find() || chart;
        if (c.data[0] !== last) { updates++; last = c.data[0]; }
    }
    const x = last;
    return {updates, frames, seconds: (performance.now() - t0) / 1000,
            points: x.length, window_s: x.length ? x[x.length - 1] - x[0] : 0};
}"""


def measure(quick: bool) -> dict:
    from playwright.sync_api import sync_playwright

    data = Path(tempfile.mkdtemp(prefix="afm-bench-ui-"))
    bport, uport = free_port(), free_port()
    backend = start([str(BIN / "afm"), "serve", "--port", str(bport), "--data", str(data)], r"afm serve: http://")
    wait_http(f"http://127.0.0.1:{bport}/api/health")
    ui_args = ["--backend", f"http://127.0.0.1:{bport}", "--port", str(uport), "--rate", "1000", "--window", "10"]
    ui = start([str(BIN / "afm-ui"), *ui_args, "--token-file", str(data / "operator-token")], r"afm-ui: http://")
    memory = Memory(ui.pid)
    api = f"http://127.0.0.1:{bport}"
    token = (data / "operator-token").read_text().strip()
    try:
        with sync_playwright() as p:
            ctx = p.chromium.launch_persistent_context(
                str(data / "profile"),
                executable_path=CHROMIUM,
                headless=True,
                args=CHROMIUM_ARGS,
                viewport={"width": 1000, "height": 720},
            )
            page = ctx.pages[0]
            page.goto(f"http://127.0.0.1:{uport}")
            page.get_by_role("button", name="Take control", exact=True).wait_for(timeout=60_000)
            page.locator("[data-testid=link][data-up='1']").wait_for(timeout=60_000)
            log_in(page, token)
            page.wait_for_timeout(2_000 if quick else 11_000)  # fill the 10 s window
            cdp = ctx.new_cdp_session(page)
            cdp.send("Performance.enable")
            busy0 = _task_seconds(cdp)
            cpu0, t0, load0 = cpu_seconds(ui.pid), time.monotonic(), os.getloadavg()[0]
            rate = page.evaluate(_COUNT_UPDATES, 5 if quick else 15)
            span = time.monotonic() - t0
            cpu = (cpu_seconds(ui.pid) - cpu0) / span
            main_thread = (_task_seconds(cdp) - busy0) / span
            load = (load0 + os.getloadavg()[0]) / 2
            latencies = click_latencies(page, api, 5 if quick else 20)
            ctx.close()
    finally:
        rss = memory.close()
        stop(ui)
        stop(backend)
    lat = sorted(latencies)
    result = {
        "update_rate": {
            **rate,
            "rate_hz": rate["updates"] / rate["seconds"],
            "browser_fps": rate["frames"] / rate["seconds"],
        },
        "click_to_command_ms": {
            "median": statistics.median(lat),
            "p95": lat[min(len(lat) - 1, round(0.95 * (len(lat) - 1)))],
            "max": lat[-1],
            "min": lat[0],
            "runs": len(lat),
        },
        "frontend_rss_mb": rss,
        "frontend_cpu_fraction": cpu,
        # context: the browser's main thread busy fraction, and the machine's load (other work slows the browser)
        "browser_main_thread_busy_fraction": main_thread,
        "machine_load_average_1min": load,
        "telemetry_rate_hz": 1000,
        "window_s": 10,
    }
    result["targets"] = TARGETS
    result["meets"] = {
        "update_rate": result["update_rate"]["rate_hz"] >= TARGETS["update_rate_hz_min"],
        "click_latency": result["click_to_command_ms"]["p95"] < TARGETS["click_latency_ms_max"],
        "frontend_rss": rss["peak_mb"] < TARGETS["frontend_rss_mb_max"],
    }
    return result


def _task_seconds(cdp) -> float:
    metrics = {m["name"]: m["value"] for m in cdp.send("Performance.getMetrics")["metrics"]}
    return metrics["TaskDuration"]


def log_in(page, token: str) -> None:
    """The tab logs in as operator (a viewer cannot take control): the token into "Operator token", "Log in"."""
    field = page.locator("xpath=//label[normalize-space()='Operator token']/ancestor::div[.//input][1]//input")
    field.fill(token)
    page.wait_for_timeout(500)  # the typed value reaches the UI before the click
    page.get_by_role("button", name="Log in", exact=True).click()
    page.locator("[data-testid=login][data-in='1']").wait_for(timeout=30_000)


def click_latencies(page, api: str, runs: int) -> list[float]:
    """Click "Take control", time until the backend grants the lease to the tab (ms)."""
    page.evaluate("() => document.addEventListener('click', () => { window.__benchClick = Date.now() / 1000; }, true)")
    name = re.search(r"this tab is (\S+?)\)", page.locator("[data-testid=lease]").inner_text())[1]
    out = []
    with httpx.Client(base_url=api, timeout=5) as client:
        for _ in range(runs):
            if client.get("/api/lease").json().get("holder") == name:  # only the tab has its lease id
                page.get_by_role("button", name="Release control", exact=True).click()
            take = page.get_by_role("button", name="Take control", exact=True)
            page.wait_for_function(
                "() => !document.querySelector('[data-testid=lease]')?.dataset.holder", timeout=10_000
            )
            take.wait_for(state="visible")
            page.wait_for_timeout(300)
            take.click()
            while client.get("/api/lease").json().get("holder") != name:
                time.sleep(0.002)
            seen = time.time()
            out.append((seen - page.evaluate("() => window.__benchClick")) * 1e3)
    return out


def main(quick: bool = False) -> dict:
    res = measure(quick)
    write("ui", res)
    return res


if __name__ == "__main__":
    print(json.dumps(main(quick="--quick" in sys.argv), indent=1))
