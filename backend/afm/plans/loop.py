"""The seam under the supervisor: what a plan needs from a loop, and the words the loop answers in.

A plan (:mod:`afm.plans.plan`) is executed by the
:class:`~afm.plans.supervisor.Supervisor` on anything that behaves as a
:class:`Loop`: it switches controllers, sets references and exit
conditions, advances by samples and reports how the block ended, retracts,
steps the coarse stage, and offers its readings. The simulated AFM
(:class:`afm.simulation.engine.Simulator`) is one; the emulator behind the
wire runs the same simulator. The supervisor imports only this module for
it, as bluesky's plans know only ``Movable`` and ``Readable``.

The loop's vocabulary is defined here for the supervisor: the statuses of a
block (``RAN``, ``EXITED``, ``CRASHED``, ``SENSOR_FAULT``, ``SENSOR_OK``), the
columns of its records (``C_Z``, ``C_DF``, ``C_REF``, ``N_COLS``), an exit
condition (:class:`Exit`) and the divergence it may raise.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Protocol

import numpy as np

from afm.model.controller import Controller
from afm.simulation.engine import Exit, Record, SensorFault, SimulationDiverged
from afm.simulation.guard import CrashGuard
from afm.simulation.kernel import C_DF, C_REF, C_Z, CRASHED, EXITED, N_COLS, RAN, SENSOR_FAULT, SENSOR_OK
from afm.simulation.probe import ProbeParams
from afm_shared.schemas import DesignDocument

__all__ = [
    "CRASHED",
    "C_DF",
    "C_REF",
    "C_Z",
    "EXITED",
    "N_COLS",
    "RAN",
    "SENSOR_FAULT",
    "SENSOR_OK",
    "Exit",
    "Loop",
    "SimulationDiverged",
]


class Loop(Protocol):
    """What the supervisor drives: one Z loop with controllers 1 and 2, force control and the safety rules.

    Readings are SI (m, Hz, V, s); ``switches`` lists every controller switch
    so far (``time_s``, ``from``, ``to``, ``jump_v``).
    """

    design: DesignDocument
    controllers: Mapping[str, Controller]  # the ones it runs ("c1", "c2"): the design's, or changed by hand
    probe: ProbeParams
    guard: CrashGuard
    dt: float
    u_min: float
    fine_travel: float
    switches: list[dict]
    coarse_refusal: str | None

    @property
    def time_s(self) -> float: ...
    @property
    def z_m(self) -> float: ...
    @property
    def delta_f_hz(self) -> float: ...
    @property
    def u_v(self) -> float: ...
    @property
    def gap_m(self) -> float:
        """The true tip-sample gap: only a simulated loop knows it (events carry it as ``sim_gap_m``)."""
        ...

    @property
    def min_gap_m(self) -> float: ...
    @property
    def setpoint_hz(self) -> float: ...
    @property
    def force_on(self) -> bool: ...
    @property
    def withdrawing(self) -> bool: ...
    @property
    def sensor_fault(self) -> SensorFault | None: ...

    def switch_to(self, name: str) -> float: ...
    def set_reference(self, kind: str, **p: float) -> None: ...
    def set_exits(self, exits: list[Exit]) -> None: ...
    def set_excitation(self, waveform_v: np.ndarray | None) -> None: ...
    def set_force_control(self, on: bool, setpoint_hz: float | None = None) -> None: ...
    def set_pid(self, kp: float, ki: float, slope_hz_per_m: float | None = None) -> None: ...
    def bumpless_force_entry(self) -> None: ...
    def set_phase_code(self, code: int, recording: bool = False) -> None: ...
    def zero_delta_f(self) -> None: ...
    def coarse_step(self, direction: int = +1) -> bool: ...
    def advance(self, n: int) -> tuple[int, int, Record]:
        """Run up to ``n`` samples: (status, samples done, the block's record); stops at an exit or a trip."""
        ...

    def retract(self) -> None: ...
    def trip_report(self) -> tuple[str, str]: ...
    def clear_retract(self) -> None: ...
    def hold_retracted(self) -> float: ...
    def rearm(self) -> bool: ...
