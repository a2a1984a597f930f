"""405 answers that list every method of a path, and OpenAPI links from created ids to their reads.

The router answers 405 from the first route whose path matches: for
``/api/lease`` (GET, POST and DELETE declared as three routes) a ``PUT``
was told ``Allow: GET`` only. :func:`method_not_allowed` recomputes
``Allow`` from every route of the app that takes the path.
"""

from __future__ import annotations

from fastapi import FastAPI, Request
from fastapi.exception_handlers import http_exception_handler
from fastapi.responses import Response
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match
from starlette.types import Scope

#: the methods tried, in the order ``Allow`` lists them
_ORDER = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS")


def allowed_methods(app: FastAPI, scope: Scope) -> list[str]:
    """Every method of ``_ORDER`` some route of ``app`` fully matches for the request ``scope``'s path.

    Each method is tried through the routes' own matching (``BaseRoute.matches``),
    so routers included with prefixes, path converters and any nesting are
    handled as the router itself handles them.
    """
    allowed = []
    for method in _ORDER:
        probe = {**scope, "method": method}
        if any(route.matches(probe)[0] == Match.FULL for route in app.router.routes):
            allowed.append(method)
    return allowed


async def method_not_allowed(request: Request, exc: StarletteHTTPException) -> Response:
    """FastAPI's HTTP error answer, with a 405's ``Allow`` listing every method of the path."""
    if exc.status_code == 405:
        methods = allowed_methods(request.app, request.scope)
        if methods:
            headers = {**(exc.headers or {}), "Allow": ", ".join(methods)}
            exc = StarletteHTTPException(405, exc.detail, headers=headers)
    return await http_exception_handler(request, exc)


def install(app: FastAPI) -> None:
    """Register the 405 handler on ``app`` (it answers every other HTTP error as FastAPI does)."""
    app.add_exception_handler(StarletteHTTPException, method_not_allowed)


def link_to(operation_id: str, parameter: str, description: str) -> dict:
    """An OpenAPI ``links`` entry: the id in the response body's ``parameter`` field feeds ``operation_id``."""
    return {
        "operationId": operation_id,
        "parameters": {parameter: f"$response.body#/{parameter}"},
        "description": description,
    }
