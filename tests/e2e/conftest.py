"""Real processes for the real-browser tests: the backend, the UI, Debian's Chromium.

``afm serve --port P --data TMP`` runs the simulated AFM, ``afm ui
--backend ... --port Q`` the operator UI, both as separate processes on
free ports, exactly as an operator starts them; Playwright drives
``/usr/bin/chromium`` (installed by ``ensure_chromium.sh`` when missing,
never by ``playwright install``) with a fresh profile per test.

One backend and one UI serve the tests of a module (starting them takes
seconds); after every test the instrument is retracted and control
released, so each test starts from a retracted tip that nobody controls.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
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
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

from tests.service.conftest import SIM_SPEED, keep_lease_id

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
ARTIFACTS = ROOT / "artifacts"
CHROMIUM = Path("/usr/bin/chromium")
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
#: small: clicks take 0.3-1 s while a software-rendered 3D scene is visible (VISER-NOTES)
VIEWPORT = {"width": 1000, "height": 720}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def clean_env(**extra: str) -> dict[str, str]:
    """The environment without AFM_* settings a developer may have exported."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("AFM_")}
    env.update(extra)
    return env


class Proc:
    """A child process whose output is drained continuously (a full pipe would block it) and kept."""

    def __init__(self, name: str, args: list[str], env: dict[str, str]):
        self.name = name
        self.proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        self.lines: list[str] = []
        self._new: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._drain, daemon=True).start()

    def _drain(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line)
            self._new.put(line)

    def wait_for_line(self, pattern: str, timeout_s: float) -> re.Match:
        deadline = time.monotonic() + timeout_s
        for line in list(self.lines):
            if m := re.search(pattern, line):
                return m
        while True:
            try:
                line = self._new.get(timeout=max(0.05, deadline - time.monotonic()))
            except queue.Empty:
                line = ""
            if m := re.search(pattern, line):
                return m
            if self.proc.poll() is not None and self._new.empty():
                raise AssertionError(f"{self.name} exited with {self.proc.returncode}:\n{self.output()}")
            if time.monotonic() > deadline:
                raise AssertionError(f"{self.name} printed no {pattern!r} in {timeout_s} s:\n{self.output()}")

    def output(self) -> str:
        return "".join(self.lines[-60:])

    def stop(self, timeout_s: float = 20) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()


