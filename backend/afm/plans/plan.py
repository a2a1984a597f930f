"""Protocols as data (format ``afm-protocol/1``): phases, references, exit conditions.

A protocol is a list of phases. Each phase names its online controller
(``c1``, ``c2``, or ``force``: controller 2 following the force PID, paper
Fig. 20a), a reference generator, optional entry actions and an ordered list
of exits: the first exit whose condition has held for ``hold_s`` moves to
its ``next`` phase (or ``end``). Reference values can be absolute (m) or
anchored to what happened: the position at phase entry, at the detection
event, at the contact threshold. Each phase declares the operator mode it
puts the loop in (``mode``: what the UI and the service report while it
runs). The engine only executes; a user composes a new protocol by writing a
file like the bundled ``protocol-*.json``.

Files written before phases declared their mode are migrated when read
(:func:`migrate_plan`): a phase without ``mode`` gets the one its name had
in the product's own plans; any other name must say its mode.

Safety rules (crash limit, global abort, travel limit, watchdog, coarse-step
interlock) are not part of a protocol: they always hold.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from importlib import resources
from pathlib import Path
from typing import Annotated, Literal, get_args

import numpy as np
from pydantic import ConfigDict, Discriminator, Field, Tag, field_validator, model_validator

from afm.documents import read_json, validate_document
from afm.errors import AFMError
from afm_shared.schemas.inputs import InputModel

PROTOCOL_FORMAT = "afm-protocol/1"
Signal = Literal[
    "z_m",
    "delta_f_hz",
    "delta_f_drift_bound_hz",
    "time_in_phase_s",
    "time_s",
    "u_v",
    "z_ref_m",
    "coarse_position_m",
    "tracking_error_m",
]
EventName = Literal["contact_detected", "contact_threshold", "not_found"]
#: what a phase tells the operator the loop is doing (``afm_shared``'s loop modes but the loop's own
#: ``fault`` and ``offline``, which no plan can declare)
PhaseMode = Literal[
    "approaching",
    "landing",
    "in_contact_region",
    "force_control",
    "sweeping",
    "identifying",
    "retracting",
    "retracted",
]


class PlanError(AFMError):
    """A protocol that cannot run as written."""


class _Strict(InputModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _finite(v: float, what: str) -> float:
    if not math.isfinite(v):
        raise ValueError(f"{what} must be finite")
    return v


class Anchored(_Strict):
    """A position relative to something the run measured, plus an offset (m)."""

    anchor: Literal["z_at_entry", "ref_at_entry", "detection_z", "threshold_z"]
    offset_m: float = 0.0

    @field_validator("offset_m")
    @classmethod
    def _f(cls, v: float) -> float:
        return _finite(v, "offset_m")


#: a position: metres, or anchored to something the run measured. A mistake is reported against the form it is
#: written in (``value.anchored.anchor: ...``), not as both forms' complaints
Position = Annotated[
    Annotated[float, Tag("number")] | Annotated[Anchored, Tag("anchored")],
    Discriminator(lambda v: "anchored" if isinstance(v, dict | Anchored) else "number"),
]


class Reference(_Strict):
    """Reference generator of a phase (all lengths in m, rates in m/s, omega in rad/s).

    * ``hold``: ``value``
    * ``ramp``: from ``start`` (default: the reference at entry) at ``rate`` until ``end``
    * ``sine``: ``center + amplitude sin(omega t + phase_rad)``
    * ``growing_sine``: ``center + min(amplitude_rate t, max_amplitude) sin(omega t)``
    """

    kind: Literal["hold", "ramp", "sine", "growing_sine"]
    value: Position | None = None
    start: Position | None = None
    end: Position | None = None
    rate_m_per_s: float | None = Field(default=None, ge=-1e-3, le=1e-3)
    center: Position | None = None
    amplitude_m: float | None = Field(default=None, ge=0, le=1.5e-6)
    omega_rad_s: float | None = Field(default=None, gt=0, le=1e4)
    phase_rad: float = Field(default=0.0, ge=-7, le=7)
    amplitude_rate_m_per_s: float | None = Field(default=None, gt=0, le=1e-3)
    max_amplitude_m: float | None = Field(default=None, gt=0, le=1.5e-6)

    @model_validator(mode="after")
    def _complete(self) -> Reference:
        need = {
            "hold": ("value",),
            "ramp": ("end", "rate_m_per_s"),
            "sine": ("center", "amplitude_m", "omega_rad_s"),
            "growing_sine": ("center", "omega_rad_s", "amplitude_rate_m_per_s", "max_amplitude_m"),
        }[self.kind]
        missing = [n for n in need if getattr(self, n) is None]
        if missing:
            raise ValueError(f"a {self.kind} reference needs {', '.join(missing)}")
        for n in ("value", "start", "end", "center", "rate_m_per_s"):
            v = getattr(self, n)
            if isinstance(v, float):
                _finite(v, n)
        if self.kind == "ramp" and self.rate_m_per_s == 0:
            raise ValueError("a ramp needs a non-zero rate")
        return self


class Condition(_Strict):
    """``signal op value`` held for ``hold_s``; ``value`` may be anchored (positions only)."""

    signal: Signal
    op: Literal["<=", ">="]
    value: Position
    hold_s: float = Field(default=0.0, ge=0, le=60)

    @field_validator("value")
    @classmethod
    def _f(cls, v: float | Anchored) -> float | Anchored:
        return _finite(v, "value") if isinstance(v, float) else v


class ExitRule(_Strict):
    when: Condition
    next: str = Field(min_length=1)
    event: EventName | None = None


class Action(_Strict):
    """Entry action: one coarse step, PID tuning from recorded phases, zeroing Delta-f (far from the sample)."""

    action: Literal["coarse_step", "tune_pid", "zero_delta_f"]
    direction: Literal[-1, 1] = 1
    from_phases: list[str] = Field(default_factory=list)


class Excitation(_Strict):
    """A small-signal voltage added to the online controller's output: the input of an identification experiment.

    ``multisine``: one period of ``period_s`` with a line every ``1 / period_s``
    Hz from ``f_min_hz`` to ``f_max_hz``, all of one amplitude, random phases
    (``seed``), scaled to ``rms_v``, repeated while the phase runs. The safety
    rules hold as in any phase (the voltage limits clip it); a retract stops it.

    >>> w = Excitation(rms_v=1.0, f_min_hz=20.0, f_max_hz=22000.0).waveform(2e-5)
    >>> w.size, round(float(w.std()), 6), round(abs(float(w.mean())), 12)
    (5000, 1.0, 0.0)
    """

    kind: Literal["multisine"] = "multisine"
    rms_v: float = Field(gt=0, le=5.0)
    f_min_hz: float = Field(gt=0, le=1e6)
    f_max_hz: float = Field(gt=0, le=1e6)
    period_s: float = Field(default=0.1, ge=1e-3, le=10.0)
    seed: int = Field(default=0, ge=0, le=2**32 - 1)

    @model_validator(mode="after")
    def _band(self) -> Excitation:
        if math.ceil(self.f_min_hz * self.period_s) > math.floor(self.f_max_hz * self.period_s):
            raise ValueError(
                f"no line between f_min_hz {self.f_min_hz:g} and f_max_hz {self.f_max_hz:g}: the lines are "
                f"{1 / self.period_s:g} Hz apart (1 / period_s)"
            )
        return self

    def check_rate(self, dt_s: float) -> None:
        """Refuse a band the loop sampled every ``dt_s`` cannot carry.

        Raises
        ------
        PlanError
            ``f_max_hz`` at or above the loop's Nyquist frequency.
        """
        if self.f_max_hz >= 0.5 / dt_s:
            raise PlanError(
                f"the excitation's f_max_hz {self.f_max_hz:g} Hz is at or above the loop's Nyquist frequency "
                f"{0.5 / dt_s:g} Hz"
            )

    def waveform(self, dt_s: float) -> np.ndarray:
        """One period sampled every ``dt_s``: V, zero mean, RMS ``rms_v`` (after :meth:`check_rate`)."""
        self.check_rate(dt_s)
        n = round(self.period_s / dt_s)
        lines = np.arange(math.ceil(self.f_min_hz * self.period_s), math.floor(self.f_max_hz * self.period_s) + 1)
        spectrum = np.zeros(n // 2 + 1, complex)
        spectrum[lines] = np.exp(1j * np.random.default_rng(self.seed).uniform(0.0, 2 * math.pi, lines.size))
        w = np.fft.irfft(spectrum, n)
        return w * (self.rms_v / w.std())


class Phase(_Strict):
    name: str = Field(min_length=1, max_length=64, pattern=r"^[a-z0-9_\-]+$")
    description: str = ""
    mode: PhaseMode = Field(description="the operator mode while this phase runs")
    controller: Literal["c1", "c2", "force"]
    reference: Reference | None = None
    setpoint_hz: float | Literal["current"] | None = Field(
        default=None, description="force control only: Delta-f setpoint, or the value at entry"
    )
    actions: list[Action] = Field(default_factory=list)
    exits: list[ExitRule] = Field(default=[], max_length=16)
    record: bool = Field(default=False, description="keep this phase's samples as characterisation data")
    max_visits: int = Field(default=100000, ge=1)
    landed: bool = Field(default=False, description="the tip is held inside the force region in this phase")
    excitation: Excitation | None = Field(
        default=None, description="identification: a voltage excitation added to the online controller's output"
    )

    @field_validator("setpoint_hz", mode="before")
    @classmethod
    def _setpoint_form(cls, v: object) -> object:
        # one complaint for a misspelt word (the union would give one per form, in pydantic's names)
        if isinstance(v, str) and v != "current":
            raise ValueError(f"a value in Hz or 'current', not {v!r}")
        return v

    @model_validator(mode="after")
    def _check(self) -> Phase:
        if self.controller == "force":
            if self.reference is not None:
                raise ValueError("a force-control phase takes its reference from the PID, not from 'reference'")
            if self.setpoint_hz is None:
                raise ValueError("a force-control phase needs setpoint_hz (a value in Hz or 'current')")
            if isinstance(self.setpoint_hz, float):
                _finite(self.setpoint_hz, "setpoint_hz")
            if self.excitation is not None:
                raise ValueError("a force-control phase cannot carry an excitation: it regulates the force")
        elif self.reference is None:
            raise ValueError(f"phase {self.name!r} with {self.controller} online needs a reference")
        return self


class Scenario(_Strict):
    """Where the simulated sample starts for this protocol (overrides the simulation settings)."""

    initial_gap_m: float | None = Field(default=None, gt=0, le=1e-2)
    probe: bool | None = None

    def apply(self, config):
        """The simulation settings with this scenario's overrides."""
        upd = {}
        if self.initial_gap_m is not None:
            upd["sample"] = config.sample.model_copy(update={"initial_gap_m": self.initial_gap_m})
        if self.probe is not None:
            upd["probe"] = config.probe.model_copy(update={"enabled": self.probe})
        return config.model_copy(update=upd)


