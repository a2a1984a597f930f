"""Multimodel eigenstructure assignment with modal observers (paper Section IV).

One sign convention, used everywhere (``docs/esa-notes.md`` section 1,
positive feedback, as the paper's eqs. 14, 19, 21, 22)::

    plant        x'  = A x + B u,          y = C x
    integrator   xi' = r - y
    observers    Z'  = Lo Z - To y + G u   (rows: Uo A + To C = Lo Uo, G = Uo B_k)
    control law  u   = Ky y + Kz Z + Ki xi  = K w,   w = [y; Z; xi]

The realised controller has order ``n_o + 1`` (observer states plus the
integrator) and the product's controller convention
``xc' = Ac xc + Bcy y + Bcr r``, ``u = Cc xc + Dcy y``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from afm.errors import SpecError
from afm.model.controller import Controller
from afm.model.plant import PlantModel

# Two poles closer than this (relative) are "equal": the inverse (pi I - A)^-1
# or (lambda I - Lo)^-1 would be numerically singular.
_POLE_TOL = 1e-6
#: two constraint columns whose |cos angle| exceeds 1 - this are quasi-similar (:func:`solve_gains`)
SIMILARITY_TOL = 1e-9


def _as_pole(p: complex) -> complex:
    p = complex(p)
    if not (np.isfinite(p.real) and np.isfinite(p.imag)):
        raise SpecError(f"pole {p} is not finite")
    if p.real >= 0:
        raise SpecError(f"pole {p.real:g}{p.imag:+g}j is not in the open left half plane")
    return complex(p.real, abs(p.imag))


def _near_any(p: complex, others: Sequence[complex]) -> bool:
    """Whether ``p`` (or its conjugate) equals one of ``others`` to the pole tolerance.

    A loop over Python numbers: ``others`` is a handful of poles, and a design's search asks some 70 000
    times (with numpy's per-call overhead this check was a tenth of a design's time).
    """
    scale, pr, pc = max(1.0, abs(p)), p.real, p.conjugate() if p.imag else None
    for o in others:
        o = complex(o)
        tol = _POLE_TOL * max(scale, abs(o))
        # |o - p| and |o - conj p| are at least their real part: most poles are told apart by it alone
        if abs(o.real - pr) <= 2.0 * tol and (abs(o - p) <= tol or (pc is not None and abs(o - pc) <= tol)):
            return True
    return False


def _block_diag(blocks: Sequence[np.ndarray]) -> np.ndarray:
    n = sum(b.shape[0] for b in blocks)
    out = np.zeros((n, n))
    i = 0
    for b in blocks:
        k = b.shape[0]
        out[i : i + k, i : i + k] = b
        i += k
    return out


def _solve_shifted(shifts: np.ndarray, M: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row ``k``: the solution of ``(shifts[k] I - M) x = b`` (or ``b[k]``), every system in one stacked call.

    Raises ``np.linalg.LinAlgError`` when one of them is singular (the caller says which).
    """
    n = M.shape[0]
    stack = shifts[:, None, None] * np.eye(n) - M
    rhs = np.empty((shifts.size, n, 1), dtype=complex)
    rhs[:, :, 0] = b
    return np.linalg.solve(stack, rhs)[..., 0]


@dataclass(frozen=True)
class ObserverBlock:
    """Modal observers designed on one model (paper eqs. 6-8, 17).

    ``poles`` lists one entry per real pole or per complex pair (positive
    imaginary part); a pair occupies two observer states.
    """

    poles: tuple[complex, ...]
    U: np.ndarray
    L: np.ndarray
    T: np.ndarray
    G: np.ndarray
    model_index: int | None = None

    @property
    def n_states(self) -> int:
        return self.L.shape[0]


def modal_observer(model: PlantModel, poles: Sequence[complex]) -> ObserverBlock:
    """Modal observers of ``model`` with the given poles (eq. 7, ``t = 1``).

    For a pole pi the row is ``u = C (pi I - A)^-1`` so that
    ``u A + C = pi u``. A complex pair becomes the real 2x2 block
    ``[[s, -w], [w, s]]`` with rows ``[Re u; Im u]`` and ``t = [1; 0]``.

    Parameters
    ----------
    model : PlantModel
        The model the observers are designed on; ``G = Uo B`` uses its B.
    poles : sequence of complex
        Observer poles in the open left half plane, distinct from the plant
        poles of ``model`` and from each other.

    Returns
    -------
    ObserverBlock

    Raises
    ------
    SpecError
        A pole in the closed right half plane, a repeated pole, or a pole
        equal to a plant pole (the inverse would not exist).
    """
    ps = _observer_poles(model, poles)
    if not ps:
        n = model.n_states
        return ObserverBlock((), np.zeros((0, n)), np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((0, 1)), model.index)
    # one stacked solve for every pole: LAPACK solves each system as alone (the same numbers), without
    # numpy's per-call overhead (a design's search builds some 11 000 observer blocks)
    return _observer_block(model, ps, _solve_shifted(np.array(ps), model.A.T, model.C[0]))


