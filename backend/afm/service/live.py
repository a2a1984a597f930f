"""The service's side of the live loop: events fan-out, audit log, sweep recording.

The loop target runs in its own thread (simulator) or on a board (TCP); it
calls back from that thread. Nothing here may block it: events go into
bounded per-client queues on the event loop (``call_soon_threadsafe``) and
into the audit log through a writer thread; sweep samples are buffered and
committed block by block by the same writer, so a slow disk delays only the
writer, never the loop.

A failed write is a fact the service reports, not a log line: the writer
hands the failure to whoever submitted the write (a future, an ``on_error``
callback); a sweep whose block cannot be stored is marked ``failed`` with the
reason at once; every failure is published as a ``storage_fault`` event (the
UI and ``/ws/telemetry`` show it); and :meth:`EventHub.record` tells a
command route whether its audit record reached the disk.
"""

from __future__ import annotations

import asyncio
import json
import logging
import queue
import sqlite3
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout

import numpy as np

from afm.errors import AFMError
from afm.plans.sweep import curve_figures, detrend
from afm.simulation.probe import ProbeParams, load_probe
from afm.store import Store
from afm.store.db import StoreError, to_json
from afm_shared.schemas import SWEEP_RECORDED_COLUMNS

log = logging.getLogger("afm.service")

#: samples per committed sweep block (0.1 s at 50 kHz): what a crash can lose at most
BLOCK_SAMPLES = 5000


class Writer:
    """One background thread that performs store writes in order.

    :meth:`submit` never blocks (the loop thread and the event loop call it)
    and returns a :class:`~concurrent.futures.Future` of the write: whoever
    submitted a write learns whether it reached the disk, from the future or
    from ``on_error`` (called on the writer thread with the exception). A
    failed write does not stop the ones after it.
    """

    def __init__(self) -> None:
        self._q: queue.Queue = queue.Queue()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="afm-store-writer", daemon=True)
        self._thread.start()

    def submit(self, fn: Callable[[], object], on_error: Callable[[BaseException], object] | None = None) -> Future:
        """Queue ``fn``; its future holds its result, or the exception the write raised."""
        fut: Future = Future()
        if self._closed:
            exc = StoreError("the store writer is stopped: the write was not done")
            fut.set_exception(exc)
            _report(on_error, exc)
            return fut
        self._q.put((fn, fut, on_error))
        return fut

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            fn, fut, on_error = item
            if not fut.set_running_or_notify_cancel():
                continue
            try:
                result = fn()
            except Exception as exc:  # one failed write must not stop the others
                log.error("store write failed: %s", storage_reason(exc), exc_info=not _is_storage_error(exc))
                fut.set_exception(exc)
                _report(on_error, exc)
            else:
                fut.set_result(result)

    def flush(self, timeout: float = 10.0) -> bool:
        """Wait until every write submitted before is done; False if that took longer than ``timeout``."""
        try:
            self.submit(lambda: None).exception(timeout)
        except FutureTimeout:
            return False
        return True

    def close(self) -> None:
        self.flush()
        self._closed = True
        self._q.put(None)
        self._thread.join(timeout=5)


def _report(on_error: Callable[[BaseException], object] | None, exc: BaseException) -> None:
    if on_error is None:
        return
    try:
        on_error(exc)
    except Exception:
        log.exception("reporting a failed store write failed")


def _is_storage_error(exc: BaseException) -> bool:
    return isinstance(exc, (sqlite3.Error, OSError, StoreError))


def storage_reason(exc: BaseException) -> str:
    """One line saying why a store write failed, e.g. ``database or disk is full``."""
    if isinstance(exc, sqlite3.Error):
        return str(exc) or type(exc).__name__
    if isinstance(exc, OSError):
        return exc.strerror or str(exc)
    if isinstance(exc, StoreError):
        return str(exc)
    return f"{type(exc).__name__}: {exc}"


