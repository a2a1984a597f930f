"""H-infinity mixed-sensitivity baseline (paper Section VIII's comparison).

Designed on the nominal model with :func:`control.mixsyn` (SLICOT through
slycot), so the product can put its order and its robustness on the 90
models beside the multimodel controllers. The plant is scaled to
micrometres for the Riccati solvers (gains of 1e-8 m/V are badly scaled) and
the controller scaled back to SI. It acts on the error: ``u = K (r - y)``,
i.e. in the product's convention ``Bcy = -Bk``, ``Bcr = Bk``,
``Dcy = -Dk``, ``Dcr = Dk``.
"""

from __future__ import annotations

import warnings
from typing import TYPE_CHECKING

import numpy as np

from afm.errors import SynthesisError
from afm.model.controller import Controller
from afm.model.plant import PlantModel
from afm_shared.schemas import HinfSpec

if TYPE_CHECKING:  # python-control is imported where its objects are made: with it come scipy.signal and
    import control  # matplotlib (1.5 s), which a process that only simulates or serves never needs

_UM = 1e6  # metres -> micrometres


def hinf_weights(spec: HinfSpec) -> tuple[control.TransferFunction, ...]:
    """``W1`` on S, ``W2`` on KS, ``W3`` on T, in the micrometre scaling."""
    import control

    wb, M, A = spec.bandwidth_rad_s, spec.sensitivity_peak, spec.low_frequency_error
    w1 = control.tf([1.0 / M, wb], [1.0, wb * A])
    w2 = control.tf([_UM / spec.max_control_gain_v_per_m], [1.0])
    wt, e = spec.robustness_bandwidth_rad_s, spec.t_high_frequency_bound
    w3 = control.tf([1.0, wt / 2.0], [e, wt])
    return w1, w2, w3


def hinf_controller(nominal: PlantModel, spec: HinfSpec) -> tuple[Controller, float]:
    """Mixed-sensitivity controller for the nominal model.

    Returns
    -------
    controller : Controller
        Order = plant order + weight orders (9 with the defaults).
    gamma : float
        Achieved closed-loop H-infinity norm of the weighted problem.

    Raises
    ------
    SynthesisError
        When the Riccati solvers find no admissible controller for these weights.
    """
    # Same transfer function in micrometres per volt; the factor goes into B,
    # whose entries (~1e-8) are the badly scaled ones.
    import control

    G = control.ss(nominal.A, nominal.B * _UM, nominal.C, np.zeros((1, 1)))
    w1, w2, w3 = hinf_weights(spec)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            K, _, info = control.mixsyn(G, w1, w2, w3)
    except Exception as exc:  # slycot raises its own error types
        raise SynthesisError(f"H-infinity synthesis failed for these weights: {exc}") from None
    Bk = np.asarray(K.B) * _UM
    Dk = np.asarray(K.D) * _UM
    ctl = Controller(np.asarray(K.A), -Bk, Bk, np.asarray(K.C), -Dk, Dk, "hinf")
    return ctl, float(info[0])