def _observer_poles(model: PlantModel, poles: Sequence[complex]) -> list[complex]:
    """``poles`` checked for :func:`modal_observer` (raises its :class:`SpecError`)."""
    plant_poles = model.poles().tolist()
    ps = [_as_pole(p) for p in poles]
    for i, p in enumerate(ps):
        if _near_any(p, ps[i + 1 :]):
            raise SpecError(f"observer pole {p.real:g}{p.imag:+g}j is repeated")
        if _near_any(p, plant_poles):
            raise SpecError(f"observer pole {p.real:g}{p.imag:+g}j equals a plant pole of {model.label()}")
    return ps


def _observer_block(model: PlantModel, ps: list[complex], rows: np.ndarray) -> ObserverBlock:
    """The observers of ``model`` at the (checked, not empty) poles ``ps`` from their rows ``u = C (pi I - A)^-1``."""
    k = sum(1 if p.imag == 0 else 2 for p in ps)
    U, L, T = np.empty((k, model.n_states)), np.zeros((k, k)), np.zeros((k, 1))
    i = 0
    for p, u in zip(ps, rows, strict=True):
        U[i], L[i, i], T[i, 0] = u.real, p.real, 1.0
        if p.imag != 0:  # the pair's real block [[s, -w], [w, s]], rows [Re u; Im u], t = [1; 0]
            U[i + 1], L[i + 1, i + 1], L[i, i + 1], L[i + 1, i] = u.imag, p.real, -p.imag, p.imag
        i += 1 if p.imag == 0 else 2
    return ObserverBlock(tuple(ps), U, L, T, U @ model.B, model.index)


@dataclass(frozen=True)
class ObserverBank:
    """All observers of one controller, stacked (eq. 17): ``Lo``, ``To``, ``G``."""

    blocks: tuple[ObserverBlock, ...]
    Lo: np.ndarray
    To: np.ndarray
    G: np.ndarray

    @classmethod
    def of(cls, blocks: Sequence[ObserverBlock]) -> ObserverBank:
        blocks = tuple(b for b in blocks if b.n_states)
        if not blocks:
            return cls((), np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((0, 1)))
        return cls(
            blocks,
            _block_diag([b.L for b in blocks]),
            np.vstack([b.T for b in blocks]),
            np.vstack([b.G for b in blocks]),
        )

    @property
    def n_states(self) -> int:
        return self.Lo.shape[0]

    def poles(self) -> list[complex]:
        return [p for b in self.blocks for p in b.poles]


@dataclass(frozen=True)
class Assignment:
    """Closed-loop poles to assign on one model (one row block of eq. 13)."""

    model: PlantModel
    poles: tuple[complex, ...]

    @property
    def n_constraints(self) -> int:
        return sum(2 if complex(p).imag != 0 else 1 for p in self.poles)


def admissible_vector(model: PlantModel, lam: complex) -> tuple[np.ndarray, complex]:
    """Admissible eigenvector of the plant with integrator for ``omega = 1``.

    Solves ``[[A - lam I, 0], [-C, -lam]] [nu; xi] = -[B; 0]`` (eq. 4 on the
    plant augmented with the integrator), i.e. ``nu = (lam I - A)^-1 B`` and
    ``xi = -C nu / lam``.

    Returns
    -------
    nu : ndarray, shape (n,)
    xi : complex
    """
    _as_pole(lam)  # validates: finite, open left half plane
    n = model.n_states
    try:
        nu = np.linalg.solve(lam * np.eye(n) - model.A, model.B[:, 0].astype(complex))
    except np.linalg.LinAlgError:
        raise SpecError(f"assigned pole {lam} equals a plant pole of {model.label()}") from None
    return nu, -(model.C[0] @ nu) / lam


