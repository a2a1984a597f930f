"""Operator UI benchmark: update rate in the browser, click-to-command latency, UI memory.

The real thing, end to end: ``afm serve`` (simulated AFM) and ``afm-ui``
as separate processes, Debian's Chromium driven by Playwright (headless,
software-rendered 3D, as on the development machines). Targets:

- UI update rate >= 20 Hz with a full 10 s window of 1 kHz telemetry:
  distinct data pushes the browser's position chart receives per second,
  counted in the page at every animation frame.
- click-to-backend-command latency < 100 ms: the browser's click on
  "Take control" (timestamped in the page, capture phase) to the backend
  granting the lease to that tab (the grant's time from ``GET /api/lease``:
  ``expires_at - duration_s``, polled every 20 ms so that the measurement
  does not load the machine it measures).
  Beside it, the click's delivery: how long the browser took from the
  click (Playwright's, through the browser's input path) to handing it to
  the page.

Each is measured in four conditions: the machine quiet or loaded by
paper-preset syntheses (``afm design``, one after the other), and the
tab's 3D view hidden (as a tab opens) or shown ("Show 3D view"). Both
targets must hold with the 3D view hidden, quiet and loaded.
- frontend RSS < 300 MB: the UI process, sampled through the whole run.

Then, what an operator meets first: fresh tabs (each its own browser) opened
with one CPU-bound process beside them, seconds until the page is linked,
until the clicks that log in and take control were delivered and acted on.

Usage: ``python bench/bench_ui.py [--quick]``; writes ``bench/results/ui.json``.
"""

from __future__ import annotations

import json
import os
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
from common import write

from afm.service.jobs import DESIGN_WORKER_NICENESS
from afm.service.settings import default_design_workers

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root: the e2e suite's browser set-up
from tests.e2e.conftest import CHROMIUM_ARGS, free_port, install_chromium

BIN = Path(sys.executable).parent
TARGETS = {"update_rate_hz_min": 20.0, "click_latency_ms_max": 100.0, "frontend_rss_mb_max": 300.0}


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
    proc.seen = seen  # its output so far, for a failed run's report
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


#: the situations measured: the machine quiet or loaded by synthesis jobs; the 3D view hidden (as a tab opens)
#: or shown (the operator ticked "Show 3D view"; rendered in software without a GPU)
CONDITIONS = (("quiet", False), ("quiet", True), ("synthesis", False), ("synthesis", True))


class SynthesisLoad:
    """Keeps a paper-preset synthesis running beside the UI (``afm design``, one after the other), as a control
    engineer's design job loads the machine: at the priority and with the scoring processes the service gives
    its design jobs (nice 10, a core left to the loop). A process of its own: the tab holds the control lease,
    which a design job of the service would need."""

    def __init__(self, out: Path):
        workers = ["--workers", str(default_design_workers())]
        self._args = [str(BIN / "afm"), "design", "--preset", "paper", *workers, "--out", str(out), "--quiet"]
        self._stop = threading.Event()
        self._proc: subprocess.Popen | None = None
        self.jobs = 0
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self._proc = subprocess.Popen(
                self._args,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                preexec_fn=lambda: os.nice(DESIGN_WORKER_NICENESS),
            )
            self.jobs += 1
            while self._proc.poll() is None and not self._stop.wait(0.2):
                pass

    def close(self) -> None:
        self._stop.set()
        if self._proc is not None and self._proc.poll() is None:
            self._proc.kill()
        self._thread.join()


def show_scene(page, shown: bool) -> None:
    """Tick or untick the tab's "Show 3D view" (a real click), wait until the canvas is (not) drawn."""
    box = page.get_by_label("Show 3D view", exact=True)
    if box.is_checked() != shown:
        box.click(timeout=120_000)
    page.wait_for_function(
        "(shown) => { const c = document.querySelector('canvas[data-engine]');"
        " return !!c && (getComputedStyle(c).display !== 'none') === shown; }",
        arg=shown,
        timeout=60_000,
    )
    page.wait_for_timeout(1_000)


