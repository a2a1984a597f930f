"""A design on the measured stage: the designed loop closed on each dynamics record's own frequency response.

The identified model is what the synthesis saw; the records are what the
stage did. Closing the designed loop on the measured response instead of
the model shows whether the model's errors (a mode it placed wrong, one
beyond its band, a delay) cost the loop its robustness. With the
controller's feedback path ``Kyu(s) = Cc (sI - Ac)^-1 Bcy + Dcy`` (the
positive-feedback convention of :mod:`afm.analysis.margins`) the loop is
``L = -Kyu G``; its smallest distance from -1 over the measured band (the
modulus margin, ``1 / max |S|``) is compared with the same distance on the
fitted model at the same frequencies. Only the measured band is seen:
a margin outside it is the model's word alone.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from afm.identification.dynamics import fit_dynamics
from afm.identification.records import IdentificationError, Record
from afm.model.controller import Controller

#: a measured distance from -1 below this fraction of the model's: the model overstates the loop's robustness
OVERSTATED = 0.8


@dataclass(frozen=True)
class LoopOnRecord:
    """One controller closed on one record's measured response, beside the fitted model's."""

    record: str
    stage: str
    controller: str
    band_hz: tuple[float, float]
    measured_distance: float  # min |1 + L| over the coherent bins
    measured_at_hz: float
    model_distance: float  # the same on the fitted model, at the same bins
    model_at_hz: float

    @property
    def overstated(self) -> bool:
        """The measured loop comes nearer -1 than the model says (by more than :data:`OVERSTATED`)."""
        return self.measured_distance < OVERSTATED * self.model_distance

    def line(self) -> str:
        flag = "  WARNING: the model overstates the margin" if self.overstated else ""
        return (
            f"{self.controller} on {self.stage} ({Path(self.record).name}, "
            f"{self.band_hz[0]:.0f}-{self.band_hz[1]:.0f} Hz): "
            f"distance from -1 {self.measured_distance:.3f} at {self.measured_at_hz:.0f} Hz measured, "
            f"{self.model_distance:.3f} at {self.model_at_hz:.0f} Hz on the model{flag}"
        )


def feedback_response(ctl: Controller, frequency_hz: np.ndarray) -> np.ndarray:
    """``Kyu(j w)`` of a controller at the given frequencies (complex, one value each).

    Not at the controller's poles: c2's integrator makes 0 Hz one.

    Examples
    --------
    >>> from afm.design import load_design
    >>> from afm.design.document import controller_from_doc
    >>> k = feedback_response(controller_from_doc(load_design().c2), np.array([100.0, 1000.0]))
    >>> k.shape, bool(np.isfinite(k).all())
    ((2,), True)
    """
    s = 2j * np.pi * np.asarray(frequency_hz, float)
    n = ctl.order
    resolvent = s[:, None, None] * np.eye(n) - ctl.Ac  # (f, n, n)
    x = np.linalg.solve(resolvent, np.broadcast_to(ctl.Bcy[:, :1], (s.size, n, 1)))
    return (ctl.Cc[0] @ x)[:, 0] + ctl.Dcy[0, 0]


def _nearest(loop: np.ndarray, f: np.ndarray) -> tuple[float, float]:
    d = np.abs(1.0 + loop)
    i = int(np.argmin(d))
    return float(d[i]), float(f[i])


def validate_on_records(controllers: dict[str, Controller], records: list[Record]) -> list[LoopOnRecord]:
    """Close each controller on each dynamics record's measured response and on its fitted model.

    Parameters
    ----------
    controllers : dict
        e.g. ``{"c1": ..., "c2": ...}`` from a design document
        (:func:`afm.design.document.controller_from_doc`).
    records : list of Record
        Identification records; the hysteresis ones are skipped (they carry
        no small-signal response).

    Returns
    -------
    list of LoopOnRecord
        One per record and controller, records in the given order.

    Raises
    ------
    IdentificationError
        No dynamics record among them, or one whose response cannot be
        estimated or fitted (the message names it and why).
    """
    dynamics = [r for r in records if r.experiment == "dynamics"]
    if not dynamics:
        raise IdentificationError("no dynamics record: the loop can only be closed on a small-signal response")
    out = []
    for rec in dynamics:
        fit = fit_dynamics(rec)
        f = fit.response.frequency_hz
        for name, ctl in controllers.items():
            k = feedback_response(ctl, f)
            measured = _nearest(-k * fit.response.response_m_per_v, f)
            model = _nearest(-k * fit.fitted_m_per_v, f)
            out.append(LoopOnRecord(rec.path, fit.stage, name, fit.response.band_hz, *measured, *model))
    return out
