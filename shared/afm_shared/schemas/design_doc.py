"""Design document: what ``afm design`` writes and ``GET /api/designs/{id}`` serves.

All values are SI: y in metres, u in volts, time in seconds, poles in rad/s.
A controller is ``xc' = Ac xc + Bcy y + Bcr r``, ``u = Cc xc + Dcy y + Dcr r``
(``Dcr`` is zero for the eigenstructure-assignment controllers; the
H-infinity baseline acts on the error and may have one). Complex numbers are
``[re, im]`` pairs.
"""

from __future__ import annotations

import math

from pydantic import ConfigDict, Field, model_validator

from .actuator import ActuatorFile
from .design_spec import DesignSpec
from .inputs import InputModel

DESIGN_FORMAT = "afm-design/1"

Matrix = list[list[float]]
ComplexPair = tuple[float, float]


class _Doc(InputModel):
    model_config = ConfigDict(extra="forbid")


def _shape(name: str, m: Matrix) -> tuple[int, int]:
    if not m or not all(isinstance(r, list) for r in m):
        raise ValueError(f"{name} must be a non-empty list of rows")
    cols = len(m[0])
    if cols == 0 or any(len(r) != cols for r in m):
        raise ValueError(f"{name} is not rectangular")
    if not all(math.isfinite(v) for r in m for v in r):
        raise ValueError(f"{name} has non-finite entries")
    return len(m), cols


class GridModelDoc(_Doc):
    """One LTI model G(Delta_i) of the actuator: x' = A x + B u, y = C x."""

    index: int | None = Field(default=None, ge=0, description="grid index; None off the grid")
    actuator: int | None = Field(default=None, description="1-based actuator of the model file, if any")
    fundamental_hz: float
    static_gain_m_per_v: float
    delay_s: float
    A: Matrix
    B: Matrix
    C: Matrix

    @model_validator(mode="after")
    def _shapes(self) -> GridModelDoc:
        n, n2 = _shape("A", self.A)
        if n != n2:
            raise ValueError(f"A must be square, got {n}x{n2}")
        if _shape("B", self.B) != (n, 1):
            raise ValueError(f"B must be {n}x1")
        if _shape("C", self.C) != (1, n):
            raise ValueError(f"C must be 1x{n}")
        return self


class ModelMetricsDoc(_Doc):
    """Analysis of one closed loop (one controller on one model)."""

    model_index: int
    stable: bool
    max_real_pole_rad_s: float
    overshoot_pct: float | None
    settling_time_s: float | None = Field(description="None: not settled within the analysis horizon")
    static_error: float | None
    peak_u_v: float | None
    gain_margin_db: float | None = Field(default=None, description="None: infinite")
    phase_margin_deg: float | None = None
    implemented_radius: float | None = Field(
        default=None, description="spectral radius of the loop in discrete time with the true delay (< 1 stable)"
    )
    passes: bool
    violations: list[str]
    closed_loop_poles: list[ComplexPair]


class AnalysisSummaryDoc(_Doc):
    n_models: int
    n_stable: int
    n_implemented_stable: int | None = None
    n_pass: int
    worst_overshoot_pct: float | None
    worst_settling_time_s: float | None
    worst_static_error: float | None
    worst_peak_u_v: float | None
    min_gain_margin_db: float | None
    min_phase_margin_deg: float | None
    settling_band: float
    step_m: float


class AssignmentDoc(_Doc):
    """Poles assigned (or observer poles placed) on one model (conjugates listed)."""

    model_index: int | None = Field(description="grid index; None for a model off the grid")
    model_label: str
    poles: list[ComplexPair]


class GainSolutionDoc(_Doc):
    """How well-posed the gain solve K W = Omega was (docs/esa-notes.md section 3)."""

    n_constraints: int
    n_gains: int
    rank: int
    cond_scaled: float
    residual: float
    k_norm: float
    dropped: list[str] = Field(default_factory=list)


