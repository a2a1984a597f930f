"""``/api/lease``: take, renew, release or inspect operator control."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, HTTPException

from afm.service.deps import AuditDep, ClientDep, LeaseDep, LeaseIdDep, OperatorDep, require_token
from afm.service.routers import CONTROL_ERRORS, api_router
from afm.service.security import LeaseConflict
from afm_shared.schemas import LeaseGrant, LeaseInfo

router = api_router(prefix="/api/lease", tags=["lease"])


@router.get("", summary="Who holds operator control", description="No token needed: anyone may see who is in control.")
async def get_lease(lease: LeaseDep) -> LeaseInfo:
    return lease.info()


@router.post(
    "",
    summary="Acquire or renew operator control",
    description="Grants control to this `X-AFM-Client` for `duration_s` and returns the lease id; "
    "every control request that sends it back as `X-AFM-Lease` renews the lease too.",
    responses=CONTROL_ERRORS,
)
async def acquire_lease(operator: OperatorDep) -> LeaseGrant:
    return LeaseGrant(**operator.lease.model_dump(), lease_id=operator.lease_id)


@router.delete(
    "",
    summary="Release operator control",
    description="Only the holder, with its lease id (`X-AFM-Lease`), can release it; "
    "releasing a lease nobody holds succeeds.",
    responses=CONTROL_ERRORS,
)
def release_lease(
    _: Annotated[None, Depends(require_token)],
    client: ClientDep,
    given_lease_id: LeaseIdDep,
    lease: LeaseDep,
    audit: AuditDep,
) -> LeaseInfo:
    try:
        info, released = lease.release(client, given_lease_id)
    except LeaseConflict as exc:
        raise HTTPException(409, str(exc)) from None
    if released:
        audit("lease_released", f"operator control released by {client!r}", origin=client)
    return info
