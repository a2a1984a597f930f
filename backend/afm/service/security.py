"""Who may command the instrument: the operator token and the control lease.

Two checks guard every control request. The bearer token proves the caller
is an operator at all (one token per installation). The lease makes sure
only one operator client commands the tip at a time: two people clicking
"land" and "retract" from two browsers is how a tip gets crashed. A client
names itself with the ``X-AFM-Client`` header; the lease is granted to that
name together with a secret lease id, renewed by each control request that
carries both, and lapses after ``duration_s`` of silence or when released.

The name is public (``GET /api/lease`` shows it, so that operators know who
is in control); the lease id is not. Binding the lease to the name alone let
anyone with the token take over a running operation by sending the
holder's name.
"""

from __future__ import annotations

import hmac
import logging
import os
import re
import secrets
import stat
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

from afm.errors import AFMError
from afm.service.settings import Settings, SettingsError, check_token_text
from afm_shared.schemas import LeaseInfo

#: a URL query parameter whose name says it holds a credential (token, access_token, api_key, key, password...)
_SECRET_PARAM = re.compile(
    r"(?i)(?<=[?&;])([^=&;\s\"']*(?:token|key|secret|passw(?:or)?d|auth(?:orization)?|lease)[^=&;\s\"']*=)[^&;\s\"']*"
)
#: an Authorization header value or a bearer token written out
_SECRET_HEADER = re.compile(r"(?i)\b(authorization\s*[:=]\s*|bearer\s+)[^\s\"',;]+(?:\s+[^\s\"',;]+)?")
SCRUBBED = "***"
#: the loggers that write request lines (uvicorn's access log; its error log names WebSocket paths)
SCRUBBED_LOGGERS = ("uvicorn.access", "uvicorn.error")


def scrub_credentials(text: str) -> str:
    """``text`` with the values of credential query parameters and of Authorization headers replaced by ***."""
    text = _SECRET_PARAM.sub(lambda m: m[1] + SCRUBBED, text)
    return _SECRET_HEADER.sub(lambda m: m[1] + SCRUBBED, text)