def constraint_vector(model: PlantModel, lam: complex, bank: ObserverBank) -> np.ndarray:
    """Column ``w`` of the constraint ``K w = omega = 1`` for pole ``lam`` on ``model``.

    ``w = [C nu; gamma; xi]`` with ``gamma = (lam I - Lo)^-1 (G - To C nu)``
    (eq. 14 with the controller's own fixed G, docs/esa-notes.md section 3).
    """
    return constraint_vectors(model, [lam], bank)[0]


def constraint_vectors(model: PlantModel, poles: Sequence[complex], bank: ObserverBank) -> list[np.ndarray]:
    """:func:`constraint_vector` of every pole of one assignment, each kind of system solved in one stacked call.

    The same numbers as one call per pole (LAPACK solves each system of the stack as alone) without numpy's
    per-call overhead: a design's search asks for some 28 000 columns.

    Raises
    ------
    SpecError
        A pole outside the open left half plane, or equal to a plant or an observer pole (named).
    """
    return list(_assignment_columns(model, poles, bank))


def _assignment_columns(model: PlantModel, poles: Sequence[complex], bank: ObserverBank) -> np.ndarray:
    """:func:`constraint_vectors` as one array (a row per pole)."""
    lams = _assigned_poles(poles)
    if not lams:
        return np.zeros((0, bank.n_states + 2), dtype=complex)
    try:
        nus = _solve_shifted(np.array(lams), model.A, model.B[:, 0])  # eq. 4 on the plant with its integrator
    except np.linalg.LinAlgError:
        for lam in lams:  # which pole: the one whose system alone is singular
            admissible_vector(model, lam)
        raise
    return _constraint_columns([(model, lams, nus)], bank)[0]


def _assigned_poles(poles: Sequence[complex]) -> list[complex]:
    """``poles`` as complex numbers, each checked: finite, in the open left half plane."""
    lams = [complex(p) for p in poles]
    for lam in lams:
        _as_pole(lam)
    return lams


def _constraint_columns(
    assignments: Sequence[tuple[PlantModel, list[complex], np.ndarray]], bank: ObserverBank
) -> list[np.ndarray]:
    """The columns ``w`` (one row each) of every ``(model, poles, admissible vectors nu)``, the observer
    systems of all of them solved in one stacked call."""
    no = bank.n_states
    shifts = np.array([lam for _, lams, _ in assignments for lam in lams])
    w = np.empty((shifts.size, no + 2), dtype=complex)
    w[:, 0] = [model.C[0] @ nu for model, _, nus in assignments for nu in nus]
    if no:
        observer_poles = bank.poles()
        for _, lams, _ in assignments:
            for lam in lams:
                if _near_any(lam, observer_poles):
                    raise SpecError(f"assigned pole {lam.real:g}{lam.imag:+g}j equals an observer pole")
        w[:, 1 : no + 1] = _solve_shifted(shifts, bank.Lo, bank.G[:, 0] - bank.To[:, 0] * w[:, :1])
    w[:, no + 1] = -w[:, 0] / shifts
    columns, start = [], 0
    for _, lams, _ in assignments:
        columns.append(w[start : start + len(lams)])
        start += len(lams)
    return columns


@dataclass(frozen=True)
class GainSolution:
    """Result of the stacked gain solve ``K W = Omega`` (eq. 15)."""

    K: np.ndarray
    n_constraints: int
    rank: int
    cond_scaled: float
    residual: float
    dropped: tuple[str, ...] = ()
    n_gains: int = 0
    """Number of free gains (``K`` also holds a structural ``Ky = 0``)."""

    @property
    def k_norm(self) -> float:
        return float(np.linalg.norm(self.K))


def solve_gains(
    assignments: Sequence[Assignment],
    bank: ObserverBank,
    *,
    direct_feedthrough: bool = True,
    similarity_tol: float = SIMILARITY_TOL,
) -> GainSolution:
    """Stack every assignment constraint and solve for ``K = [Ky, Kz, Ki]``.

    With ``direct_feedthrough=False`` the gain is structured with ``Ky = 0``
    (paper Section VIII: the gains of eq. 15 can be structured): the control
    law uses the measurement only through the observers and the integrator,
    so the controller is strictly proper and rolls off over the actuator's
    resonances instead of having to phase-stabilise them. The measured output
    then no longer counts as a degree of freedom: ``p_eff = 1``.

    Each real pole gives one real column, each complex pair two (real and
    imaginary parts of one complex constraint). Rows and columns of ``W`` are
    equilibrated before a least-squares solve; the condition number reported
    is that of the scaled ``W``. A column quasi-parallel to an earlier one
    (``|cos angle| > 1 - similarity_tol``: the same pole on a nearly
    identical model) is a quasi-similar assignment and is dropped (Fig. 8,
    robustification step): it would only inflate the gains.

    Returns
    -------
    GainSolution

    Raises
    ------
    SpecError
        More independent constraints than gains cannot be met exactly; this
        is reported rather than silently least-squared.
    """
    columns = [_assignment_columns(a.model, a.poles, bank) for a in assignments]
    return _gains(assignments, columns, direct_feedthrough, similarity_tol)


