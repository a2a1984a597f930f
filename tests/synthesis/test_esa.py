"""Eigenstructure assignment: every assigned pole lands in the closed loop of its model."""

import numpy as np
import pytest

import afm.synthesis.esa as esa
from afm.errors import SpecError
from afm.model.controller import closed_loop
from afm.synthesis.esa import (
    DESIGN_ERRORS,
    Assignment,
    ObserverBank,
    constraint_vector,
    constraint_vectors,
    esa_controller,
    esa_design,
    esa_designs,
    modal_observer,
    solve_gains,
)


def _has_pole(model, ctl, p, rtol=1e-5):
    cl = np.linalg.eigvals(closed_loop(model, ctl).A)
    return np.min(np.abs(cl - p)) <= rtol * max(1.0, abs(p))


def test_modal_observer_rows_satisfy_equation_7(nominal):
    blk = modal_observer(nominal, [-700.0, complex(-3000, 4000)])
    assert blk.n_states == 3
    lhs = blk.U @ nominal.A + blk.T @ nominal.C
    assert np.allclose(lhs, blk.L @ blk.U, rtol=1e-9, atol=1e-9 * np.abs(lhs).max())
    assert np.allclose(blk.G, blk.U @ nominal.B)


def test_paper_first_synthesis_assigns_its_four_poles(nominal):
    poles = (-20.0, -300.0, -220.0, -5000.0)
    ctl, sol, bank = esa_controller([Assignment(nominal, poles)], [modal_observer(nominal, [-200.0, -700.0])])
    assert ctl.order == bank.n_states + 1 == 3
    assert sol.rank == 4 and sol.residual < 1e-9
    for p in poles:
        assert _has_pole(nominal, ctl, p)
    # the observer error is autonomous: observer poles are closed-loop poles of their model
    for p in (-200.0, -700.0):
        assert _has_pole(nominal, ctl, p)


def test_multimodel_constraints_hold_on_every_model_they_were_set_on(grid):
    nom, worst = grid[64], grid[89]
    ctl, _sol, _bank = esa_controller(
        [Assignment(nom, (-20.0, -300.0, -220.0, -5000.0)), Assignment(worst, (-30.0, -520.0))],
        [modal_observer(nom, [-200.0, -700.0]), modal_observer(worst, [-100.0, -250.0])],
    )
    assert ctl.order == 5
    for p in (-20.0, -300.0, -220.0, -5000.0, -200.0, -700.0):
        assert _has_pole(nom, ctl, p)
    for p in (-30.0, -520.0, -100.0, -250.0):
        assert _has_pole(worst, ctl, p)
    # and not, in general, on the other model: the constraints are model-specific
    assert not _has_pole(nom, ctl, -520.0, rtol=1e-3)


def test_complex_pairs_are_assigned_with_their_conjugates(nominal):
    pair = complex(-900.0, 600.0)
    ctl, sol, _ = esa_controller(
        [Assignment(nominal, (-800.0, pair, -4000.0))],
        [modal_observer(nominal, [complex(-2500.0, 1500.0)])],
    )
    assert sol.n_constraints == 4 and ctl.order == 3
    for p in (-800.0, pair, pair.conjugate(), -4000.0, complex(-2500.0, 1500.0), complex(-2500.0, -1500.0)):
        assert _has_pole(nominal, ctl, p)


def test_quasi_similar_constraints_are_dropped_and_reported(grid):
    a, b = grid[64], grid[64]
    bank = ObserverBank.of([modal_observer(a, [-200.0, -700.0])])
    sol = solve_gains([Assignment(a, (-20.0, -300.0, -220.0, -5000.0)), Assignment(b, (-300.0,))], bank)
    assert len(sol.dropped) == 1 and "-300" in sol.dropped[0]


def test_a_quasi_similar_pair_is_dropped_with_both_its_parts_named(grid):
    a = grid[64]
    pair = complex(-300.0, 100.0)
    bank = ObserverBank.of([modal_observer(a, [-200.0, -700.0, complex(-900.0, 300.0)])])
    sol = solve_gains([Assignment(a, (-20.0, pair, -5000.0)), Assignment(a, (pair, -220.0))], bank)
    label = f"-300+100j on {a.label()}"
    assert sol.dropped == (f"{label} (re)", f"{label} (im)") and sol.n_constraints == 7


