"""``afm dashboard``: the whole product on one machine: the service on the simulated AFM and the UI.

Two processes, as in production (the UI never shares the service's
process): ``afm serve --loop-process`` first (the simulated instrument in a
process of its own, its child: its loop out of reach of the service's
clients), then, once it answers, the UI pointed at it.
The UI reads the service's operator token only to print a one-time login
link: the first browser tab opening it is logged in as operator, and the
link is then spent. Every other tab watches until it logs in with the
operator token (``DATA_DIR/operator-token``). Ctrl-C (or SIGTERM) stops
both; if one of them ends, the other is stopped too.
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from afm.children import start_child
from afm.cli.serve import _port
from afm.errors import AFMError


def register(sub) -> None:
    p = sub.add_parser("dashboard", help="run the service (simulated AFM) and the browser UI together")
    p.add_argument("--port", type=_port, default=8000, help="port of the service (default 8000)")
    p.add_argument("--ui-port", type=_port, default=8080, help="port of the UI (default 8080)")
    p.add_argument("--data", type=Path, metavar="DIR", help="data folder (default $AFM_DATA_DIR or ~/.local/share/afm)")
    p.add_argument(
        "--loop-in-service",
        action="store_true",
        help="run the simulated instrument inside the service's process (default: a process of its own)",
    )
    p.set_defaults(run=run_dashboard_cmd)


def _wait_url(proc: subprocess.Popen, pattern: str, timeout_s: float, echo_match: bool = True) -> str:
    """The first match of ``pattern`` in the child's output, echoing the lines read (the match's too, if asked)."""
    deadline = time.monotonic() + timeout_s
    for line in proc.stdout:
        m = re.search(pattern, line)
        if m is None or echo_match:
            sys.stdout.write(line)
        if m:
            return m[1]
        if time.monotonic() > deadline:
            break
    raise AFMError(f"the child process did not start (exit status {proc.poll()})")


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def run_dashboard_cmd(args) -> int:
    from afm.service.settings import Settings

    data = Settings.from_env(port=args.port, data_dir=args.data).data_dir
    where = [] if args.loop_in_service else ["--loop-process"]
    serve = start_child(
        [sys.executable, "-m", "afm.cli", "serve", "--port", str(args.port), "--data", str(data), *where],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    procs = [serve]
    try:
        url = _wait_url(serve, r"afm serve: (http://\S+)", 60)
        ui = start_child(
            [
                sys.executable,
                "-m",
                "afm_ui",
                "--backend",
                url,
                "--port",
                str(args.ui_port),
                "--token-file",
                str(data / "operator-token"),
                "--login-link",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        procs.append(ui)
        ui_url = _wait_url(ui, r"(http://\S+:\d+)", 60)
        # not echoed: the banner below gives it, once (it was printed twice)
        link = _wait_url(ui, r"one-time login link .*: (http://\S+)", 30, echo_match=False)
        print(
            f"\nAFM dashboard ready (service {url}, UI {ui_url}). Ctrl-C stops both.\n"
            f"Open this one-time link to operate (it logs in the first tab that opens it, then is spent):\n"
            f"    {link}\n"
            f"Other tabs watch until they log in with the operator token ({data / 'operator-token'}).",
            flush=True,
        )
        for p in procs:  # keep forwarding their output: a full pipe would block them
            threading.Thread(target=lambda p=p: [sys.stdout.write(line) for line in p.stdout], daemon=True).start()
        signal.signal(signal.SIGTERM, _interrupt)
        while all(p.poll() is None for p in procs):
            time.sleep(0.5)
        return next(p.returncode for p in procs if p.poll() is not None) or 0
    except KeyboardInterrupt:
        return 0
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
