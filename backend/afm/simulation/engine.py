"""The simulated AFM: a design, an actuator model, a probe and a sample, run sample by sample.

:class:`Simulator` owns the state of the compiled loop (:mod:`afm.simulation.kernel`)
and offers the operations a supervisor needs: choose the online controller
(bumpless), set a reference generator and exit conditions, turn force
control on or off, step the coarse stage, retract, re-arm after a sensor
fault, and advance time. Faults listed in the simulation settings
(:class:`afm.simulation.config.FaultCfg`) are injected by the loop itself, on
its own clock, so a fault scenario is as reproducible as the rest.

Sensor faults
-------------
A reading that is not a number, or that stays exactly constant while it
should change, is a *sensor fault*, not a diverged simulation: the loop
freezes both controllers (their input is not valid), withdraws the tip open
loop and waits for the readings to be valid again; the supervisor then
re-arms it through the retract sequence. :class:`SensorSupervision` holds
the rules and derives their numbers from the actuator.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from afm.design.document import compensators_from_doc, controller_from_doc, model_from_doc
from afm.design.hybrid import SWITCHED, HybridController
from afm.errors import AFMError
from afm.model.actuator import load_actuator
from afm.model.controller import Controller
from afm.model.grid import nominal_model
from afm.model.plant import PlantModel
from afm.simulation import kernel as kn
from afm.simulation.config import SimConfig, load_sim_config
from afm.simulation.discrete import DiscreteController, discretise_controller, discretise_plant
from afm.simulation.guard import CrashGuard
from afm.simulation.hysteresis import hysteresis_for_gain, remanence_m
from afm.simulation.pll import pll_discrete
from afm.simulation.probe import DeltaFTable, ProbeParams, curve_landmarks, delta_f_table, ktf_hz_per_v, load_probe
from afm.synthesis.compensator import Compensator
from afm_shared.schemas import ActuatorFile, DesignDocument

CONTROLLERS = SWITCHED  # index: the kernel's online-controller state
SIGNALS = {
    "z_m": kn.S_Z,
    "delta_f_hz": kn.S_DF,
    "time_in_phase_s": kn.S_T_PHASE,
    "time_s": kn.S_T,
    "u_v": kn.S_U,
    "z_ref_m": kn.S_REF,
    "coarse_position_m": kn.S_COARSE,
    "tracking_error_m": kn.S_TRACK_ERR,
    "delta_f_drift_bound_hz": kn.S_DF_DRIFT_BOUND,
}
MAX_EXITS = 16
FAULT_KINDS = {
    "position_nan": kn.FK_Z_NAN,
    "position_stuck": kn.FK_Z_STUCK,
    "position_spike": kn.FK_Z_SPIKE,
    "delta_f_nan": kn.FK_DF_NAN,
    "delta_f_stuck": kn.FK_DF_STUCK,
    "delta_f_spike": kn.FK_DF_SPIKE,
    "dust_particle": kn.FK_DUST,
    "amplifier_clamp": kn.FK_AMP_CLAMP,
    "actuator_gain": kn.FK_GAIN,
}
SENSOR_NAMES = {kn.SENSOR_Z: "position", kn.SENSOR_DF: "delta_f"}
CAUSES = {
    kn.CAUSE_Z_NAN: ("position", "the reading is not a number"),
    kn.CAUSE_Z_STUCK: ("position", "the reading does not follow the drive (sensor stuck, or the stage does not move)"),
    kn.CAUSE_DF_NAN: ("delta_f", "the reading is not a number"),
    kn.CAUSE_DF_STUCK: ("delta_f", "the reading is frozen (a PLL output with noise never repeats exactly)"),
    kn.CAUSE_Z_JUMP: (
        "position",
        "the reading jumped farther in one sample than the stage moves under control (a glitch, or the drive failed)",
    ),
}
TRIPS = {
    kn.TRIP_TRAVEL: "travel",
    kn.TRIP_CRASH: "crash",
    kn.TRIP_ABORT: "abort",
    kn.TRIP_SATURATION: "saturation",
    kn.TRIP_AMPLIFIER: "amplifier",
    kn.TRIP_REPULSION: "repulsion",
    kn.TRIP_GUARD: "guard",
}


@dataclass(frozen=True)
class SensorSupervision:
    """The loop's sensor and amplifier supervision and its open-loop withdraw, with their reasons.

    Numbers are for the paper's actuator (:meth:`for_actuator` derives the
    first three from any actuator file).

    Attributes
    ----------
    slew_v_per_s : float
        Slope of the open-loop withdraw. A voltage *step* would ring the
        lightly damped actuator (damping 0.01-0.02): released from an
        extension, the stage swings back to within 6 % of it every period of
        its fundamental, i.e. back toward the sample. A ramp of slope S does
        not: while it falls the stage's velocity is ``-g S (1 - cos w t)``,
        never toward the sample, and when it stops the mode keeps at most
        ``2 g S / w`` of ringing (g the static gain, w the mode's angular
        frequency). The rate is the largest S whose residual ringing stays
        within one encoder step on every model of the box (largest gain,
        lowest fundamental): 5 nm x 2 pi 1500 Hz / (2 x 32.4 nm/V) = 727 V/s,
        a full 100 V withdraw in 0.14 s, out of the force region (the 63 nm
        from the contact-threshold gap to the detection gap) in at most 7 ms.
    stuck_dv_v : float
        The position reading counts as stuck only while the applied voltage
        has moved by more than this since the reading last changed: two
        encoder steps at the smallest local slope of the actuator (12.4 nm/V,
        right after a reversal of the hysteresis), 0.81 V. Between two changes
        of the 5 nm reading the stage moves one step, 0.40 V at most; at rest
        the integrator moves the voltage by less before the reading changes:
        no false alarm, though the reading often stays the same for seconds.
    position_jump_m : float
        Under control (not while retracting), a reading more than this away
        from the previous one is a glitch: 100 nm in one sample, ten times the
        fastest motion under control (10 nm per sample, every protocol on the
        90 models). A controller fed a -1 um glitch pushes the tip into the
        sample; up to this size the force loop absorbs one. A retract may
        move faster (30 nm per sample from full extension, more after an
        amplifier fault's voltage step), away from the sample: not checked.
    position_jump_calm_v : float
        The jump rule holds only while the drive has been calm: the applied
        voltage moved by less than 0.5 V per sample over the last ~2 ms (a
        decaying envelope, :data:`afm.simulation.kernel.U_ACTIVITY_TAU_S`).
        A voltage step of 4 V starts the 5.95 kHz fundamental at 32.4 nm/V
        moving 100 nm per sample; after larger steps (a switch without
        compensator, a diverging loop) the stage really moves that fast, and
        the travel limit and the divergence check are the rules that apply.
        Under control the voltage moves by millivolts per sample.
    position_stuck_s : float
        How long the stuck condition must last: 1 ms, more than twice the
        measurement delay plus the rise of the fundamental (0.25 + 0.17 ms).
        Faster matters: a controller reading a frozen position integrates
        the error it believes in and extends toward the sample; in force
        control (about 17 nm from hard contact) it is caught after 10 nm.
    delta_f_stuck_s : float
        A Delta-f reading exactly equal to the previous one for 10 ms is
        frozen: with the PLL's noise (0.02 Hz rms) two samples never repeat
        exactly. Only checked when the probe noise is simulated (a noiseless
        simulation far from the sample legitimately repeats itself) and
        below the VCO span (a saturated reading is held at the span). A PID
        reading a frozen value drifts at ki x error, about 20 nm/s for a 0.1
        Hz error: 0.2 nm in those 10 ms.
    rearm_s : float
        The readings must be valid (numbers; a stuck one seen changing)
        for 50 ms, three PLL time constants, with the withdraw complete,
        before the loop is re-armed.
    amplifier_tolerance_v, amplifier_s : float
        The amplifier's output (its monitor) more than 0.5 V away from what
        the loop asks within the rated range, for 0.1 ms: an amplifier fault,
        a safety trip. Left alone, a clamped amplifier that recovers steps the
        voltage back up, and the step rings the stage into the sample (a 30
        ms clamp to 5 V in force control did: a true gap of -121 nm). 0.1 ms
        is shorter than the measurement delay: the trip comes before the
        stage's reaction to the clamp reaches the position reading.
    saturation_s : float
        The amplifier at its upper limit, below what the loop asks, for 0.1
        s: the stage cannot follow (a reference beyond reach, a gain lost),
        a safety trip. No protocol of the product saturates there (the
        largest demand, c1's 1 um step on the least sensitive model, peaks at
        80.6 V of 100).
    repulsion_hz : float
        Under force control (an attractive setpoint) a Delta-f of +0.5 Hz or
        more is a safety trip: only hard contact makes Delta-f positive (far
        from the sample it is 0 within the 0.02 Hz noise: 25 sigma), and on
        that branch the PID pushes the wrong way, into the sample, until the
        global abort (+5 Hz) trips nanometres deeper. A particle taller than
        the gap (20 nm at the -0.2 Hz setpoint) put the tip 7.8 nm from the
        sample that way; the PLL's output crosses +0.5 Hz within 4 ms.
    """

    slew_v_per_s: float
    stuck_dv_v: float
    position_jump_m: float
    position_stuck_s: float = 1e-3
    delta_f_stuck_s: float = 10e-3
    rearm_s: float = 0.05
    amplifier_tolerance_v: float = 0.5
    amplifier_s: float = 1e-4
    saturation_s: float = 0.1
    repulsion_hz: float = 0.5
    position_jump_calm_v: float = 0.5

    @classmethod
    def for_actuator(cls, actuator: ActuatorFile) -> SensorSupervision:
        """The rules for an actuator (``DesignDocument.actuator``)."""
        q = actuator.limits.encoder_resolution_m
        gain = actuator.static_gain_m_per_v
        f1 = actuator.fundamental_range_hz[0]
        return cls(
            slew_v_per_s=q * 2 * np.pi * f1 / (2 * gain.max),
            stuck_dv_v=2 * q / gain.min,
            position_jump_m=20 * q,
        )

    def vector(self, delta_f_noisy: bool) -> np.ndarray:
        out = np.zeros(kn.N_SFP)
        out[kn.SF_SLEW] = self.slew_v_per_s
        out[kn.SF_DV_STUCK] = self.stuck_dv_v
        out[kn.SF_Z_STUCK_S] = self.position_stuck_s
        out[kn.SF_DF_STUCK_S] = self.delta_f_stuck_s
        out[kn.SF_REARM_S] = self.rearm_s
        out[kn.SF_SAT_S] = self.saturation_s
        out[kn.SF_DF_NOISY] = 1.0 if delta_f_noisy else 0.0
        out[kn.SF_Z_JUMP_M] = self.position_jump_m
        out[kn.SF_AMP_TOL_V] = self.amplifier_tolerance_v
        out[kn.SF_AMP_S] = self.amplifier_s
        out[kn.SF_REPULSION_HZ] = self.repulsion_hz
        out[kn.SF_Z_JUMP_CALM_V] = self.position_jump_calm_v
        return out


@dataclass(frozen=True)
class SensorFault:
    """A sensor fault in progress: which sensors, why, and what the loop does about it."""

    sensors: tuple[str, ...]
    causes: tuple[tuple[str, str], ...]
    slew_v_per_s: float

    @property
    def message(self) -> str:
        what = "; ".join(f"{'Delta-f' if s == 'delta_f' else s} sensor: {why}" for s, why in self.causes)
        return f"sensor fault ({what}): open-loop withdraw to the lower voltage limit at {self.slew_v_per_s:.0f} V/s"


class SimulationDiverged(AFMError):
    """The simulated loop produced a non-finite value (reported, never written as data).

    ``record`` holds the samples of the failing call before the non-finite one (all finite).
    """

    def __init__(self, message: str, record: Record | None = None):
        super().__init__(message)
        self.record = record if record is not None else Record(np.zeros((0, kn.N_COLS)))


@dataclass(frozen=True)
class Exit:
    """``signal op value`` held for ``hold_s`` seconds (op is ``"<="`` or ``">="``)."""

    signal: str
    op: str
    value: float
    hold_s: float = 0.0


@dataclass
class Record:
    """Recorded samples (columns of :mod:`afm.simulation.kernel`, ``C_*``)."""

    data: np.ndarray

    def column(self, c: int) -> np.ndarray:
        return self.data[:, c]


class Simulator:
    """The hybrid closed loop on one actuator model.

    Parameters
    ----------
    design : DesignDocument or HybridController
        Controllers c1 and c2, compensators, force PID; the document's
        actuator limits (a :class:`~afm.design.hybrid.HybridController`
        runs its own objects, changed by hand or not, with its document's
        limits).
    model : PlantModel, optional
        The actuator (default: the design's c2 nominal model). With
        hysteresis on, the model gets its own hysteresis: its static gain
        kept, its local slopes around it inside the design box
        (:func:`afm.simulation.hysteresis.hysteresis_for_gain`).
    config : SimConfig, optional
        Effects and sample placement (default: every effect on).
    probe : ProbeParams, optional
        Tip-sample physics and measurement chain (default: bundled probe).
    decimation : int
        Record one sample in ``decimation``.
    compensators : bool
        False runs the offline controllers free (no bumpless compensation),
        to show what the compensators prevent.
    crash_guard : bool
        False takes the crash guard (:mod:`afm.simulation.guard`) away, to
        test what the other safety rules do without it. Not a setting of any
        file or API: the product always runs with it.
    controllers : mapping of str to Controller, optional
        Controllers that run in place of the document's (``"c1"``, ``"c2"``),
        e.g. one changed by hand in a notebook; the document's compensators,
        force PID and limits stay.

    Examples
    --------
    Controller 2 with twice the document's feedback gain, on the nominal model:

    >>> from dataclasses import replace
    >>> from afm.design import load_design
    >>> from afm.design.document import controller_from_doc
    >>> doc = load_design()
    >>> c2 = controller_from_doc(doc.c2)
    >>> hot = replace(c2, Cc=2 * c2.Cc, Dcy=2 * c2.Dcy)
    >>> sim = Simulator(doc, controllers={"c2": hot})
    >>> sim.discrete[1].order == c2.order
    True
    """

    def __init__(
        self,
        design: DesignDocument | HybridController,
        model: PlantModel | None = None,
        config: SimConfig | None = None,
        probe: ProbeParams | None = None,
        decimation: int = 1,
        compensators: bool = True,
        crash_guard: bool = True,
        controllers: Mapping[str, Controller] | None = None,
    ):
        unknown = set(controllers or {}) - set(CONTROLLERS)
        if unknown:
            raise ValueError(f"controllers may replace {' and '.join(CONTROLLERS)}, not {', '.join(sorted(unknown))}")
        hybrid = design if isinstance(design, HybridController) else None
        if hybrid is not None:  # the objects run; the document they came from gives the limits
            design, controllers = hybrid.document, {**hybrid.controllers, **(controllers or {})}
        self.design = design
        self.config = cfg = config or load_sim_config()
        # the simulated stage: the caller's model, else the hidden actuator's nominal model (a truth the design and an
        # identification do not see), else the design's own nominal model
        hidden = load_actuator(cfg.actuator_file) if cfg.actuator_file is not None and model is None else None
        self.model = model or (nominal_model(hidden) if hidden is not None else model_from_doc(design.c2.nominal))
        self.probe = probe or load_probe(cfg.probe.file)
        if decimation < 1:
            raise ValueError("decimation must be >= 1")
        self.decimation = decimation
        self.dt = cfg.dt_s
        limits = design.actuator.limits
        self.u_min, self.u_max = limits.u_min_v, limits.u_max_v
        self.fine_travel = limits.fine_travel_m
        self.quant = limits.encoder_resolution_m if cfg.quantisation.enabled else 0.0
        self._rng = np.random.default_rng(cfg.seed)
        # plant
        self.plant = discretise_plant(self.model, self.dt, cfg.true_delay.enabled)
        self.x = np.zeros(self.plant.Phi.shape[0])
        self.ring = np.zeros(max(4, int(np.ceil(self.plant.delay_samples)) + 4))
        box = (hidden or design.actuator).static_gain_m_per_v  # the local slopes stay inside the stage's own box
        gmin, gmax = box.min, box.max
        hc = cfg.hysteresis  # this model's own hysteresis: its gain kept, its slopes around it, inside the box
        self.hyst = hysteresis_for_gain(
            self.model.static_gain_m_per_v, hc.slope_spread, gmin, gmax, hc.n_operators, hc.max_threshold_v,
            hc.reference_excursion_m,
        )  # fmt: skip
        self.hout = np.zeros(self.hyst.thresholds_v.size)
        # controllers (c1 = index 0, c2 = index 1) and the compensators that drive them offline
        comps = dict(hybrid.compensators) if hybrid is not None else compensators_from_doc(design)
        if not compensators:
            comps = {c: Compensator(f"none-{c}", c, 0.0, 0.0, ()) for c in CONTROLLERS}
        given = dict(controllers or {})  # a controller made by hand runs in place of the document's
        #: the controllers this loop runs, continuous-time (the force PID is tuned on controller 2's loop)
        self.controllers = {c: given.get(c) or controller_from_doc(getattr(design, c)) for c in CONTROLLERS}
        self.load_controllers([discretise_controller(self.controllers[c], comps[c], self.dt) for c in CONTROLLERS])
        pid = hybrid.force_pid if hybrid is not None else design.force_pid
        self.pid = np.array([pid.kp_m_per_hz, pid.ki_m_per_hz_s, pid.kd_m_s_per_hz])
        self.pid_slope_hz_per_m = pid.slope_hz_per_m
        # probe chain
        tbl = _table(self.probe)
        self._tbl = (tbl.d_min_m, tbl.step_m, np.ascontiguousarray(tbl.values_hz))
        self.pll = pll_discrete(self.probe, self.dt)
        self.xp = np.zeros(self.pll.order)
        self.df_clip = ktf_hz_per_v(self.probe) * self.probe.ur_v
        noise_in = self.pll.input_noise_std_hz(self.probe.noise_hz_rms)
        self._pll_noise_in = noise_in if cfg.probe.noise else 0.0
        # the crash guard (afm.simulation.guard): its estimator models the PLL with the file's noise, on or off
        self.guard = _guard(self.probe, self.pll, noise_in, self.dt, design)
        est = self.guard.estimator
        self._est = (np.ascontiguousarray(est.A), np.ascontiguousarray(est.K), np.ascontiguousarray(est.H))
        self.est_s = np.zeros(est.A.shape[0])
        n = self.pll.order
        self._est_unit = np.zeros(est.A.shape[0])  # the estimator's state at lock on a constant 1 Hz
        self._est_unit[:n] = np.linalg.solve(np.eye(n) - self.pll.Phi, self.pll.Gam)
        self._est_unit[n] = 1.0
        self._gfp = self.guard.vector(enabled=cfg.probe.enabled and crash_guard)
        w = 2 * np.pi / cfg.drift.period_s
        on = cfg.drift.enabled
        self._drift = np.array(
            [
                cfg.drift.gap_drift_m_per_s / w if on else 0.0,
                w,
                self.probe.drift_hz_per_s / w if cfg.probe.drift else 0.0,
                w,
                cfg.drift.gain_aging_per_s / w if on else 0.0,
                w,
            ]
        )
        # state
        self.fs = np.zeros(kn.N_FS)
        self.ist = np.zeros(kn.N_IS, dtype=np.int64)
        self.fs[kn.GAIN] = self.model.static_gain_m_per_v
        self.fs[kn.AGING] = 1.0
        self.fs[kn.COARSE] = self.fs[kn.COARSE_TARGET] = cfg.sample.initial_coarse_m
        self.fs[kn.SETPOINT] = self.probe.contact_threshold_hz
        self.gap0 = cfg.sample.initial_gap_m + cfg.sample.initial_coarse_m
        self.refp = np.zeros(8)
        self.excitation = np.zeros(0)  # one period of an identification's input (V); empty: none
        self.ex_sig = np.zeros(MAX_EXITS, dtype=np.int64)
        self.ex_op = np.zeros(MAX_EXITS, dtype=np.int64)
        self.ex_val = np.zeros(MAX_EXITS)
        self.ex_hold = np.zeros(MAX_EXITS)
        self.ex_since = np.full(MAX_EXITS, -1.0)
        self.n_exits = 0
        self.crash_df = self.probe.crash_limit_hz
        self.abort_df = self.probe.abort_abs_hz
        self.switches: list[dict] = []
        self.exit_index: int | None = None
        # sensor supervision, safety bookkeeping and the injected faults
        self.supervision = SensorSupervision.for_actuator(design.actuator)
        self._sfp = self.supervision.vector(cfg.probe.enabled and cfg.probe.noise and self.probe.noise_hz_rms > 0)
        self.fs[kn.GAP_MIN] = np.inf
        self.fs[kn.Z_FROZEN] = np.inf
        self.fs[kn.Z_FELT] = np.inf
        self.fs[kn.DF_EST_MIN] = np.inf
        self.coarse_refusal: str | None = None
        timers = (kn.Y_STILL_T0, kn.DF_STILL_T0, kn.VALID_T0, kn.SAT_T0, kn.AMP_T0, kn.ENGAGE_T0, kn.RELEASE_T0)
        for i in (*timers, kn.FREEZE_T0):  # not running: a first estimate at the freeze level waits its hold
            self.fs[i] = -1.0
        self.faults = _fault_table(cfg, self.dt)

    def load_controllers(self, discrete: list[DiscreteController]) -> None:
        """Run these discrete controllers (c1, c2, in that order), from rest.

        A hardware target runs what it was uploaded; the emulator uses this to
        run the uploaded matrices instead of its own discretisation.
        """
        if len(discrete) != 2:
            raise ValueError("give the two controllers c1 and c2")
        self.discrete = list(discrete)
        nmax = max(d.order for d in self.discrete)
        self._ctl = _stack_controllers(self.discrete, nmax)
        self.xc = np.zeros((2, nmax + 1))

    # --- read-outs -----------------------------------------------------------
    @property
    def time_s(self) -> float:
        return float(self.ist[kn.K] * self.dt)

    @property
    def z_m(self) -> float:
        """The position reading (m); the last valid one while the position sensor is in fault."""
        return float(self.fs[kn.Y_HELD])

    @property
    def z_true_m(self) -> float:
        return float(self.fs[kn.Z_TRUE])

    @property
    def delta_f_hz(self) -> float:
        """The Delta-f reading (Hz); the last valid one while the Delta-f sensor is in fault."""
        return float(self.fs[kn.DF_HELD])

    @property
    def gap_m(self) -> float:
        return float(self.fs[kn.GAP])

    @property
    def u_v(self) -> float:
        return float(self.fs[kn.U])

    @property
    def z_ref_m(self) -> float:
        return float(self.fs[kn.REF])

    @property
    def coarse_m(self) -> float:
        return float(self.fs[kn.COARSE])

    @property
    def online(self) -> str:
        return CONTROLLERS[int(self.ist[kn.ONLINE])]

    @property
    def force_on(self) -> bool:
        return bool(self.ist[kn.FORCE])

    @property
    def retracting(self) -> bool:
        return bool(self.ist[kn.RETRACT])

    @property
    def delta_f_estimate_hz(self) -> float:
        """The crash guard's estimate of the true Delta-f behind the PLL lag (Hz, zeroed like the measurement)."""
        return float(self.fs[kn.DF_EST])

    @property
    def explored_m(self) -> float:
        """Deepest position (m) the crash guard lets the tip reach at the plan's own speed (beyond it: slowly)."""
        return float(min(self.fs[kn.Z_EXPLORED], self.fs[kn.Z_FROZEN]))

    @property
    def guard_state(self) -> str:
        """What the crash guard's probe feels: ``free``, ``feels`` (final approach speed) or ``frozen``."""
        return ("free", "feels", "frozen")[int(self.ist[kn.ENGAGED])]

    @property
    def min_gap_m(self) -> float:
        """Smallest true tip-sample gap since the start or :meth:`reset_min_gap` (every sample, recorded or not)."""
        return float(self.fs[kn.GAP_MIN])

    def reset_min_gap(self) -> None:
        """Restart :attr:`min_gap_m` and :attr:`delta_f_estimate_min_hz`."""
        self.fs[kn.GAP_MIN] = np.inf
        self.fs[kn.DF_EST_MIN] = np.inf

    @property
    def delta_f_estimate_min_hz(self) -> float:
        """Deepest estimated true Delta-f less its drift allowance since the start or :meth:`reset_min_gap` (Hz).

        The guard trips where this reaches :attr:`CrashGuard.guard_hz` (its level rises with the same allowance):
        the distance between the two is a run's room against a false trip.
        """
        return float(self.fs[kn.DF_EST_MIN])

    @property
    def trip(self) -> str | None:
        """What made the loop's last safety trip: ``travel``, ``crash``, ``abort`` or ``saturation``."""
        return TRIPS.get(int(self.ist[kn.TRIP]))

    def trip_report(self) -> tuple[str, str]:
        """The last safety trip in words: what the loop saw (for the event) and a short form (for the state)."""
        s = self
        if s.trip == "travel":
            what = f"z = {s.z_m * 1e9:.0f} nm went past the fine travel {s.fine_travel * 1e9:.0f} nm"
            short = f"travel limit exceeded (z {s.z_m * 1e9:.0f} nm)"
        elif s.trip == "abort":
            what = f"|Delta-f| = {abs(s.delta_f_hz):.3f} Hz reached the global abort {s.abort_df:.2f} Hz"
            short = f"global abort (Delta-f {s.delta_f_hz:.3f} Hz)"
        elif s.trip == "amplifier":
            what = (
                f"the amplifier gives {s.u_v:.1f} V, more than {s.supervision.amplifier_tolerance_v:g} V away from "
                f"what the loop asks for {s.supervision.amplifier_s * 1e3:g} ms (an amplifier fault)"
            )
            short = f"amplifier fault (u {s.u_v:.1f} V)"
        elif s.trip == "repulsion":
            what = (
                f"Delta-f {s.delta_f_hz:.3f} Hz (estimated true {s.delta_f_estimate_hz:.3f} Hz) is repulsive (at or "
                f"above {s.supervision.repulsion_hz:g} Hz) after the probe felt the sample: the tip touches it"
            )
            short = f"repulsion (Delta-f {s.delta_f_hz:.3f} Hz)"
        elif s.trip == "guard":
            g = s.guard
            what = (
                f"the true Delta-f estimated behind the PLL lag, {s.delta_f_estimate_hz:.3f} Hz (measured "
                f"{s.delta_f_hz:.3f} Hz), reached the crash guard {g.guard_hz:.3f} Hz, "
                f"{g.guard_gap_m * 1e9:.1f} nm from "
                f"the sample on the probe's curve ({g.touch_gap_m * 1e9:.1f} nm: touching)"
            )
            short = f"crash guard (estimated true Delta-f {s.delta_f_estimate_hz:.3f} Hz)"
        elif s.trip == "saturation":
            what = (
                f"the amplifier was at its limit, below what the loop asks, for "
                f"{s.supervision.saturation_s * 1e3:.0f} ms (u = {s.u_v:.1f} V): the stage cannot follow"
            )
            short = f"actuator saturated (u {s.u_v:.1f} V)"
        else:
            what = f"Delta-f {s.delta_f_hz:.3f} Hz crossed the crash limit {s.crash_df:.2f} Hz"
            short = f"crash limit crossed (Delta-f {s.delta_f_hz:.3f} Hz)"
        return what, short

    @property
    def sensor_fault(self) -> SensorFault | None:
        """The sensor fault in progress (the loop withdraws open loop), or None."""
        bits = int(self.ist[kn.SENSOR])
        if not bits:
            return None
        causes = tuple(v for c, v in CAUSES.items() if int(self.ist[kn.CAUSE]) & c)
        return SensorFault(tuple(n for b, n in SENSOR_NAMES.items() if bits & b), causes, self.supervision.slew_v_per_s)

    @property
    def withdrawing(self) -> bool:
        """The open-loop withdraw of a sensor fault is in progress (until :meth:`rearm`)."""
        return bool(self.ist[kn.SENSOR])

    # --- commands --------------------------------------------------------------
    def switch_to(self, name: str) -> float:
        """Make ``name`` the online controller (bumpless); returns the voltage jump (V)."""
        if name not in CONTROLLERS:
            raise ValueError(f"unknown controller {name!r}")
        new = CONTROLLERS.index(name)
        if new == self.ist[kn.ONLINE]:
            return 0.0
        old = self.online
        c = self._ctl
        jump = kn.switch_online(
            new, self.fs, self.ist, self.xc, c["Cc"], c["Dcy"], c["Dcr"], c["ky"], c["ki"], c["order"]
        )
        self.switches.append({"time_s": self.time_s, "from": old, "to": name, "jump_v": float(jump)})
        return float(jump)

    def set_reference(self, kind: str, **p: float) -> None:
        """Reference generator from now on (time origin: now).

        ``hold(value)``, ``ramp(start, rate, end)``, ``sine(center, amplitude, omega, phase=0)``,
        ``growing_sine(center, omega, amplitude_rate, max_amplitude)`` (m, m/s, rad/s).

        Raises
        ------
        ValueError
            An unknown kind, a missing, unknown or non-finite parameter; the
            generator in use is left as it was.
        """
        names = {
            "hold": (kn.R_HOLD, ("value",)),
            "ramp": (kn.R_RAMP, ("start", "rate", "end")),
            "sine": (kn.R_SINE, ("center", "amplitude", "omega", "phase")),
            "growing_sine": (kn.R_GROWING_SINE, ("center", "omega", "amplitude_rate", "max_amplitude")),
        }
        if kind not in names:
            raise ValueError(f"unknown reference kind {kind!r}; known: {', '.join(names)}")
        code, fields = names[kind]
        if kind == "sine":
            p = {"phase": 0.0, **p}
        missing, unknown = [f for f in fields if f not in p], sorted(set(p) - set(fields))
        if missing or unknown:
            raise ValueError(f"a {kind} reference takes {', '.join(fields)} (missing {missing}, unknown {unknown})")
        vals = [float(p[f]) for f in fields]
        if not all(np.isfinite(vals)):
            raise ValueError(f"a {kind} reference needs finite parameters, got {dict(zip(fields, vals))}")
        self.refp[:] = 0.0
        self.refp[0] = code
        self.refp[1 : 1 + len(vals)] = vals
        self.fs[kn.PHASE_T0] = self.time_s

    def set_excitation(self, waveform_v: np.ndarray | None) -> None:
        """Add one period of ``waveform_v`` (V, repeated) to the online controller's output; None stops it.

        The safety rules hold as without it: the voltage limits clip the sum and a retract stops it.

        Raises
        ------
        ValueError
            Not a 1-D array of finite voltages.
        """
        if waveform_v is None:
            self.excitation = np.zeros(0)
            return
        w = np.asarray(waveform_v, dtype=float)
        if w.ndim != 1 or not np.isfinite(w).all():
            raise ValueError("an excitation must be a 1-D array of finite voltages")
        self.excitation = np.ascontiguousarray(w)

    def set_exits(self, exits: list[Exit]) -> None:
        """Exit conditions from now on (the first that holds for its ``hold_s`` stops :meth:`advance`)."""
        if len(exits) > MAX_EXITS:
            raise ValueError(f"at most {MAX_EXITS} exit conditions per phase")
        for e in exits:
            if e.signal not in SIGNALS:
                raise ValueError(f"unknown exit signal {e.signal!r}; known: {', '.join(SIGNALS)}")
            if e.op not in ("<=", ">="):
                raise ValueError(f"exit operator must be '<=' or '>=', got {e.op!r}")
            if not (np.isfinite(e.value) and np.isfinite(e.hold_s) and e.hold_s >= 0):
                raise ValueError(f"exit on {e.signal}: value and hold_s must be finite (hold_s >= 0)")
        for i, e in enumerate(exits):
            self.ex_sig[i] = SIGNALS[e.signal]
            self.ex_op[i] = 0 if e.op == "<=" else 1
            self.ex_val[i] = e.value
            self.ex_hold[i] = e.hold_s
        self.ex_since[:] = -1.0
        self.n_exits = len(exits)

    def set_force_control(self, on: bool, setpoint_hz: float | None = None) -> None:
        """Selector of Fig. 20a. On: controller 2 follows ``memory + PID(df_ref - df)``.

        At switch-on the last controller-2 reference is stored (the memory
        function) and the PID integrator starts at zero: the reference, hence
        the voltage, does not jump.
        """
        if on:
            if self.online != "c2":
                raise AFMError("force control needs controller 2 online (the selector is on 'Controller 2')")
            self.fs[kn.MEMORY] = self.fs[kn.REF]
            self.fs[kn.PID_I] = 0.0
            if setpoint_hz is not None:
                self.fs[kn.SETPOINT] = setpoint_hz
            self.ist[kn.FORCE] = 1
            self.fs[kn.PHASE_T0] = self.time_s  # a new phase of the run: its clock starts now
        else:
            if self.ist[kn.FORCE]:
                # back to position control: hold the reference the force loop had reached
                self.set_reference("hold", value=float(self.fs[kn.REF]))
            self.ist[kn.FORCE] = 0

    def set_setpoint(self, delta_f_hz: float) -> None:
        self.fs[kn.SETPOINT] = delta_f_hz

    @property
    def setpoint_hz(self) -> float:
        return float(self.fs[kn.SETPOINT])

    def set_pid(self, kp: float, ki: float, slope_hz_per_m: float | None = None) -> None:
        """New force-PID gains. Under force control the integrator takes up the change of ``kp e``: no jump."""
        if self.force_on:
            self.fs[kn.PID_I] += (self.pid[0] - kp) * self.fs[kn.PID_E]
        self.pid[0], self.pid[1] = kp, ki
        if slope_hz_per_m is not None:
            self.pid_slope_hz_per_m = slope_hz_per_m

    def bumpless_force_entry(self) -> None:
        """Memory function of Fig. 20a without the proportional kick: the reference does not jump at the switch.

        Call right after ``set_force_control(True, ...)``: it starts the PID's
        integrator at ``-kp e`` so that ``memory + kp e + integral`` equals the
        stored reference on the first sample under force control.
        """
        self.fs[kn.PID_I] = -self.pid[0] * (self.setpoint_hz - self.delta_f_hz)

    def coarse_step(self, direction: int = +1) -> bool:
        """One stick-slip step (``+1`` toward the sample). Refused while the fine stage is extended."""
        cfg = self.config.coarse
        if not cfg.enabled:
            raise AFMError("the coarse stage is disabled in the simulation settings")
        self.coarse_refusal = None
        if direction > 0 and not self.fine_retracted:
            self.coarse_refusal = "the fine stage is extended"
            self.ist[kn.COARSE_REFUSED] = 1
            return False
        size = cfg.step_m * (1.0 + cfg.step_jitter * self._rng.standard_normal())
        # crash guard: the probe felt the sample at Z_FELT; a step may not bring that point within the detection
        # distance of the tip (the largest step the jitter allows is what counts)
        clearance = float(self.fs[kn.Z_FELT]) - self.z_m
        worst = cfg.step_m * (1.0 + 3.0 * cfg.step_jitter)
        if direction > 0 and clearance - worst < self.guard.detection_gap_m:
            self.coarse_refusal = (
                f"the probe felt the sample {clearance * 1e9:.0f} nm beyond the tip: "
                f"a {worst * 1e9:.0f} nm coarse step "
                f"would bring it within the detection distance ({self.guard.detection_gap_m * 1e9:.0f} nm)"
            )
            self.ist[kn.COARSE_REFUSED] = 1
            return False
        target = min(max(self.fs[kn.COARSE_TARGET] + direction * size, 0.0), 12e-3)
        self.fs[kn.COARSE_TARGET] = target
        return True

    @property
    def retract_floor_m(self) -> float:
        """The lowest position the drive can bring the stage to from its present state (m).

        0 without hysteresis; with it, the remanent extension: the play operators
        keep ``sum_i w_i min(y_i, r_i)`` at the lower voltage limit and no input
        of a 0..100 V amplifier removes it (:func:`afm.simulation.hysteresis.remanence_m`).
        """
        if not self.config.hysteresis.enabled:
            return max(0.0, float(self.fs[kn.GAIN] * self.fs[kn.AGING]) * self.u_min)
        return remanence_m(self.hyst, self.hout, self.u_min) * float(self.fs[kn.AGING])

    @property
    def fine_retracted(self) -> bool:
        """The fine stage is as far back as it goes, *measured*: within 20 nm of 0, or within 20 nm of
        :attr:`retract_floor_m` with the drive at its lower limit (a remanent extension is reported,
        not hidden: the position reading says where the stage is). A reading held by a sensor fault
        does not count as retracted unless it says so."""
        if self.z_m <= 2e-8:
            return True
        return self.u_v <= self.u_min + 0.5 and self.z_m <= self.retract_floor_m + 2e-8

    def retract_state(self) -> dict:
        """Where the stage is at the end of a retract (SI): reading, truth, drive, remanence.

        A value that is not a number (after a diverged simulation) is None.
        """

        def num(v: float) -> float | None:
            return float(v) if np.isfinite(v) else None

        return {
            "z_m": num(self.z_m),
            "z_true_m": num(self.z_true_m),
            "gap_m": num(self.gap_m),
            "u_v": num(self.u_v),
            "remanence_m": num(self.retract_floor_m),
            "at_lower_voltage_limit": bool(self.u_v <= self.u_min + 0.5),
            "fine_retracted": self.fine_retracted,
        }

    def zero_delta_f(self) -> None:
        """Take the present Delta-f as zero (done far from the sample, as operators do before an approach).

        Uses the 0.1 s average of the measurement, not one noisy sample.
        """
        shift = float(self.fs[kn.DF_AVG])
        self.fs[kn.DF_OFFSET] += shift
        self.fs[kn.DF_AVG] = 0.0
        # the guard's estimator follows the new zero at once instead of reading the shift as a sudden force
        self.est_s -= shift * self._est_unit
        self.fs[kn.DF_EST] -= shift
        self.fs[kn.T_ZERO] = self.time_s

    @property
    def coarse_moving(self) -> bool:
        return bool(self.fs[kn.COARSE_TARGET] != self.fs[kn.COARSE])

    def retract(self) -> None:
        """Emergency retract: force control off, controller 2 online, reference 0 (fast withdraw).

        During a sensor fault's open-loop withdraw the controllers stay frozen (:meth:`rearm` brings
        controller 2 back once the readings are valid).
        """
        self.ist[kn.FORCE] = 0
        self.excitation = np.zeros(0)
        if not self.withdrawing:
            self.switch_to("c2")
            self.set_reference("hold", value=0.0)
        self.ist[kn.RETRACT] = 1

    def clear_retract(self) -> None:
        self.ist[kn.RETRACT] = 0

    def hold_retracted(self) -> float:
        """Controller 1 online at rest, reference 0, at the present reading and voltage (end of a retract).

        The compensator makes the offline controller 1's *output* follow the voltage, but leaves its
        states away from rest: switched on as they are after controller 2's fast withdraw, they push
        the stage back out (72 nm and 5.9 V on the nominal model without hysteresis, peaking 15 ms
        after the switch, back in ~0.3 s; a 114 nm remanence pinning the voltage at 0 V used to hide
        it). Given the rest state
        (as :meth:`rearm` does), controller 1 holds the stage where the retract left it. Returns the
        voltage jump (V).
        """
        y, u = float(self.fs[kn.Y]), float(self.fs[kn.U])
        before = self.online
        self.switch_to("c1")
        d = self.discrete[0]
        self.xc[0, :] = 0.0
        self.xc[0, : d.order] = _rest_state(d, y, 0.0, u)
        self.set_reference("hold", value=0.0)
        c = self._ctl
        jump = abs(kn.controller_output(0, self.xc, c["Cc"], c["Dcy"], c["Dcr"], c["order"], y, 0.0) - u)
        if before != "c1" and self.switches:
            self.switches[-1]["jump_v"] = float(jump)
        return float(jump)

    def rearm(self) -> bool:
        """Close the loop again after a sensor fault, once the loop said so (status ``SENSOR_OK``).

        Both controllers are frozen during the withdraw, so their states no
        longer match the voltage that was applied: switched back on as they
        are, they would step the voltage (toward the sample, for a fault in
        the force region). Each is given the state it would have at rest with
        the present reading and voltage, so that its output equals the applied
        voltage: controller 2 comes online with reference 0 and the retract
        flag set (the supervisor's retract sequence follows), controller 1
        offline with its compensator at rest. Returns False (nothing done)
        unless a re-arm is due.
        """
        if not (self.ist[kn.SENSOR] and self.ist[kn.REARM] == 2):
            return False
        y, u = float(self.fs[kn.Y]), float(self.fs[kn.U])
        before = self.online
        for j, d in enumerate(self.discrete):
            self.xc[j, :] = 0.0
            self.xc[j, : d.order] = _rest_state(d, y, 0.0, u)
            if d.ki != 0.0:  # offline: the compensator's integrator such that it does not push (Uc = 0)
                self.xc[j, d.order] = -d.ky * u / d.ki
        self.ist[kn.ONLINE] = 1
        self.ist[kn.FORCE] = 0
        self.set_reference("hold", value=0.0)
        self.fs[kn.U1] = self.fs[kn.U2] = u
        self.ist[kn.RETRACT] = 1
        for i in (kn.SENSOR, kn.CAUSE, kn.CHANGED, kn.REARM):
            self.ist[i] = 0
        for i in (kn.Y_STILL_T0, kn.DF_STILL_T0, kn.VALID_T0, kn.SAT_T0, kn.AMP_T0):
            self.fs[i] = -1.0
        self.fs[kn.U_AT_Y_CHANGE] = u
        c = self._ctl
        jump = abs(kn.controller_output(1, self.xc, c["Cc"], c["Dcy"], c["Dcr"], c["order"], y, 0.0) - u)
        self.switches.append({"time_s": self.time_s, "from": before, "to": "c2", "jump_v": float(jump), "rearm": True})
        return True

    def set_phase_code(self, code: int, recording: bool = False) -> None:
        """The phase's code in every record from the next sample on, and whether the phase records.

        ``recording`` sets the records' ``F_RECORD`` flag (telemetry's
        ``FLAG_RECORDING``): the samples of a characterisation (the landing's,
        a sweep's), which the UI's live Delta-f(z) curve is drawn from.
        """
        self.ist[kn.PHASE] = code
        if recording:
            self.ist[kn.FLAGS] |= kn.F_RECORD
        else:
            self.ist[kn.FLAGS] &= ~kn.F_RECORD

    def set_safety(self, crash_df: float | None = None, abort_df: float | None = None) -> None:
        if crash_df is not None:
            self.crash_df = crash_df
        if abort_df is not None:
            self.abort_df = abort_df

    # --- time -------------------------------------------------------------------
    def advance(self, n: int) -> tuple[int, int, Record]:
        """Run up to ``n`` samples. Returns the kernel status, the samples done and the recorded rows.

        Besides the statuses of a run (``RAN``), an exit (``EXITED``) and a
        safety trip (``CRASHED``), the loop stops after the sample in which a
        sensor fault began (``SENSOR_FAULT``; :attr:`sensor_fault` says which)
        and before the sample at which it may be re-armed (``SENSOR_OK``;
        :meth:`rearm`). Without a re-arm it keeps the voltage at the lower
        limit.

        Raises
        ------
        SimulationDiverged
            A non-finite state appeared: nothing of this call after it is returned.
        """
        cfg = self.config
        noise = self._rng.standard_normal((n, 2))
        noise[:, 0] *= cfg.sensor_noise.rms_m if cfg.sensor_noise.enabled else 0.0
        noise[:, 1] *= self._pll_noise_in
        rec = np.empty((n // self.decimation + 1, kn.N_COLS))
        c = self._ctl
        before = self.online
        p = self.plant
        status, done, rows = kn.run(
            n, self.fs, self.ist, noise,
            p.Phi, p.Gam, p.Cz, p.Cm, self.x, self.ring, p.delay_samples,
            self.hyst.thresholds_v, self.hyst.weights_m_per_v, self.hout, cfg.hysteresis.enabled,
            c["Phi_on"], c["Gam_on"], c["Phi_off"], c["Gam_off"], c["Cc"], c["Dcy"], c["Dcr"], c["ky"], c["ki"],
            c["order"], c["integ"], self.xc,
            self.pid, self._tbl[0], self._tbl[1], self._tbl[2], cfg.probe.enabled,
            self.pll.Phi, self.pll.Gam, self.pll.C, self.xp, self.df_clip,
            self.probe.contact_threshold_hz,
            self.quant, self.u_min, self.u_max, cfg.saturation.enabled, self.gap0, self._drift,
            cfg.coarse.step_m / cfg.coarse.step_duration_s,
            self.refp, self.excitation, self.ex_sig, self.ex_op, self.ex_val, self.ex_hold, self.ex_since, self.n_exits,
            self.crash_df, self.abort_df, self.fine_travel, self.dt,
            rec, self.decimation, self.faults, self.faults.shape[0], self._sfp,
            self._gfp, self._est[0], self._est[1], self._est[2], self.est_s, self._est_unit,
        )  # fmt: skip
        if status == kn.DIVERGED:
            raise SimulationDiverged(
                f"the simulation diverged at t = {self.time_s:.6f} s (non-finite state) with {self.online} online; "
                "no further samples were produced",
                Record(rec[:rows].copy()),
            )
        if status == kn.CRASHED:
            jump = float(self.fs[kn.JUMP]) if before != "c2" else 0.0
            self.switches.append({"time_s": self.time_s, "from": before, "to": "c2", "jump_v": jump, "safety": True})
        self.exit_index = int(self.ist[kn.EXIT_I]) if status == kn.EXITED else None
        return status, done, Record(rec[:rows])


@functools.lru_cache(maxsize=8)
def _guard_cached(
    probe_json: str, dt: float, noise_in: float, settling: tuple[float, float], encoder_m: float
) -> CrashGuard:
    probe = ProbeParams.model_validate_json(probe_json)
    table = _table(probe)
    pll = pll_discrete(probe, dt)
    return CrashGuard.for_probe(
        probe, curve_landmarks(probe, table), table, (pll.Phi, pll.Gam, pll.C), noise_in, dt, settling, encoder_m
    )


def _guard(probe: ProbeParams, pll, noise_in: float, dt: float, design: DesignDocument) -> CrashGuard:
    """The crash guard of a probe and a design, derived once per probe, rate and settling times (~0.5 s)."""
    settling = (design.spec.c1.specs.settling_time_max_s, design.spec.c2.specs.settling_time_max_s)
    encoder = design.actuator.limits.encoder_resolution_m
    return _guard_cached(probe.model_dump_json(), float(dt), float(noise_in), settling, encoder)


def _fault_table(cfg: SimConfig, dt: float) -> np.ndarray:
    """The settings' faults as the loop reads them: kind, first sample, end sample (excluded), magnitude."""
    out = np.zeros((len(cfg.faults), 4))
    for i, f in enumerate(cfg.faults):
        k0 = round(f.start_s / dt)
        out[i] = (FAULT_KINDS[f.kind], k0, k0 + max(1, round(f.duration_s / dt)), f.magnitude)
    return out


def _rest_state(d: DiscreteController, y: float, r: float, u: float) -> np.ndarray:
    """A state of controller ``d`` (online form) at rest with inputs ``y, r, u`` and output ``u``.

    Every state but the reference integrator is stationary, ``x = Phi_on x + Gam_on [y, r, u]``; the
    integrator (which integrates ``r - y`` and cannot be at rest unless they are equal) is what makes the
    output ``Cc x + Dcy y + Dcr r`` equal ``u``. Solved in the least-squares sense (exact for the designs'
    controllers, which have the integrator).
    """
    n = d.order
    rows = [i for i in range(n) if i != d.integrator]
    A = np.vstack([(np.eye(n) - d.Phi_on)[rows], d.Cc[None, :]])
    b = np.concatenate([(d.Gam_on @ np.array([y, r, u]))[rows], [u - d.Dcy * y - d.Dcr * r]])
    return np.linalg.lstsq(A, b, rcond=None)[0]


@functools.lru_cache(maxsize=8)
def _table_cached(probe_json: str) -> DeltaFTable:
    return delta_f_table(ProbeParams.model_validate_json(probe_json))


def _table(probe: ProbeParams) -> DeltaFTable:
    """The Delta-f table of a probe, computed once per set of parameters (~0.5 s)."""
    return _table_cached(probe.model_dump_json())


def _stack_controllers(ds: list[DiscreteController], nmax: int) -> dict[str, np.ndarray]:
    """Pad both controllers' matrices to one size for the kernel."""
    out = {
        "Phi_on": np.zeros((2, nmax, nmax)),
        "Gam_on": np.zeros((2, nmax, 3)),
        "Phi_off": np.zeros((2, nmax + 1, nmax + 1)),
        "Gam_off": np.zeros((2, nmax + 1, 3)),
        "Cc": np.zeros((2, nmax)),
        "Dcy": np.array([d.Dcy for d in ds]),
        "Dcr": np.array([d.Dcr for d in ds]),
        "ky": np.array([d.ky for d in ds]),
        "ki": np.array([d.ki for d in ds]),
        "order": np.array([d.order for d in ds], dtype=np.int64),
        "integ": np.array([d.integrator for d in ds], dtype=np.int64),
    }
    for j, d in enumerate(ds):
        n = d.order
        out["Phi_on"][j, :n, :n] = d.Phi_on
        out["Gam_on"][j, :n] = d.Gam_on
        out["Phi_off"][j, : n + 1, : n + 1] = d.Phi_off
        out["Gam_off"][j, : n + 1] = d.Gam_off
        out["Cc"][j, :n] = d.Cc
    return out