@pytest.mark.parametrize("bad", [0.0, 15.0, complex(2.0, 3.0), float("nan"), float("inf")])
def test_poles_outside_the_open_left_half_plane_are_refused(nominal, bad):
    with pytest.raises(SpecError):
        esa_controller([Assignment(nominal, (-20.0, -300.0, bad))], [modal_observer(nominal, [-700.0])])
    with pytest.raises(SpecError):
        modal_observer(nominal, [bad])


def test_observer_pole_equal_to_a_plant_pole_is_refused(nominal):
    pade_pole = -2 / nominal.delay_s
    with pytest.raises(SpecError, match="equals a plant pole"):
        modal_observer(nominal, [pade_pole])


def test_the_columns_of_an_assignment_solved_together_are_those_solved_one_at_a_time(nominal):
    bank = ObserverBank.of([modal_observer(nominal, [-700.0, complex(-3000, 4000)])])
    poles = (-20.0, complex(-300, 200), -5000.0)
    together = constraint_vectors(nominal, poles, bank)
    for p, w in zip(poles, together, strict=True):
        assert np.array_equal(w, constraint_vector(nominal, p, bank))  # the same numbers, not merely close


def test_assigned_pole_equal_to_a_plant_pole_is_refused_naming_it(nominal):
    pade_pole = -2 / nominal.delay_s  # exactly a pole of the model: its shifted system is singular
    with pytest.raises(SpecError, match=r"assigned pole \(-8000\+0j\) equals a plant pole"):
        esa_controller([Assignment(nominal, (-20.0, pade_pole))], [modal_observer(nominal, [-700.0])])


def test_assigned_pole_equal_to_an_observer_pole_is_refused(nominal):
    with pytest.raises(SpecError, match="equals an observer pole"):
        esa_controller([Assignment(nominal, (-20.0, -700.0, -300.0))], [modal_observer(nominal, [-700.0])])


def test_repeated_observer_poles_are_refused(nominal):
    with pytest.raises(SpecError, match="repeated"):
        modal_observer(nominal, [-700.0, -700.0])


def test_more_constraints_than_gains_are_refused(grid):
    with pytest.raises(SpecError, match="independent assignment constraints but only"):
        esa_controller([Assignment(grid[64], (-20.0, -300.0, -220.0, -5000.0))], [modal_observer(grid[64], [-700.0])])


def test_a_controller_designed_from_its_observers_poles_is_the_one_made_from_their_blocks(grid):
    # every shifted system of both models solved in one stack: the same numbers as model by model
    nom, worst = grid[64], grid[89]
    assignments = [Assignment(nom, (-20.0, complex(-300.0, 200.0), -5000.0)), Assignment(worst, (-30.0, -520.0))]
    observers = [(nom, [-200.0, complex(-3000.0, 4000.0)]), (worst, [-100.0, -250.0])]
    ctl, sol, bank = esa_design(assignments, observers, "c", direct_feedthrough=False)
    ref, ref_sol, ref_bank = esa_controller(assignments, [modal_observer(m, p) for m, p in observers], "c", False)
    for name in ("Ac", "Bcy", "Bcr", "Cc", "Dcy", "Dcr"):
        assert getattr(ctl, name).tobytes() == getattr(ref, name).tobytes(), name
    assert sol.K.tobytes() == ref_sol.K.tobytes()
    assert (sol.cond_scaled, sol.residual, sol.rank) == (ref_sol.cond_scaled, ref_sol.residual, ref_sol.rank)
    assert bank.poles() == ref_bank.poles() and _has_pole(worst, ctl, -520.0)


def test_a_design_from_poles_refuses_what_the_step_by_step_design_refuses(nominal):
    pade_pole = -2 / nominal.delay_s
    with pytest.raises(SpecError, match=r"assigned pole \(-8000\+0j\) equals a plant pole"):
        esa_design([Assignment(nominal, (-20.0, pade_pole))], [(nominal, [-700.0])])
    with pytest.raises(SpecError, match="equals a plant pole of"):
        esa_design([Assignment(nominal, (-20.0, -300.0))], [(nominal, [pade_pole])])
    with pytest.raises(SpecError, match="equals an observer pole"):
        esa_design([Assignment(nominal, (-20.0, -700.0, -300.0))], [(nominal, [-700.0])])


def _designed_alone(candidate, direct_feedthrough):
    """The candidate designed step by step: its observer blocks one by one, then its gains (esa_controller)."""
    assignments, observers = candidate
    try:
        return esa_controller(assignments, [modal_observer(m, p) for m, p in observers], "c", direct_feedthrough)
    except DESIGN_ERRORS as exc:
        return exc


