"""Design specification: what the synthesis tool is asked to build.

A spec is a JSON document (``afm design --spec FILE`` or ``POST /api/designs``).
It names the performance specifications of each position controller, the
eigenstructure-assignment constraints of each robustification iteration
(fixed poles or poles the tool searches), the compensator poles, the PID
force-controller specifications and the H-infinity baseline weights.

Poles are in rad/s. A real pole is a number; a complex pair is
``{"re": -300, "im": 400}`` (both ``re + j im`` and its conjugate are
assigned). A pole the tool must choose is a search slot::

    {"search": "real", "min_rad_s": 50, "max_rad_s": 30000}
    {"search": "pair", "min_rad_s": 500, "max_rad_s": 5000, "damping": [0.3, 0.95]}

(``min_rad_s``/``max_rad_s`` bound the pole magnitude).
"""

from __future__ import annotations

import math
from pathlib import PurePath
from typing import Annotated, Literal

from pydantic import ConfigDict, Discriminator, Field, Tag, field_validator, model_validator

from .actuator import MAX_DELAY_S, MAX_FUNDAMENTAL_HZ, MAX_STATIC_GAIN_M_PER_V
from .inputs import InputModel

SPEC_FORMAT = "afm-design-spec/1"

#: the actuator models the service ships and designs on by name (``afm/data/actuators/<name>.json``)
ActuatorName = Literal["slc1720"]

#: bounds of the search budget a spec may ask for. The paper preset uses popsize 12 (the default), maxiter 80
#: and 4000 analysis samples; these allow about 4x its population, 2.5x its generations and 5x its analysis
#: resolution, so that one spec cannot ask for hours of work (a job also has a wall-time limit in the service)
MAX_POPSIZE = 50
MAX_MAXITER = 200
MAX_ITERATIONS = 10
MAX_ANALYSIS_STEPS = 20000
#: the largest pole magnitude a spec may give (rad/s): 300 times the Nyquist frequency of the fastest
#: implementation rate (500 kHz: 3.1e6 rad/s), so no loop the product runs needs more; poles near the float
#: range overflowed the moduli the synthesis takes (an OverflowError, not a refusal naming the pole)
MAX_POLE_RAD_S = 1e9


