"""The iterative robust synthesis of paper Fig. 8, run by the tool.

1. Initialisation: assign the first block's poles on the nominal model with
   its observers; free poles (observer poles, and assigned poles the spec
   leaves open) are searched against the nominal model only.
2. Analysis: every model of the grid, exact step responses, specs.
3. Robustification: the worst model (unstable first, then the one farthest
   from any specification) receives the next block of constraints and new
   observers designed on it (docs/esa-notes.md section 4: designing them on the
   nominal model brings the fragility back). All free poles of all blocks are
   then searched together against all models, because the
   reference-to-input zeros sit at the observer poles and stop cancelling on
   models the observers were not designed on. Quasi-similar constraints are
   dropped by the gain solve.

The loop stops when every model meets the specs, or honestly reports what
is left when the iteration or order budget is spent.

The search is scipy's differential evolution over log-magnitudes (and
damping ratios of complex pairs), seeded, so a design is reproducible. Each
candidate is scored by its worst normalised spec violation over the
evaluation models (<= 1 meets every spec); unstable candidates are rejected
early on the corner models of the box before the full set is analysed.
Each trial is scored against the member of the population it would replace
(:class:`_TargetScores`): once it is known to lose, its checks stop
(:class:`Objective`). The search takes the same path as with every score
computed in full, so the design is the same, to the last bit.
"""

from __future__ import annotations

import contextlib
import math
import multiprocessing
import os
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field

import numpy as np
import scipy.optimize

from afm.analysis.closed_loop import ClosedLoopStack, stack_closed_loops
from afm.analysis.implementation import ImplementedLoops, implemented_loop_radius
from afm.analysis.specs import check_specs, worst_model
from afm.analysis.step import StepAnalysis, step_analysis
from afm.children import Progress, can_fork, die_with_parent, ended_abruptly
from afm.errors import SpecError
from afm.model.controller import Controller
from afm.model.plant import ModelSet, PlantModel
from afm.synthesis.compensator import tracking_loops
from afm.synthesis.esa import (
    Assignment,
    Candidate,
    GainSolution,
    ObserverBank,
    controllers_poles,
    esa_design,
    esa_designs,
)
from afm_shared.schemas import ComplexPole, ConstraintBlock, ControllerSpec, ModelRef, PoleSearch, slot_size

#: search steps of the step analysis during the search (the final analysis uses the spec's)
SEARCH_STEPS = 1500
#: horizon of every step analysis, in multiples of the settling-time spec
HORIZON_FACTOR = 3.0


@dataclass
class Block:
    """A constraint block instantiated on a model."""

    model: PlantModel
    model_index: int | None
    poles: list
    observers: list
    reason: str


def _auto_observers(template: ConstraintBlock, count: int) -> list:
    lo, hi = template.observer_range_rad_s
    return [PoleSearch(search="real", min_rad_s=lo, max_rad_s=hi) for _ in range(count)]


def instantiate(
    template: ConstraintBlock, model: PlantModel, model_index: int | None, first: bool, reason: str, p_eff: int = 2
) -> Block:
    """Bind a block template to a model; fill in searched observer slots if none are given."""
    brings = template.n_constraints - p_eff if first else template.n_constraints
    observers = list(template.observers) if template.observers is not None else _auto_observers(template, brings)
    if sum(slot_size(s) for s in observers) != brings:
        raise SpecError(f"block needs {brings} observer states, got {sum(slot_size(s) for s in observers)}")
    return Block(model, model_index, list(template.poles), observers, reason)


def _fixed(slot) -> complex:
    if isinstance(slot, ComplexPole):
        return complex(slot.re, abs(slot.im))
    return complex(float(slot))


