"""Controller synthesis (paper Sections IV-VII).

Multimodel eigenstructure assignment with modal observers
(:func:`esa_controller`), the iterative worst-case robustification of paper
Fig. 8 (:func:`synthesize_controller`), the bumpless-switch compensators
(:func:`design_compensator`), the force PID tuned from a measured curve
(:func:`tune_force_pid`) and the H-infinity baseline
(:func:`hinf_controller`). Each returns the product's
:class:`afm.model.Controller` (with what the synthesis found); the names
are imported on first use.

Examples
--------
>>> import afm.synthesis as synthesis
>>> sorted(synthesis.__all__)[:3]
['Assignment', 'Compensator', 'ControllerResult']
"""

from __future__ import annotations

from afm.exports import lazy_exports

#: each exported name and the module that defines it
_EXPORTS = {
    "Compensator": "compensator",
    "design_compensator": "compensator",
    "Assignment": "esa",
    "ObserverBlock": "esa",
    "esa_controller": "esa",
    "esa_design": "esa",
    "esa_designs": "esa",
    "modal_observer": "esa",
    "solve_gains": "esa",
    "hinf_controller": "hinf",
    "ForcePID": "pid",
    "tune_force_pid": "pid",
    "ControllerResult": "robustify",
    "synthesize_controller": "robustify",
}

__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