def _wait_http(url: str, proc: Proc, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        assert proc.proc.poll() is None, f"{proc.name} exited:\n{proc.output()}"
        with contextlib.suppress(httpx.TransportError):
            if httpx.get(url, timeout=2).status_code == 200:
                return
        assert time.monotonic() < deadline, f"{url} did not answer:\n{proc.output()}"
        time.sleep(0.1)


def start_backend(data_dir: Path, port: int, sim: Path | None = None) -> Proc:
    """``afm serve`` with the simulated AFM (its settings ``sim``: e.g. a fault scenario), answering on /api/health."""
    args = [str(BIN / "afm"), "serve", "--port", str(port), "--data", str(data_dir), "--sim-speed", f"{SIM_SPEED:g}"]
    proc = Proc("afm serve", args + (["--sim", str(sim)] if sim is not None else []), clean_env())
    proc.wait_for_line(r"afm serve: http://", 60)
    _wait_http(f"http://127.0.0.1:{port}/api/health", proc, 60)
    return proc


def start_ui(backend_url: str, token_file: Path, attempts: int = 3) -> tuple[Proc, str]:
    """``afm ui`` on a free port; another port if someone took it in between (the UI refuses a busy one)."""
    for _ in range(attempts):
        port = free_port()
        args = [str(BIN / "afm"), "ui", "--backend", backend_url, "--port", str(port), "--token-file", str(token_file)]
        proc = Proc("afm ui", args, clean_env())
        try:
            proc.wait_for_line(r"afm-ui: http://", 60)
        except AssertionError:
            if "already in use" in proc.output():
                continue
            raise
        url = f"http://127.0.0.1:{port}"
        _wait_http(url, proc, 30)
        return proc, url
    raise AssertionError("no free port for the UI")


@dataclass
class Stack:
    """A running backend and UI."""

    data_dir: Path
    backend_port: int
    backend: Proc
    ui: Proc
    ui_url: str

    @property
    def backend_url(self) -> str:
        return f"http://127.0.0.1:{self.backend_port}"

    @property
    def token(self) -> str:
        return (self.data_dir / "operator-token").read_text().strip()

    def api(self, name: str = "e2e-harness") -> httpx.Client:
        headers = {"X-AFM-Client": name, "Authorization": f"Bearer {self.token}"}
        client = httpx.Client(base_url=self.backend_url, headers=headers, timeout=30)
        client.event_hooks["response"].append(lambda r: keep_lease_id(client, r))
        return client

    def loop(self) -> dict:
        return httpx.get(f"{self.backend_url}/api/loop", timeout=10).json()

    def wait_mode(self, *modes: str, timeout_s: float = 120) -> dict:
        deadline = time.monotonic() + timeout_s
        while (st := self.loop())["mode"] not in modes:
            assert time.monotonic() < deadline, f"loop still {st['mode']} after {timeout_s} s (wanted {modes})"
            time.sleep(0.2)
        return st

    def restart_backend(self) -> None:
        self.backend = start_backend(self.data_dir, self.backend_port)

    def restart_ui(self, timeout_s: float = 30) -> None:
        """A new ``afm ui`` on the port of the last one (stopped or killed), so that open pages find it again.

        The port can be briefly busy after a kill: the UI refuses a busy port,
        so it is tried again until ``timeout_s``.
        """
        port = int(self.ui_url.rsplit(":", 1)[1])
        token_file = str(self.data_dir / "operator-token")
        args = [str(BIN / "afm"), "ui", "--backend", self.backend_url, "--port", str(port), "--token-file", token_file]
        deadline = time.monotonic() + timeout_s
        while True:
            proc = Proc("afm ui", args, clean_env())
            try:
                proc.wait_for_line(r"afm-ui: http://", 60)
                break
            except AssertionError:
                if "already in use" not in proc.output() or time.monotonic() > deadline:
                    raise
                proc.stop()
                time.sleep(0.5)
        _wait_http(self.ui_url, proc, 30)
        self.ui = proc

    def make_safe(self) -> None:
        """Retract, wait until retracted, release control whoever holds it (between tests)."""
        if self.backend.proc.poll() is not None:
            self.restart_backend()
        with self.api() as c:
            c.post("/api/loop/retract", json={"reason": "e2e: between tests"})
            self.wait_mode("retracted", "fault", timeout_s=60)
            holder = c.get("/api/lease").json().get("holder")
            if holder:
                c.delete("/api/lease", headers={"X-AFM-Client": holder})
                # a tab's lease is bound to that tab's lease id: the UI releases it when the tab closes
                # (the browser closed before this runs), or it lapses 30 s after its last renewal
                deadline = time.monotonic() + 45
                while holder := c.get("/api/lease").json().get("holder"):
                    assert time.monotonic() < deadline, f"control still held by {holder} between tests"
                    time.sleep(0.2)


def install_chromium() -> Path:
    """Debian's Chromium, installed once per machine (a lock: xdist workers start together)."""
    if not CHROMIUM.exists():
        with open("/tmp/afm-e2e-chromium.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            if not CHROMIUM.exists():
                subprocess.run(["bash", str(Path(__file__).with_name("ensure_chromium.sh"))], check=True, timeout=1200)
    assert CHROMIUM.exists(), "ensure_chromium.sh did not install /usr/bin/chromium"
    return CHROMIUM


@pytest.fixture(scope="session")
def chromium() -> Path:
    return install_chromium()


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    data_dir = tmp_path_factory.mktemp("afm-data")
    port = free_port()
    backend = start_backend(data_dir, port)
    try:
        ui, url = start_ui(f"http://127.0.0.1:{port}", data_dir / "operator-token")
    except BaseException:
        backend.stop()
        raise
    s = Stack(data_dir, port, backend, ui, url)
    try:
        yield s
    finally:
        s.ui.stop()
        s.backend.stop()


@pytest.hookimpl(wrapper=True, tryfirst=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo):
    """Keep each phase's report on the item, so fixtures can tell a failed test at teardown."""
    report = yield
    setattr(item, f"report_{report.when}", report)
    return report


def _failed(request: pytest.FixtureRequest) -> bool:
    report = getattr(request.node, "report_call", None)
    return report is not None and report.failed


@pytest.fixture
def safe_stack(stack: Stack, request: pytest.FixtureRequest) -> Iterator[Stack]:
    """The stack, left retracted and with control free after the test; a failure shows the loop's state."""
    yield stack
    if _failed(request):
        with contextlib.suppress(Exception):
            print(f"--- loop state at the failure ---\n{json.dumps(stack.loop(), indent=1)}")
        print(f"--- backend output ---\n{stack.backend.output()}\n--- UI output ---\n{stack.ui.output()}")
    stack.make_safe()


@pytest.fixture(scope="session")
def playwright_driver(chromium: Path):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        yield p


@contextlib.contextmanager
def _chromium_context(driver, chromium: Path, profile: Path, request: pytest.FixtureRequest, label: str):
    context = driver.chromium.launch_persistent_context(
        str(profile),
        executable_path=str(chromium),
        headless=True,
        args=CHROMIUM_ARGS,
        viewport=VIEWPORT,
        accept_downloads=True,
    )
    # an action (a click) waits for the page to take it: a loaded machine's software-rendered page has taken over
    # 30 s to (the click on "Show 3D view", with the suite and two more test runs on two cores)
    context.set_default_timeout(120_000)
    try:
        yield context
        if _failed(request):  # what the operator saw when it went wrong
            (ARTIFACTS / "failures").mkdir(parents=True, exist_ok=True)
            for i, page in enumerate(context.pages):
                with contextlib.suppress(Exception):
                    page.screenshot(path=str(ARTIFACTS / "failures" / f"{request.node.name}-{label}{i}.png"))
    finally:
        context.close()


@pytest.fixture
def browser(playwright_driver, chromium: Path, tmp_path: Path, request: pytest.FixtureRequest):
    """A fresh Chromium profile (its own --user-data-dir); pages of it are tabs of one browser."""
    with _chromium_context(playwright_driver, chromium, tmp_path / "profile", request, "tab") as context:
        yield context


@pytest.fixture
def other_browser(playwright_driver, chromium: Path, tmp_path: Path, request: pytest.FixtureRequest):
    """A second Chromium (its own process and profile): another operator's PC.

    Two live pages of one headless browser share its compositor, which draws
    in software here: on a loaded 2-core machine one page then stalls for
    seconds (a notification came and went unseen). Tests whose second tab
    need not be the same browser's use this one.
    """
    with _chromium_context(playwright_driver, chromium, tmp_path / "profile-2", request, "other") as context:
        yield context
