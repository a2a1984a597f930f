"""Hybrid closed-loop simulation of the AFM (paper Sections VI-VII).

The compiled hybrid loop (:class:`Simulator`, its records and exits), the
probe's physics (:class:`ProbeParams`, the Delta-f curve), the PLL and the
crash guard, and the simulation settings (:class:`SimConfig`). The names
below are imported on first use: ``import afm.simulation.config`` does not
compile the loop.

Examples
--------
The shipped probe's frequency shift 100 nm from the sample, where the landings detect the force:

>>> import afm.simulation as simulation
>>> round(float(simulation.delta_f_of_gap(100e-9, simulation.load_probe())), 2)
-0.11
"""

from __future__ import annotations

from afm.exports import lazy_exports

#: each exported name and the module that defines it
_EXPORTS = {
    "SimConfig": "config",
    "load_sim_config": "config",
    "parse_sim_config": "config",
    "Exit": "engine",
    "Record": "engine",
    "SensorFault": "engine",
    "SimulationDiverged": "engine",
    "Simulator": "engine",
    "CrashGuard": "guard",
    "PllModel": "pll",
    "pll_discrete": "pll",
    "ProbeParams": "probe",
    "delta_f_of_gap": "probe",
    "load_probe": "probe",
    "parse_probe": "probe",
    "tip_force": "probe",
}

__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