def percentile(values: list[float], q: float) -> float:
    v = sorted(values)
    return v[min(len(v) - 1, round(q * (len(v) - 1)))]


def summary_ms(values: list[float]) -> dict:
    return {"median": statistics.median(values), "p95": percentile(values, 0.95), "max": max(values),
            "min": min(values), "runs": len(values)}  # fmt: skip


def measure_condition(ctx, page, api: str, ui_pid: int, quick: bool, scene: bool) -> dict:
    show_scene(page, scene)
    cdp = ctx.new_cdp_session(page)
    cdp.send("Performance.enable")
    busy0 = _task_seconds(cdp)
    cpu0, t0, load0 = cpu_seconds(ui_pid), time.monotonic(), os.getloadavg()[0]
    rate = page.evaluate(_COUNT_UPDATES, 5 if quick else 15)
    span = time.monotonic() - t0
    cpu = (cpu_seconds(ui_pid) - cpu0) / span
    main_thread = (_task_seconds(cdp) - busy0) / span
    cdp.detach()
    command, delivery = click_latencies(page, api, 4 if quick else (12 if scene else 20))
    return {
        "update_rate_hz": rate["updates"] / rate["seconds"],
        "browser_fps": rate["frames"] / rate["seconds"],
        "points": rate["points"],
        "click_to_command_ms": summary_ms(command),
        "click_delivery_ms": summary_ms(delivery),
        "frontend_cpu_fraction": cpu,
        # context: the browser's main thread busy fraction, and the machine's load (other work slows the browser)
        "browser_main_thread_busy_fraction": main_thread,
        "machine_load_average_1min": (load0 + os.getloadavg()[0]) / 2,
    }


def launch_browser(p, profile: Path, **options):
    """Debian's Chromium, headless with the e2e suite's flags, on a profile of its own (a fresh browser)."""
    return p.chromium.launch_persistent_context(
        str(profile), executable_path=str(install_chromium()), headless=True, args=CHROMIUM_ARGS, **options
    )


