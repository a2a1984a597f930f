"""``/api/sweeps``: force-distance characterisation sweeps, recorded as they run, and their CSV."""

from __future__ import annotations

import datetime as dt
import math
import secrets
from collections.abc import Iterator
from typing import Annotated

from fastapi import HTTPException, Path, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.responses import StreamingResponse

from afm.plans.sweep import DRIFT_METHOD, drift_line, remove_drift
from afm.service.deps import OperatorDep, SettingsDep, StoreDep, TargetDep
from afm.service.live import SweepRecorder
from afm.service.methods import link_to
from afm.service.routers import CONTROL_ERRORS, NOT_FOUND, api_router
from afm.service.settings import Settings
from afm.targets.target import CommandRefused
from afm_shared.schemas import SweepCreated, SweepRequest, SweepSummary
from afm_shared.sweep_csv import sweep_csv_head, sweep_csv_rows

router = api_router(prefix="/api/sweeps", tags=["sweeps"])

SweepId = Annotated[str, Path(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_-]+$")]


@router.post(
    "",
    status_code=202,
    summary="Start a characterisation sweep",
    description="Controller 2 follows a sine around the force region (its top stops just short of the contact "
    "threshold unless `center_m` is given); samples are committed as they are recorded. Refused (409) unless "
    "the tip is landed. Its length `cycles * 2 pi / omega_rad_s` is at most the setting `max_sweep_duration_s` "
    "(default 600 s: 422 naming omega_rad_s beyond) and its samples, that length times `record_rate_hz`, at most "
    "`max_sweep_samples` (default 3 000 000: 422 naming record_rate_hz beyond).",
    responses={
        **CONTROL_ERRORS,
        202: {
            "links": {
                "GetSweep": link_to("get_sweep_api_sweeps__sweep_id__get", "sweep_id", "follow the sweep"),
            }
        },
    },
)
def start_sweep(
    request: Request,
    body: SweepRequest,
    operator: OperatorDep,
    target: TargetDep,
    store: StoreDep,
    settings: SettingsDep,
) -> SweepCreated:
    check_sweep_size(body, settings)
    sweep_id = "sw-" + dt.datetime.now(dt.UTC).strftime("%Y%m%d-%H%M%S-") + secrets.token_hex(3)
    st = target.state()
    rec = SweepRecorder(
        store,
        request.app.state.writer,
        sweep_id,
        body.model_dump(mode="json"),
        st.design_id,
        target.model_description(),
        events=request.app.state.events,  # a failed write is announced as a storage_fault event
        probe=target.probe,
    )
    try:
        center = target.start_sweep(body, sweep_id, rec)
    except CommandRefused as exc:
        raise HTTPException(409, str(exc)) from None
    # the centre it runs at (as afm sweep's files give it), and whether it was asked for or left to the landing
    rec.params.update(center_m=center, center_from="landing" if body.center_m is None else "request")
    rec.open()  # a store that cannot take the sweep marks it failed (GET says why): never an error, it runs
    # through the writer: a full disk leaves the audit record out (a storage_fault event says so), not the answer
    request.app.state.events.record(
        "sweep_started",
        f"sweep {sweep_id} started (centre {center * 1e9:.1f} nm)",
        origin=operator.client,
        detail={"sweep_id": sweep_id, "center_m": center},
    )
    return SweepCreated(sweep_id=sweep_id)


@router.get("", summary="List the recorded sweeps", description="Newest first.")
def list_sweeps(store: StoreDep) -> list[SweepSummary]:
    return [r.to_summary() for r in store.sweeps.list()]


@router.get(
    "/{sweep_id}.csv",
    summary="A sweep's approach/retract curve as CSV",
    description="Commented metadata header (state, `partial: true` unless the sweep ran to its end, units, "
    "design, sweep parameters with the centre it ran at, model, start time, drift removed, and the curve's figures "
    "as `afm sweep` gives them: max_slope_hz_per_m, loop_area_hz_m, separation_hz, noise_std_hz, separation_sigma, "
    "lag_separation_hz), then "
    "time_s, z_ref_m, z_m, delta_f_hz, delta_f_detrended_hz, u_v, branch, cycle.",
    response_class=Response,
    responses={200: {"content": {"text/csv": {}}}, **NOT_FOUND},
)
def sweep_csv(sweep_id: SweepId, store: StoreDep) -> Response:
    rec = store.sweeps.get(sweep_id)
    # the blocks stored now: a running sweep's CSV is what was recorded when it was asked for
    n_blocks = store.sweeps.block_count(sweep_id)
    # the drift is fitted on the whole record (three columns in memory); the rows then stream block by block
    fit = store.sweeps.read_columns(sweep_id, ("time_s", "z_m", "delta_f_hz"), stop=n_blocks)
    line = drift_line(fit["time_s"], fit["z_m"], fit["delta_f_hz"])
    drift = 0.0 if line is None else float(line[2])
    del fit
    # a record that did not run to its end (interrupted by a crash or a lost link, failed, or still running)
    # says so in its header: a file passed on without the API around it must not pass for a complete sweep
    meta = {
        "sweep_id": sweep_id, "state": rec.state, "partial": "false" if rec.state == "done" else "true",
        "message": " ".join(rec.message.split()),  # one line, whatever the target wrote
        "design_id": rec.design_id, "model": rec.model_desc,
        **{k: v for k, v in rec.params.items()},
        "range_m": 2 * rec.params["amplitude_m"],  # the peak-to-peak, as afm sweep's files give it beside A
        "start_time": dt.datetime.fromtimestamp(rec.created_at, dt.UTC).isoformat(timespec="seconds"),
        "drift_removed": DRIFT_METHOD, "drift_removed_hz_per_s": drift,  # as afm sweep's files say it
        **{k: v for k, v in rec.summary.items()},
    }  # fmt: skip

    def lines() -> Iterator[bytes]:  # run on the thread pool by StreamingResponse, one chunk at a time
        yield sweep_csv_head(meta).encode()
        for block in store.sweeps.iter_blocks(sweep_id, stop=n_blocks):
            block["delta_f_detrended_hz"] = remove_drift(block["time_s"], block["delta_f_hz"], line)
            yield sweep_csv_rows(block).encode()

    return StreamingResponse(
        lines(),
        media_type="text/csv",
        headers={"Content-Disposition": f'attachment; filename="{sweep_id}.csv"'},
    )


@router.get("/{sweep_id}", summary="One sweep", responses=NOT_FOUND)
def get_sweep(sweep_id: SweepId, store: StoreDep) -> SweepSummary:
    return store.sweeps.get(sweep_id).to_summary()


def check_sweep_size(body: SweepRequest, settings: Settings) -> None:
    """422 naming the field when the sweep would last or record more than the settings allow."""
    duration_s = body.cycles * 2 * math.pi / body.omega_rad_s  # omega > 0: at worst inf, never an error
    if not duration_s <= settings.max_sweep_duration_s:
        least = body.cycles * 2 * math.pi / settings.max_sweep_duration_s
        raise _invalid(
            "omega_rad_s",
            f"{body.cycles} cycles at {body.omega_rad_s:g} rad/s last {duration_s:.4g} s, more than the "
            f"{settings.max_sweep_duration_s:g} s a sweep may last (setting max_sweep_duration_s): "
            f"use omega_rad_s >= {least:.4g} or fewer cycles",
        )
    samples = duration_s * body.record_rate_hz
    if samples > settings.max_sweep_samples:
        most = settings.max_sweep_samples / duration_s
        raise _invalid(
            "record_rate_hz",
            f"{duration_s:.4g} s at {body.record_rate_hz:g} Hz record {samples:.4g} samples, more than the "
            f"{settings.max_sweep_samples} a sweep may record (setting max_sweep_samples): "
            f"use record_rate_hz <= {most:.4g} or a shorter sweep",
        )


def _invalid(field: str, message: str) -> RequestValidationError:
    return RequestValidationError([{"type": "value_error", "loc": ("body", field), "msg": message}])