class _Strict(InputModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ComplexPole(_Strict):
    """A fixed complex-conjugate pair ``re +/- j im`` (rad/s)."""

    re: float
    im: float

    @model_validator(mode="after")
    def _check(self) -> ComplexPole:
        if not (math.isfinite(self.re) and math.isfinite(self.im)):
            raise ValueError("pole must be finite")
        if max(abs(self.re), abs(self.im)) > MAX_POLE_RAD_S:
            raise ValueError(f"pole {self.re:g}{self.im:+g}j is beyond {MAX_POLE_RAD_S:g} rad/s")
        if self.re >= 0:
            raise ValueError(
                f"pole {self.re}{self.im:+}j is not in the open left half plane "
                "(a pole at 0 or with a positive real part cannot be assigned)"
            )
        if self.im == 0:
            raise ValueError("a complex pair needs a non-zero imaginary part; give a real pole as a number")
        return self


class PoleSearch(_Strict):
    """A pole the synthesis searches: real, or a complex pair of bounded damping."""

    search: Literal["real", "pair"]
    min_rad_s: float = Field(gt=0, le=MAX_POLE_RAD_S, description="lower bound of the pole magnitude, rad/s")
    max_rad_s: float = Field(gt=0, le=MAX_POLE_RAD_S, description="upper bound of the pole magnitude, rad/s")
    damping: tuple[float, float] = Field(default=(0.3, 0.95), description="damping-ratio range of a searched pair")

    @model_validator(mode="after")
    def _check(self) -> PoleSearch:
        if not (math.isfinite(self.min_rad_s) and math.isfinite(self.max_rad_s)):
            raise ValueError("search bounds must be finite")
        if self.min_rad_s >= self.max_rad_s:
            raise ValueError(f"min_rad_s ({self.min_rad_s}) must be below max_rad_s ({self.max_rad_s})")
        lo, hi = self.damping
        if not (0 < lo < hi < 1):
            raise ValueError(f"damping range must satisfy 0 < low < high < 1, got {self.damping}")
        return self

    @property
    def size(self) -> int:
        return 2 if self.search == "pair" else 1


def _pole_kind(value: object) -> str | None:
    """Which of the three forms a slot is written in, so that a mistake is reported against that form only."""
    if isinstance(value, PoleSearch) or (isinstance(value, dict) and "search" in value):
        return "search"
    if isinstance(value, ComplexPole | dict):
        return "pair"
    if isinstance(value, int | float | str) and not isinstance(value, bool):
        return "number"
    return None


#: a pole slot: a real pole (a number), a fixed complex pair ``{re, im}`` or a search slot ``{search, ...}``. The tags
#: name the form in an error's place (``poles.1.pair.im: Field required``) instead of listing every form's complaints
PoleSlot = Annotated[
    Annotated[float, Tag("number")] | Annotated[ComplexPole, Tag("pair")] | Annotated[PoleSearch, Tag("search")],
    Discriminator(
        _pole_kind,
        custom_error_type="pole_slot",
        custom_error_message='a pole is a number (a real pole, rad/s), {"re", "im"} (a fixed complex pair) or '
        '{"search", "min_rad_s", "max_rad_s"} (a pole the synthesis searches)',
    ),
]


def slot_size(slot: float | ComplexPole | PoleSearch) -> int:
    """Number of real constraints (or observer states) one slot uses: 1 or 2."""
    if isinstance(slot, ComplexPole):
        return 2
    if isinstance(slot, PoleSearch):
        return slot.size
    return 1


def _check_fixed_poles(slots: list, what: str) -> list:
    fixed: list[complex] = []
    for i, s in enumerate(slots):
        if isinstance(s, (int, float)):
            if not math.isfinite(s):
                raise ValueError(f"{what}[{i}]: pole must be finite, got {s}")
            if abs(s) > MAX_POLE_RAD_S:
                raise ValueError(f"{what}[{i}]: pole {s:g} is beyond {MAX_POLE_RAD_S:g} rad/s")
            if s >= 0:
                raise ValueError(
                    f"{what}[{i}]: pole {s} is not in the open left half plane "
                    "(a pole at 0 is the integrator's and cannot be assigned; positive poles are unstable)"
                )
            fixed.append(complex(s))
        elif isinstance(s, ComplexPole):
            fixed.append(complex(s.re, s.im))
    for i, a in enumerate(fixed):
        for b in fixed[i + 1 :]:
            # math.hypot, not abs(): the modulus of a finite pole near the float range is inf, not an OverflowError
            if math.hypot((a - b).real, (a - b).imag) <= 1e-9 * max(1.0, math.hypot(a.real, a.imag)):
                raise ValueError(f"{what}: duplicate pole {a.real:g}{a.imag:+g}j")
    return slots


class ModelRef(_Strict):
    """A point of the uncertainty box: actuator (1-based) or fundamental, gain, delay."""

    actuator: int | None = Field(default=None, ge=1, description="1-based actuator index of the model file")
    fundamental_hz: float | None = Field(default=None, gt=0, le=MAX_FUNDAMENTAL_HZ)
    static_gain_m_per_v: float = Field(gt=0, le=MAX_STATIC_GAIN_M_PER_V)
    delay_s: float = Field(gt=0, le=MAX_DELAY_S)

    @model_validator(mode="after")
    def _one_dynamics(self) -> ModelRef:
        if (self.actuator is None) == (self.fundamental_hz is None):
            raise ValueError("give exactly one of 'actuator' or 'fundamental_hz'")
        for name in ("fundamental_hz", "static_gain_m_per_v", "delay_s"):
            v = getattr(self, name)
            if v is not None and not math.isfinite(v):
                raise ValueError(f"{name} must be finite")
        return self


class ConstraintBlock(_Strict):
    """The constraints one synthesis iteration adds, and the observers it brings.

    ``model`` is ``"nominal"`` for the first synthesis, ``"worst"`` for a
    robustification block (the analysis picks the model), or an explicit point.
    The first block brings ``(constraints - p_eff)`` observers (``p_eff`` = 2
    with the direct feedthrough Ky, 1 without), every later block as many
    observers as constraints (docs/esa-notes.md section 2). When
    ``observers`` is omitted the tool searches real observer poles in
    ``observer_range_rad_s``.
    """

    model: Annotated[
        Annotated[Literal["nominal", "worst"], Tag("name")] | Annotated[ModelRef, Tag("point")],
        Discriminator(
            lambda v: "name" if isinstance(v, str) else "point" if isinstance(v, dict | ModelRef) else None,
            custom_error_type="block_model",
            custom_error_message='a block\'s model is "nominal", "worst" or a model point '
            '{"actuator" or "fundamental_hz", "static_gain_m_per_v", "delay_s"}',
        ),
    ] = "worst"
    poles: list[PoleSlot] = Field(min_length=1)
    observers: list[PoleSlot] | None = None
    observer_range_rad_s: tuple[float, float] = (30.0, 3.0e4)

    @field_validator("poles")
    @classmethod
    def _poles(cls, v: list) -> list:
        return _check_fixed_poles(v, "poles")

    @field_validator("observers")
    @classmethod
    def _observers(cls, v: list | None) -> list | None:
        return None if v is None else _check_fixed_poles(v, "observers")

    @field_validator("observer_range_rad_s")
    @classmethod
    def _range(cls, v: tuple[float, float]) -> tuple[float, float]:
        lo, hi = v
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi <= MAX_POLE_RAD_S):
            raise ValueError(f"observer_range_rad_s must satisfy 0 < low < high <= {MAX_POLE_RAD_S:g}, got {v}")
        return v

    @property
    def n_constraints(self) -> int:
        return sum(slot_size(s) for s in self.poles)


