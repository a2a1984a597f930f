"""The UI's only way to the backend: REST (httpx) for commands, a WebSocket for telemetry.

Both run on the UI's asyncio loop. Every request of a browser tab carries
that tab's own ``X-AFM-Client`` name, so that the backend's control lease
is held by one tab, not by the UI process as a whole; a control request
carries that tab's own operator token (the tab logged in with it) and lease
id, both kept in the tab's :class:`Session`. A refused or failed
request raises :class:`BackendError` whose message an operator can read
(:func:`afm_ui.display.describe_failure`).
"""

from __future__ import annotations

import asyncio
import json
import logging
import random
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Annotated, Any, Protocol
from urllib.parse import urlsplit, urlunsplit

import httpx
import websockets
from pydantic import Field, TypeAdapter, ValidationError
from websockets.asyncio.client import connect

from afm_shared.schemas import (
    DesignDocument,
    DesignSummary,
    EventMsg,
    HealthResponse,
    IdentificationRequest,
    IdentificationStatus,
    JobResponse,
    LeaseInfo,
    LoopState,
    StateMsg,
    SweepRequest,
    SweepSummary,
    SwitchInfo,
    TelemetryFrame,
    TelemetryHello,
)

from .display import describe_failure
from .state import SampleRows

log = logging.getLogger(__name__)


class BackendError(Exception):
    """A request the backend refused or could not serve; ``str()`` is for the operator.

    ``status`` is the HTTP status, or None when the backend was not reached.
    """

    def __init__(self, message: str, status: int | None = None):
        super().__init__(message)
        self.status = status


LEASE_HEADER = "X-AFM-Lease"


@dataclass
class Session:
    """One browser tab as the backend sees it: its name, its operator token once logged in, its lease id.

    The token and the lease id stay in the UI process: nothing of them goes
    into the page. ``token`` is None until the tab logs in (a viewer);
    ``lease_id`` is the secret the backend bound the control lease to
    (``X-AFM-Lease``), None while the tab holds no lease or the backend sends
    none.
    """

    name: str
    token: str | None = field(default=None, repr=False)
    lease_id: str | None = field(default=None, repr=False)

    @property
    def logged_in(self) -> bool:
        return self.token is not None

    def log_out(self) -> None:
        self.token = None
        self.lease_id = None


NOT_LOGGED_IN = "This tab is not logged in: log in with the operator token to operate (Retract needs no login)."


