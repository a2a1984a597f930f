"""The safety stop's request handling: nothing in a retract request may refuse or delay it.

A retract executes for any request to its URL. Its inputs are cosmetic
(a client name and a reason for the audit log), so instead of validating
them this module *sanitises* them and says what it changed; the route
(:func:`afm.service.routers.loop.retract`) reports those notes in the
response's ``warnings`` and the audit record. Before, ``X-AFM-Client:
lab-pc/alice``, a name such as ``José``, a 201-character reason, ``reason:
null`` or an extra field were a 422, and the tip stayed where it was.
"""

from __future__ import annotations

import asyncio
import json
import logging
import re
from concurrent.futures import Future
from typing import Any

from starlette.requests import ClientDisconnect, Request

from afm.service.live import EventHub, storage_reason

log = logging.getLogger("afm.service")

#: the part of a retract body that is read; the rest is never received (a 30 MB body costs nothing)
RETRACT_BODY_BYTES = 4096
#: how long the body may take to arrive: the command is already given, only the audit's reason waits
RETRACT_BODY_WAIT_S = 0.5
#: how long the answer waits for the target to take the command (the simulator: one tick)
RETRACT_CONFIRM_S = 2.0
#: how long the answer waits for the audit record; slower (a stuck disk) answers "pending"
AUDIT_CONFIRM_S = 0.03
#: the client-name rule of every other route (``X-AFM-Client``), applied here by repair instead of refusal
NAME_MAX = 64
REASON_MAX = 200
DEFAULT_REASON = "operator"
_NAME_BAD = re.compile(r"[^A-Za-z0-9 ._@:+-]")

#: the documented body: any JSON (or none); ``reason`` is used when it is a string
RETRACT_BODY_SCHEMA: dict[str, Any] = {
    "description": "optional; any body is accepted. A string `reason` (cut to 200 characters) goes to the audit log",
    "example": {"reason": "operator"},
}


def _as_sent(raw: str) -> str:
    """A header value as its client wrote it.

    The server hands header bytes over as Latin-1 (HTTP's own rule); browsers and scripts send UTF-8, so
    ``José`` arrives as ``JosÃ©``. Decoded again as UTF-8 where that is what it was; kept as it came otherwise.

    >>> _as_sent("José".encode().decode("latin-1")), _as_sent("caf\xe9")
    ('José', 'café')
    """
    try:
        return raw.encode("latin-1").decode("utf-8")
    except UnicodeError:  # not Latin-1 text, or not UTF-8 bytes: as it came
        return raw


def sanitise_client_name(raw: str | None) -> tuple[str, str | None]:
    """A client name that follows the ``X-AFM-Client`` rules, and a note if ``raw`` had to be changed.

    ``raw`` is the header as the server decoded it (Latin-1); the note quotes it as the client sent it.

    >>> sanitise_client_name("lab-pc/alice")
    ('lab-pc_alice', "X-AFM-Client 'lab-pc/alice' sanitised to 'lab-pc_alice'")
    >>> sanitise_client_name("José".encode().decode("latin-1"))
    ('Jos_', "X-AFM-Client 'José' sanitised to 'Jos_'")
    >>> sanitise_client_name(None)
    ('anonymous', None)
    """
    if raw is None or raw == "":
        return "anonymous", None
    raw = _as_sent(raw)
    name = _NAME_BAD.sub("_", raw)[:NAME_MAX].strip()
    if not name or not name[0].isalnum():
        name = "client-" + name if name else "anonymous"
        name = name[:NAME_MAX]
    if name == raw:
        return name, None
    return name, f"X-AFM-Client {raw[: NAME_MAX + 16]!r} sanitised to {name!r}"