class PerformanceSpec(_Strict):
    """Closed-loop step specifications every model must meet."""

    overshoot_max_pct: float = Field(gt=0, le=100)
    settling_time_max_s: float = Field(gt=0, le=10)
    settling_band: float = Field(default=0.05, gt=0, lt=1, description="settling band, fraction of the step")
    static_error_max: float = Field(default=1e-6, ge=0, lt=1, description="|1 - DC gain| allowed")
    step_m: float = Field(gt=0, le=2e-6, description="reference step used for the voltage check, m")
    u_max_v: float = Field(default=100.0, gt=0, description="peak |U| allowed for that step, V")


class SearchSpec(_Strict):
    """Settings of the seeded global search of free poles (differential evolution)."""

    seed: int = Field(
        default=1,
        ge=0,
        # numpy's seeds end at 2**32 - 1 and iteration i of the robustification searches with seed + i
        le=2**32 - 1 - MAX_ITERATIONS,
        description="seed of the search's random numbers (iteration i uses seed + i)",
    )
    popsize: int = Field(default=12, ge=4, le=MAX_POPSIZE, description="population per free parameter")
    maxiter: int = Field(default=40, ge=1, le=MAX_MAXITER, description="generations of the search")
    target_score: float = Field(
        default=0.92,
        gt=0,
        le=1,
        description="stop as soon as the worst normalised spec violation is below this (1 = just meets)",
    )
    max_cond: float = Field(default=1e6, gt=1, description="reject gain solves with cond(scaled W) above this")