def _gains(
    assignments: Sequence[Assignment], columns: Sequence[np.ndarray], direct_feedthrough: bool, similarity_tol: float
) -> GainSolution:
    """:func:`solve_gains` from the columns ``w`` of each assignment (one row per pole)."""
    poles = [(complex(p), a.model) for a in assignments for p in a.poles]
    ws = columns[0] if len(columns) == 1 else np.concatenate(columns)
    rows: list[int] = []  # of [Re w; Im w]: a real pole gives its real part, a pair both (one complex constraint)
    rhs: list[float] = []
    for i, (p, _) in enumerate(poles):
        if p.imag != 0:
            rows += [i, len(poles) + i]
            rhs += [1.0, 0.0]
        else:
            rows.append(i)
            rhs.append(1.0)
    W = np.concatenate([ws.real, ws.imag])[rows].T
    if not direct_feedthrough:
        W = W[1:]  # the row of Ky: structurally zero
    omega = np.array(rhs)
    n_gains = W.shape[0]
    p_eff = 2 if direct_feedthrough else 1
    # Equilibrate: rows (gain directions) then columns (constraints).
    r = 1.0 / np.maximum(np.abs(W).max(axis=1), 1e-300)
    Wr = W * r[:, None]
    c = 1.0 / np.maximum(np.abs(Wr).max(axis=0), 1e-300)
    Ws = Wr * c[None, :]
    unit = Ws / np.linalg.norm(Ws, axis=0)[None, :]
    similar = (np.abs(unit.T @ unit) > 1.0 - similarity_tol).tolist()  # a few columns: Python's lists are faster
    keep: list[int] = []
    dropped: list[str] = []
    for j in range(Ws.shape[1]):
        if any(similar[j][k] for k in keep):
            p, model = poles[rows[j] % len(poles)]
            part = "" if p.imag == 0 else " (re)" if rows[j] < len(poles) else " (im)"
            dropped.append(f"{p.real:g}{p.imag:+g}j on {model.label()}{part}")
            continue
        keep.append(j)
    if len(keep) > n_gains:
        raise SpecError(
            f"{len(keep)} independent assignment constraints but only {n_gains} gains "
            f"({n_gains - p_eff} observers): add observers or remove poles"
        )
    Wk = Ws[:, keep]
    ok = omega[keep] * c[keep]
    sv = np.linalg.svd(Wk, compute_uv=False)
    rank = int(np.sum(sv > sv[0] * 1e-12))
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    if Wk.shape[0] == Wk.shape[1] and rank == n_gains:
        Ks = np.linalg.solve(Wk.T, ok)
    else:  # fewer independent constraints than gains: the minimum-norm gains
        Ks = np.linalg.lstsq(Wk.T, ok, rcond=None)[0]
    K = Ks * r
    residual = float(np.abs(K @ W[:, keep] - omega[keep]).max())
    if not direct_feedthrough:
        K = np.concatenate([[0.0], K])
    return GainSolution(K, len(rows), rank, cond, residual, tuple(dropped), n_gains)


