"""Design jobs: each synthesis runs in a worker process of its own.

A synthesis is seconds of pure-Python and numpy work. Run in the service
process, it would hold the GIL against the live loop's thread; so every job
gets a fresh process (``spawn`` context: no copy of the service's threads,
sockets or database connections), started at a lower scheduling priority
so that on a 2-core machine the loop still wins the CPU. One job runs at a
time; the others wait in order. The worker forks the processes that score
its searches' candidates (``Settings.design_workers``: a core is left to
the loop; with two or more, c2 is synthesised in one of them beside c1),
which inherit its priority and die with it. The worker reports
over a pipe: progress messages, then the design document or an error. A
fresh process per job also makes cancelling simple: the process is
terminated.

The jobs table is the truth: a job's state is written there by this module
only, under one lock, so a job cannot be both cancelled and done.
"""

from __future__ import annotations

import atexit
import contextlib
import json
import logging
import multiprocessing
import os
import queue
import signal
import threading
import time
import traceback
import uuid
from collections.abc import Callable
from dataclasses import asdict, dataclass
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess
from pathlib import Path

from afm.children import die_with_parent
from afm.design import dumps_design, parse_spec, run_design
from afm.errors import AFMError
from afm.store import DesignMeta, JobRecord, Store
from afm_shared.schemas import DesignSpec

log = logging.getLogger(__name__)

#: ``listener(job_id, fraction, message)``: called on the runner's thread at every change of a job
ProgressListener = Callable[[str, float, str], None]

#: seconds between two routine progress messages of the worker (milestones are always sent)
PROGRESS_INTERVAL_S = 0.1
#: design workers run this much below the service (nice): the live loop and the UI keep the CPU they need
DESIGN_WORKER_NICENESS = 10
#: a design worker's ``/proc/self/oom_score_adj``: the most (1000), so that a machine out of memory ends the
#: design job, which fails saying so, and not the live loop, the service or the UI
DESIGN_WORKER_OOM_SCORE_ADJ = 1000


def _first_to_go_when_memory_runs_out() -> None:
    """Offer this process to Linux's out-of-memory killer first (raising one's own score needs no privilege)."""
    with contextlib.suppress(OSError):  # not Linux, or no /proc: the specs' size bounds are what is left
        Path("/proc/self/oom_score_adj").write_text(f"{DESIGN_WORKER_OOM_SCORE_ADJ}\n")


class JobConflict(AFMError):
    """The job cannot do that in its current state (the service answers 409)."""


class QueueFull(AFMError):
    """A client has as many unfinished jobs as it may have (the service answers 429)."""


def design_worker(spec_json: str, conn: Connection, parent_pid: int, workers: int = 1) -> None:
    """Body of a worker process: synthesise the design and report over ``conn``.

    Messages: ``("progress", fraction, message)`` any number of times, then
    exactly one of ``("done", document_json, meta_dict)`` or
    ``("failed", message)``.
    """
    die_with_parent(parent_pid)  # a killed service takes its worker along
    os.nice(DESIGN_WORKER_NICENESS)  # the service process (the live loop) must keep priority
    _first_to_go_when_memory_runs_out()
    last = 0.0

    def progress(fraction: float, message: str) -> None:
        nonlocal last
        now = time.monotonic()
        # the search reports every generation; a few messages per second are enough for a progress bar
        if "generation" in message and now - last < PROGRESS_INTERVAL_S:
            return
        last = now
        conn.send(("progress", float(fraction), message))

    try:
        # the scoring workers are forked from here: they share this process's priority and die with it
        doc = run_design(parse_spec(json.loads(spec_json), "spec"), workers=workers, progress=progress).to_document()
        conn.send(("done", dumps_design(doc), asdict(DesignMeta.of(doc))))
    except AFMError as exc:
        conn.send(("failed", str(exc)))
    except Exception as exc:
        traceback.print_exc()  # a bug: keep the traceback in the service's log
        conn.send(("failed", f"internal error in the synthesis ({type(exc).__name__}: {exc})"))
    finally:
        conn.close()


def _ended_without_result(exitcode: int | None) -> str:
    """Why a job failed whose worker ended without sending its result."""
    if exitcode is not None and exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = f"signal {-exitcode}"
        # the kernel's out-of-memory killer sends SIGKILL, and the worker is its first choice
        hint = " (the machine ran out of memory, or someone killed it)" if -exitcode == signal.SIGKILL else ""
        return f"the worker process was killed by {name}{hint}"
    return f"the worker process ended without a result (exit code {exitcode})"


