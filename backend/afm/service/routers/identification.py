"""``/api/identification``: the identification experiments on the live instrument, and the model they give.

The experiments are the bundled ``identification`` plan (docs/identification.md), run
from the retracted state; the fit of their records is the model ``afm identify``
writes, for a design job (``POST /api/designs`` with it as ``spec.actuator_model``).
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Body, HTTPException

from afm.identification import IdentificationError
from afm.service.deps import AuditDep, IdentificationDep, OperatorDep
from afm.service.routers import CONTROL_ERRORS, api_router
from afm_shared.schemas import IdentificationRequest, IdentificationStatus

router = api_router(prefix="/api/identification", tags=["identification"])


@router.get(
    "",
    summary="The identification run",
    description="Idle, running, done (with the identified afm-actuator/1 model, its summary and the fit's notes) "
    "or failed (with the reason).",
)
async def get_identification(runner: IdentificationDep) -> IdentificationStatus:
    return runner.status()


@router.post(
    "",
    status_code=202,
    summary="Run the identification experiments",
    description="Runs the 'identification' plan on the instrument (a clearance check with the probe watching, a "
    "multisine added to controller 1's voltage, slow sweeps; about 5 s of the instrument's time), then fits its "
    "records; follow it with GET /api/identification. Refused (409) unless the tip is retracted, or while a run "
    "is going on. A retract stops it.",
    responses=CONTROL_ERRORS,
)
def start_identification(
    operator: OperatorDep,
    runner: IdentificationDep,
    audit: AuditDep,
    body: Annotated[IdentificationRequest | None, Body()] = None,
) -> IdentificationStatus:
    try:
        status = runner.start(body or IdentificationRequest())
    except IdentificationError as exc:
        raise HTTPException(409, str(exc)) from None
    audit("identification", f"identification experiments started ({status.stage})", origin=operator.client)
    return status