def realise_controller(K: np.ndarray, bank: ObserverBank, name: str = "controller") -> Controller:
    """State-space controller of order ``n_o + 1`` from the gains (Fig. 7).

    With ``xc = [Z; xi]``::

        Ac  = [[Lo + G Kz, G Ki], [0, 0]]    Bcy = [G Ky - To; -1]    Bcr = [0; 1]
        Cc  = [Kz, Ki]                       Dcy = Ky
    """
    no = bank.n_states
    K = np.asarray(K, dtype=float).ravel()
    if K.size != no + 2:
        raise ValueError(f"K has {K.size} entries, expected n_o + 2 = {no + 2}")
    Ky, Kz, Ki = K[0], K[1 : 1 + no], K[-1]
    g = bank.G[:, 0]
    Ac = np.zeros((no + 1, no + 1))
    Ac[:no, :no] = bank.Lo + np.outer(g, Kz)
    Ac[:no, no] = g * Ki
    Bcy = np.zeros((no + 1, 1))
    Bcy[:no, 0] = g * Ky - bank.To[:, 0]
    Bcy[no, 0] = -1.0
    Bcr = np.zeros((no + 1, 1))
    Bcr[no, 0] = 1.0
    Cc = np.concatenate([Kz, [Ki]])[None, :]
    Bcu = np.zeros((no + 1, 1))
    Bcu[:no, 0] = g
    return Controller(Ac, Bcy, Bcr, Cc, np.array([[Ky]]), np.zeros((1, 1)), name, Bcu)


def controller_poles(bank: ObserverBank, K: np.ndarray) -> np.ndarray:
    """Poles of the controller itself except its integrator: eig(Lo + G Kz)."""
    if not bank.n_states:
        return np.zeros(0, dtype=complex)
    return np.linalg.eigvals(_observer_dynamics(bank, K))


def controllers_poles(designs: Sequence[tuple[ObserverBank, np.ndarray]]) -> list[np.ndarray]:
    """:func:`controller_poles` of each ``(bank, K)``, those of one order in one call (LAPACK's eigenvalues
    of each matrix of a stack as alone: the same numbers)."""
    out = [np.zeros(0, dtype=complex)] * len(designs)
    by_order: dict[int, list[int]] = {}
    for k, (bank, _) in enumerate(designs):
        if bank.n_states:
            by_order.setdefault(bank.n_states, []).append(k)
    for ks in by_order.values():
        poles = np.linalg.eigvals(np.array([_observer_dynamics(*designs[k]) for k in ks]))
        for k, p in zip(ks, poles, strict=True):
            out[k] = p
    return out


def _observer_dynamics(bank: ObserverBank, K: np.ndarray) -> np.ndarray:
    return bank.Lo + np.outer(bank.G[:, 0], np.asarray(K).ravel()[1 : 1 + bank.n_states])


def esa_design(
    assignments: Sequence[Assignment],
    observers: Sequence[tuple[PlantModel, Sequence[complex]]],
    name: str = "controller",
    direct_feedthrough: bool = True,
) -> tuple[Controller, GainSolution, ObserverBank]:
    """:func:`esa_controller` with observers designed on ``(model, poles)`` (:func:`modal_observer`).

    The same controller to the last bit: :func:`esa_designs` of this one candidate (each kind of
    system solved in one stacked call; LAPACK solves each system of a stack as alone).

    Parameters
    ----------
    assignments : sequence of Assignment
        The poles to assign on each model (eq. 13).
    observers : sequence of (PlantModel, sequence of complex)
        Each block of observers: its model and its poles (eq. 7).
    name, direct_feedthrough
        As :func:`esa_controller`.

    Returns
    -------
    Controller, GainSolution, ObserverBank

    Raises
    ------
    SpecError
        As :func:`modal_observer` and :func:`solve_gains` (or ``np.linalg.LinAlgError``).
    """
    design = esa_designs([(assignments, observers)], name, direct_feedthrough)[0]
    if isinstance(design, Exception):
        raise design
    return design


#: what a candidate's design may raise for its poles (a search scores it as invalid)
DESIGN_ERRORS = (SpecError, np.linalg.LinAlgError, ValueError)

#: a candidate of :func:`esa_designs`: its assignments and its observers' ``(model, poles)``
Candidate = tuple[Sequence[Assignment], Sequence[tuple[PlantModel, Sequence[complex]]]]