@dataclass
class FreeParameters:
    """Maps a search vector to the poles of every block.

    A searched real pole is one coordinate ``log10 |p|``; a searched pair two:
    ``log10 |p|`` and the damping ratio.
    """

    blocks: list[Block]
    slots: list[tuple[int, str, int, PoleSearch]] = field(init=False)
    bounds: list[tuple[float, float]] = field(init=False)

    def __post_init__(self) -> None:
        self.slots, self.bounds = [], []
        for b, blk in enumerate(self.blocks):
            for kind in ("poles", "observers"):
                for j, s in enumerate(getattr(blk, kind)):
                    if isinstance(s, PoleSearch):
                        self.slots.append((b, kind, j, s))
                        self.bounds.append((math.log10(s.min_rad_s), math.log10(s.max_rad_s)))
                        if s.search == "pair":
                            self.bounds.append(tuple(s.damping))

    @property
    def dim(self) -> int:
        return len(self.bounds)

    def decode(self, x) -> list[tuple[tuple[complex, ...], tuple[complex, ...]]]:
        values: dict[tuple[int, str, int], complex] = {}
        k = 0
        for b, kind, j, s in self.slots:
            mag = 10.0 ** x[k]
            k += 1
            if s.search == "pair":
                z = x[k]
                k += 1
                values[(b, kind, j)] = complex(-z * mag, mag * math.sqrt(1 - z * z))
            else:
                values[(b, kind, j)] = complex(-mag)
        out = []
        for b, blk in enumerate(self.blocks):
            poles = tuple(values.get((b, "poles", j)) or _fixed(s) for j, s in enumerate(blk.poles))
            obs = tuple(values.get((b, "observers", j)) or _fixed(s) for j, s in enumerate(blk.observers))
            out.append((poles, obs))
        return out

    def encode_previous(self, previous: FreeParameters | None, x_prev) -> np.ndarray:
        """Warm start: previous values for the slots that existed, mid-range for new ones."""
        x0 = np.array([(lo + hi) / 2 for lo, hi in self.bounds])
        if previous is None or x_prev is None:
            return x0
        where: dict[tuple[int, str, int], tuple[int, int]] = {}
        k = 0
        for b, kind, j, s in previous.slots:
            where[(b, kind, j)] = (k, s.size)
            k += s.size
        k = 0
        for b, kind, j, s in self.slots:
            if (b, kind, j) in where:
                kp, size = where[(b, kind, j)]
                x0[k : k + size] = x_prev[kp : kp + size]
            k += s.size
        return x0


def _candidate(blocks: list[Block], poles) -> Candidate:
    """The assignments and observers of decoded poles (:func:`afm.synthesis.esa.esa_design`'s arguments)."""
    return (
        [Assignment(blk.model, p) for blk, (p, _) in zip(blocks, poles, strict=True)],
        [(blk.model, o) for blk, (_, o) in zip(blocks, poles, strict=True)],
    )


def build_controller(
    blocks: list[Block], poles, name: str, direct_feedthrough: bool = True
) -> tuple[Controller, GainSolution, ObserverBank]:
    """Observers, gains and realisation for decoded poles (one candidate)."""
    return esa_design(*_candidate(blocks, poles), name, direct_feedthrough)


def compensator_is_stable(ctl: Controller, poles: tuple[float, float]) -> bool:
    """Whether the bumpless compensator of this controller has a stable tracking loop."""
    return compensators_are_stable([ctl], poles)[0]


def compensators_are_stable(ctls: list[Controller], poles: tuple[float, float]) -> list[bool]:
    """:func:`compensator_is_stable` of each controller, the loops of one order in one call of each kind."""
    loops = tracking_loops(ctls, poles)
    out = [False] * len(ctls)
    by_shape: dict[tuple, list[int]] = {}
    for k, loop in enumerate(loops):
        if loop is not None:
            by_shape.setdefault(loop.shape, []).append(k)
    for ks in by_shape.values():
        abscissa = np.linalg.eigvals(np.array([loops[k] for k in ks])).real.max(axis=1)
        for k, a in zip(ks, abscissa, strict=True):
            out[k] = bool(a < 0)
    return out


def corner_indices(models: ModelSet) -> list[int]:
    """Models at the corners of the gain x delay box of each fundamental frequency."""
    if len(models) <= 12:
        return list(range(len(models)))
    k, d, f = models.static_gain_m_per_v, models.delay_s, models.fundamental_hz
    sel = [
        i
        for i in range(len(models))
        if (np.isclose(k[i], k.min()) or np.isclose(k[i], k.max()))
        and (np.isclose(d[i], d.min()) or np.isclose(d[i], d.max()))
    ]
    return sel if sel and len(set(np.round(f[sel]))) == len(set(np.round(f))) else list(range(len(models)))


#: loops a stability stage computes at once while the candidate may still be rejected early: a few
#: first (those that failed the stage most often), then more, then the rest
SCREEN_BATCHES = (2, 4, 8, 16)
#: models whose steps a candidate that may be rejected is analysed on first (those that were the worst most
#: often), before the others: a step analysis costs about as much to call as for eight models
STEP_SCREEN = 8


