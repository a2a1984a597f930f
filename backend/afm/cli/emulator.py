"""``afm target-emulator``: the simulated AFM behind the ``afm-target/1`` TCP protocol, as its own process."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path


def _port(text: str) -> int:
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer in 0..65535, got {text!r}") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"must be in 0..65535, got {port}")
    return port


def register(sub) -> None:
    p = sub.add_parser(
        "target-emulator",
        help="serve the simulated AFM over the afm-target/1 TCP protocol (stands in for the real-time board)",
        description="A separate process that implements the hardware-target protocol (docs/target-protocol.md) on "
        "the simulator: run 'afm serve --target tcp://HOST:PORT' against it. One backend at a time; the tip is held "
        "retracted until a backend uploads its controllers, and retracted by the link watchdog when the backend goes "
        "silent.",
    )
    p.add_argument("--port", type=_port, required=True, help="TCP port to listen on (0 picks a free one)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine only)")
    p.add_argument("--sim", type=Path, metavar="FILE", help="simulation settings, afm-sim/1 (default: every effect on)")
    p.add_argument(
        "--actuator",
        type=Path,
        metavar="FILE",
        help="the emulated stage, afm-actuator/1, hidden from the backend (overrides the settings' actuator_file; "
        "default: the uploaded design's nominal model)",
    )
    p.add_argument(
        "--sim-speed",
        type=float,
        default=1.0,
        metavar="X",
        help="pace of the emulated instrument, simulated seconds per second (default 1: real time; at most 10)",
    )
    p.add_argument("--quiet", action="store_true", help="only warnings on stderr")
    p.set_defaults(run=run_emulator_cmd)


def run_emulator_cmd(args) -> int:
    # options first (a bad --sim file is exit 2 before anything heavy is imported)
    from afm.service.settings import check_sim_speed
    from afm.simulation.config import load_sim_config

    config = load_sim_config(args.sim)
    speed = check_sim_speed(args.sim_speed)
    if args.actuator is not None:
        from afm.model.actuator import load_actuator

        load_actuator(args.actuator)  # a bad file is exit 2 here, its problem named
        config = config.model_copy(update={"actuator_file": str(args.actuator)})
    from afm.targets.emulator import run_emulator
    from afm.targets.wire import PROTOCOL_VERSION

    logging.basicConfig(
        level=logging.WARNING if args.quiet else logging.INFO,
        format="afm target-emulator: %(levelname)s %(message)s",
        stream=sys.stderr,
    )

    def ready(host: str, port: int) -> None:
        shown = f"[{host}]" if ":" in host else host
        print(
            f"afm target-emulator: listening on tcp://{shown}:{port} ({PROTOCOL_VERSION}, "
            f"{config.sample_rate_hz:g} Hz{'' if speed == 1 else f', {speed:g}x real time'})",
            flush=True,
        )
        if host in ("0.0.0.0", "::"):
            print("WARNING: listening on every network interface: anyone who can connect commands the instrument")

    run_emulator(args.host, args.port, config, on_ready=ready, speed=speed)
    return 0