def esa_designs(
    candidates: Sequence[Candidate], name: str = "controller", direct_feedthrough: bool = True
) -> list[tuple[Controller, GainSolution, ObserverBank] | Exception]:
    """:func:`esa_design` of many candidates: each one's controller, or the error it raises for that one.

    The same numbers to the last bit, without numpy's per-call overhead: a search's generation
    (some 55 candidates) is designed in one pass. Candidates of one structure (the same models, the
    same real and complex poles in the same places) are designed together, each step one call on the
    stack of them all: element by element as alone, and LAPACK's solves and SVDs on each matrix of a
    stack as alone; the dot products stay one per pole. A candidate that needs a path of its own
    (refused poles, a singular system, a quasi-similar constraint dropped, fewer independent
    constraints than gains) is designed step by step, as :func:`esa_controller` from
    :func:`modal_observer` blocks (the same numbers, and the error met first named).

    Parameters
    ----------
    candidates : sequence of (assignments, observers)
        Each candidate's arguments of :func:`esa_design`.
    name, direct_feedthrough
        As :func:`esa_design`, for all of them.

    Returns
    -------
    list
        Per candidate, in order: ``(Controller, GainSolution, ObserverBank)``, or the exception of
        :data:`DESIGN_ERRORS` that designing it raises.
    """
    out: list = [None] * len(candidates)
    together: dict[tuple, list[tuple[int, list, list]]] = {}
    alone: list[int] = []
    for i, (assignments, observers) in enumerate(candidates):
        try:  # the poles' own checks; those against each other: _design_together, for all at once
            designs = [(model, [_as_pole(p) for p in poles]) for model, poles in observers]
            lams = [_assigned_poles(a.poles) for a in assignments]
        except DESIGN_ERRORS:
            alone.append(i)  # designed step by step, which names the error it meets first
            continue
        structure = (
            tuple((id(model), tuple(p.imag != 0 for p in ps)) for model, ps in designs),
            tuple((id(a.model), tuple(lam.imag != 0 for lam in ls)) for a, ls in zip(assignments, lams, strict=True)),
        )
        together.setdefault(structure, []).append((i, designs, lams))
    for members in together.values():
        alone += _design_together(candidates, members, name, direct_feedthrough, out)
    for i in alone:  # model by model, as esa_controller's callers do: it names the error it meets first
        assignments, observers = candidates[i]
        try:
            out[i] = esa_controller(assignments, [modal_observer(m, p) for m, p in observers], name, direct_feedthrough)
        except DESIGN_ERRORS as exc:
            out[i] = exc
    return out


def _maybe_near(p: np.ndarray, o: np.ndarray) -> np.ndarray:
    """Per candidate (the first axis): whether a pole of ``p`` may be :func:`_near_any` the pole of ``o`` paired
    with it (the two broadcast together). Within twice the tolerance: a sure "no" otherwise, however numpy rounds."""
    tol = 2.0 * _POLE_TOL * np.maximum(np.maximum(1.0, np.abs(p)), np.abs(o))
    near = (np.abs(o - p) <= tol) | (np.abs(o - np.conj(p)) <= tol)
    return near.reshape(len(near), -1).any(axis=1)


def _design_together(
    candidates: Sequence[Candidate], members: list[tuple[int, list, list]], name: str, direct_feedthrough: bool, out
) -> list[int]:
    """:func:`esa_designs` of candidates of one structure, written into ``out``: the candidates left to design alone."""
    index = [i for i, _, _ in members]
    _, designs, lams = members[0]
    assignments = candidates[index[0]][0]
    blocks = [(model, len(ps), [p.imag != 0 for p in ps]) for model, ps in designs if ps]
    systems = [(model.A.T, model.C[0]) for model, k, _ in blocks for _ in range(k)]
    systems += [(a.model.A, a.model.B[:, 0]) for a, ls in zip(assignments, lams, strict=True) for _ in ls]
    if not blocks or not all(lams) or len({M.shape for M, _ in systems}) > 1:
        return index  # step by step (no observer, no pole to assign, models of different orders)
    # 0. no pole equal to another it must differ from (:func:`_observer_poles`, :func:`_constraint_columns`):
    # those that may be go alone, where the one found first is named
    shifts = np.array([[p for _, ps in d for p in ps] + [lam for ls in lm for lam in ls] for _, d, lm in members])
    n_obs = sum(k for _, k, _ in blocks)
    flagged = _maybe_near(shifts[:, n_obs:, None], shifts[:, None, :n_obs])
    start = 0
    for model, k, _ in blocks:
        ps = shifts[:, start : start + k]
        first, second = np.triu_indices(k, 1)
        flagged |= _maybe_near(ps[:, first], ps[:, second]) | _maybe_near(ps[:, :, None], model.poles()[None, None, :])
        start += k
    checked = [mb for mb, f in zip(members, flagged, strict=True) if not f]
    alone = [i for i, f in zip(index, flagged, strict=True) if f]
    if not checked:
        return alone
    designed = _design_checked(candidates, checked, shifts[~flagged], blocks, systems, name, direct_feedthrough, out)
    return alone + designed