class Plan(_Strict):
    format: str = PROTOCOL_FORMAT
    name: str = Field(min_length=1, max_length=64)
    description: str = ""
    start: str
    phases: list[Phase] = Field(min_length=1, max_length=64)
    watchdog_s: float = Field(default=600.0, gt=0, le=86400, description="whole-protocol time limit")
    scenario: Scenario = Scenario()

    @model_validator(mode="after")
    def _graph(self) -> Plan:
        if self.format != PROTOCOL_FORMAT:
            raise ValueError(f"format must be {PROTOCOL_FORMAT!r}, got {self.format!r}")
        names = [p.name for p in self.phases]
        if len(set(names)) != len(names):
            raise ValueError("phase names must be unique")
        if self.start not in names:
            raise ValueError(f"start phase {self.start!r} is not defined")
        for p in self.phases:
            for e in p.exits:
                if e.next != "end" and e.next not in names:
                    raise ValueError(f"phase {p.name!r}: exit to unknown phase {e.next!r}")
            for a in p.actions:
                for f in a.from_phases:
                    if f not in names:
                        raise ValueError(f"phase {p.name!r}: action uses unknown phase {f!r}")
        return self

    def check_travel(self, fine_travel_m: float) -> None:
        """Refuse absolute references outside the fine travel before anything runs."""
        for p in self.phases:
            r = p.reference
            if r is None:
                continue
            vals = [v for v in (r.value, r.start, r.end) if isinstance(v, float)]
            if isinstance(r.center, float):
                amp = r.amplitude_m if r.kind == "sine" else (r.max_amplitude_m or 0.0)
                vals += [r.center - amp, r.center + amp]
            for v in vals:
                if not 0.0 <= v <= fine_travel_m:
                    raise PlanError(
                        f"phase {p.name!r}: reference {v * 1e9:.1f} nm is outside the fine travel "
                        f"0..{fine_travel_m * 1e9:.0f} nm"
                    )

    def check_setpoints(self, setpoint_range_hz: tuple[float, float]) -> None:
        """Refuse a force-control setpoint outside the probe's safe range before anything runs.

        The range is the one the loop holds an operator's setpoint to
        (``ProbeParams.setpoint_range_hz``): deeper, the crash guard would hold
        the tip back or retract it; shallower, there is no force to regulate.
        """
        lo, hi = setpoint_range_hz
        for p in self.phases:
            if isinstance(p.setpoint_hz, float) and not lo <= p.setpoint_hz <= hi:
                raise PlanError(
                    f"phase {p.name!r}: force setpoint {p.setpoint_hz:g} Hz is outside the probe's safe range "
                    f"{lo:g}..{hi:g} Hz (its contact threshold to its detection level)"
                )

    def phase(self, name: str) -> Phase:
        for p in self.phases:
            if p.name == name:
                return p
        raise PlanError(f"unknown phase {name!r}")

    def phase_index(self, name: str) -> int:
        return [p.name for p in self.phases].index(name)