class ControllerSpec(_Strict):
    """One position controller: specs, nominal model, iterations, order budget."""

    specs: PerformanceSpec
    nominal: ModelRef | None = Field(
        default=None,
        description="the model of the first synthesis; none: the actuator model's own nominal (its 'nominal': "
        "the paper's choice, the stiffest stage with the softest gain and the longest delay)",
    )
    blocks: list[ConstraintBlock] = Field(min_length=1)
    max_iterations: int = Field(default=3, ge=1, le=MAX_ITERATIONS)
    max_order: int = Field(default=5, ge=1, le=20)
    stability_margin: float = Field(
        default=0.1,
        ge=0,
        le=1,
        description="robustified designs must also be stable (continuous and as implemented) on every actuator "
        "of the file with gain and delay beyond the box by this fraction of their ranges (0: no margin)",
    )
    direct_feedthrough: bool = Field(
        default=True,
        description="keep the gain Ky on the raw measurement (the paper's structure); false makes the "
        "controller strictly proper (Ky = 0, paper Section VIII: structured gains)",
    )
    search: SearchSpec = SearchSpec()

    @property
    def p_eff(self) -> int:
        """Measured outputs the gain uses: the integrator, plus y when Ky is free."""
        return 2 if self.direct_feedthrough else 1

    @model_validator(mode="after")
    def _check_blocks(self) -> ControllerSpec:
        first = self.blocks[0]
        p_eff = self.p_eff
        if first.model == "worst":
            raise ValueError("blocks[0] is the first synthesis: its model must be 'nominal' or explicit")
        if first.n_constraints < p_eff:
            raise ValueError(
                f"blocks[0] assigns {first.n_constraints} pole(s): at least {p_eff} are needed "
                "(the measured outputs the gain uses)"
            )
        for i, b in enumerate(self.blocks):
            brings = b.n_constraints - p_eff if i == 0 else b.n_constraints
            if b.observers is not None:
                given = sum(slot_size(s) for s in b.observers)
                if given != brings:
                    raise ValueError(
                        f"blocks[{i}] has {b.n_constraints} constraint(s) and needs {brings} observer "
                        f"state(s), but {given} are given"
                    )
        first_order = 1 + first.n_constraints - p_eff
        if first_order > self.max_order:
            raise ValueError(
                f"blocks[0] alone gives a controller of order {first_order}, above max_order {self.max_order} "
                "(too many constraints)"
            )
        return self


class CompensatorSpec(_Strict):
    """Bumpless-switch compensators Cp1, Cp2: the two poles assigned on model (23)."""

    poles: tuple[float, float] = (-5.0e4, -4.0e4)

    @field_validator("poles")
    @classmethod
    def _poles(cls, v: tuple[float, float]) -> tuple[float, float]:
        _check_fixed_poles(list(v), "poles")
        return v


class ForcePIDSpec(_Strict):
    """PID force controller (paper Fig. 20b): tuned on the highest Delta-f/z slope."""

    slope_hz_per_m: float = Field(
        default=-2.0e7, description="Delta-f / z slope used for the bundled tuning, Hz/m (negative: attractive)"
    )
    response_time_min_s: float = Field(default=0.1, gt=0)
    response_time_target_s: float = Field(default=0.3, gt=0)
    phase_margin_deg: float = Field(default=90.0, gt=0, le=120)

    @model_validator(mode="after")
    def _check(self) -> ForcePIDSpec:
        if not math.isfinite(self.slope_hz_per_m) or self.slope_hz_per_m == 0:
            raise ValueError("slope_hz_per_m must be finite and non-zero")
        if self.response_time_target_s < self.response_time_min_s:
            raise ValueError("response_time_target_s must not be below response_time_min_s")
        return self


class HinfSpec(_Strict):
    """Mixed-sensitivity H-infinity baseline on the nominal model (S / KS / T weights).

    ``W1 = (s/M + wb) / (s + wb A)``, ``W2 = 1 / max_control_gain``,
    ``W3 = (s + wt/2) / (e s + wt)`` with ``e = t_high_frequency_bound``:
    controller order = plant (7) + 1 + 1 = 9, as in the paper's reference.
    """

    enabled: bool = True
    bandwidth_rad_s: float = Field(default=700.0, gt=0, description="wb: performance weight crossover")
    sensitivity_peak: float = Field(default=1.5, gt=1, description="M: allowed peak of |S|")
    low_frequency_error: float = Field(default=1e-4, gt=0, lt=1, description="A: allowed |S| at DC")
    max_control_gain_v_per_m: float = Field(default=1e8, gt=0, description="allowed |K S|, V/m")
    robustness_bandwidth_rad_s: float = Field(default=6000.0, gt=0, description="wt: weight on T crossover")
    t_high_frequency_bound: float = Field(default=0.05, gt=0, lt=1, description="allowed |T| far above wt")


