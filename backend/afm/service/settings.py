"""Settings of one service instance, validated once at start.

Everything comes from the command line (``afm serve``) or the environment
(:meth:`Settings.from_env`); nothing is read later, so a running service
never changes behaviour because its environment did.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from afm.children import MAX_WORKERS, usable_cores
from afm.errors import AFMError
from afm_shared.paths import OPERATOR_TOKEN_FILE, default_data_dir


class SettingsError(AFMError):
    """A setting with a value the service cannot use (the message names it)."""


@dataclass(frozen=True)
class TargetSpec:
    """Where the live loop runs: the simulator, or a hardware target over TCP."""

    kind: Literal["sim", "tcp"]
    host: str | None = None
    port: int | None = None

    @property
    def address(self) -> str | None:
        """``HOST:PORT`` of a TCP target (None for the simulator)."""
        if self.kind != "tcp":
            return None
        return f"[{self.host}]:{self.port}" if ":" in str(self.host) else f"{self.host}:{self.port}"


_TCP = re.compile(r"^tcp://(?:\[(?P<ip6>[0-9A-Fa-f:.]+)\]|(?P<host>[A-Za-z0-9.-]+)):(?P<port>[0-9]{1,5})$")


def parse_target(text: str) -> TargetSpec:
    """``"sim"`` or ``"tcp://HOST:PORT"`` (IPv6 as ``tcp://[::1]:PORT``).

    >>> parse_target("tcp://192.0.2.7:5020").address
    '192.0.2.7:5020'

    Raises
    ------
    SettingsError
        Anything else; the message shows the accepted forms.
    """
    if text == "sim":
        return TargetSpec("sim")
    m = _TCP.match(text)
    port = int(m["port"]) if m else 0
    if not m or not 1 <= port <= 65535:
        raise SettingsError(f"target must be 'sim' or 'tcp://HOST:PORT' with PORT in 1..65535, got {text!r}")
    return TargetSpec("tcp", m["ip6"] or m["host"], port)


#: fastest pace of the simulated instrument: at 10 the loop computes 500 000 samples per second, a tenth of
#: one core (README, Benchmarks), and the operator can still follow it
MAX_SIM_SPEED = 10.0


def default_design_workers() -> int:
    """Processes a design job scores with: the cores this process may use but one, left to the live loop (>= 1)."""
    return max(1, usable_cores() - 1)


@dataclass(frozen=True)
class Settings:
    """One service instance.

    Parameters
    ----------
    data_dir : Path
        Folder of the database and the operator-token file (created if missing).
    host, port : str, int
        Where the HTTP API listens; port 0 picks a free port.
    target : str
        ``"sim"`` or ``"tcp://HOST:PORT"`` (see :func:`parse_target`).
    operator_token : str or None
        The bearer token of operator commands. None: use the token file
        ``DATA_DIR/operator-token`` (created, mode 0600, at first start).
    lease_s : float
        How long operator control stays with a client after its last
        control request.
    sim_file : Path or None
        Settings of the simulated instrument (``afm-sim/1``, e.g. with a
        fault scenario); simulated target only. None: every effect on, no
        fault.
    sim_speed : float
        Pace of the simulated instrument: simulated seconds per wall-clock
        second, 1 (real time, the default) to 10; simulated target only.
        The physics, the plans and every record are in simulated time: a
        landing at 4 takes a quarter of the wall time with the same curve.
        For demonstrations and the test suite, not for timing studies.
    loop_process : bool
        Run the simulated instrument in a process of its own
        (``afm target-emulator`` as a child, reached over loopback like a
        board, :mod:`afm.targets.loop_process`): the service's load (many
        telemetry clients) no longer stalls its loop through the GIL.
        Simulated target only.
    allowed_hosts : tuple of str
        Host names (no port) the service answers in the ``Host`` header, on
        top of this machine's loopback names and ``host``
        (``AFM_ALLOWED_HOSTS``, comma-separated; ``*`` accepts any).
        Listening on every interface adds this machine's host name.
    control_body_bytes, upload_body_bytes : int
        Largest body of a control request (land, selector, sweep, ...) and
        of a design specification; larger ones are refused (413) before
        they are read.
    max_sweep_duration_s : float
        Longest sweep a request may ask for (``cycles * 2 pi / omega_rad_s``);
        longer ones are a 422 naming ``omega_rad_s``.
    max_sweep_samples : int
        Most samples a sweep may record (duration times the record rate);
        more are a 422 naming ``record_rate_hz``. The default is
        ``max_sweep_duration_s`` at the default 5 kHz record rate (about 135 MB
        in the store, 230 MB of CSV).
    job_time_limit_s : float
        Wall time a design job may run; then it is stopped and failed
        saying so (the paper preset takes 5-7 s in one process).
    design_workers : int
        Processes scoring a design job's candidates, at the job's low
        priority (with 2 or more, c2 is synthesised in one of them beside
        c1); the design does not depend on their number. Default: the
        cores the service may use but one, which is left to the live loop
        and the service (at least 1: on 2 cores, 1).
    max_jobs_per_client : int
        Design jobs one ``X-AFM-Client`` may have queued or running; more
        are a 429 with ``Retry-After``.
    max_telemetry_clients : int
        Telemetry WebSocket clients served at once; more are refused with
        HTTP 503 before the upgrade. Chosen so that the live loop keeps real
        time with that many clients at 1 kHz: on 2 cores, with each frame
        encoded once per rate (``afm.service.fanout``) and the loop's thread
        at real-time priority, 16 clients cost the loop 0 deadline misses in
        8 s, 32 clients 0-1, 200 clients 2-3 (README, Benchmarks; at normal
        priority 2-6 for 16 and 36-43 for 32).
        The UI process holds one connection, whatever its number of tabs.
    """

    data_dir: Path
    host: str = "127.0.0.1"
    port: int = 8000
    target: str = "sim"
    operator_token: str | None = None
    lease_s: float = 30.0
    sim_file: Path | None = None
    sim_speed: float = 1.0
    loop_process: bool = False
    allowed_hosts: tuple[str, ...] = ()
    control_body_bytes: int = 16 * 1024
    upload_body_bytes: int = 1024 * 1024
    max_sweep_duration_s: float = 600.0
    max_sweep_samples: int = 3_000_000
    job_time_limit_s: float = 600.0
    design_workers: int = field(default_factory=default_design_workers)
    max_jobs_per_client: int = 4
    max_telemetry_clients: int = 16

    def __post_init__(self) -> None:
        object.__setattr__(self, "data_dir", Path(self.data_dir))
        if not isinstance(self.port, int) or not 0 <= self.port <= 65535:
            raise SettingsError(f"port must be an integer in 0..65535, got {self.port!r}")
        if not self.host:
            raise SettingsError("host must not be empty")
        if parse_target(self.target).kind != "sim" and self.sim_file is not None:
            raise SettingsError("simulation settings apply to the simulated target only (target 'sim')")
        if self.sim_file is not None:
            object.__setattr__(self, "sim_file", Path(self.sim_file))
        speed = check_sim_speed(self.sim_speed)
        if parse_target(self.target).kind != "sim" and speed != 1:
            raise SettingsError("sim_speed applies to the simulated target only (target 'sim')")
        if self.loop_process and parse_target(self.target).kind != "sim":
            raise SettingsError("a loop process applies to the simulated target only (target 'sim')")
        if not (isinstance(self.lease_s, (int, float)) and math.isfinite(self.lease_s) and 0 < self.lease_s <= 3600):
            raise SettingsError(f"lease duration must be between 0 and 3600 s, got {self.lease_s!r}")
        if self.operator_token is not None:
            check_token_text(self.operator_token, "the operator token")
        object.__setattr__(self, "allowed_hosts", tuple(h.strip().lower() for h in self.allowed_hosts if h.strip()))
        _check_limits(self)

    @property
    def host_names(self) -> frozenset[str]:
        """The ``Host`` names (no port) this service answers (see ``allowed_hosts``)."""
        names = {"localhost", "127.0.0.1", "[::1]", *self.allowed_hosts}
        if self.host in ("0.0.0.0", "::", ""):
            import socket

            names |= {socket.gethostname().lower(), socket.getfqdn().lower()}
        else:
            names.add(f"[{self.host}]" if ":" in self.host else self.host.lower())
        return frozenset(names)

    @property
    def target_spec(self) -> TargetSpec:
        return parse_target(self.target)

    @property
    def token_file(self) -> Path:
        return self.data_dir / OPERATOR_TOKEN_FILE

    @property
    def database_file(self) -> Path:
        return self.data_dir / "afm.sqlite3"

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None, **overrides) -> Settings:
        """Settings from ``AFM_OPERATOR_TOKEN`` and ``AFM_DATA_DIR``, then ``overrides``.

        Overrides that are None are ignored, so command-line options can be
        passed through as they are.
        """
        env = os.environ if env is None else env
        values: dict = {"data_dir": default_data_dir(env)}
        if env.get("AFM_OPERATOR_TOKEN"):
            values["operator_token"] = env["AFM_OPERATOR_TOKEN"]
        if env.get("AFM_ALLOWED_HOSTS"):
            values["allowed_hosts"] = tuple(env["AFM_ALLOWED_HOSTS"].split(","))
        values.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**values)


#: range of each limit on work: (lowest, highest, must be an integer)
_LIMITS: dict[str, tuple[float, float, bool]] = {
    "control_body_bytes": (1024, 64 * 1024 * 1024, True),
    "upload_body_bytes": (1024, 64 * 1024 * 1024, True),
    "max_sweep_duration_s": (1.0, 86400.0, False),
    "max_sweep_samples": (1000, 100_000_000, True),
    "job_time_limit_s": (1.0, 86400.0, False),
    "design_workers": (1, MAX_WORKERS, True),
    "max_jobs_per_client": (1, 1000, True),
    "max_telemetry_clients": (1, 10000, True),
}


def _check_limits(settings: Settings) -> None:
    for name, (lo, hi, integer) in _LIMITS.items():
        v = getattr(settings, name)
        ok = isinstance(v, int) if integer else isinstance(v, (int, float)) and math.isfinite(v)
        if isinstance(v, bool) or not ok or not lo <= v <= hi:
            kind = "an integer" if integer else "a number"
            bounds = f"{int(lo)} and {int(hi)}" if integer else f"{lo:g} and {hi:g}"
            raise SettingsError(f"{name} must be {kind} between {bounds}, got {v!r}")


def check_sim_speed(speed: object) -> float:
    """The pace of a simulated instrument, simulated seconds per wall-clock second: 1 to :data:`MAX_SIM_SPEED`.

    >>> check_sim_speed(4)
    4.0

    Raises
    ------
    SettingsError
        Anything else (a slower pace than real time is not offered).
    """
    if isinstance(speed, bool) or not isinstance(speed, (int, float)) or not 1 <= speed <= MAX_SIM_SPEED:
        raise SettingsError(
            f"sim_speed (simulated seconds per second) must be a number between 1 and {MAX_SIM_SPEED:g}, got {speed!r}"
        )
    return float(speed)


MIN_TOKEN_LENGTH = 16


def check_token_text(token: str, what: str) -> str:
    """Refuse tokens that are short or contain whitespace (they end up in HTTP headers)."""
    if len(token) < MIN_TOKEN_LENGTH or not token.isprintable() or any(c.isspace() for c in token):
        raise SettingsError(
            f"{what} must be at least {MIN_TOKEN_LENGTH} printable characters without spaces "
            f"(got {len(token)} characters)"
        )
    return token
