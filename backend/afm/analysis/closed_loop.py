"""Batched closed loops: one controller on every model of a set at once."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from afm.model.controller import Controller
from afm.model.plant import ModelSet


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

    @property
    def n_models(self) -> int:
        return self.A.shape[0]


def stack_closed_loops(models: ModelSet, ctl: Controller) -> ClosedLoopStack:
    """``A_cl = [[A + B Dcy C, B Cc], [Bcy C, Ac]]`` for every model."""
    A, B, C = models.A, models.B, models.C
    g, n, _ = A.shape
    nc = ctl.order
    N = n + nc
    b = B[:, :, 0]  # (g, n)
    c = C[:, 0, :]  # (g, n)
    Acl = np.empty((g, N, N))
    Acl[:, :n, :n] = A + ctl.Dcy[0, 0] * b[:, :, None] * c[:, None, :]
    Acl[:, :n, n:] = b[:, :, None] * ctl.Cc[0][None, None, :]
    Acl[:, n:, :n] = ctl.Bcy[:, 0][None, :, None] * c[:, None, :]
    Acl[:, n:, n:] = ctl.Ac
    Bcl = np.empty((g, N))
    Bcl[:, :n] = b * ctl.Dcr[0, 0]
    Bcl[:, n:] = ctl.Bcr[:, 0]
    Cy = np.zeros((g, N))
    Cy[:, :n] = c
    Cu = np.empty((g, N))
    Cu[:, :n] = ctl.Dcy[0, 0] * c
    Cu[:, n:] = ctl.Cc[0]
    return ClosedLoopStack(Acl, Bcl, Cy, Cu, np.full(g, ctl.Dcr[0, 0]))


def max_real_poles(stack: ClosedLoopStack) -> np.ndarray:
    """Largest real part of the closed-loop poles of each model (rad/s)."""
    return np.linalg.eigvals(stack.A).real.max(axis=1)
