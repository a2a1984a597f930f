"""The FastAPI application: built by :func:`create_app` from injected settings.

``app.state`` holds what the routes use (see :mod:`afm.service.deps`):

``settings``        the :class:`~afm.service.settings.Settings`
``store``           the open :class:`~afm.store.Store`
``jobs``            the :class:`~afm.service.jobs.JobRunner` (started by the lifespan)
``lease``           the operator control :class:`~afm.service.security.Lease`
``operator_token``  the bearer token of control requests
``token_source``    where that token comes from (a file path or the setting), for messages
``target``          the live-loop target (:class:`afm.targets.target.Target`), or None
``events``          the :class:`~afm.service.live.EventHub` (loop events to clients and the audit log)
``writer``          the :class:`~afm.service.live.Writer` thread of the loop's store writes
``safety``          the executor of retract commands (its own threads: a flood of requests that
                    exhausts the shared thread pool cannot hold up a retract)
``reads``           the executor of the heavy reads anyone may make (a page of events): one thread,
                    so that any number of readers take one thread's share of the GIL from the retract
``started_at``      ``time.monotonic()`` at creation (health's uptime)
"""

from __future__ import annotations

import asyncio
import json
import sqlite3
import time
from collections.abc import AsyncIterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

import afm
from afm.design import default_design_path, parse_design
from afm.errors import AFMError
from afm.service import methods
from afm.service.boundary import RequestBoundary
from afm.service.identification import IdentificationRunner
from afm.service.jobs import JobRunner
from afm.service.live import EventHub, Writer, storage_reason
from afm.service.routers import designs, events, health, identification, jobs, lease, loop, sweeps, telemetry
from afm.service.routers.loop import LOOP_DESIGN_KEY
from afm.service.security import Lease, install_log_scrubber, prepare_data_folder, resolve_operator_token
from afm.service.settings import Settings
from afm.store import BUNDLED_DESIGN_ID, DesignMeta, Store, UnknownIdError
from afm.targets.target import CommandRefused, TargetOffline, check_runs_at, check_within_limits
from afm_shared.schemas import DesignDocument

DESCRIPTION = """Control service of the AFM robust hybrid controller.

Reading is open; control requests (anything that changes the instrument or
starts work) need `Authorization: Bearer <operator token>` and the control
lease, which one `X-AFM-Client` at a time holds (see `/api/lease`).
"""


def create_app(settings: Settings, target: object | None = None, *, live_loop: bool = False) -> FastAPI:
    """Build the service: open the store, create the job runner, register the routers.

    Parameters
    ----------
    settings : Settings
    target : object, optional
        The live-loop target (simulator or TCP hardware).
    live_loop : bool
        Without ``target``: build the one ``settings.target`` names (``afm
        serve`` does), running the design last loaded or the bundled one.
        Neither: the service runs without a loop (health reports it offline).

    Returns
    -------
    FastAPI
        Run it with uvicorn (``afm serve``); its lifespan starts the job
        runner and, at shutdown, stops it and closes the store.

    Raises
    ------
    SettingsError
        The data folder or the operator token cannot be used.
    StoreError
        The database is held by another process or cannot be opened.
    """
    prepare_data_folder(settings.data_dir)  # this user's, private, writable: else a SettingsError
    install_log_scrubber()  # credentials in a URL never reach the access log
    token, token_source = resolve_operator_token(settings)
    store = Store.open(settings.database_file)
    try:
        _ensure_bundled_design(store)
    except BaseException:
        store.close()
        raise
    runner = JobRunner(store, time_limit_s=settings.job_time_limit_s, workers=settings.design_workers)
    writer = Writer()
    hub = EventHub(store, writer)
    safety = ThreadPoolExecutor(max_workers=2, thread_name_prefix="afm-retract")
    reads = ThreadPoolExecutor(max_workers=1, thread_name_prefix="afm-reads")
    if target is None and live_loop:
        try:
            target = make_target(settings, store)
        except BaseException:
            writer.close()
            store.close()
            raise

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        hub.bind(asyncio.get_running_loop())
        runner.add_progress_listener(
            lambda job_id, fraction, message: hub.publish(
                {"kind": "job_progress", "time_s": 0.0, "message": message,
                 "detail": {"job_id": job_id, "progress": fraction}}, origin="jobs")
        )  # fmt: skip
        runner.start()
        unsubscribe = None
        if target is not None:
            unsubscribe = target.subscribe(hub.publish)
            target.start()
        try:
            yield
        finally:
            if target is not None:
                unsubscribe()
                target.stop()
            runner.close()
            safety.shutdown(wait=True)
            reads.shutdown(wait=True, cancel_futures=True)
            writer.close()
            store.close()

    app = FastAPI(title="AFM control service", version=afm.__version__, description=DESCRIPTION, lifespan=lifespan)
    app.state.settings = settings
    app.state.store = store
    app.state.jobs = runner
    app.state.lease = Lease(settings.lease_s)
    app.state.operator_token = token
    app.state.token_source = token_source
    app.state.target = target
    app.state.identification = (
        IdentificationRunner(target, settings.data_dir / "identification", lambda ev: hub.publish(ev, origin="loop"))
        if target is not None
        else None
    )
    app.state.events = hub
    app.state.writer = writer
    app.state.safety = safety
    app.state.reads = reads
    app.state.started_at = time.monotonic()
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(UnknownIdError, _unknown_id)
    app.add_exception_handler(TargetOffline, _target_offline)
    app.add_exception_handler(AFMError, _domain_error)
    app.add_exception_handler(sqlite3.Error, _storage_error)
    methods.install(app)  # a 405 lists every method of its path in Allow
    for module in (health, lease, designs, jobs, loop, identification, sweeps, events, telemetry):
        app.include_router(module.router)
    app.add_middleware(
        RequestBoundary,
        allowed_hosts=settings.host_names,
        control_body_bytes=settings.control_body_bytes,
        upload_body_bytes=settings.upload_body_bytes,
    )
    return app