class CredentialScrubber(logging.Filter):
    """A logging filter that removes credentials from a record's message and arguments (never drops it)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.msg, str):
            record.msg = scrub_credentials(record.msg)
        if isinstance(record.args, tuple):
            record.args = tuple(scrub_credentials(a) if isinstance(a, str) else a for a in record.args)
        elif isinstance(record.args, dict):
            record.args = {k: scrub_credentials(v) if isinstance(v, str) else v for k, v in record.args.items()}
        return True


def install_log_scrubber() -> None:
    """Put a :class:`CredentialScrubber` on uvicorn's loggers (idempotent; survives uvicorn's logging config).

    A token sent as ``?token=...`` is refused, but without this it would be
    written in clear to the access log of every request line.
    """
    for name in SCRUBBED_LOGGERS:
        logger = logging.getLogger(name)
        if not any(isinstance(f, CredentialScrubber) for f in logger.filters):
            logger.addFilter(CredentialScrubber())


def tokens_match(given: str, expected: str) -> bool:
    """Constant-time comparison (a plain ``==`` leaks the matching prefix length through timing)."""
    return hmac.compare_digest(given.encode(), expected.encode())


def prepare_data_folder(path: Path) -> None:
    """Create the data folder (mode 0700) if missing, and check that it is this user's, private and writable.

    Raises
    ------
    SettingsError
        It cannot be created, others could have prepared it (:func:`check_data_folder`), or it is read-only.
    """
    try:
        path.mkdir(parents=True, exist_ok=True, mode=0o700)
    except OSError as exc:
        raise SettingsError(f"cannot use the data folder {path}: {exc.strerror}") from None
    check_data_folder(path)
    if not os.access(path, os.W_OK | os.X_OK):
        raise SettingsError(
            f"the data folder {path} is read-only: the service writes its database and audit log there; "
            "make it writable by this user (or remount its filesystem read-write), or use another folder (--data)"
        )


def check_data_folder(path: Path) -> None:
    """Refuse a data folder someone else could have prepared: it holds the token and the audit log.

    The folder must be a directory of the user running the service that no
    other user can write (no group or world write bit): otherwise another
    account could plant an operator token it knows, or swap the database.

    Raises
    ------
    SettingsError
        The folder is not a directory, belongs to another user, or others can write it (the message says
        how to fix it).
    """
    try:
        st = path.stat()
    except OSError as exc:
        raise SettingsError(f"cannot use the data folder {path}: {exc.strerror}") from None
    if not stat.S_ISDIR(st.st_mode):
        raise SettingsError(f"the data folder {path} is not a directory")
    me = os.geteuid()
    if st.st_uid != me:
        raise SettingsError(
            f"the data folder {path} belongs to user id {st.st_uid}, not to the user running the service "
            f"({me}): its token and database may not be yours; use a folder of your own (--data) or "
            f"take it over: chown {me} {path} && chmod 700 {path}"
        )
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o022:
        who = " and ".join(w for w, bit in (("its group", 0o020), ("every user", 0o002)) if mode & bit)
        raise SettingsError(
            f"the data folder {path} can be written by {who} (mode {mode:04o}): another account could plant "
            f"an operator token or alter the database; make it private: chmod 700 {path} "
            "(and check that its operator-token is yours, or delete it for a new one)"
        )


def load_or_create_token(path: Path) -> str:
    """The token stored in ``path``; a new random one (mode 0600) if the file does not exist.

    An existing file readable by others is tightened to 0600 rather than
    refused: the token is still secret from now on, and refusing would
    leave the operator without a service. A symbolic link, a special file or
    a file of another user is refused: chmod-ing or reading through a link
    acts on a file someone else chose.

    Raises
    ------
    SettingsError
        The file cannot be read or written, is not a regular file of this user, or holds an unusable token.
    """
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    except FileExistsError:
        return _read_token(path)
    except OSError as exc:
        raise SettingsError(f"cannot create the operator token file {path}: {exc.strerror}") from None
    token = secrets.token_urlsafe(32)
    with os.fdopen(fd, "w") as f:
        os.fchmod(f.fileno(), 0o600)  # exactly 0600: a strict umask may have removed the owner's bits too
        f.write(token + "\n")
    return token


def _read_token(path: Path) -> str:
    try:
        if stat.S_ISLNK(os.lstat(path).st_mode):
            raise SettingsError(
                f"the operator token file {path} is a symbolic link: refused (it could point to a file chosen by "
                f"someone else); remove it (rm {path}) and the service writes a new token, or put the token itself "
                "in the file or in AFM_OPERATOR_TOKEN"
            )
        # O_NOFOLLOW: a link swapped in after the check is refused too; O_NONBLOCK: a FIFO cannot hang the start
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    except SettingsError:
        raise
    except OSError as exc:
        raise SettingsError(f"cannot read the operator token file {path}: {exc.strerror}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise SettingsError(f"the operator token file {path} is not a regular file: remove it")
        if st.st_uid != os.geteuid():
            raise SettingsError(
                f"the operator token file {path} belongs to user id {st.st_uid}, not to the user running the "
                f"service ({os.geteuid()}): someone else may know it; remove it (rm {path}) for a new one"
            )
        if stat.S_IMODE(st.st_mode) != 0o600:
            os.fchmod(fd, 0o600)  # on the file opened, never through a path
        text = os.read(fd, 4096).decode("utf-8", errors="replace").strip()
    except OSError as exc:
        raise SettingsError(f"cannot read the operator token file {path}: {exc.strerror}") from None
    finally:
        os.close(fd)
    return check_token_text(text, f"the token in {path}")


def resolve_operator_token(settings: Settings) -> tuple[str, str]:
    """The operator token and where it came from (for the start-up message, never the token itself)."""
    if settings.operator_token is not None:
        return settings.operator_token, "the AFM_OPERATOR_TOKEN setting"
    return load_or_create_token(settings.token_file), f"the file {settings.token_file}"


class LeaseConflict(AFMError):
    """Control is held by another client (the service answers 409)."""

    def __init__(self, holder: str, expires_at: float, remaining_s: float, *, same_name: bool = False):
        when = datetime.fromtimestamp(expires_at, UTC).isoformat(timespec="seconds").replace("+00:00", "Z")
        why = (
            "; this request does not carry that lease's id (the X-AFM-Lease header of the response that granted it)"
            if same_name
            else ""
        )
        super().__init__(
            f"control is held by {holder!r} until {when} ({remaining_s:.0f} s left){why}; "
            "it is released when that client sends DELETE /api/lease or stops sending control requests"
        )
        self.holder, self.expires_at = holder, expires_at


@dataclass(frozen=True)
class _Grant:
    holder: str
    lease_id: str  # the holder's secret: a request must carry it to renew or release
    deadline: float  # on the monotonic clock: immune to wall-clock jumps

    def held_by(self, client: str, lease_id: str | None) -> bool:
        return client == self.holder and lease_id is not None and tokens_match(lease_id, self.lease_id)


class Lease:
    """Exclusive operator control, held by one client name at a time.

    Parameters
    ----------
    duration_s : float
        Length of the lease granted (or renewed) by each :meth:`acquire`.
    clock : callable, optional
        Monotonic clock in seconds (tests pass a fake one).
    """

    def __init__(self, duration_s: float, clock: Callable[[], float] = time.monotonic):
        self.duration_s = float(duration_s)
        self._clock = clock
        self._grant: _Grant | None = None
        self._lock = threading.Lock()  # control requests arrive on several server threads

    def acquire(self, client: str, lease_id: str | None = None) -> tuple[LeaseInfo, bool, str]:
        """Grant the lease to ``client``, or renew it if ``lease_id`` is the current one.

        Returns
        -------
        info : LeaseInfo
        new : bool
            True if a new lease was granted (nobody held one).
        lease_id : str
            The secret the holder sends with its next control requests.

        Raises
        ------
        LeaseConflict
            An unexpired lease is held by another client, or by this name
            but with another id.
        """
        with self._lock:
            now = self._clock()
            g = self._current(now)
            if g is not None and not g.held_by(client, lease_id):
                raise self._conflict(g, now, client)
            secret = g.lease_id if g is not None else secrets.token_urlsafe(24)
            self._grant = _Grant(client, secret, now + self.duration_s)
            return self._info(now), g is None, secret

    def release(self, client: str, lease_id: str | None = None) -> tuple[LeaseInfo, bool]:
        """Give control back; releasing a lease nobody holds is not an error.

        Returns
        -------
        info : LeaseInfo
        released : bool
            True if ``client`` held the lease until this call.

        Raises
        ------
        LeaseConflict
            Someone else holds it (only the holder, with its lease id, can release it).
        """
        with self._lock:
            now = self._clock()
            g = self._current(now)
            if g is not None and not g.held_by(client, lease_id):
                raise self._conflict(g, now, client)
            self._grant = None
            return self._info(now), g is not None

    def _conflict(self, g: _Grant, now: float, client: str) -> LeaseConflict:
        left = g.deadline - now
        return LeaseConflict(g.holder, self._wall(left), left, same_name=client == g.holder)

    def info(self) -> LeaseInfo:
        with self._lock:
            return self._info(self._clock())

    def _current(self, now: float) -> _Grant | None:
        g = self._grant
        return g if g is not None and g.deadline > now else None

    def _info(self, now: float) -> LeaseInfo:
        g = self._current(now)
        if g is None:
            return LeaseInfo(held=False, duration_s=self.duration_s)
        left = g.deadline - now
        return LeaseInfo(
            held=True, holder=g.holder, expires_at=self._wall(left), expires_in_s=left, duration_s=self.duration_s
        )

    @staticmethod
    def _wall(seconds_from_now: float) -> float:
        return time.time() + seconds_from_now
