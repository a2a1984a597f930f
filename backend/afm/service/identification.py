"""The service's identification run: the experiments on the live instrument, the fit, the model they give.

One run at a time. :meth:`IdentificationRunner.start` starts the
``identification`` plan on the target between two of its ticks (refused, a
409, unless the tip is retracted) and returns; a thread of the service then
reads every sample of the run from the target's telemetry ring, cuts the
records when the plan ends, fits them (a fraction of a second) and keeps the
model with its evidence for ``GET /api/identification``. A retract stops the
experiments like any plan (the run then fails: "did not complete"). The
records stay in the data folder (``identification/<run_id>/``).
"""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path

from afm.identification import IdentificationError, identify
from afm.identification.experiments import collect_from_target, start_on_target
from afm.model.actuator import load_actuator
from afm_shared.schemas import IdentificationRequest, IdentificationStatus


class RunInProgress(IdentificationError):
    """An identification run is already going on."""


class IdentificationRunner:
    """Runs the identification experiments on ``target`` and fits them; its :meth:`status` is the API's answer.

    Parameters
    ----------
    target : Target
        The live loop's target (the simulated AFM or a board over the wire).
    folder : Path
        Where each run's records go (a folder per run).
    on_done : callable(dict), optional
        Called with an event (``identification_done`` or ``identification_failed``) when a run ends.
    """

    def __init__(self, target, folder: Path, on_done: Callable[[dict], object] | None = None):
        self.target, self.folder, self.on_done = target, folder, on_done
        self._lock = threading.Lock()
        self._status = IdentificationStatus(state="idle")
        self._starting = False

    def status(self) -> IdentificationStatus:
        with self._lock:
            return self._status

    def start(self, req: IdentificationRequest) -> IdentificationStatus:
        """Start the experiments; returns the running status.

        Raises
        ------
        RunInProgress
            A run is going on.
        IdentificationError
            The target refused the plan (the tip not retracted, offline).
        """
        with self._lock:
            if self._status.state == "running" or self._starting:
                raise RunInProgress("an identification run is running: follow it with GET /api/identification")
            self._starting = True
        try:
            # outside the lock: the loop takes the command between two ticks, and GET /api/identification (on the
            # event loop, beside the retract) must never wait for that
            started = start_on_target(self.target)
            run_id = uuid.uuid4().hex[:12]
            status = IdentificationStatus(
                state="running", run_id=run_id, stage=req.stage, started_at=time.time(),
                message="experiments running on the instrument",
            )  # fmt: skip
            with self._lock:
                self._status = status
        finally:
            with self._lock:
                self._starting = False
        threading.Thread(target=self._run, args=(run_id, started, req), name="afm-identification", daemon=True).start()
        return status

    def _run(self, run_id: str, started: tuple[int, float], req: IdentificationRequest) -> None:
        try:
            records, instrument_s = collect_from_target(self.target, started, self.folder / run_id, req.stage)
            result = identify(records, load_actuator(), n_modes=req.modes, name=f"identified: {req.stage}")
        except IdentificationError as exc:
            self._finish(run_id, "failed", str(exc))
            return
        except Exception as exc:  # a bug must end the run as failed, never leave it running
            self._finish(run_id, "failed", f"internal error of the identification: {exc}")
            return
        a = result.actuator
        g, d = a.static_gain_m_per_v, a.delay_s
        summary = [f"{x.name}: fundamental {x.fundamental_hz:.1f} Hz" for x in a.actuators]
        summary += [
            f"mode {i}: ratio {m.frequency_ratio:.3f}, damping {m.damping_ratio:.4f}, participation "
            f"{m.participation:.3f}"
            for i, m in enumerate(a.modes, 1)
        ]
        summary.append(f"static gain {g.min * 1e9:.2f} .. {g.max * 1e9:.2f} nm/V; delay {d.min * 1e6:.1f} .. "
                       f"{d.max * 1e6:.1f} us")  # fmt: skip
        self._finish(
            run_id, "done", f"identified from {len(records)} records", instrument_s=instrument_s,
            actuator=a.model_dump(mode="json"), summary=summary, notes=list(result.notes),
        )  # fmt: skip

    def _finish(self, run_id: str, state: str, message: str, **fields) -> None:
        with self._lock:
            self._status = self._status.model_copy(
                update={"state": state, "message": message, "finished_at": time.time(), **fields}
            )
        if self.on_done is not None:
            self.on_done({
                "kind": f"identification_{state}", "time_s": 0.0, "message": f"identification {run_id}: {message}",
                "detail": {"run_id": run_id},
            })  # fmt: skip