class IterationDoc(_Doc):
    """One pass of the Fig. 8 loop: synthesis, then analysis on every model."""

    iteration: int
    model_index: int
    reason: str
    assigned: list[ComplexPair]
    observers: list[ComplexPair]
    order: int
    n_unstable: int
    n_pass: int
    score: float = Field(description="worst normalised spec violation over the models (<= 1 meets every spec)")
    worst_model_index: int
    worst_reason: str
    search_evaluations: int
    gain_solution: GainSolutionDoc


class ControllerDoc(_Doc):
    """A linear controller in the product's one convention (see module docstring)."""

    name: str
    kind: str = Field(description="'esa' (multimodel eigenstructure assignment) or 'hinf'")
    order: int
    Ac: Matrix
    Bcy: Matrix
    Bcr: Matrix
    Cc: Matrix
    Dcy: Matrix
    Dcr: Matrix = Field(default_factory=lambda: [[0.0]])
    Bcu: Matrix | None = Field(
        default=None,
        description="input of the applied voltage in the observer form (anti-windup); None: not observer-based",
    )
    nominal: GridModelDoc | None = Field(default=None, description="model of the first synthesis")
    assigned: list[AssignmentDoc] = Field(default_factory=list)
    observers: list[AssignmentDoc] = Field(default_factory=list)
    gain_solution: GainSolutionDoc | None = None
    history: list[IterationDoc] = Field(default_factory=list)
    meets_specs: bool
    report: str
    analysis: list[ModelMetricsDoc]
    summary: AnalysisSummaryDoc

    @model_validator(mode="after")
    def _shapes(self) -> ControllerDoc:
        n, n2 = _shape("Ac", self.Ac)
        if n != n2 or n != self.order:
            raise ValueError(f"Ac must be {self.order}x{self.order}, got {n}x{n2}")
        for name, want in (("Bcy", (n, 1)), ("Bcr", (n, 1)), ("Cc", (1, n)), ("Dcy", (1, 1)), ("Dcr", (1, 1))):
            if _shape(name, getattr(self, name)) != want:
                raise ValueError(f"{name} must be {want[0]}x{want[1]}")
        if self.Bcu is not None and _shape("Bcu", self.Bcu) != (n, 1):
            raise ValueError(f"Bcu must be {n}x1")
        return self


class CompensatorDoc(_Doc):
    """Bumpless compensator: Uc = ky U_self + ki xi_c, xi_c' = U_online - U_self.

    ``name`` is the paper's (Cp1 is active while controller 1 is online and
    drives controller 2, the offline one). ``Uc`` is added to the driven
    controller's integrator input.
    """

    name: str
    drives: str
    poles: list[float]
    ky: float
    ki: float
    closed_loop_poles: list[ComplexPair]


class ForcePIDDoc(_Doc):
    """PID force controller: z_ref = memory + kp e + ki int(e) + kd de/dt, e = df_ref - df."""

    kp_m_per_hz: float
    ki_m_per_hz_s: float
    kd_m_s_per_hz: float
    derivative_filter_s: float
    slope_hz_per_m: float
    phase_margin_deg: float
    crossover_rad_s: float
    response_time_s: float


class DesignDocument(_Doc):
    """Everything a simulator, a hardware target or the UI needs from one design."""

    format: str = DESIGN_FORMAT
    name: str
    generator: str
    spec: DesignSpec
    actuator: ActuatorFile = Field(description="the afm-actuator/1 model the grid was built from")
    models: list[GridModelDoc]
    c1: ControllerDoc
    c2: ControllerDoc
    hinf: ControllerDoc | None = None
    compensators: list[CompensatorDoc]
    force_pid: ForcePIDDoc
    summary: list[str]

    @model_validator(mode="after")
    def _check(self) -> DesignDocument:
        if self.format != DESIGN_FORMAT:
            raise ValueError(f"format must be {DESIGN_FORMAT!r}, got {self.format!r}")
        if not self.models:
            raise ValueError("models must not be empty")
        n = len(self.models[0].A)
        if any(len(m.A) != n for m in self.models):
            raise ValueError("all models must have the same number of states")
        if self.c2.nominal is None:
            raise ValueError("c2.nominal is required (the force PID is tuned on it)")
        return self
