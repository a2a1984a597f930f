"""Rate-independent piezo hysteresis: a Prandtl-Ishlinskii model.

``z_static(U) = sum_i w_i F_{r_i}[U]`` with play operators
``F_r[U](k) = max(U - r, min(U + r, F_r[U](k-1)))`` and thresholds
``0 = r_0 < r_1 < ... < r_{m-1}``. Right after a reversal of the input only
the zero-threshold operator moves, so the local slope is ``w_0``; once the
input has travelled ``2 r_i`` the operator i joins. The weights are chosen so
that the local slopes span exactly the paper's static-gain uncertainty:
``w_0 = slope_min`` (12.4 nm/V) and ``sum w = slope_max`` (32.4 nm/V). This is
the multilinear picture of paper Section II-B-2 (hysteresis seen as a gain
uncertainty) made into a model: :func:`prandtl_ishlinskii`.

One plant per model
-------------------
The simulator gives each actuator model its own hysteresis,
:func:`hysteresis_for_gain`: the model keeps its static gain ``g`` and its
local slopes lie around it. The rule, with ``s`` = ``slope_spread`` (afm-sim/1,
default 0.4) and ``U = x_ref / g`` the voltage of the reference excursion
(``reference_excursion_m``, default the 1 um approach every protocol starts
with):

* the span of the local slopes is ``s g`` wide, ``[g - s g p, g + s g (1 - p)]``,
  where ``p = phi(U) / U`` is the fraction of the span the virgin curve has
  reached on average over ``0..U`` (``phi(U) = mean_i max(U - r_i, 0)`` over the
  operators with a threshold). Placed so, the average slope from rest to the
  reference excursion, ``z(U) / U``, is exactly ``g``: the voltage that holds
  1 um is the linear model's (the paper's gain identification is a large-signal
  one);
* the span is then clipped to the design box ``[gmin, gmax]`` (widened to
  contain ``g`` for a model beyond the box): a model of the box never shows a
  local slope the controllers were not designed for; a model beyond it keeps
  its own gain as the edge of its slopes. Where clipping acts (the box's edges)
  the average slope moves off ``g`` by at most ``s p (1 - p) g <= s g / 4``
  and the hysteresis is thinner: a model at the softest gain cannot have
  softer slopes and stay in the box.

Numbers for the paper's actuator (8 operators, thresholds 0..10 V, s = 0.4):
gain 22.4 nm/V -> slopes 14.6..23.6 nm/V; 12.4 (box minimum) -> 12.4..12.75
(average +2.7 %); 32.4 (box maximum) -> 21.8..32.4 (average -6 %). The
remanence after an excursion beyond ``2 r_max`` is ``sum_i w_i r_i``:
``(b - a) r_max n / (2 (n - 1))``, 5.7 V times the span (51 nm at 22.4 nm/V,
114 nm for the old box-wide span).

Remanence and a unipolar amplifier
----------------------------------
A play operator's output ``y`` can only decrease while ``y > u + r``, and then
becomes ``u + r``: with ``u >= 0`` no input brings it below ``min(y, r)``. The
remanent extension ``sum_i w_i min(y_i, r_i)`` left by an excursion therefore
stays, whatever a 0..100 V amplifier does (:func:`remanence_m` is the
displacement at the lower voltage limit from a given state). Removing it needs
a negative voltage (a bipolar drive; a decaying alternation down to
``-r_max`` zeroes every operator), as with real piezo stacks, whose remanent
strain after unipolar cycling is removed only by a reverse field.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np


@dataclass(frozen=True)
class Hysteresis:
    """Thresholds (V) and weights (m/V) of the play operators."""

    thresholds_v: np.ndarray
    weights_m_per_v: np.ndarray

    @property
    def slope_min(self) -> float:
        return float(self.weights_m_per_v[0])

    @property
    def slope_max(self) -> float:
        return float(self.weights_m_per_v.sum())


def prandtl_ishlinskii(slope_min: float, slope_max: float, n_operators: int, max_threshold_v: float) -> Hysteresis:
    """Play operators whose local slopes span ``[slope_min, slope_max]``.

    Parameters
    ----------
    slope_min, slope_max : float
        Local slope right after a reversal and after a long monotonic travel, m/V.
    n_operators : int
        Number of play operators (>= 2).
    max_threshold_v : float
        Largest threshold; the full slope is reached ``2 * max_threshold_v``
        volts after a reversal.

    Examples
    --------
    >>> h = prandtl_ishlinskii(12.4e-9, 32.4e-9, 8, 25.0)
    >>> round(h.slope_min * 1e9, 3), round(h.slope_max * 1e9, 3)
    (12.4, 32.4)
    """
    if not (0 < slope_min < slope_max) or n_operators < 2 or max_threshold_v <= 0:
        raise ValueError("need 0 < slope_min < slope_max, n_operators >= 2 and max_threshold_v > 0")
    r = np.linspace(0.0, max_threshold_v, n_operators)
    w = np.full(n_operators, (slope_max - slope_min) / (n_operators - 1))
    w[0] = slope_min
    return Hysteresis(r, w)


def _virgin_fraction(thresholds_v: np.ndarray, u_v: float) -> float:
    """``p = phi(U) / U``: how much of the span beyond ``w_0`` the virgin curve has reached on average over 0..U."""
    r = thresholds_v[1:]
    return float(np.maximum(u_v - r, 0.0).mean() / u_v)


def hysteresis_for_gain(
    static_gain_m_per_v: float,
    spread: float,
    box_min: float,
    box_max: float,
    n_operators: int,
    max_threshold_v: float,
    excursion_m: float = 1e-6,
) -> Hysteresis:
    """Play operators for one actuator model: its static gain kept, its local slopes around it.

    The rule is in the module docstring: a span ``spread * g`` wide placed so
    that the average slope over the reference excursion (``excursion_m`` from
    rest) is ``g``, clipped to the design box (or to the hull of the box and
    ``g`` for a model beyond it).

    Parameters
    ----------
    static_gain_m_per_v : float
        The model's static gain ``g``, m/V.
    spread : float
        Width of the span of local slopes as a fraction of ``g`` (> 0).
    box_min, box_max : float
        The design's static-gain range, m/V.
    n_operators, max_threshold_v
        As :func:`prandtl_ishlinskii`.
    excursion_m : float
        The reference excursion from rest, m.

    Examples
    --------
    >>> h = hysteresis_for_gain(22.4e-9, 0.4, 12.4e-9, 32.4e-9, 8, 10.0)
    >>> round(h.slope_min * 1e9, 2), round(h.slope_max * 1e9, 2)
    (14.59, 23.55)
    >>> round(virgin_secant(h, 1e-6 / 22.4e-9) * 1e9, 6)
    22.4
    """
    g = float(static_gain_m_per_v)
    if not (g > 0 and spread > 0 and 0 < box_min < box_max and excursion_m > 0):
        raise ValueError("need a positive gain, spread and excursion and 0 < box_min < box_max")
    r = np.linspace(0.0, max_threshold_v, n_operators)
    p = _virgin_fraction(r, excursion_m / g)
    width = spread * g
    lo, hi = min(box_min, g), max(box_max, g)
    a = min(max(g - width * p, lo), g)
    b = max(min(g + width * (1.0 - p), hi), g)
    if b <= a:  # no room at all (a degenerate box): a gain without hysteresis
        b = a * (1.0 + 1e-9)
    return prandtl_ishlinskii(a, b, n_operators, max_threshold_v)


def virgin_secant(h: Hysteresis, u_v: float) -> float:
    """Average slope ``z(U) / U`` from rest (every operator at 0) to ``U`` volts, m/V."""
    y = np.maximum(u_v - h.thresholds_v, 0.0)
    return float(h.weights_m_per_v @ y / u_v)


def remanence_m(h: Hysteresis, outputs: np.ndarray, u_min_v: float = 0.0) -> float:
    """Displacement (m) the hysteresis gives at ``u_min_v`` from the operator state ``outputs``.

    The lowest a drive limited to ``u >= u_min_v`` can bring the stage (the
    operators only lose what lies beyond ``u_min + r_i``); ``outputs`` is not
    changed.
    """
    y = np.clip(outputs, u_min_v - h.thresholds_v, u_min_v + h.thresholds_v)
    return float(h.weights_m_per_v @ y)


@numba.njit(cache=True, nogil=True, inline="always")
def play_update(u: float, thresholds, outputs) -> None:  # pragma: no cover - compiled
    """Advance every play operator to input ``u`` (in place)."""
    for i in range(thresholds.size):
        lo = u - thresholds[i]
        hi = u + thresholds[i]
        y = outputs[i]
        if y < lo:
            y = lo
        elif y > hi:
            y = hi
        outputs[i] = y


@numba.njit(cache=True, nogil=True, inline="always")
def hysteresis_output(u: float, thresholds, weights, outputs) -> float:  # pragma: no cover - compiled
    """Static displacement (m) for input ``u`` (V); updates the operator states."""
    play_update(u, thresholds, outputs)
    z = 0.0
    for i in range(thresholds.size):
        z += weights[i] * outputs[i]
    return z


def static_curve(h: Hysteresis, u: np.ndarray) -> np.ndarray:
    """Displacement along an input history (for tests and plots)."""
    out = np.zeros(h.thresholds_v.size)
    return np.array([hysteresis_output(float(x), h.thresholds_v, h.weights_m_per_v, out) for x in u])