def _same_design(a, b):
    if isinstance(a, Exception) or isinstance(b, Exception):
        return type(a) is type(b) and str(a) == str(b)
    (ctl, sol, bank), (ref, ref_sol, ref_bank) = a, b
    arrays = [(getattr(ctl, n), getattr(ref, n)) for n in ("Ac", "Bcy", "Bcr", "Cc", "Dcy", "Dcr", "Bcu")]
    arrays += [(sol.K, ref_sol.K), (bank.Lo, ref_bank.Lo), (bank.To, ref_bank.To), (bank.G, ref_bank.G)]
    arrays += [(getattr(x, n), getattr(y, n)) for x, y in zip(bank.blocks, ref_bank.blocks) for n in "ULTG"]
    return (
        all(x.shape == y.shape and x.tobytes() == y.tobytes() for x, y in arrays)
        and len(bank.blocks) == len(ref_bank.blocks)
        and [(b.poles, b.model_index) for b in bank.blocks] == [(b.poles, b.model_index) for b in ref_bank.blocks]
        and (sol.n_constraints, sol.rank, sol.dropped, sol.n_gains) == (ref_sol.n_constraints, ref_sol.rank,
                                                                          ref_sol.dropped, ref_sol.n_gains)
        and np.float64(sol.cond_scaled).tobytes() == np.float64(ref_sol.cond_scaled).tobytes()
        and np.float64(sol.residual).tobytes() == np.float64(ref_sol.residual).tobytes()
    )  # fmt: skip


@pytest.mark.parametrize("direct_feedthrough", [True, False])
def test_candidates_designed_together_are_those_designed_alone_to_the_last_bit(grid, direct_feedthrough, monkeypatch):
    nom, worst = grid[64], grid[89]
    pade_pole = -2 / nom.delay_s
    rng = np.random.default_rng(7)

    def candidate(pair=True):
        obs = [-(10 ** rng.uniform(2, 3.5)), complex(-(10 ** rng.uniform(2.5, 3.5)), 10 ** rng.uniform(2, 3.5))]
        assigned = (-20.0, complex(-(10 ** rng.uniform(2, 3)), 10 ** rng.uniform(1.5, 2.5)), -5000.0) if pair else (
            -20.0, -(10 ** rng.uniform(2, 3)), -5000.0)  # fmt: skip
        # as many constraints as gains (5 observer states, the integrator and Ky): solved, not least-squared
        columns = len(assigned) + sum(complex(p).imag != 0 for p in assigned)
        worst_poles = tuple(-(10 ** rng.uniform(1, 3)) for _ in range((7 if direct_feedthrough else 6) - columns))
        return ([Assignment(nom, assigned), Assignment(worst, worst_poles)],
                [(nom, obs), (worst, [-(10 ** rng.uniform(1.5, 2.5)), -250.0])])  # fmt: skip

    candidates = [candidate(pair=k % 3 != 0) for k in range(24)]  # two structures, mixed
    # and those each take a path of their own: refused poles, a singular system, a constraint dropped
    candidates += [
        ([Assignment(nom, (-20.0, -300.0, 15.0))], [(nom, [-700.0, -900.0])]),  # right half plane
        ([Assignment(nom, (-20.0, -300.0))], [(nom, [-700.0, -700.0])]),  # a repeated observer pole
        ([Assignment(nom, (-20.0, pade_pole, -300.0))], [(nom, [-700.0, -900.0])]),  # a plant pole
        ([Assignment(nom, (-20.0, -700.0, -300.0))], [(nom, [-700.0, -900.0])]),  # an observer pole
        ([Assignment(nom, (-20.0, -300.0, -220.0, -5000.0))], [(nom, [-700.0])]),  # more constraints than gains
        ([Assignment(nom, (-20.0, -300.0, -220.0)), Assignment(nom, (-300.0,))], [(nom, [-200.0, -700.0])]),
    ]
    candidates.insert(5, candidates.pop())  # each result in its candidate's place
    by_itself = []
    monkeypatch.setattr(esa, "esa_controller", lambda *args: by_itself.append(args) or esa_controller(*args))
    together = esa_designs(candidates, "c", direct_feedthrough)
    monkeypatch.undo()
    alone = [_designed_alone(c, direct_feedthrough) for c in candidates]
    # the 24 of the two structures designed together, the 6 others step by step, where the error met first is
    # named (the repeated observer pole by modal_observer, before esa_controller)
    assert len(by_itself) == 5
    assert all(_same_design(a, b) for a, b in zip(together, alone, strict=True))
    assert sum(isinstance(a, Exception) for a in alone) == 5 and alone[5][1].dropped  # each path was taken
