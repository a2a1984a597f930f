"""Measurement records of the Z actuator (format ``afm-record-csv/1``): reading and checking them.

A record is what a lab measured on its stage, with this product or other
equipment: the voltage applied and the position read, sampled uniformly::

    # format: afm-record-csv/1
    # experiment: dynamics          (or: hysteresis)
    # stage: stage A                (records of one stage are fitted together)
    time_s,u_v,z_m
    0.0,20.0,4.12e-07
    2e-05,20.3,4.13e-07
    ...

``dynamics``: a small-signal excitation (multisine, chirp or noise) around
an offset, sampled fast enough for the modes (tens of kHz); ``hysteresis``:
slow voltage sweeps (triangles at several offsets and amplitudes) whose
local slopes bound the static gain. Any other ``# key: value`` line is kept
as metadata. SI units: s, V, m.

Every problem is an :class:`IdentificationError` naming the file and what is
wrong (a record that cannot carry a model is refused, never fitted).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from afm.errors import AFMError

RECORD_FORMAT = "afm-record-csv/1"
COLUMNS = ("time_s", "u_v", "z_m")
Experiment = Literal["dynamics", "hysteresis"]
#: fewest samples a record may have (a dynamics record needs many more to resolve its modes)
MIN_SAMPLES = 200
#: sampling may jitter by this fraction of its period (a logger's clock), not more
MAX_JITTER = 0.01
#: a position that sits at its extreme in more than this fraction of a record, and ``CLIPPED_PILE_UP`` times as
#: often as at the level next to it (when the levels before were visited less and less), is clipped
MAX_CLIPPED_FRACTION = 0.01
CLIPPED_PILE_UP = 1.5
#: a hysteresis record whose position stays on its extreme level while the voltage goes on towards that extreme by
#: more than this many levels' worth (at the record's mean slope) is clipped. The simulator's records rise by at most
#: 0.21 of a level there (the quantised position reaches its last level just before the ramp turns; nine records:
#: the default stage and two others, three seeds each); the same records clipped at 90 % of their span, 10.7-26.5
CLIPPED_RISE_LEVELS = 2.0
#: the noise of a measured voltage is allowed for that many sigmas (from its second differences): the largest of
#: a dwell's readings less its first one. With 0.2 V rms on 60 V ramps, three records of five were refused without it
CLIPPED_NOISE_SIGMAS = 6.0


class IdentificationError(AFMError):
    """A record, or a set of records, that cannot give a model (the message says which and why)."""


@dataclass(frozen=True)
class Record:
    """One checked record: uniform samples of the applied voltage and the measured position."""

    path: str
    experiment: Experiment
    stage: str
    time_s: np.ndarray
    u_v: np.ndarray
    z_m: np.ndarray
    metadata: dict[str, str] = field(default_factory=dict)

    @property
    def dt_s(self) -> float:
        return float((self.time_s[-1] - self.time_s[0]) / (self.time_s.size - 1))

    @property
    def sample_rate_hz(self) -> float:
        return 1.0 / self.dt_s

    def __len__(self) -> int:
        return self.time_s.size


def read_record(path: str | Path) -> Record:
    """Read and check one ``afm-record-csv/1`` file.

    Raises
    ------
    IdentificationError
        Missing or unreadable file, wrong format or columns, a value that is
        not a finite number, too few samples, time not uniform, or a clipped
        position; the message names the file (and the line where it helps).

    Examples
    --------
    >>> import tempfile, os
    >>> f = tempfile.NamedTemporaryFile("w", suffix=".csv", delete=False)
    >>> _ = f.write("# format: afm-record-csv/1\\n# experiment: hysteresis\\n# stage: A\\ntime_s,u_v,z_m\\n")
    >>> _ = f.write("".join(f"{k * 1e-3},{k * 0.1},{k * 1.2e-9 + (k % 3) * 1e-10}\\n" for k in range(300)))
    >>> f.close()
    >>> r = read_record(f.name)
    >>> r.experiment, r.stage, len(r), round(r.sample_rate_hz)
    ('hysteresis', 'A', 300, 1000)
    >>> os.unlink(f.name)
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise IdentificationError(f"record {p} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise IdentificationError(f"record {p} cannot be read: {exc}") from None
    meta: dict[str, str] = {}
    lines = text.splitlines()
    body_start = 0
    for i, line in enumerate(lines):
        if not line.startswith("#"):
            body_start = i
            break
        key, sep, value = line[1:].partition(":")
        if sep:
            meta[key.strip()] = value.strip()
    else:
        raise IdentificationError(f"record {p} has no header line {','.join(COLUMNS)}")
    if meta.get("format") != RECORD_FORMAT:
        raise IdentificationError(f"record {p}: '# format: {RECORD_FORMAT}' expected, got {meta.get('format')!r}")
    experiment = meta.get("experiment")
    if experiment not in ("dynamics", "hysteresis"):
        raise IdentificationError(f"record {p}: '# experiment:' must be dynamics or hysteresis, got {experiment!r}")
    stage = meta.get("stage") or "stage 1"
    # (line number, fields) of every line that is not blank: a trailing empty line is not a sample
    rows = [(body_start + k + 1, r) for k, r in enumerate(csv.reader(lines[body_start:])) if any(f.strip() for f in r)]
    header = [h.strip() for h in rows[0][1]] if rows else []
    if sorted(header) != sorted(COLUMNS):
        raise IdentificationError(f"record {p}: columns must be {', '.join(COLUMNS)}, got {', '.join(header)}")
    order = [header.index(c) for c in COLUMNS]
    data = np.empty((len(rows) - 1, 3))
    for k, (line_no, row) in enumerate(rows[1:]):
        try:
            data[k] = [float(row[j]) for j in order]
        except (ValueError, IndexError):
            raise IdentificationError(
                f"record {p}, line {line_no}: three numbers expected, got {','.join(row)!r}"
            ) from None
    if data.shape[0] < MIN_SAMPLES:
        raise IdentificationError(f"record {p} has {data.shape[0]} samples; at least {MIN_SAMPLES} are needed")
    if not np.isfinite(data).all():
        bad = int(np.argmax(~np.isfinite(data).all(axis=1)))
        raise IdentificationError(f"record {p}, line {rows[bad + 1][0]}: a value is not a finite number")
    t, u, z = data.T
    dt = np.diff(t)
    period = (t[-1] - t[0]) / (t.size - 1)
    if period <= 0 or np.max(np.abs(dt - period)) > MAX_JITTER * period:
        raise IdentificationError(
            f"record {p}: time_s must increase by one sampling period (jitter at most {MAX_JITTER:.0%}); "
            f"steps range {dt.min():.3g} .. {dt.max():.3g} s"
        )
    if np.all(z == z[0]):
        raise IdentificationError(f"record {p}: z_m never changes: nothing was excited or measured")
    # a clip, told apart by what each record's drive does: the multisine's levels thin out towards the extremes
    # (a clip piles up on the last); a hysteresis record's ramps dwell where they turn by design (seen: 1.9 times
    # the next level's count over TCP), and its voltage then goes back, where at a clip it goes on
    if experiment == "dynamics":
        _check_not_clipped(p, z)
    else:
        _check_follows_the_drive(p, u, z)
    return Record(str(p), experiment, stage, t, u, z, meta)


def _check_not_clipped(p: Path, z: np.ndarray) -> None:
    """Refuse a record whose position piles up at its extreme: a clipped record.

    Applied to the dynamics record only (see :func:`read_record`). A quantised sensor dwells on every level
    it passes. Under a multisine,
    chirp or noise the levels are visited less and less often towards the
    extremes; a clipped record breaks that trend with a pile-up on its last
    level (the stage or the sensor at a limit). (A pure sine dwells longest
    at its crests by nature; it is not refused, nor checked, by this rule.)
    """
    levels, counts = np.unique(z, return_counts=True)
    if levels.size < 4:
        return  # too few levels to see a trend
    for end, (n_end, n_next, n_before) in ((levels[-1], counts[:-4:-1]), (levels[0], counts[:3])):
        if n_end > MAX_CLIPPED_FRACTION * z.size and n_end > CLIPPED_PILE_UP * n_next and n_next <= n_before:
            raise IdentificationError(
                f"record {p}: z_m sits at {end:.4g} m in {n_end / z.size:.1%} of the samples, "
                f"{n_end / n_next:.1f} times as often as at the next level (the sensor or the stage at a "
                "limit): a saturated record cannot be fitted; measure again inside the range"
            )


def _check_follows_the_drive(p: Path, u: np.ndarray, z: np.ndarray) -> None:
    """Refuse a hysteresis record whose position stays at an extreme while the voltage pushes on past it: clipped.

    Where a hysteresis record's ramps turn, the position holds its last level while the voltage goes *back* (the
    play of the hysteresis), as often as the ramps turn; at a clip (the sensor or the stage at a limit) it holds
    while the voltage goes on *towards* the extreme. So each stretch of consecutive samples on the highest level
    (the lowest) is measured by how far the voltage rose (fell) during it, less what its noise explains, in levels'
    worth at the record's mean slope, span of the position over span of the voltage.

    Examples
    --------
    >>> u = np.concatenate([np.linspace(0.0, 10.0, 500), np.linspace(10.0, 0.0, 500)])
    >>> z = np.round(u * 20e-9 / 1e-9) * 1e-9  # 20 nm/V, quantised to 1 nm
    >>> _check_follows_the_drive(Path("r.csv"), u, z)  # turns at both ends: not a clip
    >>> try:
    ...     _check_follows_the_drive(Path("r.csv"), u, np.minimum(z, 150e-9))  # clipped at 150 nm
    ... except IdentificationError as e:
    ...     print(str(e).split(": ")[1])
    z_m stays at 1.5e-07 m while u_v goes on rising by 2.51 V (37.6 levels' worth)
    """
    levels = np.unique(z)  # at least two (read_record)
    span_u = float(u.max() - u.min())
    if span_u <= 0.0:
        raise IdentificationError(f"record {p}: u_v never changes: nothing was excited or measured")
    slope = (levels[-1] - levels[0]) / span_u
    # the noise from the second differences: a ramp's cancel, up or down, and the noise of three readings remains
    # (variance 6 sigma^2); their median absolute deviation is blind to the few at the turns
    bends = np.diff(u, 2)
    noise_v = 1.4826 * float(np.median(np.abs(bends - np.median(bends)))) / math.sqrt(6.0)
    top = (levels[-1], levels[-1] - levels[-2], 1.0, "rising")
    bottom = (levels[0], levels[1] - levels[0], -1.0, "falling")
    for end, step, sign, way in (top, bottom):
        at = np.flatnonzero(z == end)
        breaks = np.flatnonzero(np.diff(at) > 1)
        for first, last in zip(np.r_[at[0], at[breaks + 1]], np.r_[at[breaks], at[-1]], strict=True):
            push = sign * (u[first : last + 1] - u[first])
            worth = (float(push.max()) - CLIPPED_NOISE_SIGMAS * noise_v) * slope / step
            if worth > CLIPPED_RISE_LEVELS:
                raise IdentificationError(
                    f"record {p}: z_m stays at {end:.4g} m while u_v goes on {way} by {push.max():.3g} V "
                    f"({worth:.1f} levels' worth): the sensor or the stage at a limit; a saturated record cannot be "
                    "fitted; measure again inside the range"
                )


def read_records(paths: list[str | Path]) -> list[Record]:
    """Read and check several records (each as :func:`read_record`)."""
    if not paths:
        raise IdentificationError("no record given")
    return [read_record(p) for p in paths]


def write_record(
    path: str | Path, experiment: Experiment, stage: str, t: np.ndarray, u: np.ndarray, z: np.ndarray, **meta: str
) -> Path:
    """Write a record in ``afm-record-csv/1`` (what :func:`read_record` reads back)."""
    p = Path(path)
    head = [f"# format: {RECORD_FORMAT}", f"# experiment: {experiment}", f"# stage: {stage}"]
    head += [f"# {k}: {v}" for k, v in meta.items()]
    body = "\n".join(f"{a!r},{b!r},{c!r}" for a, b, c in zip(t.tolist(), u.tolist(), z.tolist()))
    p.write_text("\n".join([*head, ",".join(COLUMNS), body]) + "\n", encoding="utf-8")
    return p