class BackendClient:
    """REST client of the control service, shared by every tab; credentials come with each call's :class:`Session`.

    Parameters
    ----------
    base_url : str
        ``http://host:port`` of ``afm serve``.
    timeout_s : float
        Per request. Commands return at once (long work is a job or runs
        in the loop), so a request that takes longer means trouble.
    transport : httpx.AsyncBaseTransport, optional
        Tests pass ``httpx.MockTransport``.

    A control request sends the tab's token and, once known, its lease id;
    the lease id is taken from the ``X-AFM-Lease`` header of any control
    response (or ``lease_id`` of ``POST /api/lease``) and forgotten when the
    lease is released, refused (409 naming a holder) or the token refused
    (401, which also logs the tab out). A backend that sends no lease id
    gets none back.
    """

    def __init__(self, base_url: str, *, timeout_s: float = 10.0, transport: httpx.AsyncBaseTransport | None = None):
        self.base_url = base_url.rstrip("/")
        self._http = httpx.AsyncClient(base_url=self.base_url, timeout=timeout_s, transport=transport)

    async def aclose(self) -> None:
        await self._http.aclose()

    @property
    def telemetry_url(self) -> str:
        parts = urlsplit(self.base_url)
        scheme = "wss" if parts.scheme == "https" else "ws"
        return urlunsplit((scheme, parts.netloc, parts.path + "/ws/telemetry", "", ""))

    async def _request(self, method: str, path: str, *, body: Any = None) -> httpx.Response:
        return await self._send(method, path, {}, body)

    async def _send(self, method: str, path: str, headers: dict[str, str], body: Any) -> httpx.Response:
        try:
            r = await self._http.request(method, path, json=body, headers=headers)
        except httpx.TimeoutException:
            raise BackendError(f"The backend at {self.base_url} did not answer in time.") from None
        except httpx.TransportError as exc:
            raise BackendError(f"The backend at {self.base_url} cannot be reached ({exc}).") from None
        if r.status_code >= 400:
            raise BackendError(describe_failure(r.status_code, _payload(r)), r.status_code)
        return r

    async def _control(
        self, method: str, path: str, session: Session, *, body: Any = None, token: str | None = None
    ) -> httpx.Response:
        """A request that needs the operator token (``token``, else the session's) and the tab's lease."""
        token = token if token is not None else session.token
        if token is None:
            raise BackendError(NOT_LOGGED_IN, 401)
        headers = {"X-AFM-Client": session.name, "Authorization": f"Bearer {token}"}
        if session.lease_id is not None:
            headers[LEASE_HEADER] = session.lease_id
        try:
            r = await self._send(method, path, headers, body)
        except BackendError as exc:
            if exc.status == 401:
                session.lease_id = None
                if token == session.token:  # the backend no longer takes it: the tab is a viewer again
                    session.token = None
            elif exc.status == 409 and "control is held by" in str(exc):
                session.lease_id = None  # the lease is someone else's, or ours without a valid id
            raise
        granted = r.headers.get(LEASE_HEADER)
        if granted:
            session.lease_id = granted
        return r

    # --- reading (open to anyone) ---
    async def health(self) -> HealthResponse:
        return HealthResponse.model_validate_json((await self._request("GET", "/api/health")).content)

    async def loop_state(self) -> LoopState:
        return LoopState.model_validate_json((await self._request("GET", "/api/loop")).content)

    async def lease(self) -> LeaseInfo:
        return LeaseInfo.model_validate_json((await self._request("GET", "/api/lease")).content)

    async def sweeps(self) -> list[SweepSummary]:
        r = await self._request("GET", "/api/sweeps")
        return _SWEEPS.validate_json(r.content)

    async def sweep_csv(self, sweep_id: str) -> bytes:
        return (await self._request("GET", f"/api/sweeps/{sweep_id}.csv")).content

    async def designs(self) -> list[DesignSummary]:
        return _DESIGNS.validate_json((await self._request("GET", "/api/designs")).content)

    async def design(self, design_id: str) -> DesignDocument:
        raw = (await self._request("GET", f"/api/designs/{design_id}")).content
        # half a megabyte of matrices: validate off the loop so the plots keep moving
        return await asyncio.to_thread(DesignDocument.model_validate_json, raw)

    async def job(self, job_id: str) -> JobResponse:
        return JobResponse.model_validate_json((await self._request("GET", f"/api/jobs/{job_id}")).content)

    async def identification(self) -> IdentificationStatus:
        return IdentificationStatus.model_validate_json((await self._request("GET", "/api/identification")).content)

    # --- logging in ---
    async def verify_token(self, session: Session, token: str) -> None:
        """Raise :class:`BackendError` (status 401) unless the backend accepts ``token``.

        Asked with ``DELETE /api/lease`` in the tab's own name: the backend
        checks the token first (401), and a tab that holds no lease releases
        nothing (200, or 409 when another client holds control: the token was
        accepted all the same). No side effect, unlike ``POST /api/lease``.
        """
        try:
            await self._control("DELETE", "/api/lease", session, token=token)
        except BackendError as exc:
            if exc.status != 409:
                raise

    # --- control (token and lease) ---
    async def take_control(self, session: Session) -> LeaseInfo:
        r = await self._control("POST", "/api/lease", session)
        data = r.json()
        lease_id = data.pop("lease_id", None) if isinstance(data, dict) else None
        if lease_id:
            session.lease_id = str(lease_id)
        return LeaseInfo.model_validate(data)

    async def release_control(self, session: Session) -> LeaseInfo:
        try:
            r = await self._control("DELETE", "/api/lease", session)
        finally:
            session.lease_id = None
        return LeaseInfo.model_validate(r.json())

    async def land(self, session: Session, protocol: str = "protocol-iii") -> None:
        await self._control("POST", "/api/loop/land", session, body={"protocol": protocol})

    async def retract(self, session: Session, reason: str = "operator") -> None:
        # sent without the token on purpose: the backend accepts a retract from
        # anyone, and a wrong or expired token must never stand in its way
        await self._send("POST", "/api/loop/retract", {"X-AFM-Client": session.name}, {"reason": reason})

    async def set_selector(self, session: Session, position: str) -> SwitchInfo | None:
        r = await self._control("POST", "/api/loop/selector", session, body={"position": position})
        data = r.json()
        return None if data is None else SwitchInfo.model_validate(data)

    async def set_force_setpoint(self, session: Session, delta_f_hz: float) -> float:
        r = await self._control("POST", "/api/loop/force-setpoint", session, body={"delta_f_hz": delta_f_hz})
        return float(r.json()["delta_f_hz"])

    async def load_design(self, session: Session, design_id: str) -> None:
        await self._control("POST", "/api/loop/design", session, body={"design_id": design_id})

    async def start_sweep(self, session: Session, request: SweepRequest) -> str:
        r = await self._control("POST", "/api/sweeps", session, body=request.model_dump(mode="json"))
        return str(r.json()["sweep_id"])

    async def start_identification(self, session: Session, request: IdentificationRequest) -> IdentificationStatus:
        r = await self._control("POST", "/api/identification", session, body=request.model_dump(mode="json"))
        return IdentificationStatus.model_validate_json(r.content)

    async def submit_design(self, session: Session, *, preset: str | None = None, spec: dict | None = None) -> str:
        body = {"preset": preset} if preset is not None else {"spec": spec}
        r = await self._control("POST", "/api/designs", session, body=body)
        return str(r.json()["job_id"])


def _payload(r: httpx.Response) -> object:
    try:
        return r.json()
    except ValueError:
        return r.text


_SWEEPS = TypeAdapter(list[SweepSummary])
_DESIGNS = TypeAdapter(list[DesignSummary])

