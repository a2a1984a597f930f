"""``afm-ui`` (also ``python -m afm_ui`` and the backend's ``afm ui``): serve the operator UI.

Whoever opens the page is a viewer: live status and plots, the sweeps and
their CSV, the designs, and Retract (it needs no login). To operate (take
control, land, selector, setpoint, sweeps, design jobs) a tab logs in: type
the operator token (``AFM_OPERATOR_TOKEN``, or the backend's file
``DATA_DIR/operator-token``) into "Operator token" and press "Log in"; the
token is kept for that tab only, in the UI process. "Log out" ends it.

``--login-link`` prints a one-time link (``http://127.0.0.1:PORT/?login=...``)
that logs in the first tab opening it, then is spent; for it the UI reads
the token: ``--token-file``, else ``AFM_OPERATOR_TOKEN``, else
``DATA_DIR/operator-token`` (DATA_DIR as the backend finds it:
``$AFM_DATA_DIR``, else ``$XDG_DATA_HOME/afm``, else ``~/.local/share/afm``).
``afm dashboard`` passes it. Without ``--login-link`` the UI holds no token.

The page answers only to its own names (``Host``: loopback names, ``--host``,
and each ``--allowed-host``; 421 otherwise), its WebSocket only to pages of
those names (``Origin``; 403 otherwise), and no other site may frame it.

Exit status: 0 stopped normally (Ctrl-C, SIGTERM); 2 bad input (the
message names the problem).
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import sys
from collections.abc import Mapping
from pathlib import Path
from urllib.parse import urlsplit

from afm_shared.paths import operator_token_file
from afm_shared.schemas.loop import TELEMETRY_RATE_MAX_HZ, TELEMETRY_RATE_MIN_HZ

from .app import UIConfig, UIError, serve_ui

EXIT_OK, EXIT_BAD_INPUT = 0, 2


def resolve_token(env: Mapping[str, str], token_file: Path | None) -> tuple[str | None, str]:
    """The operator token and where it came from (for the start-up line, never the token itself).

    Raises
    ------
    UIError
        ``token_file`` was given but cannot be read or is empty.
    """
    if token_file is not None:
        try:
            token = token_file.read_text().strip()
        except OSError as exc:
            raise UIError(f"cannot read the token file {token_file}: {exc.strerror or exc}") from None
        if not token:
            raise UIError(f"the token file {token_file} is empty")
        return token, f"the file {token_file}"
    if env.get("AFM_OPERATOR_TOKEN"):
        return env["AFM_OPERATOR_TOKEN"].strip(), "AFM_OPERATOR_TOKEN"
    path = operator_token_file(env)
    try:
        token = path.read_text().strip()
    except OSError:
        token = ""
    if token:
        return token, f"the file {path}"
    return None, f"none (no --token-file, no AFM_OPERATOR_TOKEN, no {path}): watching only"


def _port(text: str) -> int:
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer in 1..65535, got {text!r}") from None
    if not 1 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"must be in 1..65535, got {port}")
    return port


def _url(text: str) -> str:
    parts = urlsplit(text)
    if parts.scheme not in ("http", "https") or not parts.netloc:
        raise argparse.ArgumentTypeError(f"must be an http:// or https:// URL, got {text!r}")
    return text.rstrip("/")


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be positive, got {text!r}")
    return value


def _telemetry_rate(text: str) -> float:
    """A rate the backend's telemetry serves (it refuses any other with a 422, and the UI would retry for ever)."""
    value = _positive(text)
    if not TELEMETRY_RATE_MIN_HZ <= value <= TELEMETRY_RATE_MAX_HZ:
        raise argparse.ArgumentTypeError(
            f"must be from {TELEMETRY_RATE_MIN_HZ:g} to {TELEMETRY_RATE_MAX_HZ:g} samples per second, got {text!r}"
        )
    return value


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # exit 2 like the backend's CLI, without a traceback
        self.print_usage(sys.stderr)
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(EXIT_BAD_INPUT)


def build_parser(prog: str = "afm-ui") -> argparse.ArgumentParser:
    p = _Parser(prog=prog, description="Operator UI of the AFM in the browser (viser).")
    p.add_argument(
        "--backend",
        type=_url,
        default=os.environ.get("AFM_BACKEND_URL", "http://127.0.0.1:8000"),
        help="URL of the control service, afm serve (default $AFM_BACKEND_URL or http://127.0.0.1:8000)",
    )
    p.add_argument("--host", default="127.0.0.1", help="address the UI listens on (default 127.0.0.1: this machine)")
    p.add_argument("--port", type=_port, default=8080, help="port of the UI (default 8080)")
    p.add_argument(
        "--token-file", type=Path, metavar="FILE", help="file holding the operator token (read for --login-link only)"
    )
    p.add_argument(
        "--login-link",
        action="store_true",
        help="print a one-time link that logs in the first tab opening it (reads the operator token)",
    )
    p.add_argument(
        "--allowed-host",
        action="append",
        default=[],
        metavar="NAME[:PORT]",
        help="another name browsers use for this UI (a DNS name, a proxy); repeatable. "
        "Loopback names and --host are always allowed",
    )
    p.add_argument(
        "--rate", type=_telemetry_rate, default=1000.0, metavar="HZ", help="telemetry samples per second (default 1000)"
    )
    p.add_argument("--window", type=_positive, default=10.0, metavar="S", help="rolling plot window (default 10 s)")
    p.add_argument("--log-level", default="warning", choices=("debug", "info", "warning", "error"))
    return p


def main(argv: list[str] | None = None, prog: str = "afm-ui") -> int:
    args = build_parser(prog).parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        token = None
        if args.login_link:
            token, source = resolve_token(os.environ, args.token_file)
            if token is None:
                raise UIError(f"--login-link needs the operator token; found {source.split(' (')[0]}")
        config = UIConfig(
            backend_url=args.backend,
            host=args.host,
            port=args.port,
            token=token,
            login_links=args.login_link,
            allowed_hosts=tuple(args.allowed_host),
            telemetry_rate_hz=args.rate,
            window_s=args.window,
        )

        def announce(link: str | None) -> None:
            shown = f"[{args.host}]" if ":" in args.host else args.host
            print(f"{prog}: http://{shown}:{args.port} (backend {args.backend})", flush=True)
            print("viewers watch; to operate, a tab logs in with the operator token", flush=True)
            if link is not None:
                print(f"one-time login link (operator token from {source}): {link}", flush=True)
            if args.host in ("0.0.0.0", "::"):
                print("note: the UI listens on every network interface; only logged-in tabs operate")

        asyncio.run(serve_ui(config, on_ready=announce))
    except UIError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        return EXIT_OK
    return EXIT_OK