class ImplementationSpec(_Strict):
    """How the controllers will run: every design is checked at this rate with the true delay.

    The synthesis models the encoder delay by a first-order Pade; with
    ``check_true_delay`` a candidate must also be stable in discrete time at
    ``sample_rate_hz`` with the exact delay of each model (the loop the
    simulator and a real-time board run).
    """

    sample_rate_hz: float = Field(default=50000.0, ge=5000.0, le=500000.0)
    check_true_delay: bool = True


class DesignSpec(_Strict):
    """The whole hybrid-controller design request."""

    format: Literal["afm-design-spec/1"] = SPEC_FORMAT
    name: str = Field(default="custom", min_length=1, max_length=100)
    actuator_file: str | None = Field(
        default=None,
        max_length=4096,
        description="command line only (`afm design --spec FILE`): path of a model file (afm-actuator/1), "
        "relative to the spec file. Give at most one of actuator_file, actuator_name and actuator_model; "
        "none: the bundled SLC-1720 reconstruction",
    )
    actuator_name: ActuatorName | None = Field(
        default=None, description="a model the tool ships, by name (slc1720: the SLC-1720 reconstruction)"
    )
    actuator_model: dict | None = Field(
        default=None,
        description="the actuator model inline: the JSON object of an afm-actuator/1 file, validated as a file is",
    )
    c1: ControllerSpec
    c2: ControllerSpec
    compensators: CompensatorSpec = CompensatorSpec()
    force_pid: ForcePIDSpec = ForcePIDSpec()
    hinf: HinfSpec = HinfSpec()
    implementation: ImplementationSpec = ImplementationSpec()
    analysis_steps: int = Field(
        default=4000, ge=200, le=MAX_ANALYSIS_STEPS, description="samples of each step analysis"
    )

    @model_validator(mode="after")
    def _one_actuator(self) -> DesignSpec:
        given = [n for n in ("actuator_file", "actuator_name", "actuator_model") if getattr(self, n) is not None]
        if len(given) > 1:
            raise ValueError(f"give at most one of actuator_file, actuator_name and actuator_model, got {given}")
        return self

    def designing_on(
        self, *, actuator_file: str | None = None, actuator_model: dict | None = None, model_name: str | None = None
    ) -> DesignSpec:
        """This spec on another actuator model (a file, or inline), both controllers on that model's own nominal.

        The way from an identified stage to its controllers: the specifications,
        searches and compensators kept, the model replaced, no ``nominal`` (the
        model's own: the paper's choice of the stiffest stage, the softest gain,
        the longest delay of its box). The spec is renamed ``<name> on <model>``
        (``model_name``; by default the inline model's ``name``, or the file's
        stem): a design of the paper's spec on another stage is not the paper's.
        """
        if (actuator_file is None) == (actuator_model is None):
            raise ValueError("give exactly one of actuator_file and actuator_model")
        if model_name is None:
            model_name = str((actuator_model or {}).get("name") or PurePath(actuator_file or "").stem)
        name = f"{self.name} on {' '.join(model_name.split()) or 'another actuator'}"
        return self.model_copy(
            update={
                "name": name if len(name) <= 100 else name[:97] + "...",
                "actuator_file": actuator_file,
                "actuator_name": None,
                "actuator_model": actuator_model,
                "c1": self.c1.model_copy(update={"nominal": None}),
                "c2": self.c2.model_copy(update={"nominal": None}),
            }
        )
