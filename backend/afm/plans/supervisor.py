"""The supervisor: executes a protocol (data) on a loop, phase after phase.

It owns no physics and no control law: it tells the loop which controller
is online, which reference to follow and which conditions end the phase,
and reacts to what the loop reports (an exit, a safety trip, a sensor
fault). The same supervisor drives the simulated AFM and, through the target
protocol, a real-time board. Safety rules are not a protocol's business: a
trip of the crash limit, the global abort, the travel limit or the
saturation watchdog (done by the loop itself within the sample), the
protocol watchdogs, the coarse interlock, or an operator's retract all end
in the built-in retract sequence below. A sensor fault is handled by the
loop first (it withdraws open loop while the readings are invalid); once
they are valid again the supervisor re-arms it into the same sequence.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from concurrent.futures import Executor, Future
from dataclasses import dataclass, field

import numpy as np

from afm.errors import AFMError
from afm.plans import tuning
from afm.plans.loop import (
    C_DF,
    CRASHED,
    EXITED,
    N_COLS,
    RAN,
    SENSOR_FAULT,
    SENSOR_OK,
    Exit,
    Loop,
    SimulationDiverged,
)
from afm.plans.plan import Action, Anchored, Condition, ExitRule, Phase, Plan, Reference

#: how long the retracted state must hold before the safety rules re-arm (s): the PLL's output shows the Delta-f
#: that tripped for three time constants (17.5 ms each) after the tip has left; re-armed earlier, the rules trip
#: again on the stale reading
RETRACT_SETTLE_S = 0.06

#: built-in retract sequence (always available, whatever the protocol)
RETRACT_PHASES = (
    Phase(
        name="safety-retract",
        mode="retracting",
        controller="c2",
        description="fast withdraw with controller 2 to 0",
        reference=Reference(kind="hold", value=0.0),
        exits=[
            ExitRule(when=Condition(signal="z_m", op="<=", value=2e-8, hold_s=RETRACT_SETTLE_S), next="retracted"),
            # with hysteresis the stage may stop short of 0 once the amplifier is at its lower limit
            ExitRule(when=Condition(signal="u_v", op="<=", value=0.5, hold_s=RETRACT_SETTLE_S), next="retracted"),
        ],
    ),
    Phase(
        name="retracted",
        mode="retracted",
        controller="c1",
        description="fine stage held at 0 by controller 1",
        reference=Reference(kind="hold", value=0.0),
    ),
    # a label for the loop's own open-loop withdraw (never entered by a protocol's exit in practice)
    Phase(
        name="sensor-withdraw",
        mode="retracting",
        controller="c2",
        description="sensor fault: controllers frozen, the voltage falls open loop to its lower limit at a "
        "bounded slew rate; once every reading is valid again the loop is re-armed into safety-retract",
        reference=Reference(kind="hold", value=0.0),
    ),
)

Event = dict


def margins(min_true_gap_m: float | None, touch_gap_m: float) -> dict:
    """How close the tip came to the sample, SI: the names every summary, event and sweep file uses.

    ``min_true_gap_m`` the smallest true gap, ``touch_gap_m`` the gap at which
    the oscillating tip touches (``A + a0``), ``margin_m`` their difference,
    ``touched`` whether it went below zero; no margin without a gap (nothing
    measured yet, or a diverged run).
    """
    if min_true_gap_m is None or not math.isfinite(min_true_gap_m):
        return {"min_true_gap_m": None, "touch_gap_m": touch_gap_m, "margin_m": None, "touched": False}
    margin = float(min_true_gap_m) - touch_gap_m
    return {"min_true_gap_m": float(min_true_gap_m), "touch_gap_m": touch_gap_m, "margin_m": margin,
            "touched": bool(margin < 0.0)}  # fmt: skip


def sim_margins(sim) -> dict:
    """:func:`margins` of a simulator since its run (or its sweep) began."""
    return margins(sim.min_gap_m, sim.guard.touch_gap_m)


@dataclass
class RunResult:
    """What a protocol run produced (SI units)."""

    protocol: str
    phase_names: list[str]
    records: np.ndarray
    events: list[Event]
    switches: list[dict]
    state: str
    message: str
    detection_z_m: float | None
    threshold_z_m: float | None
    pid: dict | None
    recorded_phases: dict[str, np.ndarray] = field(default_factory=dict)


class Supervisor:
    """Runs ``protocol`` on ``sim``.

    Parameters
    ----------
    sim : Loop
        The loop the plan runs on (:class:`afm.plans.loop.Loop`: the simulator, or the emulator's).
    protocol : Plan
    stop_before_force : bool
        Live operation: do not enter force-control phases by script; the
        run stays in the landed phase until the operator moves the selector.
    on_event : callable(dict), optional
        Called for every event (contact detected, switch, fault, phase...).
    keep_records : bool
        Keep every recorded row in memory (CLI runs); the live loop streams
        them instead (``on_rows``).
    on_rows : callable(ndarray), optional
    background : concurrent.futures.Executor, optional
        Runs slow computations (the PID tuning) off the loop's thread (live use).
    """

    def __init__(
        self,
        sim: Loop,
        protocol: Plan,
        *,
        stop_before_force: bool = False,
        on_event: Callable[[Event], None] | None = None,
        keep_records: bool = True,
        on_rows: Callable[[np.ndarray], None] | None = None,
        background: Executor | None = None,
    ):
        self.sim, self.protocol = sim, protocol
        self.stop_before_force = stop_before_force
        self.on_event, self.on_rows = on_event, on_rows
        self.keep_records = keep_records
        self.background = background
        self._pid_future: Future | None = None
        self.phases: dict[str, Phase] = {p.name: p for p in protocol.phases}
        for p in RETRACT_PHASES:
            self.phases.setdefault(p.name, p)
        self.phase_names = list(self.phases)
        protocol.check_travel(sim.fine_travel)  # refused before anything runs
        protocol.check_setpoints(sim.probe.setpoint_range_hz)
        for p in protocol.phases:
            if p.excitation is not None:
                p.excitation.check_rate(sim.dt)
        self.events: list[Event] = []
        self._blocks: list[np.ndarray] = []
        self._recorded: dict[str, list[np.ndarray]] = {}
        self.visits: dict[str, int] = {}
        self.current: Phase | None = None
        self.state = "idle"
        self.message = ""
        self.detection_z: float | None = None
        self.threshold_z: float | None = None
        self.pid: dict | None = None
        self.pid_schedule = None  # SlopeSchedule of the last characterisation
        self._force_pid = None
        self._entry: dict[str, float] = {}
        self._t_start = 0.0
        self._n_switches = len(sim.switches)  # report only the switches of this run
        self._awaiting_operator = False  # stop_before_force: the script reached a force phase
        # a trip while the tip was held retracted at 0: re-armed, the rules would trip again at once on the same
        # reading (a drifted PLL), every settling time, for ever; they stay tripped until a plan starts
        self._tripped_at_rest = False

    # --- events -------------------------------------------------------------------
    #: events that say how close the tip came: they carry the margin to touching
    MARGIN_EVENTS = frozenset({"contact_threshold", "limit_hit", "fault", "retract"})

    def emit(self, kind: str, message: str, **detail) -> None:
        if kind in self.MARGIN_EVENTS:
            detail = {**sim_margins(self.sim), **detail}
        ev = {"kind": kind, "time_s": self.sim.time_s, "message": message, "detail": detail}
        self.events.append(ev)
        if self.on_event:
            self.on_event(ev)

    def _report_switches(self) -> None:
        for sw in self.sim.switches[self._n_switches :]:
            self.emit("switch", f"{sw['from']} -> {sw['to']}: voltage jump {sw['jump_v'] * 1e3:.2f} mV", **sw)
        self._n_switches = len(self.sim.switches)

    # --- phases -------------------------------------------------------------------
    def _value(self, v: float | Anchored | None, default: float | None = None) -> float:
        if v is None:
            if default is None:
                raise ValueError("missing value")
            return default
        if isinstance(v, Anchored):
            base = {
                "z_at_entry": self._entry.get("z"),
                "ref_at_entry": self._entry.get("ref"),
                "detection_z": self.detection_z,
                "threshold_z": self.threshold_z,
            }[v.anchor]
            if base is None:
                raise RuntimeError(f"anchor {v.anchor} is not known yet in phase {self.current.name}")
            return base + v.offset_m
        return float(v)

    def _set_reference(self, ref: Reference) -> None:
        s = self.sim
        if ref.kind == "hold":
            s.set_reference("hold", value=self._value(ref.value))
        elif ref.kind == "ramp":
            s.set_reference(
                "ramp",
                start=self._value(ref.start, self._entry["ref"]),
                rate=ref.rate_m_per_s,
                end=self._value(ref.end),
            )
        elif ref.kind == "sine":
            s.set_reference(
                "sine",
                center=self._value(ref.center),
                amplitude=ref.amplitude_m,
                omega=ref.omega_rad_s,
                phase=ref.phase_rad,
            )
        else:
            s.set_reference(
                "growing_sine",
                center=self._value(ref.center),
                omega=ref.omega_rad_s,
                amplitude_rate=ref.amplitude_rate_m_per_s,
                max_amplitude=ref.max_amplitude_m,
            )

    def enter(self, name: str) -> None:
        """Enter phase ``name`` (or finish on ``end``)."""
        s = self.sim
        if name == "end":
            s.set_exits([])
            s.set_excitation(None)
            self.state = "done"
            self.message = f"{self.protocol.name} finished in phase {self.current.name if self.current else '-'}"
            self.emit("protocol_done", self.message)
            return
        phase = self.phases[name]
        if phase.controller == "force" and self.stop_before_force:
            s.set_exits([])
            self.state = "landed"
            self._awaiting_operator = True
            self.message = "landed: waiting for the operator's selector"
            return
        self.visits[name] = self.visits.get(name, 0) + 1
        if self.visits[name] > phase.max_visits:
            self.fault(f"phase {name!r} entered more than {phase.max_visits} times (approach watchdog)")
            return
        self.current = phase
        self._entry = {"z": s.z_m, "ref": s.z_ref_m, "df": s.delta_f_hz}
        if phase.record:  # keep the latest visit only: an earlier one may be from another coarse position
            self._recorded[name] = []
        if phase.controller == "force":
            sp = s.delta_f_hz if phase.setpoint_hz == "current" else float(phase.setpoint_hz)
            lo, hi = s.probe.setpoint_range_hz
            if not lo <= sp <= hi:  # 'current' only (a value was checked before the run); NaN: a sensor fault
                self.fault(
                    f"phase {name!r}: its force setpoint 'current' reads {sp:g} Hz, outside the probe's safe range "
                    f"{lo:g}..{hi:g} Hz: not regulated there"
                )
                return
            s.switch_to("c2")
            s.set_force_control(True, sp)
            self.retune_for_setpoint(sp)  # the gains for this setpoint, then the integrator for them
            s.bumpless_force_entry()
        else:
            if s.force_on:
                s.set_force_control(False)
            s.switch_to(phase.controller)
            self._set_reference(phase.reference)
        s.set_excitation(phase.excitation.waveform(s.dt) if phase.excitation is not None else None)
        exits = [Exit(e.when.signal, e.when.op, self._value(e.when.value), e.when.hold_s) for e in phase.exits]
        s.set_exits(exits)
        s.set_phase_code(self.phase_names.index(name), recording=phase.record)
        self._report_switches()
        for a in phase.actions:
            self._act(a)
        if self.state in ("fault",):
            return
        if phase.landed:
            self.state = "landed"
        elif self.state != "retracting":
            self.state = "running"
        self.emit("protocol_phase", f"phase {name}", phase=name, controller=phase.controller)

    def _act(self, a: Action) -> None:
        if a.action == "coarse_step":
            try:
                accepted = self.sim.coarse_step(a.direction)
            except AFMError as exc:  # e.g. the coarse stage is disabled: a safety stop, not a crash of the loop
                self.fault(f"coarse step impossible: {exc}")
                return
            if not accepted:
                self.fault(f"coarse step refused: {self.sim.coarse_refusal or 'the fine stage is extended'}")
        elif a.action == "tune_pid":
            self.tune_pid(a.from_phases)
        elif a.action == "zero_delta_f":
            self.sim.zero_delta_f()

    def tune_pid(self, phases: list[str]) -> None:
        """Tune the force PID on the recorded Delta-f(z) at the operating point (paper Fig. 20b).

        The slope is the local one at the setpoint force control will hold
        (the protocol's force phase, else the loop's present setpoint), the
        PLL's lag is in the tuning model, and the slopes of the whole measured
        curve are kept for :meth:`retune_for_setpoint`. With a ``background``
        executor the tuning (tens of ms of python-control) runs off the loop's
        thread and is applied when ready; meanwhile the previous tuning stays
        in place.
        """
        rows = [r for p in phases for r in self._recorded.get(p, [])]
        if not rows:
            self.emit("limit_hit", "no characterisation data: the PID keeps the design's tuning")
            return
        # a static curve recorded slowly: 1 sample in 50 (1 kHz) is plenty, and keeps the tuning light
        data = np.vstack(rows)[::50]
        if data[:, C_DF].min() > 0.8 * self.sim.probe.contact_threshold_hz:
            self.emit("limit_hit", "the characterisation did not reach the force region: the PID keeps its tuning")
            return
        force = [p.setpoint_hz for p in self.protocol.phases if p.controller == "force"]
        setpoint = self.sim.setpoint_hz
        if force and isinstance(force[0], float) and not self.stop_before_force:
            setpoint = force[0]
        args = (self.sim.design, self.sim.controllers["c2"], data, setpoint, self.sim.probe.pll_time_constant_s)
        if self.background is None:
            self._apply_pid(tuning.tune_on_curve(*args))
        else:
            self._pid_future = self.background.submit(tuning.tune_on_curve, *args)

    def apply_finished_tuning(self) -> None:
        """Apply a tuning that finished in the background (a no-op while none is pending or it still runs).

        A tuning that failed leaves the PID as it was and says why in a
        ``limit_hit`` event: the loop goes on.
        """
        fut = self._pid_future
        if fut is None or not fut.done():
            return
        self._pid_future = None
        try:
            pid = fut.result()
        except Exception as exc:  # a numerical failure of the tuning must not stop the loop
            self.emit("limit_hit", f"PID tuning failed ({exc}): the PID keeps its tuning")
            return
        self._apply_pid(pid)

    def _apply_pid(self, pid: dict) -> None:
        pid = dict(pid)
        self.pid_schedule = pid.pop("schedule", None)
        self._force_pid = tuning.force_pid_of(pid)
        self._set_pid_gains(pid["kp_m_per_hz"], pid["ki_m_per_hz_s"], pid["slope_hz_per_m"])
        self.pid = pid
        self.emit(
            "protocol_phase",
            f"PID tuned on slope {pid['slope_hz_per_m']:.3g} Hz/m at {pid['setpoint_hz']:.3f} Hz "
            f"(steepest {pid['max_slope_hz_per_m']:.3g} Hz/m; PLL lag {pid['pll_time_constant_s'] * 1e3:.1f} ms "
            f"in the model; {pid['tuning_time_s'] * 1e3:.0f} ms)",
            **pid,
        )
        if self.sim.force_on:  # tuned while force control already runs: re-check at the present setpoint
            self.retune_for_setpoint(self.sim.setpoint_hz)

    def _set_pid_gains(self, kp: float, ki: float, slope_hz_per_m: float) -> None:
        """New gains without a jump of the reference (the loop's integrator takes up the change of ``kp e``)."""
        self.sim.set_pid(kp, ki, slope_hz_per_m)

    def retune_for_setpoint(self, setpoint_hz: float, from_hz: float | None = None) -> bool:
        """Gain schedule on the measured curve: re-check the PID for a new setpoint (tens of microseconds).

        The PID is rescaled (same phase margin and response time, see
        :meth:`ForcePID.at_slope`), bumplessly, when the slope it should have
        differs from its present one by more than ``RETUNE_FRACTION`` (10 %):
        the steepest local slope of the measured curve between ``from_hz``
        (the previous setpoint) and ``setpoint_hz``, or the local slope at
        ``setpoint_hz`` alone. Call it when the setpoint changes. Returns
        whether it retuned.
        """
        sch = self.pid_schedule
        if sch is None:
            return False
        new = sch.pid_for(setpoint_hz, self._force_pid, from_hz)
        if new is None:
            return False
        self._force_pid = new
        self._set_pid_gains(new.kp_m_per_hz, new.ki_m_per_hz_s, new.slope_hz_per_m)
        self.pid = {
            **self.pid,
            "kp_m_per_hz": new.kp_m_per_hz,
            "ki_m_per_hz_s": new.ki_m_per_hz_s,
            "slope_hz_per_m": new.slope_hz_per_m,
            "setpoint_hz": float(setpoint_hz),
        }
        self.emit(
            "protocol_phase",
            f"PID retuned on slope {new.slope_hz_per_m:.3g} Hz/m for the setpoint {setpoint_hz:.3f} Hz",
            **self.pid,
        )
        return True

    # --- faults and retracts -----------------------------------------------------------
    def fault(self, message: str) -> None:
        """Safety stop: retract at once and end in the retracted state."""
        self.emit("fault", message)
        self.sim.retract()
        self.state = "fault"
        self.message = message
        self._enter_retract()

    def retract(self, origin: str = "operator") -> None:
        """Operator's retract: always accepted."""
        self.emit("retract", f"retract requested by {origin}", origin=origin)
        self.sim.retract()
        if self.state != "fault":
            self.state = "retracting"
            self.message = f"retracted by {origin}"
        self._enter_retract()

    def _enter_retract(self) -> None:
        self.sim.set_excitation(None)
        if self.sim.withdrawing:  # the loop's open-loop withdraw goes on; the retract sequence follows its re-arm
            self.current = self.phases["sensor-withdraw"]
            self.sim.set_exits([])
            self.sim.set_phase_code(self.phase_names.index("sensor-withdraw"))
            return
        self.current = self.phases["safety-retract"]
        self._entry = {"z": self.sim.z_m, "ref": 0.0}
        hold = RETRACT_SETTLE_S
        self.sim.set_exits([Exit("z_m", "<=", 2e-8, hold), Exit("u_v", "<=", self.sim.u_min + 0.5, hold)])
        self.sim.set_phase_code(self.phase_names.index("safety-retract"))
        self._report_switches()

    # --- time -----------------------------------------------------------------------------
    def start(self) -> None:
        if self.sim.withdrawing:
            raise AFMError(f"cannot start {self.protocol.name}: {self.sim.sensor_fault.message}")
        self._t_start = self.sim.time_s
        self.state = "running"
        # A trip the loop handled on its own (no supervisor) leaves its retract flag set, which disarms
        # the crash rules; a new protocol always starts with them armed.
        self.sim.clear_retract()
        self.emit("protocol_phase", f"protocol {self.protocol.name} started", protocol=self.protocol.name)
        self.enter(self.protocol.start)

    @property
    def finished(self) -> bool:
        """Nothing more happens by itself: done, faulted, retracted, or landed waiting for the operator."""
        # Landed in a phase without exits (a sweep's final hold), or, with stop_before_force, at the
        # force-control phase the script may not enter: only the operator can change anything now.
        waiting = self.state == "landed" and (self._awaiting_operator or not (self.current and self.current.exits))
        return self.state in ("done", "fault", "retracted") or waiting

    def step(self, n: int) -> None:
        """Advance the loop by ``n`` samples, handling every exit and trip on the way."""
        s = self.sim
        self.apply_finished_tuning()
        left, idle_exits = n, 0
        while left > 0:
            try:
                status, done, rec = s.advance(left)
            except SimulationDiverged as exc:  # keep the finite samples before it, then report
                self._take(exc.record.data)
                self.state, self.message = "diverged", str(exc)
                self.emit("fault", str(exc))
                raise
            left -= done
            self._take(rec.data)
            if status == RAN:
                break
            idle_exits = idle_exits + 1 if done == 0 else 0
            if idle_exits > 100:
                self.fault("the protocol switches phases without time passing (its exits contradict each other)")
                continue
            if status == EXITED:
                self._on_exit(s.exit_index)
            else:
                self.react(status)
        if self.state == "running" and s.time_s - self._t_start > self.protocol.watchdog_s:
            self.fault(f"protocol watchdog: {self.protocol.watchdog_s:g} s elapsed without finishing")

    def react(self, status: int) -> None:
        """Handle a stop of the loop that happened outside :meth:`step` (a trip, a sensor fault, a re-arm)."""
        if status == CRASHED:
            self._on_trip()
        elif status == SENSOR_FAULT:
            self._on_sensor_fault()
        elif status == SENSOR_OK:
            self._on_rearm()

    def _on_trip(self) -> None:
        """The loop retracted by itself within the sample (controller 2, reference 0): say why, finish the retract."""
        s = self.sim
        what, short = s.trip_report()
        self.emit("limit_hit", f"{what}: retracted within one sample", trip=s.trip, delta_f_hz=s.delta_f_hz, z_m=s.z_m)
        if self.current is not None and self.current.name == "retracted":
            self._tripped_at_rest = True
        self.state = "fault"
        self.message = f"{short}; tip retracted"
        self._enter_retract()

    def _on_sensor_fault(self) -> None:
        """A reading became invalid: the loop withdraws open loop; report it, naming the sensor."""
        sf = self.sim.sensor_fault
        self.emit(
            "fault",
            sf.message,
            sensors=list(sf.sensors),
            causes=[why for _, why in sf.causes],
            slew_v_per_s=sf.slew_v_per_s,
            z_m=self.sim.z_m,
            u_v=self.sim.u_v,
        )
        self.state = "fault"
        self.message = sf.message
        self._enter_retract()

    def _on_rearm(self) -> None:
        """The readings are valid again and the withdraw is complete: close the loop into the retract sequence."""
        if not self.sim.rearm():
            return
        self.emit("retract", "readings valid again: loop re-armed, controller 2 finishes the retract", origin="safety")
        self._report_switches()
        self._enter_retract()

    def _on_exit(self, i: int) -> None:
        cur = self.current
        if cur.name == "safety-retract":
            self.sim.hold_retracted()  # controller 1 at rest where the retract left the stage
            self.sim.set_exits([])
            if not self._tripped_at_rest:
                self.sim.clear_retract()
            self.current = self.phases["retracted"]
            self.sim.set_phase_code(self.phase_names.index("retracted"))
            self._report_switches()
            if self.state != "fault":
                self.state = "retracted"
            self.emit("retract", "tip retracted; controller 1 holds the fine stage at 0")
            if self._tripped_at_rest:
                s = self.sim
                self.message = (
                    f"the safety rules tripped with the tip held retracted at 0 (Delta-f {s.delta_f_hz:.3f} Hz, "
                    f"estimated true {s.delta_f_estimate_hz:.3f} Hz): nothing moved toward the sample, so the PLL "
                    "has drifted since Delta-f was last zeroed, or the sample came within reach; the rules stay "
                    "tripped (the tip held at 0) until a plan starts, which zeroes Delta-f far from the sample first; "
                    "withdraw the coarse stage if the sample came closer"
                )
                self.emit("limit_hit", self.message)
            return
        rule = cur.exits[i]
        if rule.event == "contact_detected":
            self.detection_z = self.sim.z_m
            self.emit(
                "contact_detected",
                f"attractive force detected at z = {self.sim.z_m * 1e9:.1f} nm",
                z_m=self.sim.z_m,
                delta_f_hz=self.sim.delta_f_hz,
                sim_gap_m=self.sim.gap_m,
            )
        elif rule.event == "contact_threshold":
            self.threshold_z = self.sim.z_m
            self.emit(
                "contact_threshold",
                f"contact threshold reached at z = {self.sim.z_m * 1e9:.1f} nm",
                z_m=self.sim.z_m,
                delta_f_hz=self.sim.delta_f_hz,
            )
        elif rule.event == "not_found":
            self.emit("limit_hit", f"no force detected in phase {cur.name}")
        self.enter(rule.next)

    def _take(self, rows: np.ndarray) -> None:
        if not rows.size:
            return
        if self.keep_records:
            self._blocks.append(rows)
        if self.current is not None and self.current.record:
            self._recorded.setdefault(self.current.name, []).append(rows.copy())
        if self.on_rows:
            self.on_rows(rows)

    def run(self, max_time_s: float | None = None, chunk: int = 5000) -> RunResult:
        """Run to the end (CLI, tests). ``max_time_s`` bounds the simulated time."""
        if self.state == "idle":
            self.start()
        limit = max_time_s if max_time_s is not None else self.protocol.watchdog_s + 10.0
        t0 = self.sim.time_s
        while not self.finished and self.sim.time_s - t0 < limit:
            self.step(chunk)
        # a fault ends the protocol at once, but the retract it started must complete (after the open-loop
        # withdraw of a sensor fault: for as long as the fault lasts, within the time limit)
        while (
            self.current is not None
            and self.current.name in ("safety-retract", "sensor-withdraw")
            and self.sim.time_s - t0 < limit + 2
        ):
            self.step(chunk)
        if not self.finished:
            self.fault(f"simulation time limit of {limit:g} s reached")
            self.step(int(0.5 / self.sim.dt))
        return self.result()

    def result(self) -> RunResult:
        recs = np.vstack(self._blocks) if self._blocks else np.zeros((0, N_COLS))
        return RunResult(
            self.protocol.name,
            self.phase_names,
            recs,
            self.events,
            list(self.sim.switches),
            self.state,
            self.message,
            self.detection_z,
            self.threshold_z,
            self.pid,
            {k: np.vstack(v) for k, v in self._recorded.items()},
        )
