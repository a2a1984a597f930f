"""HTTP routers, one per resource. Build each with :func:`api_router`.

A route may let :class:`afm.store.UnknownIdError` propagate: the app turns
it into a 404 with its message (``no job with id 'x'``).

:func:`api_router` gives routers whose JSON bodies are checked for
non-finite numbers before FastAPI sees them. Python's JSON parser accepts
``NaN``, ``Infinity`` and overflowing literals such as ``1e999``; left alone
they would pass every ``gt``/``le``-free float field and come back as a 500
when a response cannot encode them. Here they are a 422 naming the field.

The same check answers 422 (``json_invalid``) to a body that is no JSON text
at all (bytes that are not UTF-8/16/32) or is nested too deeply to parse:
FastAPI turns those into a bare, undocumented 400 "There was an error
parsing the body" that says nothing about what is wrong.

On a control route the operator token is checked before a byte of the
body is read (a stranger's request costs no parsing), and a body larger
than :data:`PARSE_ON_LOOP_BYTES` is parsed on a worker thread, so that
parsing never holds the event loop that answers the retract. (The size of
every body is bounded before routing, :mod:`afm.service.boundary`.)
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Coroutine
from typing import Any

from fastapi import APIRouter, Request, Response
from fastapi.dependencies.models import Dependant
from fastapi.exceptions import RequestValidationError
from fastapi.routing import APIRoute
from starlette.concurrency import run_in_threadpool

from afm.service.deps import check_token, require_token
from afm_shared.schemas import ErrorResponse, ValidationErrorResponse

#: bodies up to this size are parsed on the event loop (well under a millisecond); larger ones on a thread
PARSE_ON_LOOP_BYTES = 64 * 1024


class _NonFinite:
    def __init__(self, text: str):
        self.text = text


def _parse_float(text: str) -> float | _NonFinite:
    value = float(text)
    return value if math.isfinite(value) else _NonFinite(text)


def find_non_finite(body: bytes) -> tuple[tuple[str | int, ...], str] | None:
    """Location and text of the first non-finite number of a JSON body, or None.

    Invalid JSON also gives None: FastAPI's own parser reports it.

    >>> find_non_finite(b'{"a": [1, NaN]}')
    (('a', 1), 'NaN')
    """
    try:
        doc = _parse(body)
    except (ValueError, RecursionError):
        return None
    return _first_non_finite(doc)


def _parse(body: bytes) -> Any:
    """The body as JSON, its non-finite numbers marked; raises what :func:`json.loads` raises."""
    return json.loads(body, parse_constant=_NonFinite, parse_float=_parse_float)


def _first_non_finite(doc: Any) -> tuple[tuple[str | int, ...], str] | None:
    stack: list[tuple[tuple[str | int, ...], Any]] = [((), doc)]
    while stack:
        loc, node = stack.pop()
        if isinstance(node, _NonFinite):
            return loc, node.text
        if isinstance(node, dict):
            stack.extend(((*loc, k), v) for k, v in reversed(node.items()))
        elif isinstance(node, list):
            stack.extend(((*loc, i), v) for i, v in reversed(list(enumerate(node))))
    return None


class FiniteJSONRoute(APIRoute):
    """A route that answers 422 to a JSON body holding NaN, Infinity or an overflowing number."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()
        needs_token = _depends_on(self.dependant, require_token)
        takes_body = self.body_field is not None  # a route without a body parameter never reads one (retract)

        async def checked(request: Request) -> Response:
            if needs_token:
                check_token(request)  # before the body: a stranger's request is not even read
            if takes_body and "json" in request.headers.get("content-type", ""):
                body = await request.body()  # cached for the handler
                try:
                    doc = _parse(body) if len(body) <= PARSE_ON_LOOP_BYTES else await run_in_threadpool(_parse, body)
                    found = _first_non_finite(doc)
                    if found is None:
                        request._json = doc  # Starlette's cache of request.json(): FastAPI does not parse it again
                except UnicodeDecodeError as exc:
                    raise _not_json(exc.start, f"not {exc.encoding} text at byte {exc.start}") from None
                except RecursionError:
                    raise _not_json(0, "nested too deeply") from None
                except json.JSONDecodeError:
                    found = None  # a JSON syntax error: FastAPI's own parser answers it (422 json_invalid)
                except ValueError as exc:  # valid JSON Python will not read: an integer of over 4300 digits
                    raise _not_json(0, str(exc)) from None
                if found is not None:
                    loc, text = found
                    raise RequestValidationError(
                        [
                            {
                                "type": "finite_number",
                                "loc": ("body", *loc),
                                "msg": f"Input should be a finite number, got {text}",
                            }
                        ]
                    )
            return await handler(request)

        return checked


def _depends_on(dependant: Dependant, call: Callable) -> bool:
    stack = [dependant]
    while stack:
        d = stack.pop()
        if d.call is call:
            return True
        stack.extend(d.dependencies)
    return False


def _not_json(pos: int, reason: str) -> RequestValidationError:
    return RequestValidationError(
        [{"type": "json_invalid", "loc": ("body", pos), "msg": "JSON decode error", "ctx": {"error": reason}}]
    )


def api_router(**kwargs) -> APIRouter:
    """An :class:`APIRouter` with the finite-JSON check and the documented error bodies."""
    responses = {422: {"model": ValidationErrorResponse, "description": "invalid request (each problem located)"}}
    responses.update(kwargs.pop("responses", {}))
    return APIRouter(route_class=FiniteJSONRoute, responses=responses, **kwargs)


#: OpenAPI documentation of the errors of a control (operator) endpoint
CONTROL_ERRORS: dict[int | str, dict[str, Any]] = {
    401: {"model": ErrorResponse, "description": "missing or wrong operator token"},
    409: {"model": ErrorResponse, "description": "control is held by another client"},
}
NOT_FOUND: dict[int | str, dict[str, Any]] = {404: {"model": ErrorResponse, "description": "unknown id"}}