class EventHub:
    """Fans loop events out to WebSocket clients (bounded queues) and to the audit log."""

    def __init__(self, store: Store, writer: Writer, maxsize: int = 1000):
        self.store, self.writer, self.maxsize = store, writer, maxsize
        self._clients: set[asyncio.Queue] = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._lock = threading.Lock()
        self._audit_failing = False

    def bind(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop

    def subscribe(self) -> asyncio.Queue:
        q: asyncio.Queue = asyncio.Queue(self.maxsize)
        with self._lock:
            self._clients.add(q)
        return q

    def unsubscribe(self, q: asyncio.Queue) -> None:
        with self._lock:
            self._clients.discard(q)

    def publish(self, ev: dict, origin: str = "loop") -> Future | None:
        """From any thread: log the event and hand it to every client.

        The detail is made plain JSON here (numpy values as numbers, undefined ones as null), once, so that
        no client's stream can fail on an event it cannot encode.

        Returns
        -------
        Future or None
            The audit write (None for the kinds that are not logged). A failed
            write is also announced to the clients as a ``storage_fault``
            event (once until a write succeeds again).
        """
        ev = self._event(ev)
        fut = None if ev["kind"] in ("protocol_phase", "job_progress") else self._log(ev, origin)
        self._fan_out(ev)
        return fut

    def _event(self, ev: dict) -> dict:
        detail = json.loads(to_json(ev.get("detail") or {}, "event detail"))
        return {"type": "event", "wall_time": ev.get("wall_time", time.time()), "time_s": 0.0, **ev, "detail": detail}

    def _log(self, ev: dict, origin: str) -> Future:
        kind, message, detail = ev["kind"], ev["message"], ev["detail"]

        def write() -> None:
            self.store.log_event(kind, message, origin=origin, detail=detail)
            self._audit_failing = False

        # a storage fault's own record is not reported again when it fails: the disk it reports is the cause
        return self.writer.submit(
            write, on_error=None if kind == "storage_fault" else lambda exc: self._audit_failed(kind, exc)
        )

    def record(
        self,
        kind: str,
        message: str,
        origin: str,
        detail: dict | None = None,
        timeout_s: float = 2.0,
        *,
        broadcast: bool = False,
    ) -> str | None:
        """Write an audit event through the writer thread and wait (at most ``timeout_s``) until it is on disk.

        For the command routes, which run on worker threads (never call it on
        the event loop: the retract's :func:`afm.service.retract.write_audit`
        waits there). Never raises for a
        storage failure: the command already ran, the response says what
        happened to its record. ``broadcast`` also hands the event to the
        WebSocket clients (only for the kinds of
        :class:`~afm_shared.schemas.EventMsg`, which the clients parse).

        Returns
        -------
        str or None
            None when the record is written; otherwise a warning for the
            response (the command ran, its record failed or is still queued).
        """
        fut = self.submit_record(kind, message, origin, detail, broadcast)
        try:
            exc = fut.exception(timeout_s)
        except FutureTimeout:
            return _late_warning(kind, timeout_s)
        return None if exc is None else _failed_warning(kind, exc)

    def submit_record(self, kind: str, message: str, origin: str, detail: dict | None, broadcast: bool) -> Future:
        ev = self._event({"kind": kind, "message": message, "detail": detail or {}})
        fut = self._log(ev, origin)
        if broadcast:
            self._fan_out(ev)
        return fut

    def storage_fault(self, reason: str, message: str, detail: dict | None = None, origin: str = "service") -> None:
        """Announce a failed store write (``storage_fault`` event, to the clients at once and to the log)."""
        log.error("storage fault: %s", message)
        self.publish(
            {"kind": "storage_fault", "message": message, "detail": {"reason": reason, **(detail or {})}}, origin
        )

    def _audit_failed(self, kind: str, exc: BaseException) -> None:
        if self._audit_failing:  # a full disk fails every write: one event per streak, not one per write
            return
        self._audit_failing = True
        reason = storage_reason(exc)
        self.storage_fault(
            reason, f"the audit log cannot be written ({reason}): the {kind} event is not recorded", {"event": kind}
        )

    def _fan_out(self, ev: dict) -> None:
        loop = self._loop
        if loop is None:
            return
        with self._lock:
            clients = list(self._clients)
        for q in clients:
            loop.call_soon_threadsafe(_offer, q, ev)


def _late_warning(kind: str, timeout_s: float) -> str:
    return (
        f"the command ran, but its audit record ({kind}) was not written within {timeout_s:g} s "
        "(the store is slow or stuck); it stays queued"
    )


def _failed_warning(kind: str, exc: BaseException) -> str:
    return f"the command ran, but its audit record ({kind}) could not be written: {storage_reason(exc)}"


def _offer(q: asyncio.Queue, item: dict) -> None:
    if q.full():  # a stalled client loses its oldest events, never the loop's time
        q.get_nowait()
    q.put_nowait(item)


class SweepRecorder:
    """The sink of one sweep: buffers the loop's samples and commits them block by block.

    Created before the sweep is started; :meth:`open` registers it in the
    store once the target accepted it (a refused sweep leaves no record).
    Blocks that arrive before are kept and written in order.

    A block that cannot be written (a full disk, an I/O error) ends the
    record there and then: the sweep is marked ``failed`` with the reason
    (:meth:`~afm.store.sweeps.SweepRepository.mark_fault`, kept in memory
    too if even that cannot be written), a ``storage_fault`` event is
    published, and the later blocks are dropped, so that what is stored is
    the sweep's beginning without a gap and never passes for a complete sweep.
    """

    def __init__(
        self,
        store: Store,
        writer: Writer,
        sweep_id: str,
        params: dict,
        design_id: str | None,
        model_desc: object,
        events: EventHub | None = None,
        probe: ProbeParams | None = None,
    ):
        self.store, self.writer, self.sweep_id, self.events = store, writer, sweep_id, events
        self.params, self.design_id, self.model_desc = params, design_id, model_desc
        self.probe = probe  # the detection level and the PLL's lag of the curve's analysis (default: bundled)
        self._buf: list[dict[str, np.ndarray]] = []
        self._n = 0
        self._index = 0
        self._opened = False
        self._pending: list[Callable[[], object]] = []
        self._lock = threading.Lock()
        self.fault: str | None = None  # set on the writer thread by the first failed write
        self._stored = 0  # samples durably written (writer thread)
        self._unstored = False  # the store could not even register the sweep

    def open(self) -> None:
        """Register the sweep in the store; if the store cannot take it, the sweep is served as failed from memory.

        Never raises for a storage failure: the sweep already runs on the
        instrument, and the API must say so (``failed``, "nothing of it is
        stored") rather than answer an error for a command that ran.
        """
        try:
            self.store.sweeps.create(self.sweep_id, self.params, self.design_id, self.model_desc)
        except (sqlite3.Error, OSError) as exc:
            reason = storage_reason(exc)
            self.fault = f"storage fault: {reason}; the sweep runs on the instrument but nothing of it is stored"
            self._unstored = True
            self.store.sweeps.remember_unstored(self.sweep_id, self.params, self.design_id, self.model_desc, self.fault)
            if self.events is not None:
                self.events.storage_fault(
                    reason, f"sweep {self.sweep_id}: {self.fault}", {"sweep_id": self.sweep_id, "n_samples_stored": 0}
                )
        with self._lock:
            self._opened = True
            pending, self._pending = self._pending, []
        for fn in pending:
            self.writer.submit(fn, on_error=self._write_failed)

    def _submit(self, fn: Callable[[], object]) -> None:
        with self._lock:
            if not self._opened:
                self._pending.append(fn)
                return
        self.writer.submit(fn, on_error=self._write_failed)

    def block(self, columns: dict[str, np.ndarray]) -> None:
        """From the loop thread: keep the samples; hand a full block to the writer."""
        self._buf.append({c: np.asarray(columns[c]) for c in SWEEP_RECORDED_COLUMNS})
        self._n += len(columns["time_s"])
        if self._n >= BLOCK_SAMPLES:
            self._flush_block()

    def _flush_block(self) -> None:
        if not self._buf:
            return
        cols = {c: np.concatenate([b[c] for b in self._buf]) for c in SWEEP_RECORDED_COLUMNS}
        index = self._index
        self._index += 1
        self._buf, self._n = [], 0
        self._submit(lambda: self._append(index, cols))

    def _append(self, index: int, cols: dict[str, np.ndarray]) -> None:
        if self.fault is not None:  # the record already ended at the fault: no block after a gap
            return
        self.store.sweeps.append_block(self.sweep_id, index, cols)
        self._stored += len(cols["time_s"])

    def done(self, state: str, message: str, summary: dict) -> None:
        """From the loop thread: the last block, then the verdict with the curve's slopes."""
        self._flush_block()
        self._submit(lambda: self._finish(state, message, summary))

    def _write_failed(self, exc: BaseException) -> None:
        """On the writer thread: a block or the verdict could not be stored."""
        if self.fault is not None:
            return
        reason = storage_reason(exc)
        self.fault = (
            f"storage fault: {reason}; the record ends after {self._stored} samples "
            "(the rest of the sweep is not stored)"
        )
        self.store.sweeps.mark_fault(self.sweep_id, self.fault)
        if self.events is not None:
            self.events.storage_fault(
                reason,
                f"sweep {self.sweep_id}: {self.fault}",
                {"sweep_id": self.sweep_id, "n_samples_stored": self._stored},
            )

    def _finish(self, state: str, message: str, summary: dict) -> None:
        if self._unstored:  # nothing to analyse; the verdict goes to the record kept in memory
            verdict = f"{self.fault}; the loop reported: {state}" + (f" ({message})" if message else "")
            self.store.sweeps.remember_unstored(self.sweep_id, self.params, self.design_id, self.model_desc, verdict)
            return
        summary = dict(summary)
        try:
            cols = self.store.sweeps.read_columns(self.sweep_id)
            # on the Delta-f the CSV gives detrended (its drift fitted on the whole record, as there), with the
            # figures afm sweep's files give
            cols["delta_f_detrended_hz"] = detrend(cols["time_s"], cols["z_m"], cols["delta_f_hz"])[0]
            summary.update(curve_figures(cols, self.probe or load_probe()).header())
        except AFMError as exc:  # too short a record: the verdict still goes in
            summary["analysis"] = str(exc)
        if self.fault is not None:  # the loop's verdict is kept, after the reason the record is incomplete
            summary["storage_fault"] = self.fault
            message = f"{self.fault}; the loop reported: {state}" + (f" ({message})" if message else "")
            state = "failed"
        self.store.sweeps.finish(self.sweep_id, state, message, summary)
