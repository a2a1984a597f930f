"""The simulated AFM as a live-loop target, paced to real time in its own thread.

The compiled loop releases the GIL, so HTTP requests, WebSocket clients and
(separate-process) synthesis jobs never delay it; the thread only holds the
GIL for the bookkeeping between chunks. Every command is queued and carried
out by the loop thread between two chunks (at most one tick, 1 ms, later),
so the simulator is only ever touched by that thread.

A tick is late when the simulated time lags the wall clock by more than
``max_lag_s`` at its start: that is a deadline miss, counted and exposed.
The pace is real time by default; ``speed`` runs the simulated instrument
faster (or slower) than the wall clock, e.g. for demonstrations and the
test suite: the physics, the plans and every record stay in simulated time.

Whatever happens in a tick ends in a known state: a safety trip or a sensor
fault with no protocol running gets a supervisor to report it and finish
the retract; a diverged simulation restarts the simulated instrument
retracted; an unexpected error is logged and reported as a fault, and the
loop goes on retracting.
"""

from __future__ import annotations

import logging
import queue
import sys
import threading
import time
from collections.abc import Callable, Mapping
from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np

from afm.errors import AFMError
from afm.plans.plan import Plan, load_plan
from afm.plans.supervisor import RETRACT_PHASES, Supervisor, sim_margins
from afm.plans.sweep import SweepSink, SweepStream, sweep_center, sweep_plan
from afm.realtime import normal_scheduling, request_real_time
from afm.simulation import kernel as kn
from afm.simulation.config import SimConfig, load_sim_config, stage_limits
from afm.simulation.engine import SimulationDiverged, Simulator
from afm.simulation.probe import ProbeParams
from afm.targets.target import (
    CommandRefused,
    EventSource,
    LoopStats,
    TelemetryRing,
    check_runs_at,
    check_within_limits,
)
from afm_shared.schemas import CONTROLLER_CODES, DesignDocument, LoopState, SafetyLimits, SweepRequest, SwitchInfo

log = logging.getLogger("afm.targets.sim")

#: shortest sleep of the loop thread at each tick, even when behind: a real-time thread must never spin
MIN_SLEEP_S = 1e-4


def telemetry_rows(rows: np.ndarray) -> np.ndarray:
    """Kernel records -> the columns of :data:`afm.targets.target.TELEMETRY_COLUMNS`."""
    return rows[:, [kn.C_T, kn.C_Z, kn.C_REF, kn.C_DF, kn.C_U, kn.C_CTRL, kn.C_PHASE, kn.C_FLAGS]]


#: what a loop runner lets its owner change in each simulator it builds (e.g. the controllers a target was
#: uploaded); returns a report kept as :attr:`SimTarget.adaptation`
Adapt = Callable[[Simulator], dict[str, float]]