def _bundled(folder: str) -> dict[str, Path]:
    base = resources.files("afm") / "data" / "protocols"
    where = base / folder if folder else base
    return {p.name.removesuffix(".json"): Path(str(p)) for p in where.iterdir() if p.name.endswith(".json")}


def preset_plans() -> list[str]:
    """The paper's protocols, bundled: ``protocol-i``, ``protocol-ii``, ``protocol-iii``."""
    return sorted(_bundled(""))


def experiment_plans() -> list[str]:
    """The other bundled plans, run from the retracted state too: ``identification`` (the commissioning experiments)."""
    return sorted(_bundled("experiments"))


def preset_plan_documents() -> dict[str, dict]:
    """Every bundled plan (the paper's protocols and the experiments) as data, by name: what a backend uploads."""
    return {name: load_plan(name).model_dump(mode="json") for name in preset_plans() + experiment_plans()}


def load_plan(name_or_path: str | Path) -> Plan:
    """A bundled plan by name (``protocol-i`` .. ``protocol-iii``, ``identification``) or a user's file."""
    s = str(name_or_path)
    bundled = {**_bundled(""), **_bundled("experiments")}
    if s in bundled:
        p = bundled[s]
    else:
        p = Path(s)
        if not p.suffix == ".json" and not p.exists():
            raise PlanError(
                f"unknown protocol {s!r}; presets: {', '.join(preset_plans())}, experiments: "
                f"{', '.join(experiment_plans())}, or a .json file"
            )
    return parse_plan(read_json(p, "protocol file", PlanError), str(p))


