"""The approach/retract CSV (format ``afm-sweep-csv/1``): one writer and one reader for every side.

The service streams it (``GET /api/sweeps/{id}.csv``), ``afm sweep`` writes
it, the UI reads it back to draw a recorded curve, and an operator's own
script may read it too: all of them through this module, so that the format
is defined once. A file holds ``# key: value`` metadata lines, then the
header :data:`SWEEP_CSV_COLUMNS` and one row per sample, in SI units; the
``branch`` column names the branch (``approach``: reference rising, toward
the sample; ``retract``), read back as the codes :data:`APPROACH` and
:data:`RETRACT`.

numpy only: the UI does not depend on the backend.
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from afm_shared.schemas.service import SWEEP_CSV_COLUMNS

__all__ = [
    "APPROACH",
    "BRANCH_NAMES",
    "RETRACT",
    "SWEEP_CSV_COLUMNS",
    "SWEEP_CSV_FORMAT",
    "SweepCSVError",
    "read_sweep_csv",
    "sweep_csv_head",
    "sweep_csv_rows",
    "write_sweep_csv",
]

SWEEP_CSV_FORMAT = "afm-sweep-csv/1"
#: the branch codes of a sweep record and of the ``branch`` column read back; the CSV writes their names
APPROACH, RETRACT = 0, 1
BRANCH_NAMES = ("approach", "retract")


class SweepCSVError(ValueError):
    """A text that is not an approach/retract CSV of this format; the message names what is wrong."""


def sweep_csv_head(metadata: Mapping[str, object]) -> str:
    """The CSV's title, units and ``# key: value`` metadata lines and its column header.

    A value other than a one-line string is written as JSON (``null``, ``false``, an object), so that any
    reader can parse it, not only Python; a string holding a line break is quoted, so that it cannot start
    a line of its own.

    >>> sweep_csv_head({"sweep_id": "sw-1", "center_m": None, "model": {"k": 1}}).splitlines()[2:5]
    ['# sweep_id: sw-1', '# center_m: null', '# model: {"k": 1}']
    """
    out = io.StringIO()
    out.write(f"# afm approach/retract curve (format {SWEEP_CSV_FORMAT})\n")
    out.write(
        "# units: time_s s; z_ref_m m; z_m m; delta_f_hz Hz; delta_f_detrended_hz Hz; u_v V; "
        "branch approach|retract; cycle index\n"
    )
    for k, v in metadata.items():
        one_line = isinstance(v, str) and v.isprintable()
        out.write(f"# {k}: {v if one_line else json.dumps(v, default=str)}\n")
    out.write(",".join(SWEEP_CSV_COLUMNS) + "\n")
    return out.getvalue()


def sweep_csv_rows(columns: Mapping[str, np.ndarray]) -> str:
    """The CSV lines of these samples: a long record streams as the rows of its blocks one after the other.

    ``columns`` holds every column of :data:`SWEEP_CSV_COLUMNS`; ``branch``
    as the codes :data:`APPROACH` / :data:`RETRACT`.
    """
    branch = np.asarray(columns["branch"], dtype=int)
    cycle = np.asarray(columns["cycle"], dtype=int)
    numbers = np.column_stack([columns[c] for c in SWEEP_CSV_COLUMNS[:6]])
    out = io.StringIO()
    for i in range(numbers.shape[0]):
        r = numbers[i]  # digits to each quantity's resolution: 1 us, 1e-6 relative in m, 1 uHz, 0.1 mV
        name = BRANCH_NAMES[branch[i]]
        out.write(f"{r[0]:.6f},{r[1]:.6e},{r[2]:.6e},{r[3]:.6f},{r[4]:.6f},{r[5]:.4f},{name},{cycle[i]}\n")
    return out.getvalue()


def write_sweep_csv(columns: Mapping[str, np.ndarray], metadata: Mapping[str, object]) -> str:
    """The whole CSV: :func:`sweep_csv_head` then :func:`sweep_csv_rows`."""
    return sweep_csv_head(metadata) + sweep_csv_rows(columns)


def read_sweep_csv(text: str | os.PathLike) -> tuple[dict[str, str], dict[str, np.ndarray]]:
    """The metadata and the columns of an approach/retract CSV.

    Parameters
    ----------
    text : str or path-like
        The file's text (what ``GET /api/sweeps/{id}.csv`` answers), or the path of a file (a ``Path``).

    Returns
    -------
    metadata : dict of str
        The ``# key: value`` lines, values as written (a value other than a one-line string is JSON).
    columns : dict of ndarray
        Every column of :data:`SWEEP_CSV_COLUMNS`, in that order: floats, and
        ``branch`` (:data:`APPROACH`, :data:`RETRACT`) and ``cycle`` as integers.

    Raises
    ------
    SweepCSVError
        Not this format: another header, a row of the wrong length, a value
        that is not a number or a branch that is neither approach nor retract.

    Examples
    --------
    >>> cols = {c: np.zeros(1) for c in SWEEP_CSV_COLUMNS}
    >>> meta, back = read_sweep_csv(write_sweep_csv(cols, {"omega_rad_s": 5.0}))
    >>> meta["omega_rad_s"], back["branch"].tolist()
    ('5.0', [0])
    """
    if isinstance(text, os.PathLike):
        text = Path(text).read_text()
    meta: dict[str, str] = {}
    lines = text.splitlines()
    for ln in lines:
        if ln.startswith("# ") and ": " in ln:
            k, v = ln[2:].split(": ", 1)
            meta[k] = v
    body = [ln for ln in lines if ln and not ln.startswith("#")]
    if not body or body[0].split(",") != list(SWEEP_CSV_COLUMNS):
        if len(lines) == 1 and Path(text).is_file():
            raise SweepCSVError(f"{text!r} is a file name, not its text: pass Path({text!r})")
        raise SweepCSVError(f"not a sweep CSV: expected the header {','.join(SWEEP_CSV_COLUMNS)}")
    rows = [ln.split(",") for ln in body[1:]]
    if any(len(r) != len(SWEEP_CSV_COLUMNS) for r in rows):
        raise SweepCSVError("sweep CSV has rows with the wrong number of columns")
    cols: dict[str, np.ndarray] = {}
    try:
        for j, name in enumerate(SWEEP_CSV_COLUMNS):
            if name == "branch":
                cols[name] = np.array([BRANCH_NAMES.index(r[j]) for r in rows], dtype=int)
            elif name == "cycle":
                cols[name] = np.array([int(r[j]) for r in rows], dtype=int)
            else:
                cols[name] = np.array([float(r[j]) for r in rows])
    except ValueError as exc:
        raise SweepCSVError(f"sweep CSV has a bad value: {exc}") from None
    return meta, cols
