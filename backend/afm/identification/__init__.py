"""Identification of the Z actuator from measurement records: its modes, delay and static-gain range.

A lab with its own stage measures it (``afm-record-csv/1``: time, voltage,
position), and :func:`identify` makes the ``afm-actuator/1`` model the
robust synthesis designs on: the uncertainty box of the paper's G(Delta)
with the evidence (fits, intervals, residuals). ``afm identify --from
records/*.csv`` is the command; ``docs/identification.md`` the method and
its limits.
"""

from afm.identification.actuator import Identification, identify
from afm.identification.dynamics import DynamicsFit, fit_dynamics, frequency_response
from afm.identification.hysteresis import HysteresisFit, fit_hysteresis
from afm.identification.records import RECORD_FORMAT, IdentificationError, Record, read_record, read_records

__all__ = [
    "RECORD_FORMAT",
    "DynamicsFit",
    "HysteresisFit",
    "Identification",
    "IdentificationError",
    "Record",
    "fit_dynamics",
    "fit_hysteresis",
    "frequency_response",
    "identify",
    "read_record",
    "read_records",
]