def _design_checked(
    candidates: Sequence[Candidate],
    members: list[tuple[int, list, list]],
    shifts: np.ndarray,
    blocks: list,
    systems: list,
    name: str,
    direct_feedthrough: bool,
    out: list,
) -> list[int]:
    """:func:`_design_together` of the candidates whose poles are all told apart (``shifts``: theirs, a row each)."""
    index = [i for i, _, _ in members]
    _, _, lams = members[0]
    assignments = candidates[index[0]][0]
    n, c = systems[0][0].shape[0], len(members)
    # 1. the rows of every observer and the admissible vectors of every assignment: one stacked solve
    stack = shifts[:, :, None, None] * np.eye(n) - np.array([M for M, _ in systems])
    rhs = np.empty((c, len(systems), n, 1), dtype=complex)
    rhs[..., 0] = np.array([b for _, b in systems])
    try:
        x = np.linalg.solve(stack.reshape(-1, n, n), rhs.reshape(-1, n, 1)).reshape(c, len(systems), n)
    except np.linalg.LinAlgError:  # the system of a plant pole: the step-by-step design names it
        return index
    # 2. the observer blocks (eqs. 7, 17) and their bank
    parts, start, row = [], 0, 0
    no = sum(sum(2 if cx else 1 for cx in kinds) for _, _, kinds in blocks)
    Lo, To = np.zeros((c, no, no)), np.zeros((c, no, 1))
    for model, k, kinds in blocks:
        size = sum(2 if cx else 1 for cx in kinds)
        U, L, T = np.empty((c, size, n)), np.zeros((c, size, size)), np.zeros((c, size, 1))
        i = 0
        for j, cx in enumerate(kinds):
            u, p = x[:, start + j], shifts[:, start + j]
            U[:, i], L[:, i, i], T[:, i, 0] = u.real, p.real, 1.0
            if cx:  # the pair's real block [[s, -w], [w, s]], rows [Re u; Im u], t = [1; 0]
                U[:, i + 1], L[:, i + 1, i + 1], L[:, i, i + 1], L[:, i + 1, i] = u.imag, p.real, -p.imag, p.imag
            i += 2 if cx else 1
        G = U @ model.B
        parts.append((model, start, k, U, L, T, G))
        Lo[:, row : row + size, row : row + size], To[:, row : row + size] = L, T
        start, row = start + k, row + size
    Go = np.concatenate([G for *_, G in parts], axis=1)
    banks = []
    for m, (_, d, _) in enumerate(members):
        observed = [ps for _, ps in d if ps]
        of_m = [ObserverBlock(tuple(ps), U[m], L[m], T[m], G[m], model.index)
                for (model, _, _, U, L, T, G), ps in zip(parts, observed, strict=True)]  # fmt: skip
        banks.append(ObserverBank(tuple(of_m), Lo[m], To[m], Go[m]))
    # 3. the constraint columns w = [C nu; gamma; xi] of every assigned pole (eq. 14)
    lam, nus = shifts[:, start:], x[:, start:]
    w = np.empty((c, lam.shape[1], no + 2), dtype=complex)
    # C nu: a dot product per pole, as alone (a product of stacks may sum in another order)
    outputs = [model.C[0] for a, ls in zip(assignments, lams, strict=True) for model in [a.model] * len(ls)]
    w[:, :, 0] = [[cy @ nu for cy, nu in zip(outputs, nm, strict=True)] for nm in nus]
    stack = lam[:, :, None, None] * np.eye(no) - Lo[:, None]
    rhs = Go[:, None, :, 0] - To[:, None, :, 0] * w[:, :, :1]
    try:
        gammas = np.linalg.solve(stack.reshape(-1, no, no), rhs.reshape(-1, no, 1))
    except np.linalg.LinAlgError:
        return index
    w[:, :, 1 : no + 1] = gammas.reshape(c, -1, no)
    w[:, :, no + 1] = -w[:, :, 0] / lam
    # 4. the gains: K W = Omega (eq. 15), W equilibrated; its SVD for the rank and the condition number
    rows, omega = [], []
    for j, cx in enumerate(lam[0].imag != 0):  # the same kinds for all: a real pole its real part, a pair both
        rows += [j, lam.shape[1] + j] if cx else [j]
        omega += [1.0, 0.0] if cx else [1.0]
    W = np.concatenate([w.real, w.imag], axis=1)[:, rows].transpose(0, 2, 1)
    if not direct_feedthrough:
        W = W[:, 1:]  # the row of Ky: structurally zero
    n_gains, n_cols = W.shape[1], W.shape[2]
    r = 1.0 / np.maximum(np.abs(W).max(axis=2), 1e-300)
    Wr = W * r[:, :, None]
    col = 1.0 / np.maximum(np.abs(Wr).max(axis=1), 1e-300)
    Ws = Wr * col[:, None, :]
    unit = Ws / np.linalg.norm(Ws, axis=1)[:, None, :]
    similar = np.abs(unit.transpose(0, 2, 1) @ unit) > 1.0 - SIMILARITY_TOL
    try:
        sv = np.linalg.svd(Ws, compute_uv=False)
    except np.linalg.LinAlgError:
        return index
    rank = np.sum(sv > sv[:, :1] * 1e-12, axis=1)
    # together: every constraint kept (none quasi-similar to an earlier one), as many as gains, independent
    square = ~np.tril(similar, -1).any(axis=(1, 2)) & (rank == n_gains) & (n_cols == n_gains)
    alone = [index[m] for m in np.flatnonzero(~square)]
    take = np.flatnonzero(square)
    if not take.size:
        return alone
    omega = np.array(omega)
    ok = omega * col[take]
    try:
        Ks = np.linalg.solve(Ws[take].transpose(0, 2, 1), ok[..., None])[..., 0]
    except np.linalg.LinAlgError:
        return alone + [index[m] for m in take]
    K = Ks * r[take]
    every = list(range(n_cols))
    residual = [float(np.abs(K[t] @ W[m][:, every] - omega).max()) for t, m in enumerate(take)]
    if not direct_feedthrough:
        K = np.concatenate([np.zeros((take.size, 1)), K], axis=1)
    cond = sv[take, 0] / sv[take, -1]  # full rank: sv[-1] > 0
    # 5. the controllers (Fig. 7), as realise_controller
    Ky, Kz, Ki = K[:, 0], K[:, 1 : 1 + no], K[:, -1]
    g = Go[take][:, :, 0]
    Ac = np.zeros((take.size, no + 1, no + 1))
    Ac[:, :no, :no] = Lo[take] + g[:, :, None] * Kz[:, None, :]
    Ac[:, :no, no] = g * Ki[:, None]
    Bcy = np.zeros((take.size, no + 1, 1))
    Bcy[:, :no, 0] = g * Ky[:, None] - To[take][:, :, 0]
    Bcy[:, no, 0] = -1.0
    Bcu = np.zeros((take.size, no + 1, 1))
    Bcu[:, :no, 0] = g
    Bcr, Dcr = np.zeros((take.size, no + 1, 1)), np.zeros((take.size, 1, 1))
    Bcr[:, no, 0] = 1.0
    Cc, Dcy = K[:, None, 1:].copy(), K[:, :1, None].copy()
    for t, m in enumerate(take):
        ctl = Controller(Ac[t], Bcy[t], Bcr[t], Cc[t], Dcy[t], Dcr[t], name, Bcu[t])
        sol = GainSolution(K[t], len(rows), int(rank[take[t]]), float(cond[t]), residual[t], (), n_gains)
        out[index[m]] = (ctl, sol, banks[m])
    return alone


def esa_controller(
    assignments: Sequence[Assignment],
    blocks: Sequence[ObserverBlock],
    name: str = "controller",
    direct_feedthrough: bool = True,
) -> tuple[Controller, GainSolution, ObserverBank]:
    """Observers, gain solve and realisation in one call.

    Examples
    --------
    The paper's first synthesis of controller 1 (four poles, two observers):

    >>> from afm.model import load_actuator, nominal_model
    >>> nom = nominal_model(load_actuator())
    >>> obs = modal_observer(nom, [-200.0, -700.0])
    >>> ctl, sol, bank = esa_controller([Assignment(nom, (-20, -300, -220, -5000))], [obs])
    >>> ctl.order
    3
    >>> from afm.model.controller import closed_loop
    >>> cl = np.linalg.eigvals(closed_loop(nom, ctl).A)
    >>> bool(all(np.min(np.abs(cl - p)) < 1e-3 * abs(p) for p in (-20, -300, -220, -5000)))
    True
    """
    bank = ObserverBank.of(blocks)
    sol = solve_gains(assignments, bank, direct_feedthrough=direct_feedthrough)
    return realise_controller(sol.K, bank, name), sol, bank