@dataclass(frozen=True)
class _Stability:
    """A stability stage of the score: one number per closed loop, and what failing it scores."""

    value: Callable[[np.ndarray], np.ndarray]  # a stack of loop matrices -> one number per loop
    limit: float  # a loop whose number is >= limit is unstable
    floor: float  # a candidate failing the stage scores floor + the fraction of its loops failed ...
    excess: bool = False  # ... + min(largest number - limit, 1)

    @property
    def worst(self) -> float:
        return self.floor + 1.0 + float(self.excess)

    def least_score(self, values: np.ndarray, n: int) -> float:
        """A lower bound of the score of a candidate with these numbers on some of its ``n`` loops
        (-inf when none of them fails: the stage may pass)."""
        bad = values >= self.limit
        if not bad.any():
            return -math.inf
        return self.floor + bad.sum() / n + (min(float(values.max()) - self.limit, 1.0) if self.excess else 0.0)


class _Rejected(Exception):
    """The candidate scores above the score it had to beat: at least ``score``."""

    def __init__(self, score: float):
        self.score = score


def _max_real(loops: np.ndarray) -> np.ndarray:
    return np.linalg.eigvals(loops).real.max(axis=1)


def _radius(loops: np.ndarray) -> np.ndarray:
    return np.abs(np.linalg.eigvals(loops)).max(axis=1)


_CORNERS = _Stability(_max_real, 0.0, 11.0)
_IMPLEMENTED = _Stability(_radius, 1.0, 5.0, excess=True)
_MARGIN = _Stability(_max_real, 0.0, 3.0)
_MARGIN_IMPLEMENTED = _Stability(_radius, 1.0, 3.0)