@dataclass
class _Running:
    job_id: str
    process: BaseProcess


class JobRunner:
    """Queue and run design jobs, one at a time, each in a worker process.

    Parameters
    ----------
    store : Store
        Where jobs and resulting designs are kept.
    context : str
        Multiprocessing start method; ``"spawn"`` so that the worker
        inherits nothing of the service's threads.
    time_limit_s : float or None
        Wall time a job may run (from its worker's start); a job still
        running then has its worker terminated, as a cancel does, and fails
        saying so. None: no limit.
    workers : int
        Processes the worker forks to score a search's candidates
        (:func:`afm.synthesis.robustify.scoring_map`); they die with it.

    Notes
    -----
    Call :meth:`start` once (the app's lifespan does) and :meth:`close` at
    shutdown. Listeners added with :meth:`add_progress_listener` are called
    on the runner's own thread: hand over to an event loop with
    ``loop.call_soon_threadsafe`` rather than doing slow work in them.
    """

    def __init__(self, store: Store, *, context: str = "spawn", time_limit_s: float | None = None, workers: int = 1):
        self._store = store
        self._time_limit_s = time_limit_s
        self._workers = workers
        self._active: dict[str, str] = {}  # job id -> origin, of the jobs queued or running (under _lock)
        self._ctx = multiprocessing.get_context(context)
        self._pending: queue.SimpleQueue[str | None] = queue.SimpleQueue()
        self._lock = threading.Lock()  # every state change of a job happens under it
        self._running: _Running | None = None
        self._listeners: list[ProgressListener] = []
        self._thread: threading.Thread | None = None
        self._closing = False

    def add_progress_listener(self, listener: ProgressListener) -> None:
        """Call ``listener(job_id, fraction, message)`` whenever a job progresses or finishes."""
        self._listeners.append(listener)

    def start(self) -> None:
        self._thread = threading.Thread(target=self._dispatch, name="afm-design-jobs", daemon=True)
        self._thread.start()
        # the worker is not a daemonic process (see _run): a service leaving without close() must still end it,
        # and before multiprocessing's own exit handler, which would wait for it (handlers run last in first)
        atexit.register(self._end_worker)

    def _end_worker(self) -> None:
        with self._lock:
            if self._running is not None:
                self._running.process.terminate()

    def active_count(self, origin: str) -> int:
        """Jobs of ``origin`` queued or running."""
        with self._lock:
            return sum(1 for o in self._active.values() if o == origin)

    def submit(self, spec: DesignSpec, *, origin: str, max_active: int | None = None) -> JobRecord:
        """Queue a design of ``spec`` (already validated); returns the queued job.

        Raises
        ------
        QueueFull
            ``origin`` already has ``max_active`` jobs queued or running.
        """
        job_id = uuid.uuid4().hex
        with self._lock:
            mine = sum(1 for o in self._active.values() if o == origin)
            if max_active is not None and mine >= max_active:
                raise QueueFull(
                    f"client {origin!r} has {mine} design jobs queued or running, the most a client may have "
                    f"({max_active}): wait for one to finish or cancel one"
                )
            rec = self._store.jobs.create(job_id, "design", spec.model_dump(mode="json"))
            self._active[job_id] = origin
        self._store.log_event(
            "job_submitted",
            f"design job {job_id} for spec {spec.name!r} queued",
            origin=origin,
            detail={"job_id": job_id},
        )
        self._pending.put(job_id)
        return rec

    def cancel(self, job_id: str, *, origin: str) -> JobRecord:
        """Cancel a queued or running job (a running worker is terminated).

        Raises
        ------
        UnknownIdError
            No such job.
        JobConflict
            The job has already finished.
        """
        with self._lock:
            rec = self._store.jobs.get(job_id)
            if rec.finished:
                raise JobConflict(f"job {job_id} is already {rec.state}; only queued or running jobs can be cancelled")
            self._store.jobs.finish(job_id, "cancelled", f"cancelled by {origin}")
            self._active.pop(job_id, None)
            if self._running is not None and self._running.job_id == job_id:
                self._running.process.terminate()
        self._store.log_event(
            "job_cancelled", f"design job {job_id} cancelled", origin=origin, detail={"job_id": job_id}
        )
        rec = self._store.jobs.get(job_id)
        self._notify(job_id, rec.progress, rec.message)
        return rec

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop: terminate a running worker (its job fails as interrupted) and end the thread."""
        atexit.unregister(self._end_worker)
        with self._lock:
            self._closing = True
        self._end_worker()
        self._pending.put(None)
        if self._thread is not None:
            self._thread.join(timeout_s)

    def _dispatch(self) -> None:
        while (job_id := self._pending.get()) is not None:
            try:
                self._run(job_id)
            except Exception:
                # the runner must survive a broken job: record it and take the next one
                log.exception("design job %s could not be run", job_id)
                self._finish_if_open(job_id, "failed", "internal error while running the job (see the service log)")

    def _run(self, job_id: str) -> None:
        with self._lock:
            if self._closing:
                return
            rec = self._store.jobs.get(job_id)
            if rec.state != "queued":  # cancelled while it waited
                self._active.pop(job_id, None)
                return
            receiver, sender = self._ctx.Pipe(duplex=False)
            proc = self._ctx.Process(
                target=design_worker,
                args=(json.dumps(rec.spec), sender, os.getpid(), self._workers),
                name=f"afm-design-{job_id[:8]}",
                # not daemonic: a daemonic process may not start processes, and the worker forks its scoring
                # workers. It still ends with the service: terminated by close() or at exit, and sent SIGTERM by
                # the kernel if the service is killed (die_with_parent)
                daemon=False,
            )
            proc.start()
            sender.close()  # the worker holds the only write end: its exit is our EOF
            self._running = _Running(job_id, proc)
            self._store.jobs.start(job_id, "worker process started")
        self._notify(job_id, 0.0, "worker process started")
        try:
            outcome = self._follow(job_id, receiver)
        finally:
            receiver.close()
            proc.join(5.0)
            if proc.is_alive():
                proc.kill()
                proc.join()
            with self._lock:
                self._running = None
        self._settle(job_id, outcome, proc.exitcode)

    def _follow(self, job_id: str, receiver: Connection) -> tuple | None:
        """Relay the worker's progress until its result; None if it died without one.

        Past the time limit the worker is terminated (as a cancel does) and the
        job's outcome is a failure saying so.
        """
        deadline = None if self._time_limit_s is None else time.monotonic() + self._time_limit_s
        while True:
            try:
                # checked before every message: a busy worker reports ten times a second, on and on
                if deadline is not None:
                    if time.monotonic() >= deadline:
                        return self._stop_overdue(job_id)
                    if not receiver.poll(max(0.0, min(deadline - time.monotonic(), 1.0))):
                        continue
                msg = receiver.recv()
            except (EOFError, OSError):
                return None
            if msg[0] != "progress":
                return msg
            _, fraction, message = msg
            self._store.jobs.progress(job_id, fraction, message)
            self._notify(job_id, self._store.jobs.get(job_id).progress, message)

    def _stop_overdue(self, job_id: str) -> tuple:
        """Terminate the worker of a job past the time limit (as a cancel does); the job's failed outcome."""
        with self._lock:
            if self._running is not None and self._running.job_id == job_id:
                self._running.process.terminate()
        return (
            "failed",
            f"stopped after {self._time_limit_s:g} s, the time limit of a design job "
            "(service setting job_time_limit_s): reduce the search budget (popsize, maxiter, "
            "max_iterations, analysis_steps) or the number of searched poles",
        )

    def _settle(self, job_id: str, outcome: tuple | None, exitcode: int | None) -> None:
        with self._lock:
            self._active.pop(job_id, None)
            if self._store.jobs.get(job_id).finished:  # cancelled meanwhile: its result is discarded
                return
            if outcome is None:
                why = "interrupted by a service shutdown" if self._closing else _ended_without_result(exitcode)
                self._store.jobs.finish(job_id, "failed", why)
            elif outcome[0] == "done":
                _, document, meta = outcome
                design_id = uuid.uuid4().hex
                with self._store.db.transaction():  # the design and the job's result appear together
                    self._store.designs.add(design_id, document, DesignMeta(**meta), "job")
                    self._store.jobs.finish(job_id, "done", "done", result_id=design_id)
            else:
                self._store.jobs.finish(job_id, "failed", outcome[1])
        rec = self._store.jobs.get(job_id)
        self._store.log_event(
            "job_finished", f"design job {job_id} {rec.state}: {rec.message}", detail={"job_id": job_id}
        )
        self._notify(job_id, rec.progress, rec.message)

    def _finish_if_open(self, job_id: str, state: str, message: str) -> None:
        with self._lock:
            self._active.pop(job_id, None)
            if not self._store.jobs.get(job_id).finished:
                self._store.jobs.finish(job_id, state, message)

    def _notify(self, job_id: str, fraction: float, message: str) -> None:
        for listener in self._listeners:
            try:
                listener(job_id, fraction, message)
            except Exception:
                log.exception("progress listener %r failed", listener)