def make_target(settings: Settings, store: Store):
    """The target ``settings.target`` names, running the design last loaded (or the bundled one)."""
    design_id = store.settings.get(LOOP_DESIGN_KEY, BUNDLED_DESIGN_ID)
    if not store.designs.exists(design_id):
        design_id = BUNDLED_DESIGN_ID
    doc = parse_design(json.loads(store.designs.document(design_id)), f"design {design_id}")

    def bundled() -> tuple[DesignDocument, str]:
        """What a target's link uploads instead of a design its rate could not hold."""
        text = store.designs.document(BUNDLED_DESIGN_ID)
        return parse_design(json.loads(text), f"design {BUNDLED_DESIGN_ID}"), BUNDLED_DESIGN_ID

    spec = settings.target_spec
    if spec.kind == "sim" and settings.loop_process:
        from afm.targets.loop_process import LoopProcessTarget

        # the link checks the design at the child's rate before it uploads it (and the child again)
        return LoopProcessTarget(doc, design_id, sim_file=settings.sim_file, speed=settings.sim_speed, fallback=bundled)
    if spec.kind == "sim":
        from afm.simulation.config import load_sim_config, stage_limits
        from afm.targets.sim import SimTarget

        config = load_sim_config(settings.sim_file)
        try:  # checked when it was loaded, but perhaps at another rate or on another stage (another --sim-file)
            check_within_limits(doc.actuator.limits, stage_limits(config), design_id)
            check_runs_at(doc, design_id, config.sample_rate_hz)
        except CommandRefused as exc:
            store.log_event("design_refused", f"{exc}; the live loop starts with design {BUNDLED_DESIGN_ID} instead")
            doc, design_id = bundled()
        return SimTarget(doc, design_id, config, speed=settings.sim_speed)
    from afm.targets.remote import RemoteTarget

    return RemoteTarget(spec.host, spec.port, doc, design_id, fallback=bundled)


def _ensure_bundled_design(store: Store) -> None:
    """Store the shipped default design at the first start of a data folder (id ``paper-default``)."""
    if store.designs.exists(BUNDLED_DESIGN_ID):
        return
    path = default_design_path()
    text = path.read_text()
    doc = parse_design(json.loads(text), str(path))
    store.designs.add(BUNDLED_DESIGN_ID, text, DesignMeta.of(doc), "bundled")


def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    """422 listing each problem with its location, plus a one-line message.

    FastAPI's default echoes the offending input and the raw error context,
    which may hold values JSON cannot encode (the response would then fail
    with a 500); only the location, message and type are returned here.
    """
    problems = []
    for e in exc.errors():
        msg = str(e.get("msg", "invalid")).removeprefix("Value error, ")
        if e.get("type") == "json_invalid":  # the parser's reason is in the context
            msg += f": {e.get('ctx', {}).get('error', 'not valid JSON')}"
        problems.append(
            {
                "loc": [x if isinstance(x, int) else str(x) for x in e.get("loc", ())],
                "msg": msg,
                "type": str(e.get("type", "value_error")),
            }
        )
    message = "; ".join(f"{'.'.join(map(str, p['loc'])) or 'request'}: {p['msg']}" for p in problems)
    return JSONResponse(status_code=422, content={"detail": problems, "message": message})


def _unknown_id(request: Request, exc: UnknownIdError) -> JSONResponse:
    return JSONResponse(status_code=404, content={"detail": str(exc)})


def _target_offline(request: Request, exc: TargetOffline) -> JSONResponse:
    """The loop target did not answer: the command may not have reached it (its watchdog protects the tip)."""
    return JSONResponse(status_code=503, content={"detail": str(exc)})


def _domain_error(request: Request, exc: AFMError) -> JSONResponse:
    """A domain error a route did not map itself: the request cannot be done as given."""
    return JSONResponse(status_code=400, content={"detail": str(exc)})


def _storage_error(request: Request, exc: sqlite3.Error) -> JSONResponse:
    """The database failed under a route (a full disk, a damaged page): 503 saying so, not a bare 500."""
    return JSONResponse(status_code=503, content={"detail": f"the service's store failed: {storage_reason(exc)}"})