#: the mode each phase name of the product's own plans had before phases declared it (Protocols I-III, the
#: sweep, the supervisor's retracts): the one place a mode still follows from a name, for files of that time
LEGACY_MODES: dict[str, str] = {
    "approach": "approaching", "settle": "approaching", "zero": "approaching", "extend": "approaching",
    "withdraw": "approaching", "coarse": "approaching", "retry": "approaching", "c1_step": "approaching",
    "back_off": "landing", "characterise": "landing", "retreat": "landing", "c2_sine": "landing",
    "landed": "in_contact_region", "hold": "in_contact_region", "force": "force_control",
    "move": "sweeping", "sweep": "sweeping", "back": "sweeping",
    "retract": "retracting", "c1_return": "retracting", "safety-retract": "retracting",
    "sensor-withdraw": "retracting", "retracted": "retracted",
}  # fmt: skip


def migrate_plan(raw: dict) -> dict:
    """``raw`` with a ``mode`` for every phase that lacks one, from :data:`LEGACY_MODES` (a copy; no I/O).

    A phase whose name is not in the table keeps no mode, and validation then
    names it: only its author knows what it does.

    >>> migrate_plan({"phases": [{"name": "extend"}, {"name": "mine", "mode": "landing"}]})["phases"]
    [{'name': 'extend', 'mode': 'approaching'}, {'name': 'mine', 'mode': 'landing'}]
    """
    phases = raw.get("phases")
    if not isinstance(phases, list):
        return raw
    out = []
    for ph in phases:
        if isinstance(ph, dict) and "mode" not in ph and ph.get("name") in LEGACY_MODES:
            ph = {**ph, "mode": LEGACY_MODES[ph["name"]]}
        out.append(ph)
    return {**raw, "phases": out}


def with_exit_hold(plan: Plan, hold_s: float, selects: Callable[[Phase, ExitRule], bool]) -> Plan:
    """The plan with the hold of every exit that ``selects(phase, exit)`` set to ``hold_s`` (``inf``: never fires).

    For studies of a rule's hold (``afm.studies.clearance``, ``afm.studies.landings``); the plan is not changed.

    Examples
    --------
    >>> plan = load_plan("protocol-ii")
    >>> slow = with_exit_hold(plan, 0.2, lambda ph, e: e.event == "contact_detected")
    >>> [e.when.hold_s for ph in slow.phases for e in ph.exits if e.event == "contact_detected"]
    [0.2]
    """
    hold = {"hold_s": 1e9 if math.isinf(hold_s) else hold_s}  # longer than any plan runs
    phases = [
        ph.model_copy(
            update={
                "exits": [
                    e.model_copy(update={"when": e.when.model_copy(update=hold)}) if selects(ph, e) else e
                    for e in ph.exits
                ]
            }
        )
        for ph in plan.phases
    ]
    return plan.model_copy(update={"phases": phases})


def parse_plan(raw: object, source: str = "protocol") -> Plan:
    """Validate an already-parsed protocol (files without phase modes migrated first, :func:`migrate_plan`)."""
    if isinstance(raw, dict):
        raw = migrate_plan(raw)
        phases = raw.get("phases")
        unsaid = (
            [p.get("name") for p in phases if isinstance(p, dict) and "mode" not in p]
            if isinstance(phases, list)
            else []
        )
        if unsaid:
            raise PlanError(
                f'{source}: phase(s) {", ".join(map(repr, unsaid))} declare no mode: give each a "mode", the '
                f"operator mode while it runs (one of {', '.join(get_args(PhaseMode))})"
            )
    return validate_document(raw, Plan, PlanError, source, "a protocol")
