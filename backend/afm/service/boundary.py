"""What every request meets before routing: the Host allow-list and the body size limits.

A pure ASGI middleware (not Starlette's ``BaseHTTPMiddleware``, which runs
the app in a task and buffers): it looks only at the request line and the
headers, so an oversized or misaddressed request costs a few microseconds
of the event loop and no memory.

* **Host allow-list.** A page on another site can make a browser send
  requests to ``127.0.0.1:8000`` under its own host name (DNS rebinding):
  the browser then treats our answers as same-origin and lets that page read
  them. Refusing a ``Host`` we were not configured for (400) closes this.
* **Body limits, before any parsing.** ``Content-Length`` is checked from the
  headers (413 before a byte of the body is read); a body without one
  (chunked) is counted while it streams and refused as soon as it passes
  the limit. Design specifications get the larger upload limit, every other
  body the small control limit. Without this, one unauthenticated 30 MB
  body held the event loop for 28 s while the JSON was parsed.
* **The retract URL is exempt from both**: the safety stop executes for any
  request to its URL (its route reads at most
  :data:`afm.service.retract.RETRACT_BODY_BYTES` and ignores the rest).

On the way out it adds the control lease's id (``X-AFM-Lease``) to every
answer of a request that was granted the lease, error answers included.
"""

from __future__ import annotations

import json
from collections.abc import Awaitable, Callable, Iterable, MutableMapping
from typing import Any

from fastapi import HTTPException

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

#: the safety stop: never refused at the door
RETRACT_PATH = "/api/loop/retract"
#: the control lease's id, on the answers of the requests that hold it (see :mod:`afm.service.deps`)
LEASE_HEADER = b"x-afm-lease"
#: a command ran, but something about it went wrong (its audit record): one header per warning
WARNING_HEADER = b"x-afm-warning"
#: paths whose bodies are design specifications (an inline actuator model may be uploaded)
UPLOAD_PATHS = frozenset({"/api/designs"})


def host_name(host_header: str) -> str:
    """The host of a ``Host`` header without its port, lower case (``[::1]:8000`` -> ``[::1]``).

    >>> host_name("LocalHost:8000"), host_name("[::1]:8000"), host_name("10.0.0.2")
    ('localhost', '[::1]', '10.0.0.2')
    """
    h = host_header.strip().lower()
    if h.startswith("["):
        return h[: h.find("]") + 1] if "]" in h else h
    return h.rsplit(":", 1)[0] if h.count(":") == 1 else h


class RequestBoundary:
    """ASGI middleware: Host allow-list and body size limits (see the module docstring).

    Parameters
    ----------
    app : ASGI app
    allowed_hosts : iterable of str
        Host names (no port) accepted in the ``Host`` header; ``"*"`` accepts any.
    control_body_bytes, upload_body_bytes : int
        Largest body of a control request and of a design specification.
    """

    def __init__(self, app: ASGIApp, *, allowed_hosts: Iterable[str], control_body_bytes: int, upload_body_bytes: int):
        self.app = app
        self.allowed_hosts = frozenset(h.lower() for h in allowed_hosts)
        self.control_body_bytes = control_body_bytes
        self.upload_body_bytes = upload_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket") or scope.get("path") == RETRACT_PATH:
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", ())}
        if "*" not in self.allowed_hosts and host_name(headers.get("host", "")) not in self.allowed_hosts:
            return await _refuse(scope, receive, send, 400, f"unknown Host {headers.get('host', '')[:100]!r}")
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        limit = self.upload_body_bytes if scope["path"] in UPLOAD_PATHS else self.control_body_bytes
        length = headers.get("content-length")
        if length is not None:
            if not length.isdigit():
                return await _refuse(scope, receive, send, 400, "Content-Length is not a number")
            if int(length) > limit:
                return await _refuse(scope, receive, send, 413, _too_large(int(length), limit))
        else:
            receive = _counting(receive, limit)
        has_body = length not in (None, "0") or "chunked" in headers.get("transfer-encoding", "")
        body = _BodyWatch(receive, has_body)
        return await self.app(scope, body.receive, _answering(scope, send, body))


class _BodyWatch:
    """Notes whether the request's body was received to its end."""

    def __init__(self, receive: Receive, has_body: bool):
        self._receive = receive
        self.complete = not has_body

    async def receive(self) -> Message:
        message = await self._receive()
        if message["type"] == "http.request" and not message.get("more_body", False):
            self.complete = True
        return message


def _answering(scope: Scope, send: Send, body: _BodyWatch) -> Send:
    """``send`` that adds the lease id and warnings to the answer, and closes a connection whose body was left unread.

    ``X-AFM-Lease`` goes on every answer of a request that was granted the
    lease (``request.state.lease_id``), ``X-AFM-Warning`` on the answer of a
    command whose audit record failed (``request.state.warnings``). An answer given before the body was
    read (a 401 from the headers, a 413) ends the connection: otherwise the
    server would go on receiving and discarding a body nobody wants.
    """

    async def sending(message: Message) -> None:
        if message["type"] == "http.response.start":
            headers = list(message.get("headers", ()))
            state = scope.get("state", {})
            if lease_id := state.get("lease_id"):
                headers.append((LEASE_HEADER, lease_id.encode()))
            for warning in state.get("warnings", ()):  # the command ran, its record failed (deps.Audit)
                headers.append((WARNING_HEADER, warning.encode("latin-1", "replace")))
            if not body.complete:
                headers.append((b"connection", b"close"))
            message["headers"] = headers
        await send(message)

    return sending


def _too_large(size: int, limit: int) -> str:
    return f"request body of {size} bytes is larger than this route's limit of {limit} bytes"


def _counting(receive: Receive, limit: int) -> Receive:
    """``receive`` that raises a 413 once a streamed (chunked) body passes ``limit`` bytes."""
    seen = 0

    async def counted() -> Message:
        nonlocal seen
        message = await receive()
        if message["type"] == "http.request":
            seen += len(message.get("body", b""))
            if seen > limit:
                # an HTTPException passes FastAPI's body reading unchanged and becomes a 413 answer
                raise HTTPException(413, _too_large(seen, limit))
        return message

    return counted


async def _refuse(scope: Scope, receive: Receive, send: Send, status: int, detail: str) -> None:
    if scope["type"] == "websocket":  # refuse the upgrade itself (HTTP 403 from the server)
        await receive()  # websocket.connect
        await send({"type": "websocket.close", "code": 1008, "reason": detail[:120]})
        return
    body = json.dumps({"detail": detail}).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
                (b"connection", b"close"),  # the unread body is not drained: the connection ends here
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})