TelemetryMessage = Annotated[TelemetryHello | TelemetryFrame | StateMsg | EventMsg, Field(discriminator="type")]
_MESSAGE = TypeAdapter(TelemetryMessage)


def parse_message(text: str | bytes) -> TelemetryHello | TelemetryFrame | SampleRows | StateMsg | EventMsg | None:
    """One telemetry message, or None for a message type this UI does not know (logged).

    Text is JSON (hello, state, event, error, a JSON samples frame); bytes are a
    binary samples frame (``?encoding=binary``), decoded to rows without parsing a number.
    """
    if isinstance(text, bytes | bytearray | memoryview):
        try:
            return SampleRows.of_binary(text)
        except ValueError as exc:
            log.warning("telemetry: unreadable binary frame: %s", exc)
            return None
    try:
        return _MESSAGE.validate_json(text)
    except ValidationError as exc:
        try:
            kind = json.loads(text).get("type")
        except (ValueError, AttributeError):
            kind = None
        if kind == "error":
            log.warning("telemetry: the backend says: %s", json.loads(text).get("message"))
        else:
            log.warning("telemetry: unreadable %r message: %s", kind, exc.errors()[0]["msg"])
        return None


class TelemetrySink(Protocol):
    """Where the telemetry task delivers (the :class:`~afm_ui.state.LoopModel` and the app)."""

    def on_message(self, msg: TelemetryHello | TelemetryFrame | SampleRows | StateMsg | EventMsg) -> None: ...

    def on_disconnected(self, reason: str, attempts: int, retry_in_s: float) -> None: ...


class Backoff:
    """Reconnection delays: fast at first (a restarting backend is back in a second), capped, jittered."""

    def __init__(self, first_s: float = 0.25, cap_s: float = 5.0, rng: Callable[[], float] = random.random):
        self.first_s, self.cap_s, self._rng = first_s, cap_s, rng
        self.attempts = 0

    def reset(self) -> None:
        self.attempts = 0

    def next_delay(self) -> float:
        base = min(self.cap_s, self.first_s * 2**self.attempts)
        self.attempts += 1
        return base * (0.8 + 0.4 * self._rng())  # jitter: tabs of several UIs do not reconnect in step


#: the longest a stopping UI waits for the backend to close the telemetry stream (s)
CLOSE_TIMEOUT_S = 1.0


async def stream_telemetry(
    url: str, rate_hz: float, sink: TelemetrySink, *, backoff: Backoff | None = None, stale_s: float = 2.0
) -> None:
    """Follow ``/ws/telemetry`` forever, reconnecting with backoff; cancel the task to stop.

    Samples come as binary frames (little-endian float64 columns, read
    without parsing a number: the UI's share of the CPU stays small at 1 kHz).

    The backend sends a state message ten times a second, so a link silent
    for ``stale_s`` is treated as lost even when TCP has not noticed (a
    frozen backend, a cut cable): the operator must see it at once.
    """
    backoff = backoff or Backoff()
    full_url = f"{url}?rate_hz={rate_hz:g}&encoding=binary"
    while True:
        reason = "the backend closed the telemetry stream"
        try:
            # no per-message deflate: it costs 2-4x the CPU for this data (VISER-NOTES). A closing UI waits at most
            # CLOSE_TIMEOUT_S for the backend's side of the close (websockets' default, 10 s, kept a UI told to stop
            # running for 10 s whenever the backend was busy: seen when its launcher was killed)
            async with connect(
                full_url, compression=None, max_size=2**24, open_timeout=5, close_timeout=CLOSE_TIMEOUT_S,
                ping_interval=None,
            ) as ws:  # fmt: skip
                backoff.reset()
                while True:
                    try:
                        text = await asyncio.wait_for(ws.recv(), stale_s)
                    except TimeoutError:
                        reason = f"no telemetry for {stale_s:g} s: the backend stopped answering"
                        break
                    msg = parse_message(text)
                    if msg is not None:
                        sink.on_message(msg)
        except asyncio.CancelledError:
            raise
        except (OSError, websockets.WebSocketException, TimeoutError) as exc:
            task = asyncio.current_task()
            if task is not None and task.cancelling():
                # cancelled while a timeout expired (the connect's open_timeout, wait_for): Python 3.11 then
                # raises TimeoutError instead; swallowing it kept a stopped UI reconnecting forever (seen)
                raise asyncio.CancelledError from exc
            reason = _link_failure(exc)
        delay = backoff.next_delay()
        sink.on_disconnected(reason, backoff.attempts, delay)
        await asyncio.sleep(delay)


def _link_failure(exc: BaseException) -> str:
    if isinstance(exc, ConnectionRefusedError):
        return "the backend refuses connections (not running?)"
    if isinstance(exc, websockets.ConnectionClosed):
        return "the backend closed the telemetry stream"
    if isinstance(exc, websockets.InvalidStatus):
        return f"the backend refused the telemetry stream (HTTP {exc.response.status_code})"
    if isinstance(exc, TimeoutError):
        return "the backend did not answer in time"
    return f"telemetry link lost ({exc.__class__.__name__}: {exc})"
