"""``/api/loop``: the live loop's state and the operator's commands.

Every command is carried out by the loop itself between two of its ticks;
a command the loop cannot carry out now is a 409 that says why, and the
loop keeps running. ``retract`` is the safety stop: always accepted, from
any client, with or without the token, and logged with its origin.
"""

from __future__ import annotations

import asyncio
import json
from typing import Annotated

from fastapi import Body, HTTPException, Request

from afm.design import parse_design
from afm.service.deps import AuditDep, OperatorDep, StoreDep, TargetDep
from afm.service.retract import (
    RETRACT_BODY_SCHEMA,
    confirmed,
    read_retract_reason,
    sanitise_client_name,
    write_audit,
)
from afm.service.routers import CONTROL_ERRORS, NOT_FOUND, api_router
from afm.targets.target import CommandRefused
from afm_shared.schemas import (
    ForceSetpointRequest,
    LandRequest,
    LoadDesignRequest,
    LoopState,
    RetractResponse,
    SelectorRequest,
    SwitchInfo,
)

router = api_router(prefix="/api/loop", tags=["loop"])

#: store setting: the design the live loop runs (survives restarts)
LOOP_DESIGN_KEY = "loop.design_id"


def _refused(exc: CommandRefused) -> HTTPException:
    return HTTPException(409, str(exc))


@router.get("", summary="The live loop's state", description="Mode, online controller, readings, limits.")
async def get_loop(request: Request, target: TargetDep) -> LoopState:
    st = target.state()
    holder = request.app.state.lease.info().holder
    return st.model_copy(update={"lease_holder": holder})


@router.post(
    "/land",
    status_code=202,
    summary="Land the tip",
    description="Runs the landing (Protocol III steps 1-2: coarse/fine approach, detection, characterisation); "
    "follow it on /ws/telemetry. Refused (409) unless the tip is retracted.",
    responses=CONTROL_ERRORS,
)
def land(
    operator: OperatorDep, target: TargetDep, audit: AuditDep, body: Annotated[LandRequest | None, Body()] = None
) -> dict:
    req = body or LandRequest()
    try:
        target.land(req.protocol)
    except CommandRefused as exc:
        raise _refused(exc) from None
    audit("land", f"landing ({req.protocol}) started", origin=operator.client)
    return {"accepted": True, "protocol": req.protocol}


@router.post(
    "/retract",
    summary="Retract the tip (safety stop)",
    description="Always executed, even mid-protocol, from any client, whatever the request: no token, no lease, "
    "any body (the `reason` field is read if present; anything unusable is sanitised and reported in `warnings`). "
    "Logged with its origin; `audit` says whether the record reached the disk.",
    openapi_extra={
        "requestBody": {
            "required": False,
            "content": {"application/json": {"schema": RETRACT_BODY_SCHEMA}},
        },
        "parameters": [
            {
                "name": "X-AFM-Client",
                "in": "header",
                "required": False,
                "schema": {"type": "string"},
                "description": "client name for the audit log; any value (sanitised to the usual name rules)",
            }
        ],
    },
)
async def retract(request: Request) -> RetractResponse:
    # On the event loop, no dependency, no body parsing before the command: nothing a request carries
    # can delay or refuse it. The command goes through the app's own safety executor (never the shared
    # thread pool, which a flood of slow requests can exhaust).
    warnings: list[str] = []
    client, note = sanitise_client_name(request.headers.get("x-afm-client"))
    if note:
        warnings.append(note)
    origin = f"{client}@{request.client.host if request.client else '?'}"
    target = request.app.state.target
    if target is None:
        raise HTTPException(503, "this service runs without a live loop")
    delivered = target.online
    command = request.app.state.safety.submit(target.retract, origin) if delivered else None
    reason, notes = await read_retract_reason(request)
    warnings += notes
    # an unreachable target retracts by itself (its link watchdog); the request is still logged.
    # The audit record and the target's confirmation are awaited together: the answer waits for the slower.
    record = write_audit(
        request.app.state.events,
        "retract",
        f"retract requested: {reason}" + ("" if delivered else " (target offline)"),
        origin,
        {"reason": reason, "delivered": delivered, "warnings": list(warnings)},
    )
    (audit, note), failure = await asyncio.gather(record, confirmed(command))
    warnings += [n for n in (note, failure) if n]
    delivered = delivered and failure is None
    return RetractResponse(accepted=True, origin=origin, delivered=delivered, audit=audit, warnings=warnings)


@router.post(
    "/selector",
    summary="Move the selector (Fig. 20a)",
    description="'controller2' or 'force' (force control); bumpless. Refused unless the tip is landed.",
    responses=CONTROL_ERRORS,
)
def selector(body: SelectorRequest, operator: OperatorDep, target: TargetDep, audit: AuditDep) -> SwitchInfo | None:
    try:
        info = target.set_selector(body.position)
    except CommandRefused as exc:
        raise _refused(exc) from None
    audit("selector", f"selector on {body.position}", origin=operator.client)
    return info


@router.post(
    "/force-setpoint",
    summary="Set the force-control setpoint (Delta-f, Hz)",
    description="Bounded by the shipped probe's safe range (the schema's bounds) and by the running loop's limits "
    "(`GET /api/loop` -> limits.setpoint_min_hz/max_hz): 422 outside either.",
    responses=CONTROL_ERRORS,
)
def force_setpoint(body: ForceSetpointRequest, operator: OperatorDep, target: TargetDep, audit: AuditDep) -> dict:
    lim = target.state().limits
    if not lim.setpoint_min_hz <= body.delta_f_hz <= lim.setpoint_max_hz:
        from fastapi.exceptions import RequestValidationError

        raise RequestValidationError([{
            "type": "value_error", "loc": ("body", "delta_f_hz"),
            "msg": f"setpoint {body.delta_f_hz:g} Hz is outside the safe range "
                   f"{lim.setpoint_min_hz:.2f} .. {lim.setpoint_max_hz:.2f} Hz",
        }])  # fmt: skip
    try:
        accepted = target.set_force_setpoint(body.delta_f_hz)
    except CommandRefused as exc:
        raise _refused(exc) from None
    # the loop's own event says origin "loop": this record names who asked
    audit("force_setpoint", f"force setpoint {accepted:g} Hz", origin=operator.client)
    return {"delta_f_hz": accepted}


@router.post(
    "/design",
    summary="Load a design into the live loop",
    description="Refused (409) unless the tip is retracted. The choice survives restarts.",
    responses={**CONTROL_ERRORS, **NOT_FOUND},  # an unknown design_id is a 404 (store.designs.document)
)
def load_design(
    body: LoadDesignRequest, operator: OperatorDep, target: TargetDep, store: StoreDep, audit: AuditDep
) -> dict:
    text = store.designs.document(body.design_id)  # 404 when unknown
    doc = parse_design(json.loads(text), f"design {body.design_id}")
    try:
        target.load_design(doc, body.design_id)
    except CommandRefused as exc:
        raise _refused(exc) from None
    store.settings.set(LOOP_DESIGN_KEY, body.design_id)
    audit("design_loaded", f"design {body.design_id} loaded", origin=operator.client)
    return {"design_id": body.design_id}
