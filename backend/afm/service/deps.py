"""FastAPI dependencies: the objects the app was built with, and the operator check.

Everything a route needs is injected from ``request.app.state`` (set by
:func:`afm.service.app.create_app`), never imported as a global, so two apps
(two tests, or a test and a real service) never share state.

A control route declares ``operator: Operator = Depends(require_operator)``
(or ``dependencies=[Depends(require_operator)]``): the bearer token is
checked first (401), then the control lease is acquired or renewed for the
caller's ``X-AFM-Client`` name (409 naming the holder if someone else has it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, Header, HTTPException, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from afm.service.jobs import JobRunner
from afm.service.security import Lease, LeaseConflict, tokens_match
from afm.service.settings import Settings
from afm.store import Store
from afm_shared.schemas import LeaseInfo

# Dependencies that only read app.state are ``async``: run on the event loop
# they skip the thread-pool hop of a plain ``def``; those writing to the
# database stay ``def`` so that a slow disk never blocks the event loop.


async def get_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_store(request: Request) -> Store:
    return request.app.state.store


async def get_jobs(request: Request) -> JobRunner:
    return request.app.state.jobs


async def get_lease(request: Request) -> Lease:
    return request.app.state.lease


_bearer = HTTPBearer(
    auto_error=False,  # our own 401 says where the token is
    scheme_name="OperatorToken",
    description="the operator token: AFM_OPERATOR_TOKEN, or the file DATA_DIR/operator-token",
)


async def client_name(
    x_afm_client: Annotated[
        str,
        Header(
            alias="X-AFM-Client",
            min_length=1,
            max_length=64,
            pattern=r"^[A-Za-z0-9][A-Za-z0-9 ._@:+-]*$",
            description="name of the operator client (browser tab, script); the control lease is granted to it",
        ),
    ] = "anonymous",
) -> str:
    return x_afm_client


def check_token(request: Request) -> None:
    """401 unless the request carries ``Authorization: Bearer <operator token>``.

    Reads the header only, so that it can run before the body is read
    (:class:`afm.service.routers.FiniteJSONRoute` does).
    """
    scheme, _, given = request.headers.get("authorization", "").partition(" ")
    if scheme.lower() != "bearer" or not given.strip():
        raise HTTPException(
            401,
            "operator token required: send 'Authorization: Bearer <token>' "
            "(the token is AFM_OPERATOR_TOKEN, or the content of DATA_DIR/operator-token)",
            headers={"WWW-Authenticate": "Bearer"},
        )
    if not tokens_match(given.strip(), request.app.state.operator_token):
        raise HTTPException(401, "invalid operator token", headers={"WWW-Authenticate": "Bearer"})


async def require_token(
    request: Request, credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]
) -> None:
    """:func:`check_token` as a dependency (``credentials`` documents the scheme in OpenAPI)."""
    check_token(request)


#: response and request header of the secret that binds the control lease to its holder
LEASE_HEADER = "X-AFM-Lease"


async def lease_id(
    x_afm_lease: Annotated[
        str | None,
        Header(
            alias=LEASE_HEADER,
            max_length=64,
            description="the lease id of the response that granted control (each control response carries it); "
            "without it a request cannot renew or release a lease held under its client name",
        ),
    ] = None,
) -> str | None:
    return x_afm_lease


class Audit:
    """Writes a command's audit record; a record that fails becomes a warning on the answer, never an error.

    The command has run when its record is written: answering 500 then
    would tell the operator that the tip did not move when it did. The
    warning goes out as an ``X-AFM-Warning`` header (added by
    :class:`afm.service.boundary.RequestBoundary`), and the failed write is
    announced by a ``storage_fault`` event.
    """

    def __init__(self, request: Request):
        self._request = request

    def __call__(self, kind: str, message: str, origin: str, detail: dict | None = None) -> str | None:
        # the machine the command came from, beside the client name it gave itself (the retract's origin says
        # both): an incident is traced to a computer, not to a name anyone can send
        peer = self._request.client
        detail = {"client_address": peer.host if peer else None, **(detail or {})}
        warning = self._request.app.state.events.record(kind, message, origin, detail)
        if warning is not None:
            self._request.state.warnings = [*getattr(self._request.state, "warnings", []), warning]
        return warning


def get_audit(request: Request) -> Audit:
    return Audit(request)


@dataclass(frozen=True)
class Operator:
    """The caller of a control request, once authorised and holding the lease."""

    client: str
    lease: LeaseInfo
    lease_id: str


def require_operator(
    _: Annotated[None, Depends(require_token)],
    client: Annotated[str, Depends(client_name)],
    given_lease_id: Annotated[str | None, Depends(lease_id)],
    lease: Annotated[Lease, Depends(get_lease)],
    request: Request,
) -> Operator:
    """Token check, then acquire or renew the control lease for this client (409 if another holds it).

    The response carries the lease id (``X-AFM-Lease``), which the client
    sends with its next control requests. Taking control is logged
    (renewals are not: a client renews every few seconds).
    """
    try:
        info, new, secret = lease.acquire(client, given_lease_id)
    except LeaseConflict as exc:
        raise HTTPException(409, str(exc)) from None
    # on every answer, errors included (RequestBoundary adds it): a request that took the lease and
    # then failed (an unknown job id, a refused command) must not leave its client locked out
    request.state.lease_id = secret
    if new:
        Audit(request)("lease_acquired", f"operator control taken by {client!r}", origin=client)
    return Operator(client, info, secret)


async def get_target(request: Request):
    """The live-loop target; 503 when the service runs without one or it is offline."""
    target = request.app.state.target
    if target is None:
        raise HTTPException(503, "this service runs without a live loop")
    if not target.online:
        raise HTTPException(503, f"the {target.kind} target is offline; the service keeps trying to reconnect")
    return target


async def get_identification(request: Request, target: Annotated[object, Depends(get_target)]):
    """The identification runner of the live loop (503 like the target when there is none or it is offline)."""
    return request.app.state.identification


StoreDep = Annotated[Store, Depends(get_store)]
TargetDep = Annotated[object, Depends(get_target)]
JobsDep = Annotated[JobRunner, Depends(get_jobs)]
LeaseDep = Annotated[Lease, Depends(get_lease)]
LeaseIdDep = Annotated[str | None, Depends(lease_id)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
OperatorDep = Annotated[Operator, Depends(require_operator)]
AuditDep = Annotated[Audit, Depends(get_audit)]
IdentificationDep = Annotated[object, Depends(get_identification)]
ClientDep = Annotated[str, Depends(client_name)]
