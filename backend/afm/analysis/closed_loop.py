"""Batched closed loops: one controller on every model of a set at once."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from afm.model.controller import Controller
from afm.model.plant import ModelSet
from afm_shared.closed_loop import closed_loop_stack


@dataclass(frozen=True)
class ClosedLoopStack:
    """Closed loops from r to y and u for g models, state ``[x; xc]``.

    ``A`` (g, N, N), ``B`` (g, N), ``Cy`` (g, N), ``Cu`` (g, N), ``Du`` (g,):
    ``y = Cy s``, ``u = Cu s + Du r``.
    """

    A: np.ndarray
    B: np.ndarray
    Cy: np.ndarray
    Cu: np.ndarray
    Du: np.ndarray

    #: the arrays, a row per loop
    FIELDS = ("A", "B", "Cy", "Cu", "Du")

    @property
    def n_models(self) -> int:
        return self.A.shape[0]

    def subset(self, rows) -> ClosedLoopStack:
        """The closed loops of the models ``rows`` (indices or a mask), in that order."""
        return ClosedLoopStack(self.A[rows], self.B[rows], self.Cy[rows], self.Cu[rows], self.Du[rows])


def stack_closed_loops(models: ModelSet, ctl: Controller) -> ClosedLoopStack:
    """``A_cl = [[A + B Dcy C, B Cc], [Bcy C, Ac]]`` for every model (the product's one builder,
    :func:`afm_shared.closed_loop.closed_loop_stack`)."""
    return ClosedLoopStack(
        *closed_loop_stack(
            models.A, models.B[:, :, 0], models.C[:, 0, :], ctl.Ac, ctl.Bcy[:, 0], ctl.Bcr[:, 0], ctl.Cc[0],
            ctl.Dcy[0, 0], ctl.Dcr[0, 0],
        )
    )  # fmt: skip


def max_real_poles(stack: ClosedLoopStack) -> np.ndarray:
    """Largest real part of the closed-loop poles of each model (rad/s)."""
    return np.linalg.eigvals(stack.A).real.max(axis=1)
