"""The closed loop of one controller with each model of a set: the one builder of the backend and the UI.

The product's controller convention (``docs/esa-notes.md`` section
1, positive feedback): ``xc' = Ac xc + Bcy y + Bcr r``, ``u = Cc xc + Dcy y +
Dcr r``, on single-input single-output models ``x' = A x + b u``, ``y = c x``.
The analysis (exact steps, margins), the synthesis and the UI's step plots
all close the loop here. numpy only: the UI does not depend on scipy.
"""

from __future__ import annotations

import numpy as np


def closed_loop_stack(
    A: np.ndarray,
    b: np.ndarray,
    c: np.ndarray,
    Ac: np.ndarray,
    Bcy: np.ndarray,
    Bcr: np.ndarray,
    Cc: np.ndarray,
    dcy: float,
    dcr: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The closed loops from r to y and u of g models, state ``[x; xc]``.

    ``A_cl = [[A + b Dcy c, b Cc], [Bcy c, Ac]]``, ``B_cl = [b Dcr; Bcr]``,
    ``y = [c, 0] s``, ``u = [Dcy c, Cc] s + Dcr r``.

    Parameters
    ----------
    A : (g, n, n) array
    b, c : (g, n) arrays
        The models' input and output vectors.
    Ac : (nc, nc) array
    Bcy, Bcr, Cc : (nc,) arrays
        The controller's measurement and reference inputs, its output row.
    dcy, dcr : float
        Its feedthrough from y and from r.

    Returns
    -------
    A_cl : (g, N, N) array
    B_cl, C_y, C_u : (g, N) arrays
    D_u : (g,) array
        ``N = n + nc``.

    Raises
    ------
    ValueError
        Shapes that do not fit together (each named).

    Examples
    --------
    A first-order plant ``x' = -x + u`` under ``u = -2 y + xc``, ``xc' = r - y``:

    >>> A, b, c = np.array([[[-1.0]]]), np.array([[1.0]]), np.array([[1.0]])
    >>> Acl, Bcl, Cy, Cu, Du = closed_loop_stack(A, b, c, np.zeros((1, 1)), np.array([-1.0]),
    ...                                          np.array([1.0]), np.array([1.0]), -2.0, 0.0)
    >>> Acl[0].tolist(), Bcl[0].tolist(), Cu[0].tolist()
    ([[-3.0, 1.0], [-1.0, 0.0]], [0.0, 1.0], [-2.0, 1.0])
    >>> closed_loop_stack(A, b, c, np.zeros((2, 2)), np.ones(1), np.ones(2), np.ones(2), 0.0, 0.0)
    Traceback (most recent call last):
    ...
    ValueError: Bcy must have shape (2,) for a controller of order 2, got (1,)
    """
    A, b, c = np.asarray(A, float), np.asarray(b, float), np.asarray(c, float)
    if A.ndim != 3 or A.shape[1] != A.shape[2]:
        raise ValueError(f"A must be a stack of square matrices (g, n, n), got {A.shape}")
    g, n, _ = A.shape
    for name, v in (("b", b), ("c", c)):
        if v.shape != (g, n):
            raise ValueError(f"{name} must have shape {(g, n)} for {g} models of order {n}, got {v.shape}")
    Ac = np.asarray(Ac, float)
    if Ac.ndim != 2 or Ac.shape[0] != Ac.shape[1]:
        raise ValueError(f"Ac must be square, got {Ac.shape}")
    nc = Ac.shape[0]
    Bcy, Bcr, Cc = (np.asarray(v, float) for v in (Bcy, Bcr, Cc))
    for name, v in (("Bcy", Bcy), ("Bcr", Bcr), ("Cc", Cc)):
        if v.shape != (nc,):
            raise ValueError(f"{name} must have shape {(nc,)} for a controller of order {nc}, got {v.shape}")
    N = n + nc
    Acl = np.empty((g, N, N))
    Acl[:, :n, :n] = A + dcy * b[:, :, None] * c[:, None, :]
    Acl[:, :n, n:] = b[:, :, None] * Cc[None, None, :]
    Acl[:, n:, :n] = Bcy[None, :, None] * c[:, None, :]
    Acl[:, n:, n:] = Ac
    Bcl = np.empty((g, N))
    Bcl[:, :n] = b * dcr
    Bcl[:, n:] = Bcr
    Cy = np.zeros((g, N))
    Cy[:, :n] = c
    Cu = np.empty((g, N))
    Cu[:, :n] = dcy * c
    Cu[:, n:] = Cc
    return Acl, Bcl, Cy, Cu, np.full(g, float(dcr))
