"""``afm serve``: run the control service (REST API) with uvicorn."""

from __future__ import annotations

import argparse
import socket
from pathlib import Path

from afm.errors import AFMError


def _port(text: str) -> int:
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer in 0..65535, got {text!r}") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"must be in 0..65535, got {port}")
    return port


def _target(text: str) -> str:
    from afm.service.settings import SettingsError, parse_target

    try:
        parse_target(text)
    except SettingsError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def register(sub) -> None:
    p = sub.add_parser("serve", help="run the control service (REST API, design jobs, live loop)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=_port, default=8000, help="TCP port (default 8000; 0 picks a free one)")
    p.add_argument(
        "--target", type=_target, default="sim", help="'sim' (simulated instrument, default) or tcp://HOST:PORT"
    )
    p.add_argument(
        "--sim",
        type=Path,
        metavar="FILE",
        help="settings of the simulated instrument, afm-sim/1 (e.g. a fault scenario); default: every effect on",
    )
    p.add_argument(
        "--sim-speed",
        type=float,
        metavar="X",
        help="pace of the simulated instrument, simulated seconds per second (default 1: real time; at most 10)",
    )
    p.add_argument(
        "--loop-process",
        action="store_true",
        help="run the simulated instrument in a process of its own (its loop out of reach of the service's load)",
    )
    p.add_argument(
        "--data",
        type=Path,
        metavar="DIR",
        help="data folder: database and operator token (default $AFM_DATA_DIR or ~/.local/share/afm)",
    )
    p.add_argument(
        "--lease-s",
        type=float,
        metavar="S",
        help="how long operator control lasts without a command from its holder (default 30 s, at most 3600)",
    )
    p.add_argument(
        "--design-workers",
        type=int,
        metavar="N",
        help="processes a design job uses to score its candidates (2 or more: c2 synthesised beside c1), "
        "at the job's low priority "
        "(default: the cores the service may use but one, left to the live loop; at least 1)",
    )
    p.add_argument(
        "--allowed-host",
        action="append",
        metavar="NAME",
        help="a Host name clients use to reach the service, on top of this machine's loopback names and --host "
        "(repeatable; also AFM_ALLOWED_HOSTS, comma-separated; '*' accepts any: no DNS-rebinding protection)",
    )
    p.set_defaults(run=run_serve_cmd)


def _listen(host: str, port: int) -> socket.socket:
    """Bind the listening socket ourselves: a busy port is then a clear error, and port 0 a known one."""
    try:
        family, kind, proto, _, addr = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
        sock = socket.socket(family, kind, proto)
    except OSError as exc:
        raise AFMError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(addr)
    except OSError as exc:
        sock.close()
        raise AFMError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
    return sock


def run_serve_cmd(args) -> int:
    from afm.service.settings import Settings

    settings = Settings.from_env(
        host=args.host,
        port=args.port,
        target=args.target,
        data_dir=args.data,
        sim_file=args.sim,
        sim_speed=args.sim_speed,
        loop_process=args.loop_process,
        lease_s=args.lease_s,
        design_workers=args.design_workers,
        allowed_hosts=tuple(args.allowed_host) if args.allowed_host else None,
    )
    if settings.sim_file is not None:  # a bad file is exit 2 before anything is bound or imported
        from afm.simulation.config import load_sim_config

        load_sim_config(settings.sim_file)
    sock = _listen(settings.host, settings.port)
    # the web stack and the design code take seconds to import: only once the options are known good
    import uvicorn

    from afm.service.app import create_app

    try:
        app = create_app(settings, live_loop=True)
    except BaseException:
        sock.close()
        raise
    host, port = sock.getsockname()[:2]
    shown = f"[{host}]" if ":" in host else host
    print(f"afm serve: http://{shown}:{port} (API docs at /docs)", flush=True)
    sim = f" (simulation settings {settings.sim_file})" if settings.sim_file is not None else ""
    if settings.loop_process:
        sim += f", its loop in a process of its own at {app.state.target.address}"
    print(f"target {settings.target}{sim}; data in {settings.data_dir}", flush=True)
    print(f"operator token: {app.state.token_source}", flush=True)
    if host in ("0.0.0.0", "::"):
        print("WARNING: listening on every network interface: anyone with the token can command the instrument")
    # no per-message deflate (2-4x the CPU for telemetry, VISER-NOTES); small client messages only
    config = uvicorn.Config(
        app, ws_per_message_deflate=False, ws_max_size=65536, log_level="info", timeout_graceful_shutdown=5
    )
    server = uvicorn.Server(config)
    server.run(sockets=[sock])
    return 0 if server.started else 1