class SimTarget(EventSource):
    """Simulated AFM behind the :class:`afm.targets.target.Target` protocol: the loop runner, paced to real time.

    Parameters
    ----------
    design : DesignDocument
        The controllers, compensators and force PID to run.
    design_id : str
        Its id in the store (reported in the state).
    config : SimConfig, optional
        The simulated instrument; the bundled one by default.
    adapt : callable, optional
        Called with every simulator built for a design (at start and at each
        :meth:`load_design`) before it runs: the emulator installs what the
        backend uploaded with it. Its report is :attr:`adaptation`.
    protocols : mapping, optional
        The plans :meth:`land` may run, by name; by default the bundled ones
        and plan files (:func:`afm.plans.plan.load_plan`).
    speed : float, optional
        Simulated seconds per wall-clock second (1: real time, the default).
        Deadlines (``tick_s``, ``max_lag_s``) stay in wall-clock time.
    real_time : bool, optional
        Ask for real-time scheduling of the loop's thread
        (:func:`afm.realtime.request_real_time`); what it got is
        :attr:`scheduling`, reported by :meth:`health`.
    """

    kind = "sim"
    address = None

    def __init__(
        self,
        design: DesignDocument,
        design_id: str,
        config: SimConfig | None = None,
        *,
        adapt: Adapt | None = None,
        protocols: Mapping[str, Plan] | None = None,
        tick_s: float = 1e-3,
        max_lag_s: float = 5e-3,
        ring_capacity: int = 1 << 19,
        speed: float = 1.0,
        real_time: bool = True,
    ):
        if not (isinstance(speed, (int, float)) and 0 < speed < float("inf")):
            raise ValueError(f"speed must be a positive number of simulated seconds per second, got {speed!r}")
        self.speed = float(speed)
        self.real_time = real_time
        self.scheduling = "not started"
        self.loop_thread_id: int | None = None
        self._adapt, self._protocols = adapt, protocols
        self.adaptation: dict[str, float] = {}
        self.config = config or load_sim_config()
        self.stage_limits = stage_limits(self.config)
        self.tick_s, self.max_lag_s = tick_s, max_lag_s
        self.telemetry = TelemetryRing(ring_capacity)
        self._commands: queue.Queue = queue.Queue()
        super().__init__()
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self._lock = threading.Lock()
        self._misses = 0
        self._worst = 0.0
        # started by the loop thread, so it would inherit its real-time policy: the tuning must not compete
        self._background = ThreadPoolExecutor(1, thread_name_prefix="afm-sim-tuning", initializer=normal_scheduling)
        self._install(design, design_id)

    # --- setup ------------------------------------------------------------------------
    def _install(self, design: DesignDocument, design_id: str) -> None:
        self.design, self.design_id = design, design_id
        self.sim = Simulator(design, config=self.config)
        if self._adapt is not None:
            self.adaptation = self._adapt(self.sim)
        self.sim.set_reference("hold", value=0.0)
        self.sim.advance(10)  # loads the compiled loop now, not in the first real-time tick
        self.sup: Supervisor | None = None
        self._tuner: Supervisor | None = None  # the landing that measured the curve the force PID is scheduled on
        self.mode = "retracted"
        self.selector = "controller2"
        self.last_fault: str | None = None
        self.contact = False
        self.detection_z: float | None = None
        self.threshold_z: float | None = None
        self._sweep: SweepStream | None = None
        self._update_snapshot()

    # --- the loop thread -----------------------------------------------------------------
    def start(self) -> None:
        if self._thread is None:
            self._running.set()
            self._thread = threading.Thread(target=self._loop, name="afm-sim-loop", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._running.clear()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None
        self._background.shutdown(wait=False)

    @property
    def online(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _loop(self) -> None:
        # the loop needs the GIL only briefly between chunks; with the default 5 ms switch interval a busy
        # request thread could hold it that long every time
        sys.setswitchinterval(5e-4)
        self.scheduling = request_real_time() if self.real_time else "normal (not asked)"
        self.loop_thread_id = threading.get_native_id()
        per_s = self.config.sample_rate_hz * self.speed  # samples per wall-clock second
        t0 = time.monotonic()
        done = 0
        while self._running.is_set():
            self._drain_commands()
            now = time.monotonic()
            due = int((now - t0) * per_s) - done
            if due / per_s > self.max_lag_s:
                self._misses += 1
                self._worst = max(self._worst, due / per_s)
            n = min(due, int(0.05 * per_s))  # never more than 50 ms (wall clock) in one go
            if n > 0:
                self._advance(n)
                done += n
                if due > n:  # far behind (the process was stopped): resynchronise rather than race
                    done = int((now - t0) * per_s)
            self._update_snapshot()
            pause = t0 + done / per_s + self.tick_s - time.monotonic()
            # a real-time thread always yields a little: even a machine too slow for the pace keeps its other work
            time.sleep(min(max(pause, MIN_SLEEP_S), self.tick_s))

    def _advance(self, n: int) -> None:
        try:
            if self.sup is None:
                status, done, rec = self.sim.advance(n)
                self._push(rec.data)
                if status not in (kn.CRASHED, kn.SENSOR_FAULT):  # no protocol: nothing else can stop the loop
                    return
                # a trip or a sensor fault with no protocol running: a supervisor reports it and finishes the retract
                self.sup = self._safety_supervisor()
                self.sup.react(status)
                self._after_step()
                n -= done
            if n > 0:
                self.sup.step(n)
                self._after_step()
            if self._tuner is not None and self._tuner is not self.sup:  # e.g. a sweep started while it tuned
                self._tuner.apply_finished_tuning()
        except SimulationDiverged as exc:
            # the simulated instrument is restarted retracted (a power cycle); the service goes on
            self._sweep_end("failed", str(exc))
            self._install(self.design, self.design_id)
            self.last_fault = f"{exc}; the simulated AFM was restarted with the tip retracted"
            self.mode = "fault"
            self._event("fault", self.last_fault)
        except Exception as exc:  # a bug must not leave the tip where it is: report it, retract, go on
            log.exception("the loop's tick failed")
            message = f"internal error of the loop ({type(exc).__name__}: {exc}); tip retracted"
            self._start_retract("failed", message, supervisor=self._safety_supervisor())

    def _supervisor(self, protocol: Plan, **live) -> Supervisor:
        """A supervisor of ``protocol`` on this loop: its events to the subscribers, its rows to the telemetry."""
        return Supervisor(self.sim, protocol, on_event=self._emit, keep_records=False, on_rows=self._push, **live)

    def _safety_supervisor(self) -> Supervisor:
        """A supervisor for the built-in retract sequence only (no protocol of its own runs)."""
        return self._supervisor(load_plan("protocol-ii"))

    def _push(self, rows: np.ndarray) -> None:
        if not rows.size:
            return
        self.telemetry.append(telemetry_rows(rows))
        cur = self.sup.current if self.sup is not None else None
        if self._sweep is not None and cur is not None and cur.record:  # the sweep plan records its sine, only it
            self._sweep.block(rows)

    # --- events ---------------------------------------------------------------------------
    def _emit(self, ev: dict) -> None:
        ev = {**ev, "wall_time": time.time()}
        kind = ev["kind"]
        if kind == "contact_detected":
            self.contact = True
            self.detection_z = ev["detail"].get("z_m")
        elif kind == "contact_threshold":
            self.threshold_z = ev["detail"].get("z_m")
        self._publish(ev)

    def _event(self, kind: str, message: str, **detail) -> None:
        self._emit({"kind": kind, "time_s": self.sim.time_s, "message": message, "detail": detail})

    # --- commands (any thread; carried out by the loop thread) -------------------------------
    def _call(self, fn, timeout: float = 5.0):
        if not self.online:  # not started (or stopped): nothing else touches the simulator
            result = fn()
            self._update_snapshot()
            return result
        fut: Future = Future()
        self._commands.put((fn, fut))
        return fut.result(timeout=timeout)

    def _drain_commands(self) -> None:
        while True:
            try:
                fn, fut = self._commands.get_nowait()
            except queue.Empty:
                return
            try:
                result = fn()
                # the snapshot with the command's effect before its caller hears back: whoever is told the
                # command was done (an HTTP answer, the emulator's ack) and reads the state sees it done
                self._update_snapshot()
                fut.set_result(result)
            except Exception as exc:  # a refused command goes back to its caller; the loop goes on
                fut.set_exception(exc)

    def _supervise(self, protocol: Plan) -> None:
        # the PID tuning (tens of ms of python-control) in the background, off the loop thread
        sup = self._supervisor(protocol, stop_before_force=True, background=self._background)
        sup.start()
        self.sup = sup  # only once it started: a refused start leaves the running supervisor in charge

    def land(self, protocol: str = "protocol-iii") -> None:
        """Run a plan from the retracted state: one of ``protocols`` if given, else a bundled one or a plan file."""
        if self._protocols is None:
            self._land(load_plan(protocol))
            return
        plan = self._protocols.get(protocol)
        if plan is None:
            raise CommandRefused(
                f"protocol {protocol!r} was not uploaded (uploaded: {', '.join(sorted(self._protocols))})"
            )
        self._land(plan)

    def _land(self, protocol) -> None:
        def go():
            if self.mode not in ("retracted", "fault"):
                raise CommandRefused(f"cannot land while {self.mode.replace('_', ' ')}: retract first")
            if self.sim.withdrawing:
                raise CommandRefused(f"cannot land during a {self.sim.sensor_fault.message}")
            self.contact, self.last_fault = False, None
            self.detection_z = self.threshold_z = None
            self._supervise(protocol)
            self._tuner = self.sup
            self.mode = protocol.phase(protocol.start).mode

        self._call(go)

    def retract(self, origin: str) -> None:
        """Always accepted: the safety stop."""

        self._call(lambda: self._start_retract("interrupted", f"interrupted by a retract ({origin})", origin=origin))

    def _start_retract(
        self, sweep_state: str, message: str, *, origin: str | None = None, supervisor: Supervisor | None = None
    ) -> None:
        """End any sweep, then the retract sequence: the operator's (``origin`` given), else a fault's."""
        self._sweep_end(sweep_state, message)
        if supervisor is not None:
            self.sup = supervisor
        elif self.sup is None:  # nothing running: a supervisor just for the retract sequence
            self.sup = self._safety_supervisor()
        if origin is not None:
            self.sup.retract(origin)
        else:
            self.sup.fault(message)
            self.last_fault = message
        self.selector, self.mode = "controller2", "retracting"

    def retract_as_fault(self, cause: str, by: str, reason: str) -> bool:
        """Retract by the supervisor's retract sequence, reported as a fault (a lost link, a watchdog).

        ``cause`` says what happened, ``by`` who retracts, ``reason`` goes in
        the fault event's detail. Returns True when the tip had to move,
        False when it was already retracted (the fault is reported either way).
        """
        message = f"{cause}; tip retracted by {by}"

        def go() -> bool:
            idle = self.sup is None or self.sup.finished
            if idle and self.mode in ("retracted", "fault") and self.sim.fine_retracted:
                self._event("fault", f"{cause}; the tip was already retracted", reason=reason)
                return False
            self._start_retract("interrupted", message)
            return True

        return self._call(go)

    def set_selector(self, position: str) -> SwitchInfo | None:
        """Fig. 20a's selector: controller 2 or force control (bumpless: the jump is measured)."""

        def go():
            if position == self.selector:
                return None
            if position == "force" and (self.mode != "in_contact_region" or self.sim.withdrawing):
                raise CommandRefused(
                    f"force control needs the tip landed in the force region (now {self.mode.replace('_', ' ')})"
                )
            u_before = self.sim.u_v
            self.sim.set_force_control(position == "force")
            if position == "force":  # the gains for this setpoint, and no proportional kick at the switch
                if self._tuner is not None:
                    self._tuner.retune_for_setpoint(self.sim.setpoint_hz)
                self.sim.bumpless_force_entry()
            self.mode = "force_control" if position == "force" else "in_contact_region"
            self.selector = position
            self._advance(1)  # one sample under the new position: the voltage step it made
            old, new = ("c2", "force") if position == "force" else ("force", "c2")
            info = SwitchInfo(
                time_s=self.sim.time_s, from_controller=old, to_controller=new, jump_v=abs(self.sim.u_v - u_before)
            )
            self.sim.switches.append({"time_s": info.time_s, "from": old, "to": new, "jump_v": info.jump_v})
            self._event(
                "selector",
                f"selector on {position}: voltage step {info.jump_v * 1e3:.2f} mV",
                position=position,
                jump_v=info.jump_v,
            )
            return info

        return self._call(go)

    def set_force_setpoint(self, delta_f_hz: float) -> float:
        lo, hi = self.sim.probe.setpoint_range_hz

        def go():
            if not lo <= delta_f_hz <= hi:
                raise CommandRefused(
                    f"setpoint {delta_f_hz:g} Hz is outside the safe range {lo:.2f} .. {hi:.2f} Hz "
                    "(between the contact threshold and the detection level: the region the landing characterised)"
                )
            old = self.sim.setpoint_hz
            self.sim.set_setpoint(delta_f_hz)
            if self._tuner is not None:  # the gain schedule on the measured curve: an interpolation, ~50 us
                self._tuner.retune_for_setpoint(delta_f_hz, from_hz=old if self.mode == "force_control" else None)
            self._event("setpoint", f"force setpoint {delta_f_hz:.3f} Hz", delta_f_hz=delta_f_hz)
            return delta_f_hz

        return self._call(go)

    def load_design(
        self,
        design: DesignDocument,
        design_id: str,
        *,
        adapt: Adapt | None = None,
        protocols: Mapping[str, Plan] | None = None,
        where: str = "the live loop",
    ) -> None:
        """Run another design (tip retracted only); ``adapt`` and ``protocols`` replace the ones given at start.

        Refused when a controller would be unstable at this loop's rate (:func:`check_runs_at`), or when the
        design's limits go beyond the simulated stage's (:func:`check_within_limits`).
        """
        check_within_limits(design.actuator.limits, self.stage_limits, design_id)
        # here, not on the loop's thread: an eigenvalue problem per model
        check_runs_at(design, design_id, self.config.sample_rate_hz)

        def go():
            if self.mode not in ("retracted", "fault") or not self.sim.fine_retracted or self.sim.withdrawing:
                raise CommandRefused(
                    f"a design can only be loaded with the tip retracted (now {self.mode.replace('_', ' ')})"
                )
            if adapt is not None:
                self._adapt = adapt
            if protocols is not None:
                self._protocols = protocols
            self._install(design, design_id)
            self._event("design_loaded", f"design {design_id} loaded into {where}", design_id=design_id)

        self._call(go, timeout=30.0)

    def start_sweep(self, req: SweepRequest, sweep_id: str, sink: SweepSink) -> float:
        def go():
            if self.mode != "in_contact_region":
                # the remedy the operator needs: under force control the tip is landed already
                remedy = "move the selector to controller 2" if self.mode == "force_control" else "land first"
                raise CommandRefused(
                    f"a sweep needs the tip landed with controller 2 (now {self.mode.replace('_', ' ')}): {remedy}"
                )
            fine = self.design.actuator.limits.fine_travel_m
            try:
                center = sweep_center(
                    req,
                    self.threshold_z,
                    fine,
                    explored_m=self.sim.explored_m,
                    explored_decay_m_per_s=self.sim.guard.explored_decay_m_per_s,
                )
            except AFMError as exc:
                raise CommandRefused(str(exc)) from None
            self._sweep = SweepStream(sweep_id, sink, req, self.config.sample_rate_hz)
            self._supervise(sweep_plan(req, center, self.sim.z_ref_m))
            self.mode = "sweeping"
            self._event("sweep_started", f"sweep {sweep_id} started", sweep_id=sweep_id, center_m=center)
            return center

        return self._call(go)

    # --- sweeps ------------------------------------------------------------------------------
    def _sweep_end(self, state: str, message: str) -> None:
        if self._sweep is None:
            return
        sweep, self._sweep = self._sweep, None
        margins = sim_margins(self.sim)  # the simulator's true gap: what no real instrument can report
        sweep.sink.done(state, message, {"n_samples": sweep.n_samples, **margins})
        sid = sweep.sweep_id
        self._event("sweep_done", f"sweep {sid} {state}: {message}", sweep_id=sid, state=state, **margins)

    # --- state -------------------------------------------------------------------------------
    def _after_step(self) -> None:
        sup = self.sup
        phase = sup.current
        if sup.state == "fault":
            self.last_fault = sup.message
            self._sweep_end("interrupted", sup.message)
            # retracting while the safety retract runs; a fault once it has ended
            self.mode = "retracting" if phase is not None and phase.mode == "retracting" else "fault"
            self.selector = "controller2"
            return
        if self._sweep is not None and phase is not None and phase.landed:  # the sweep is back at its hold
            self._sweep_end("done", "completed")
        if sup.state == "done" and self.sim.fine_retracted:  # e.g. Protocol II ends on controller 1 at 0
            self.mode = "retracted"
        elif self.mode != "force_control" and phase is not None:
            self.mode = phase.mode
        if self.mode == "retracted":
            self.contact = False
        elif self.mode == "approaching":  # an approach after a detection it could not confirm (a retry) starts afresh
            self.contact, self.detection_z, self.threshold_z = False, None, None

    def _update_snapshot(self) -> None:
        s = self.sim
        lo, hi = self.sim.probe.setpoint_range_hz
        last = s.switches[-1] if s.switches else None
        sup = self.sup
        st = LoopState(
            target_kind="sim", target_online=True, mode=self.mode,
            online_controller="force" if s.force_on else s.online, selector=self.selector,
            protocol=sup.protocol.name if sup is not None else None,
            phase=sup.current.name if sup is not None and sup.current is not None else None,
            design_id=self.design_id, design_name=self.design.name, time_s=s.time_s, z_m=s.z_m, z_ref_m=s.z_ref_m,
            delta_f_hz=s.delta_f_hz, u_v=s.u_v, coarse_position_m=s.coarse_m, force_setpoint_hz=s.setpoint_hz,
            contact_detected=self.contact, detection_z_m=self.detection_z, threshold_z_m=self.threshold_z,
            last_switch=None if last is None else SwitchInfo(
                time_s=last["time_s"], from_controller=_ctl(last["from"]), to_controller=_ctl(last["to"]),
                jump_v=last["jump_v"]),
            last_fault=self.last_fault, sweep_id=self._sweep.sweep_id if self._sweep else None,
            limits=SafetyLimits(crash_delta_f_hz=s.crash_df, abort_abs_delta_f_hz=s.abort_df, u_min_v=s.u_min,
                                u_max_v=s.u_max, fine_travel_m=s.fine_travel, setpoint_min_hz=lo,
                                setpoint_max_hz=hi),
            pid_slope_hz_per_m=s.pid_slope_hz_per_m,
            phase_names=sup.phase_names if sup is not None else [p.name for p in RETRACT_PHASES],
        )  # fmt: skip
        with self._lock:
            self._snapshot = st

    def state(self) -> LoopState:
        with self._lock:
            return self._snapshot

    def stats(self) -> LoopStats:
        return LoopStats(self.config.sample_rate_hz, self._misses, self._worst, int(self.sim.ist[kn.K]))

    def health(self) -> dict:
        return {
            **self.stats().health(self.online, self.mode),
            "sim_speed": self.speed,
            "loop_scheduling": self.scheduling,
        }

    @property
    def probe(self) -> ProbeParams:
        """The simulated probe: the loop's safety limits, and the service's analysis of a sweep."""
        return self.sim.probe

    def model_description(self) -> dict:
        m = self.sim.model
        return {
            "target": "simulator",
            "model": m.label(),
            "fundamental_hz": m.fundamental_hz,
            "static_gain_m_per_v": m.static_gain_m_per_v,
            "delay_s": m.delay_s,
        }


def _ctl(name: str) -> str:
    return name if name in CONTROLLER_CODES else "none"