class Objective:
    """Score of one search vector: worst normalised spec violation (lower is better).

    Penalty levels tell failures apart: 1e4 invalid poles, 1e3 ill-conditioned
    gain solve, 1e2 unstable controller, 50 a bumpless compensator (model 23
    closed by the PI law at the compensator poles) that would be unstable,
    10 + fraction unstable closed loops, 5 + fraction of loops unstable as
    implemented (discrete time, true delay), 3 + fraction of the margin models
    (corners of the widened box) unstable.
    A small conditioning term breaks ties between equally good designs in
    favour of the better-conditioned one.

    Called with ``reject_above``, the score of the member a trial would replace (differential
    evolution keeps a trial only if it scores no more), a candidate is scored only until it is
    known to score more. A stability stage computes the loops that failed it most often first, a
    few at a time, and stops once the failures seen score above ``reject_above``; the step analysis
    first takes the models that were the worst most often. The lower bound returned then loses the
    comparison as the full score would. The search so takes the same
    path and makes the same design, and only the candidates it may keep are checked on every loop.

    :meth:`scores` scores a generation (or a scoring worker's share of it): its candidates'
    controllers built together (:func:`afm.synthesis.esa.esa_designs`), then each one scored.
    """

    def __init__(
        self,
        blocks: list[Block],
        free: FreeParameters,
        models: ModelSet,
        cspec: ControllerSpec,
        name: str,
        compensator_poles: tuple[float, float] | None = None,
        implementation_dt: float | None = None,
        n_steps: int = SEARCH_STEPS,
        require_stable_controller: bool = True,
        margin_models: ModelSet | None = None,
    ):
        self.blocks, self.free, self.models, self.cspec, self.name = blocks, free, models, cspec, name
        self.compensator_poles = compensator_poles
        self.implementation_dt = implementation_dt
        self.require_stable_controller = require_stable_controller
        self.n_steps = n_steps
        corner_rows = np.array(corner_indices(models)) if len(models) > 12 else np.zeros(0, dtype=int)
        self.corners = models.subset(corner_rows.tolist()) if corner_rows.size else None
        #: the implemented loops of the corners, checked first, and of the models that are not corners
        self.implemented_corners = self.implemented = None
        self._corner_rows, self._other_rows = corner_rows, np.setdiff1d(np.arange(len(models)), corner_rows)
        if implementation_dt is not None:
            grid = ImplementedLoops(models, implementation_dt)
            if corner_rows.size:
                self.implemented_corners = grid.subset(corner_rows)
            self.implemented = grid.subset(self._other_rows)
        self.margin_models = margin_models
        self.margin_implemented = (
            ImplementedLoops(margin_models, implementation_dt)
            if margin_models is not None and implementation_dt is not None
            else None
        )
        #: per stage, how often each of its loops failed in this process (for the steps: which model was the
        #: worst): the order of early checks
        self._fails: dict[str, np.ndarray] = {}

    def design(self, x):
        return build_controller(self.blocks, self.free.decode(x), self.name, self.cspec.direct_feedthrough)

    def _screen(
        self, key: str, stage: _Stability, loops: np.ndarray, reject_above: float, of: int | None = None
    ) -> np.ndarray:
        """``stage.value`` of every loop of the stack ``loops``; :class:`_Rejected` once its failures
        score above ``reject_above`` (a loop's value does not depend on the others computed with it).
        ``of``: the loops the stage's fraction of failures counts, when more than these."""
        n = len(loops)
        fails = self._fails.setdefault(key, np.zeros(n, dtype=int))
        if reject_above >= stage.worst:  # no failure of this stage can be rejected: all at once
            values = stage.value(loops)
        else:
            order = np.argsort(-fails, kind="stable")
            values, start = np.empty(n), 0
            for size in (*SCREEN_BATCHES, n):
                rows = order[start : start + size]
                values[rows] = stage.value(loops[rows])
                start += rows.size
                seen = order[:start]
                least = stage.least_score(values[seen], of or n)
                if least > reject_above:
                    fails[seen] += values[seen] >= stage.limit
                    raise _Rejected(least)
                if start == n:
                    break
        fails += values >= stage.limit
        return values

    def __call__(self, x, reject_above: float = math.inf) -> float:
        return self.scores([x], np.array([reject_above]))[0]

    def scores(self, xs: list, reject_above: np.ndarray) -> list[float]:
        """The score of each candidate ``xs[i]``, against ``reject_above[i]``: their controllers built
        together (:func:`afm.synthesis.esa.esa_designs`, the same numbers as one by one), then each scored."""
        candidates = [_candidate(self.blocks, self.free.decode(x)) for x in xs]
        built = esa_designs(candidates, self.name, self.cspec.direct_feedthrough)
        out = self._controller_scores(built)
        steps = self._steps_together(built, [k for k, score in enumerate(out) if score is None])
        for k, (design, bound) in enumerate(zip(built, reject_above, strict=True)):
            if out[k] is None:
                try:
                    out[k] = self._loop_score(design[0], design[1], bound, steps.get(k))
                except _Rejected as rejected:
                    out[k] = rejected.score
        return out

    def _controller_scores(self, built: list) -> list[float | None]:
        """The score of each candidate that fails as a controller, before any loop (None for the others): its
        poles invalid, its gain solve ill-conditioned, the controller or its compensator unstable; each of
        these checks on all the candidates still in at once."""
        out: list[float | None] = [None] * len(built)
        on = []
        for k, design in enumerate(built):
            if isinstance(design, Exception):  # invalid poles (DESIGN_ERRORS)
                out[k] = 1e4
            elif not np.isfinite(cond := design[1].cond_scaled) or cond > self.cspec.search.max_cond:
                out[k] = 1e3 + min(math.log10(cond) if np.isfinite(cond) else 99, 99)
            else:
                on.append(k)
        if self.require_stable_controller:
            poles = controllers_poles([(built[k][2], built[k][1].K) for k in on])
            for k, cp in zip(on, poles, strict=True):
                if cp.size and cp.real.max() > 0:
                    out[k] = 1e2 + min(cp.real.max(), 1e6) / 1e6
            on = [k for k in on if out[k] is None]
        if self.compensator_poles is not None:
            stable = compensators_are_stable([built[k][0] for k in on], self.compensator_poles)
            for k, ok in zip(on, stable, strict=True):
                if not ok:
                    out[k] = 50.0
        return out

    def _loop_score(self, ctl: Controller, sol: GainSolution, reject_above: float, steps: tuple | None) -> float:
        """The score of a candidate that passed :meth:`_controller_scores`: its loops' stability, then its steps."""
        if self.corners is not None:
            mr = self._screen("corners", _CORNERS, stack_closed_loops(self.corners, ctl).A, reject_above)
            if mr.max() >= 0:
                return 10.0 + 1.0 + float(np.mean(mr >= 0))
        if self.implemented is not None:
            rad = np.empty(len(self.models))
            if self.implemented_corners is not None:
                corners = self._screen("implemented corners", _IMPLEMENTED, self.implemented_corners.matrices(ctl),
                                       reject_above)  # fmt: skip
                if (corners >= 1.0).any():
                    return 5.0 + float(np.mean(corners >= 1.0)) + min(float(corners.max()) - 1.0, 1.0)
                rad[self._corner_rows] = corners  # all stable: the grid's failures are among the others
            if self._other_rows.size:
                rad[self._other_rows] = self._screen("implemented", _IMPLEMENTED, self.implemented.matrices(ctl),
                                                     reject_above, of=len(self.models))  # fmt: skip
            if (rad >= 1.0).any():
                return 5.0 + float(np.mean(rad >= 1.0)) + min(float(rad.max()) - 1.0, 1.0)
        if self.margin_models is not None:
            mr = self._screen("margin", _MARGIN, stack_closed_loops(self.margin_models, ctl).A, reject_above)
            bad = mr >= 0
            if self.margin_implemented is not None:
                # the score counts the models failing either check: with one failed already, all of them
                within = math.inf if bad.any() else reject_above
                bad |= self._screen("margin implemented", _MARGIN_IMPLEMENTED,
                                    self.margin_implemented.matrices(ctl), within) >= 1.0  # fmt: skip
            if bad.any():
                return 3.0 + float(np.mean(bad))
        return self._step_score(ctl, 0.005 * math.log10(max(sol.cond_scaled, 1.0)), reject_above, steps)

    def _step_score(
        self, ctl: Controller, cond_term: float, reject_above: float, analysed: tuple | None = None
    ) -> float:
        """The score of the steps on every model: 10 + the fraction of loops unstable, else the specs' worst
        ratio + ``cond_term``. The :data:`STEP_SCREEN` models that were the worst most often are analysed
        first, and :class:`_Rejected` ends it if they score above ``reject_above`` already (a model's step
        metrics do not depend on the others analysed with it). ``analysed``: the steps on every model
        analysed already (:meth:`_steps_together`)."""
        n = len(self.models)
        worst = self._fails.setdefault("steps", np.zeros(n, dtype=int))
        stack = stack_closed_loops(self.models, ctl) if analysed is None else None

        def analyse(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            return self._steps(stack if rows.size == n else stack.subset(rows))

        stable, score = np.empty(n, dtype=bool), np.empty(n)
        if reject_above < math.inf and n > STEP_SCREEN:
            order = np.argsort(-worst, kind="stable")
            first, rest = order[:STEP_SCREEN], order[STEP_SCREEN:]
            stable[first], score[first] = analyse(first)
            if not stable[first].all():
                least, culprits = 10.0 + float(np.sum(~stable[first])) / n, first[~stable[first]]
            else:  # all stable so far: one not analysed yet may be unstable, which scores 10 + 1/n at least
                culprits = first[[score[first].argmax()]]
                least = min(float(score[culprits[0]]) + cond_term, 10.0 + 1.0 / n)
            if least > reject_above:
                worst[culprits] += 1
                raise _Rejected(least)
            stable[rest], score[rest] = analyse(rest)
        else:
            stable[:], score[:] = analysed if analysed is not None else analyse(np.arange(n))
        if not stable.all():
            worst[~stable] += 1
            return 10.0 + float(np.mean(~stable))
        worst[score.argmax()] += 1
        return float(score.max()) + cond_term

    def _steps(self, stack: ClosedLoopStack) -> tuple[np.ndarray, np.ndarray]:
        """Whether each loop of ``stack`` is stable, and its steps' score against the specs."""
        spec = self.cspec.specs
        an = step_analysis(
            None,
            None,
            horizon_s=HORIZON_FACTOR * spec.settling_time_max_s,
            n_steps=self.n_steps,
            step_m=spec.step_m,
            band=spec.settling_band,
            stack=stack,
        )
        return an.stable, check_specs(an, spec).score

    def _steps_together(self, built: list, on: list[int]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """The steps of candidates ``on`` on every model, when nothing but their steps is left to score them
        (no stability stage, all models analysed): one analysis of their loops stacked, per order."""
        if self.corners is not None or self.implemented is not None or self.margin_models is not None:
            return {}
        if len(self.models) > STEP_SCREEN:
            return {}
        stacks = {k: stack_closed_loops(self.models, built[k][0]) for k in on}
        by_shape: dict[tuple, list[int]] = {}
        for k, stack in stacks.items():
            by_shape.setdefault(stack.A.shape, []).append(k)
        out, n = {}, len(self.models)
        for ks in by_shape.values():
            parts = [stacks[k] for k in ks]
            stable, score = self._steps(
                ClosedLoopStack(*(np.concatenate([getattr(p, f) for p in parts]) for f in ClosedLoopStack.FIELDS))
            )
            for j, k in enumerate(ks):
                out[k] = (stable[j * n : (j + 1) * n], score[j * n : (j + 1) * n])
        return out


@dataclass
class IterationRecord:
    iteration: int
    block: Block
    poles: list
    controller: Controller
    solution: GainSolution
    bank: ObserverBank
    analysis: StepAnalysis
    n_pass: int
    score: float
    worst_index: int
    worst_reason: str
    evaluations: int


@dataclass
class ControllerResult:
    name: str
    controller: Controller
    solution: GainSolution
    bank: ObserverBank
    blocks: list[Block]
    poles: list
    analysis: StepAnalysis
    history: list[IterationRecord]
    meets_specs: bool
    report: str


#: the objective of the search this process scores candidates for, when it is a forked scoring worker
_FORKED_OBJECTIVE: Objective | None = None

#: what scores candidates: ``score(candidates, reject_above)``, a score per candidate, in order
Scorer = Callable[[list, np.ndarray], list[float]]


def _score_all(obj, candidates: list, reject_above: np.ndarray) -> list:
    """``obj``'s scores of ``candidates``: all at once when it can (:meth:`Objective.scores`), else one by one."""
    if isinstance(obj, Objective):
        return obj.scores(candidates, reject_above)
    return [obj(x, r) for x, r in zip(candidates, reject_above, strict=True)]


def _score_in_fork(candidates: list, reject_above: np.ndarray) -> list:
    return _score_all(_FORKED_OBJECTIVE, candidates, reject_above)


@contextlib.contextmanager
def scoring_map(obj: Callable[[np.ndarray, float], float], workers: int) -> Iterator[Scorer]:
    """What scores a generation of candidates: ``workers`` forked processes, or this process.

    The processes are forked once per search with the objective already in their memory, and each
    generation sends them only the candidates' vectors and the scores they must beat, a few chunks
    per process (:meth:`Objective.scores` builds a chunk's controllers together). scipy's own
    ``workers=N`` pickles the objective (its models and prepared implemented loops, some 200 kB)
    with every chunk of every generation and rebuilds it in the worker, which costs the search a
    good part of the second core's gain (README, Benchmarks). A candidate's score is computed by
    the same code on the same data either way, so the design does not depend on ``workers``. Where
    processes cannot be forked (not POSIX) the search runs in this process.

    The workers die with this process (a cancelled design job is terminated) and are ended when
    the search ends, however it ends. A worker that dies (the out-of-memory killer takes the
    largest of a design job's processes) fails the search with :class:`SynthesisError` instead of
    leaving it waiting for the scores that worker had.
    """
    global _FORKED_OBJECTIVE
    if workers <= 1 or not can_fork():
        yield lambda candidates, reject_above: _score_all(obj, candidates, reject_above)
        return
    _FORKED_OBJECTIVE = obj  # inherited by the forked workers; nothing of it is sent to them
    pool = ProcessPoolExecutor(
        workers, mp_context=multiprocessing.get_context("fork"), initializer=die_with_parent, initargs=(os.getpid(),)
    )

    def score_population(candidates: list, reject_above: np.ndarray) -> list[float]:
        try:
            # a few chunks per worker: candidates rejected early cost a tenth of those analysed on every model
            chunk = max(1, len(candidates) // (4 * workers))
            parts = [pool.submit(_score_in_fork, candidates[k : k + chunk], reject_above[k : k + chunk])
                     for k in range(0, len(candidates), chunk)]  # fmt: skip
            return [score for part in parts for score in part.result()]
        except BrokenProcessPool as exc:
            raise ended_abruptly("a process scoring the search's candidates") from exc

    try:
        yield score_population
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        _FORKED_OBJECTIVE = None


class _TargetScores:
    """Scipy's ``workers`` map for a search: it scores each trial against the member it would replace.

    With deferred updating, differential evolution scores a generation's trials together, keeps
    trial i if it scores no more than population member i (``_accept_trial``), then swaps the best
    member into place 0; it does the same after scoring its initial population. The search's
    callback hands over the population's scores after every generation; after the initial
    population, which has no callback, member 0's score bounds that of the member swapped with it.
    A bound that is too high only rejects less early; any call this does not recognise (not a
    whole population) is scored in full.
    """

    def __init__(self, score: Scorer):
        self._score = score
        self._next: np.ndarray | None = None
        self._initial = True

    def __call__(self, _func, candidates) -> list[float]:
        xs = list(candidates)
        bound = self._next if self._next is not None and len(self._next) == len(xs) else np.full(len(xs), np.inf)
        self._next = None  # the callback gives the next generation's
        out = self._score(xs, bound)
        if self._initial:
            self._initial = False
            first = np.array(out, dtype=float)
            first[first == first.min()] = first[0]  # whichever scipy swaps into place 0
            self.targets(first)
        return out

    def targets(self, population_scores: np.ndarray) -> None:
        """The scores of the population the next generation's trials compete with, member by member."""
        self._next = np.array(population_scores, dtype=float)


def _search(
    obj: Objective,
    x0: np.ndarray,
    cspec: ControllerSpec,
    seed: int,
    workers: int,
    progress: Progress | None,
    base: float,
    span: float,
    label: str,
    target: float,
) -> tuple[np.ndarray, int]:
    s = cspec.search
    if obj.free.dim == 0:
        return np.zeros(0), 1
    state = {"best": np.inf, "stall": 0, "gen": 0}
    patience = 15

    with scoring_map(obj, workers) as score:
        population_map = _TargetScores(score)

        def callback(intermediate_result):
            population_map.targets(intermediate_result.population_energies)
            state["gen"] += 1
            f = intermediate_result.fun
            if f < state["best"] - 1e-4:
                state["best"], state["stall"] = f, 0
            else:
                state["stall"] += 1
            if progress:
                progress(
                    base + span * min(state["gen"] / s.maxiter, 1.0),
                    f"{label}: generation {state['gen']}, best score {f:.3f}",
                )
            if f <= target or (f <= 1.0 and state["stall"] >= patience):
                raise StopIteration

        res = scipy.optimize.differential_evolution(
            obj,
            obj.free.bounds,
            seed=seed,
            popsize=s.popsize,
            maxiter=s.maxiter,
            tol=0.0,
            atol=0.0,
            polish=False,
            init="latinhypercube",
            x0=np.clip(x0, *np.array(obj.free.bounds).T),
            updating="deferred",  # a generation is scored as a whole: in parallel, and the same for any workers
            workers=population_map,
            callback=callback,
        )
    return res.x, int(res.nfev)


def synthesize_controller(
    name: str,
    cspec: ControllerSpec,
    grid: ModelSet,
    nominal: PlantModel,
    nominal_index: int | None,
    *,
    analysis_steps: int = 4000,
    workers: int = 1,
    progress: Progress | None = None,
    progress_span: tuple[float, float] = (0.0, 1.0),
    resolve: Callable[[ModelRef], PlantModel] | None = None,
    compensator_poles: tuple[float, float] | None = None,
    implementation_dt: float | None = None,
    margin_models: ModelSet | None = None,
) -> ControllerResult:
    """Run the Fig. 8 loop for one controller.

    Parameters
    ----------
    name : str
        "c1" or "c2" (used in reports).
    cspec : ControllerSpec
        Specs, first block, robustification blocks, budgets, search settings.
    grid : ModelSet
        The models every design is analysed on (the paper's 90).
    nominal : PlantModel
        The model of the first synthesis.
    analysis_steps : int
        Samples of the final step analysis of each iteration.
    workers : int
        Processes for the candidate evaluation (results do not depend on it).
    progress : callable(fraction, message), optional
    resolve : callable(ModelRef) -> PlantModel, optional
        Builds the model of a block whose ``model`` is an explicit point.
    compensator_poles : pair of float, optional
        When given, a candidate whose bumpless compensator (designed at these
        poles on model 23) would be unstable is rejected: a controller is only
        usable in the hybrid loop if it can be driven while offline.
    implementation_dt : float, optional
        When given, every design must also be stable in discrete time at this
        sample time with the true delay of each model
        (:func:`afm.analysis.implementation.implemented_loop_radius`).
    margin_models : ModelSet, optional
        Models beyond the grid (e.g. :func:`afm.model.box_corners`) on which
        robustified designs must be stable too: a margin of robustness.

    Returns
    -------
    ControllerResult
        The last iteration's controller, with the full history. ``meets_specs``
        is False (and ``report`` says why) when the budget ran out first.
    """
    spec = cspec.specs
    horizon = HORIZON_FACTOR * spec.settling_time_max_s
    blocks = [
        instantiate(cspec.blocks[0], nominal, nominal_index, True, "nominal model (first synthesis)", cspec.p_eff)
    ]
    history: list[IterationRecord] = []
    prev_free, prev_x = None, None
    p0, p1 = progress_span
    report = ""
    for it in range(1, cspec.max_iterations + 1):
        free = FreeParameters(blocks)
        eval_models = ModelSet.of([nominal]) if it == 1 else grid
        # the first synthesis is judged on the nominal model alone (paper, Fig. 8): its robustness,
        # the implemented loop and the controller's own stability included, is what the analysis of
        # all models then measures and the next iterations must achieve
        robust = it > 1
        obj = Objective(
            blocks,
            free,
            eval_models,
            cspec,
            name,
            compensator_poles if robust else None,
            implementation_dt if robust else None,
            require_stable_controller=robust,
            margin_models=margin_models if robust else None,
        )
        span = (p1 - p0) / cspec.max_iterations
        x, nfev = _search(
            obj,
            free.encode_previous(prev_free, prev_x),
            cspec,
            cspec.search.seed + it,
            workers,
            progress,
            p0 + (it - 1) * span,
            span,
            f"{name} iteration {it}",
            # the first synthesis only has to meet the specs on the nominal model; its
            # robustness is what the analysis measures, and the next iteration re-searches
            1.0 if it == 1 else cspec.search.target_score,
        )
        try:
            ctl, sol, bank = obj.design(x)
        except (SpecError, np.linalg.LinAlgError) as exc:
            raise SpecError(f"{name} iteration {it}: {exc}") from None
        if obj(x) >= 1e3:
            raise SpecError(
                f"{name} iteration {it}: no admissible design (gain solve ill-conditioned or invalid poles); "
                "check the poles of the spec"
            )
        an = step_analysis(
            grid, ctl, horizon_s=horizon, n_steps=analysis_steps, step_m=spec.step_m, band=spec.settling_band
        )
        rad = implemented_loop_radius(grid, ctl, implementation_dt) if implementation_dt is not None else None
        chk = check_specs(an, spec, rad)
        wi, why = worst_model(an, chk)
        score = float(np.max(chk.score))
        history.append(
            IterationRecord(it, blocks[-1], free.decode(x), ctl, sol, bank, an, chk.n_pass, score, wi, why, nfev)
        )
        if progress:
            progress(
                p0 + it * span,
                f"{name} iteration {it}: {chk.n_pass}/{len(grid)} models meet the specs, "
                f"{int((~an.stable).sum())} unstable",
            )
        if chk.n_pass == len(grid):
            report = f"{name}: all {len(grid)} models meet the specs after {it} iteration(s), order {ctl.order}"
            break
        if it == cspec.max_iterations:
            report = (
                f"{name}: specs NOT met on {len(grid) - chk.n_pass}/{len(grid)} models after the budget of "
                f"{it} iteration(s); worst: {grid[wi].label()} ({why})"
            )
            break
        template = cspec.blocks[min(it, len(cspec.blocks) - 1)]
        if ctl.order + template.n_constraints > cspec.max_order:
            report = (
                f"{name}: specs NOT met on {len(grid) - chk.n_pass}/{len(grid)} models; another "
                f"robustification would raise the order to {ctl.order + template.n_constraints} "
                f"> max_order {cspec.max_order}; worst: {grid[wi].label()} ({why})"
            )
            break
        if template.model == "worst":
            target, ti, reason = grid[wi], wi, f"worst case after iteration {it}: {why}"
        elif template.model == "nominal":
            target, ti, reason = nominal, nominal_index, "nominal model (spec)"
        else:
            if resolve is None:
                raise SpecError("an explicit block model needs a resolver")
            target = resolve(template.model)
            ti, reason = target.index, f"model given by the spec: {target.label()}"
        blocks.append(instantiate(template, target, ti, False, reason))
        prev_free, prev_x = free, x
    last = history[-1]
    return ControllerResult(
        name,
        last.controller,
        last.solution,
        last.bank,
        blocks,
        last.poles,
        last.analysis,
        history,
        last.n_pass == len(grid),
        report,
    )