def fresh_tabs(p, data: Path, url: str, token: str, tabs: int) -> dict:
    """A tab opened with one CPU-bound process beside it (a test run, a CLI synthesis): seconds from opening
    the page until the browser delivered the clicks that log in and take control, each tab a fresh browser."""
    burner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    opened, logged_in, taken = [], [], []
    try:
        for i in range(tabs):
            ctx = launch_browser(p, data / f"fresh-{i}")
            ctx.set_default_timeout(120_000)
            page = ctx.pages[0]
            t0 = time.monotonic()
            page.goto(url)
            page.get_by_role("button", name="Take control", exact=True).wait_for()
            page.locator("[data-testid=link][data-up='1']").wait_for()
            opened.append(time.monotonic() - t0)
            t0 = time.monotonic()
            log_in(page, token)
            logged_in.append(time.monotonic() - t0)
            t0 = time.monotonic()
            page.get_by_role("button", name="Take control", exact=True).click()
            page.locator("[data-testid=lease][data-holder]:not([data-holder=''])").wait_for()
            taken.append(time.monotonic() - t0)
            page.get_by_role("button", name="Release control", exact=True).click()
            page.locator("[data-testid=lease][data-holder='']").wait_for()
            ctx.close()
    finally:
        burner.kill()
    return {"tabs": tabs, "open_s": opened, "log_in_s": logged_in, "take_control_s": taken}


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
    conditions, jobs, fresh = {}, 0, {}
    try:
        with sync_playwright() as p:
            ctx = launch_browser(p, data / "profile", viewport={"width": 1280, "height": 900})
            ctx.set_default_timeout(60_000)
            page = ctx.pages[0]
            page.goto(f"http://127.0.0.1:{uport}")
            page.get_by_role("button", name="Take control", exact=True).wait_for(timeout=60_000)
            page.locator("[data-testid=link][data-up='1']").wait_for(timeout=60_000)
            log_in(page, token)
            page.wait_for_timeout(2_000 if quick else 11_000)  # fill the 10 s window
            load = None
            try:
                for machine, scene in CONDITIONS:
                    if machine == "synthesis" and load is None:
                        load = SynthesisLoad(data / "load-design.json")
                        page.wait_for_timeout(3_000)  # the job is running
                    name = f"{machine}, 3D view {'shown' if scene else 'hidden'}"
                    conditions[name] = measure_condition(ctx, page, api, ui.pid, quick, scene)
                    print(f"  {name}: {json.dumps(conditions[name])}", file=sys.stderr, flush=True)
            finally:
                if load is not None:
                    load.close()
                    jobs = load.jobs
            ctx.close()
            fresh = fresh_tabs(p, data, f"http://127.0.0.1:{uport}", token, 2 if quick else 6)
            print(f"  fresh tabs beside a CPU-bound process: {json.dumps(fresh)}", file=sys.stderr, flush=True)
    except BaseException:  # what the UI and the backend said before it went wrong
        for name, proc in (("UI", ui), ("backend", backend)):
            print(f"--- {name} output (last 60 lines) ---\n{''.join(proc.seen[-60:])}", file=sys.stderr)
        raise
    finally:
        rss = memory.close()
        stop(ui)
        stop(backend)
    default = conditions["quiet, 3D view hidden"]
    loaded = conditions["synthesis, 3D view hidden"]
    result = {
        # the tab as it opens (3D view hidden) on a quiet machine: the figures the README quotes first
        "update_rate": {"rate_hz": default["update_rate_hz"], "browser_fps": default["browser_fps"]},
        "click_to_command_ms": default["click_to_command_ms"],
        "conditions": conditions,
        "fresh_tabs_loaded": fresh,
        "synthesis_jobs_run": jobs,
        "frontend_rss_mb": rss,
        "telemetry_rate_hz": 1000,
        "window_s": 10,
        "viewport": "1280x900",
    }
    result["targets"] = TARGETS
    result["meets"] = {
        "update_rate": min(default["update_rate_hz"], loaded["update_rate_hz"]) >= TARGETS["update_rate_hz_min"],
        "click_latency": max(default["click_to_command_ms"]["p95"], loaded["click_to_command_ms"]["p95"])
        < TARGETS["click_latency_ms_max"],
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


def click_latencies(page, api: str, runs: int) -> tuple[list[float], list[float]]:
    """Click "Take control": ms from the page's click event to the backend granting the lease to the tab (both
    wall clocks of this machine), and ms the browser took to deliver the click (Playwright's click call, input
    through the browser, to its return)."""
    page.evaluate("() => document.addEventListener('click', () => { window.__benchClick = Date.now() / 1000; }, true)")
    name = re.search(r"this tab is (\S+?)\)", page.locator("[data-testid=lease]").inner_text())[1]
    command, delivery = [], []
    with httpx.Client(base_url=api, timeout=5) as client:
        for _ in range(runs):
            if client.get("/api/lease").json().get("holder") == name:  # only the tab has its lease id
                page.get_by_role("button", name="Release control", exact=True).click(timeout=120_000)
            take = page.get_by_role("button", name="Take control", exact=True)
            page.wait_for_function(
                "() => !document.querySelector('[data-testid=lease]')?.dataset.holder", timeout=60_000
            )
            take.wait_for(state="visible")
            page.wait_for_timeout(300)
            t0 = time.monotonic()
            take.click(timeout=120_000)
            delivery.append((time.monotonic() - t0) * 1e3)
            while (info := client.get("/api/lease").json()).get("holder") != name:
                time.sleep(0.02)  # gently: a tight poll would load the two cores the browser and UI need
            granted = info["expires_at"] - info["duration_s"]  # the backend's own clock of the grant
            command.append((granted - page.evaluate("() => window.__benchClick")) * 1e3)
    return command, delivery


def main(quick: bool = False) -> dict:
    res = measure(quick)
    write("ui", res)
    return res


if __name__ == "__main__":
    print(json.dumps(main(quick="--quick" in sys.argv), indent=1))
