"""``/api/designs``: the stored designs, and design jobs to make new ones."""

from __future__ import annotations

from typing import Annotated

from fastapi import HTTPException, Path, Response
from fastapi.exceptions import RequestValidationError

from afm.design import load_preset
from afm.design.build import check_implementation, resolve_model, spec_actuator
from afm.errors import ModelFileError, SpecError
from afm.service.deps import JobsDep, OperatorDep, SettingsDep, StoreDep
from afm.service.jobs import QueueFull
from afm.service.methods import link_to
from afm.service.routers import CONTROL_ERRORS, NOT_FOUND, api_router
from afm_shared.schemas import (
    ACTUATOR_FILE_REFUSED,
    DesignDocument,
    DesignRequest,
    DesignSpec,
    DesignSummary,
    ErrorResponse,
    JobCreated,
    ModelRef,
)

#: seconds a client refused for a full queue is told to wait (a small design takes a few seconds)
RETRY_AFTER_S = 10

router = api_router(prefix="/api/designs", tags=["designs"])

DesignId = Annotated[str, Path(min_length=1, max_length=64, description="a design id from GET /api/designs")]


@router.get("", summary="List the stored designs", description="The bundled default first, then job results.")
def list_designs(store: StoreDep) -> list[DesignSummary]:
    return [d.to_summary() for d in store.designs.list()]


@router.get(
    "/{design_id}",
    summary="One design document",
    description="The document exactly as `afm design --out` writes it (format afm-design/1).",
    response_class=Response,
    responses={200: {"model": DesignDocument, "content": {"application/json": {}}}, **NOT_FOUND},
)
def get_design(design_id: DesignId, store: StoreDep) -> Response:
    return Response(store.designs.document(design_id), media_type="application/json")


@router.post(
    "",
    status_code=202,
    summary="Start a design job",
    description=(
        "Validates the preset name or spec, then queues the synthesis; poll `GET /api/jobs/{job_id}`. "
        "When the job is done its `result_id` is the new design's id. The actuator model comes inline "
        "(`spec.actuator_model`) or by name (`spec.actuator_name`): the service reads no file a client names. "
        "A client may have a few jobs queued or running (setting `max_jobs_per_client`, default 4): 429 beyond; "
        "a job running longer than the setting `job_time_limit_s` (default 600 s) is stopped and fails."
    ),
    responses={
        **CONTROL_ERRORS,
        202: {
            "links": {
                "GetJob": link_to("get_job_api_jobs__job_id__get", "job_id", "follow the job"),
                "CancelJob": link_to("cancel_job_api_jobs__job_id__delete", "job_id", "cancel the job"),
            }
        },
        429: {
            "model": ErrorResponse,
            "description": "this client already has as many jobs queued or running as it may have",
            "headers": {"Retry-After": {"schema": {"type": "integer"}, "description": "seconds to wait"}},
        },
    },
)
def create_design(
    body: DesignRequest, operator: OperatorDep, jobs: JobsDep, settings: SettingsDep, response: Response
) -> JobCreated:
    spec = _spec_of(body)
    try:
        job = jobs.submit(spec, origin=operator.client, max_active=settings.max_jobs_per_client)
    except QueueFull as exc:
        raise HTTPException(429, str(exc), headers={"Retry-After": str(RETRY_AFTER_S)}) from None
    response.headers["Location"] = f"/api/jobs/{job.job_id}"
    return JobCreated(job_id=job.job_id)


def _invalid(loc: tuple[str | int, ...], message: str) -> RequestValidationError:
    return RequestValidationError([{"type": "value_error", "loc": loc, "msg": message}])


def _spec_of(body: DesignRequest) -> DesignSpec:
    """The spec to synthesise, refused now (422) rather than failing later in the worker."""
    if body.preset is not None:
        try:
            return load_preset(body.preset)
        except SpecError as exc:
            raise _invalid(("body", "preset"), str(exc)) from None
    spec = body.spec
    if spec.actuator_file is not None:  # the schema refuses it already; never let a path reach the file system
        raise _invalid(("body", "spec", "actuator_file"), ACTUATOR_FILE_REFUSED)
    # the model, its points and the implemented check's size are checked here: they are cheap and a wrong one
    # (an actuator the model does not have) would only fail in the worker
    where = "actuator_model" if spec.actuator_model is not None else "actuator_name"
    try:
        params = spec_actuator(spec)
    except ModelFileError as exc:
        raise _invalid(("body", "spec", where), str(exc).removeprefix("actuator_model: ")) from None
    for name in ("c1", "c2"):
        cspec = getattr(spec, name)
        refs = [(("nominal",), cspec.nominal)]
        refs += [(("blocks", i, "model"), b.model) for i, b in enumerate(cspec.blocks) if isinstance(b.model, ModelRef)]
        for loc, ref in refs:
            try:
                resolve_model(params, ref)
            except SpecError as exc:
                raise _invalid(("body", "spec", name, *loc), str(exc)) from None
    try:
        check_implementation(spec, params)
    except SpecError as exc:
        raise _invalid(("body", "spec", "implementation", "sample_rate_hz"), str(exc)) from None
    return spec