def reason_of(body: bytes) -> tuple[str, list[str]]:
    """The audit reason of a retract body, and what was wrong with the body (never an error).

    >>> reason_of(b'{"reason": "vibration"}')
    ('vibration', [])
    >>> reason_of(b'{"reason": null, "x": 1}')
    ('operator', ["field 'reason' is not a string: ignored", "unknown field(s) ignored: 'x'"])
    """
    if not body.strip():
        return DEFAULT_REASON, []
    try:
        doc = json.loads(body)
    except (ValueError, RecursionError):
        return DEFAULT_REASON, [f"body of {len(body)} bytes is not JSON: ignored"]
    if not isinstance(doc, dict):
        return DEFAULT_REASON, [f"body is a JSON {type(doc).__name__}, not an object: ignored"]
    notes = []
    reason = doc.get("reason", DEFAULT_REASON)
    if not isinstance(reason, str):
        notes.append("field 'reason' is not a string: ignored")
        reason = DEFAULT_REASON
    printable = "".join(c if c.isprintable() else " " for c in reason)  # no forged lines in the log
    if printable != reason:
        notes.append("field 'reason' held control characters: replaced by spaces")
    if len(printable) > REASON_MAX:
        notes.append(f"field 'reason' of {len(printable)} characters cut to {REASON_MAX}")
        printable = printable[:REASON_MAX]
    if extra := sorted(set(doc) - {"reason"}):
        shown = ", ".join(repr(k[:40]) for k in extra[:5]) + (", ..." if len(extra) > 5 else "")
        notes.append(f"unknown field(s) ignored: {shown}")
    return printable or DEFAULT_REASON, notes


async def read_retract_reason(request: Request) -> tuple[str, list[str]]:
    """The reason of a retract request, reading at most :data:`RETRACT_BODY_BYTES` of its body."""
    chunks: list[bytes] = []
    size, truncated = 0, False

    async def take() -> None:
        nonlocal size, truncated
        async for chunk in request.stream():
            chunks.append(chunk)
            size += len(chunk)
            if size > RETRACT_BODY_BYTES:
                truncated = True
                return  # the rest stays unread: the connection is closed after the answer

    try:
        await asyncio.wait_for(take(), RETRACT_BODY_WAIT_S)
    except TimeoutError:
        return DEFAULT_REASON, [f"body not received within {RETRACT_BODY_WAIT_S:g} s: ignored"]
    except ClientDisconnect:
        return DEFAULT_REASON, ["the client disconnected before sending its body"]
    if truncated:
        declared = request.headers.get("content-length", "?")
        return DEFAULT_REASON, [f"body of {declared} bytes is larger than {RETRACT_BODY_BYTES}: not read"]
    return reason_of(b"".join(chunks))


async def confirmed(command: Future | None) -> str | None:
    """Wait (at most :data:`RETRACT_CONFIRM_S`) for the target to take the retract; what went wrong, or None."""
    if command is None:
        return None
    done, _ = await asyncio.wait({asyncio.wrap_future(command)}, timeout=RETRACT_CONFIRM_S)
    if not done:
        return f"the target did not confirm the retract within {RETRACT_CONFIRM_S:g} s"
    if (exc := command.exception()) is not None:
        return f"the target did not take the retract ({exc}); its link watchdog retracts the tip"
    return None


async def write_audit(hub: EventHub, kind: str, message: str, origin: str, detail: dict) -> tuple[str, str | None]:
    """Write an audit record through the store's writer thread, waiting at most :data:`AUDIT_CONFIRM_S`.

    Like :meth:`EventHub.record`, but on the event loop, and the answer tells a record still queued
    from one that failed (a late failure is announced by a ``storage_fault``
    event, as every failed audit write is).

    Returns
    -------
    audit : {"written", "pending", "failed"}
    note : str or None
        What went wrong, for the response's warnings.
    """
    write_done = asyncio.wrap_future(hub.submit_record(kind, message, origin, detail, broadcast=False))
    done, _ = await asyncio.wait({write_done}, timeout=AUDIT_CONFIRM_S)  # wait, not wait_for: never cancel it
    if not done:
        write_done.add_done_callback(lambda f: f.cancelled() or f.exception())  # retrieved; reported by the hub
        return "pending", f"the audit record is not on disk yet (a slow disk: {AUDIT_CONFIRM_S * 1e3:.0f} ms)"
    if (exc := write_done.exception()) is not None:
        return "failed", f"the audit record was not written: {storage_reason(exc)}"
    return "written", None
