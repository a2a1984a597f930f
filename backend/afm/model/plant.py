"""State-space models of the uncertain actuator G(Delta) (paper eq. 2-3).

Realisation (n = 2 * modes + 1 states, input U in volts, output z in metres)::

    mode i:  q_i' = w_i^2 v_i            (w_i = 2 pi f1 r_i)
             v_i' = -q_i - 2 zeta_i w_i v_i + a_i K U
    Pade:    p'   = -(2/Tr) p + sum_i q_i
    output:  z    = (4/Tr) p - sum_i q_i

Each mode contributes ``a_i K w_i^2 / (s^2 + 2 zeta_i w_i s + w_i^2)`` and the
last state realises ``(1 - Tr s/2) / (1 + Tr s/2)``. The scaling of ``v_i``
is chosen so that the uncertainties enter exactly where the paper says:
Delta(1) (fundamental f1) only in A, Delta(2) (static gain K) only in B,
Delta(3) (delay Tr) only in A and C. The static gain is ``K`` for every f1.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np

from afm.model.actuator import ActuatorFile

if TYPE_CHECKING:  # python-control is imported where its objects are made: with it come scipy.signal and
    import control  # matplotlib (1.5 s), which a process that only simulates or serves never needs


@dataclass(frozen=True)
class PlantModel:
    """One LTI model G(Delta_i): ``x' = A x + B u``, ``y = C x`` (SI units)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    fundamental_hz: float
    static_gain_m_per_v: float
    delay_s: float
    actuator: int | None = None
    index: int | None = None

    @property
    def n_states(self) -> int:
        return self.A.shape[0]

    def ss(self) -> control.StateSpace:
        """The model as a python-control state-space system (input V, output m)."""
        import control

        return control.ss(self.A, self.B, self.C, np.zeros((1, 1)))

    def label(self) -> str:
        act = f"actuator {self.actuator}" if self.actuator is not None else f"{self.fundamental_hz:.0f} Hz"
        return f"{act}, {self.static_gain_m_per_v * 1e9:.1f} nm/V, {self.delay_s * 1e3:.2f} ms"

    def poles(self) -> np.ndarray:
        return self._poles

    @cached_property
    def _poles(self) -> np.ndarray:
        # the searches ask for them thousands of times (observer poles must avoid them)
        return np.linalg.eigvals(self.A)


def actuator_model(
    params: ActuatorFile,
    fundamental_hz: float,
    static_gain_m_per_v: float,
    delay_s: float,
    *,
    actuator: int | None = None,
    index: int | None = None,
) -> PlantModel:
    """Build one model of the family G(Delta) from an actuator file.

    Parameters
    ----------
    params : ActuatorFile
        Modal shape (frequency ratios, damping, participation).
    fundamental_hz : float
        Fundamental resonance f1 (uncertainty Delta(1)), Hz.
    static_gain_m_per_v : float
        Static gain K (Delta(2)), m/V.
    delay_s : float
        Measurement delay Tr (Delta(3)), s; first-order Pade (eq. 3).

    Returns
    -------
    PlantModel

    Examples
    --------
    >>> from afm.model import load_actuator, actuator_model
    >>> m = actuator_model(load_actuator(), 5950.0, 12.4e-9, 0.25e-3)
    >>> m.A.shape
    (7, 7)
    >>> round(float(-(m.C @ np.linalg.solve(m.A, m.B))[0, 0]) * 1e9, 6)
    12.4
    """
    for name, v in (
        ("fundamental_hz", fundamental_hz),
        ("static_gain_m_per_v", static_gain_m_per_v),
        ("delay_s", delay_s),
    ):
        if not np.isfinite(v) or v <= 0:
            raise ValueError(f"{name} must be finite and positive, got {v}")
    modes = params.modes
    n = 2 * len(modes) + 1
    A = np.zeros((n, n))
    B = np.zeros((n, 1))
    C = np.zeros((1, n))
    p = n - 1
    for i, m in enumerate(modes):
        w = 2.0 * np.pi * fundamental_hz * m.frequency_ratio
        q, v = 2 * i, 2 * i + 1
        A[q, v] = w * w
        A[v, q] = -1.0
        A[v, v] = -2.0 * m.damping_ratio * w
        B[v, 0] = m.participation * static_gain_m_per_v
        A[p, q] = 1.0
        C[0, q] = -1.0
    A[p, p] = -2.0 / delay_s
    C[0, p] = 4.0 / delay_s
    return PlantModel(A, B, C, float(fundamental_hz), float(static_gain_m_per_v), float(delay_s), actuator, index)


@dataclass(frozen=True)
class ModelSet:
    """A family of models with stacked matrices for batched analysis.

    ``A`` is (g, n, n), ``B`` (g, n, 1), ``C`` (g, 1, n); ``models[i]`` is the
    i-th :class:`PlantModel`.
    """

    models: tuple[PlantModel, ...]
    A: np.ndarray = field(repr=False)
    B: np.ndarray = field(repr=False)
    C: np.ndarray = field(repr=False)

    @classmethod
    def of(cls, models: list[PlantModel] | tuple[PlantModel, ...]) -> ModelSet:
        if not models:
            raise ValueError("a model set needs at least one model")
        ms = tuple(models)
        return cls(
            ms,
            np.stack([m.A for m in ms]),
            np.stack([m.B for m in ms]),
            np.stack([m.C for m in ms]),
        )

    def __len__(self) -> int:
        return len(self.models)

    def __getitem__(self, i: int) -> PlantModel:
        return self.models[i]

    def __iter__(self):
        return iter(self.models)

    def subset(self, indices) -> ModelSet:
        return ModelSet.of([self.models[i] for i in indices])

    @property
    def fundamental_hz(self) -> np.ndarray:
        return np.array([m.fundamental_hz for m in self.models])

    @property
    def static_gain_m_per_v(self) -> np.ndarray:
        return np.array([m.static_gain_m_per_v for m in self.models])

    @property
    def delay_s(self) -> np.ndarray:
        return np.array([m.delay_s for m in self.models])


def modal_part(model: PlantModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The mechanical part of a model, without the Pade state of the delay.

    In the realisation of :func:`actuator_model` the last state is the Pade
    state and its row of A sums the modal displacements, so the actuator's
    true displacement is ``z = C_m x_m`` with ``C_m = A[-1, :-1]``. The
    simulator uses this with a true (not Pade) measurement delay.

    Returns
    -------
    A_m : (n-1, n-1), B_m : (n-1, 1), C_m : (1, n-1)
    """
    n = model.n_states - 1
    return model.A[:n, :n], model.B[:n], model.A[n:, :n]
