"""Force-distance sweeps: their parameters and their samples, block by block.

The loop records a sweep as consecutive blocks of samples. Each block is
committed in its own transaction, so :meth:`SweepRepository.append_block`
returning means that block is on disk: a crash loses at most the block
being recorded. A block is one blob: the columns of
:data:`~afm_shared.schemas.SWEEP_RECORDED_COLUMNS` one after the other, each as
little-endian binary of the dtype in :data:`BLOCK_DTYPES` (8 bytes per float
sample, about 6x smaller and much faster to write than JSON text).
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from pydantic import BaseModel

from afm.store.db import Database, StoreError, UnknownIdError, to_json
from afm_shared.schemas import SWEEP_RECORDED_COLUMNS, SweepSummary

SweepState = Literal["running", "done", "failed", "interrupted"]

#: storage dtype of each column; ``branch`` is 0 approach / 1 retract, ``cycle`` counts from 0
BLOCK_DTYPES: dict[str, np.dtype] = {
    name: np.dtype("<i1" if name == "branch" else "<i4" if name == "cycle" else "<f8")
    for name in SWEEP_RECORDED_COLUMNS
}


@dataclass(frozen=True)
class SweepRecord:
    sweep_id: str
    state: SweepState
    params: dict
    design_id: str | None
    model_desc: object
    created_at: float
    finished_at: float | None
    message: str
    summary: dict
    n_blocks: int
    n_samples: int

    def to_summary(self) -> SweepSummary:
        """The API view; ``params`` are those of the :class:`~afm_shared.schemas.SweepRequest`."""
        p = self.params
        return SweepSummary(
            sweep_id=self.sweep_id,
            state=self.state,
            created_at=self.created_at,
            design_id=self.design_id,
            omega_rad_s=p["omega_rad_s"],
            amplitude_m=p["amplitude_m"],
            cycles=p["cycles"],
            center_m=p.get("center_m"),
            n_samples=self.n_samples,
            message=self.message,
            max_slope_hz_per_m=self.summary.get("max_slope_hz_per_m"),
            loop_area_hz_m=self.summary.get("loop_area_hz_m"),
            separation_hz=self.summary.get("separation_hz"),
            separation_sigma=self.summary.get("separation_sigma"),
            margin_m=self.summary.get("margin_m"),
        )


_COLUMNS = (
    "sweep_id, state, params, design_id, model_desc, created_at, finished_at, message, summary, n_blocks, n_samples"
)


def _record(row) -> SweepRecord:
    return SweepRecord(
        row["sweep_id"],
        row["state"],
        json.loads(row["params"]),
        row["design_id"],
        json.loads(row["model_desc"]),
        row["created_at"],
        row["finished_at"],
        row["message"],
        json.loads(row["summary"]),
        row["n_blocks"],
        row["n_samples"],
    )


def encode_block(columns: dict[str, np.ndarray]) -> tuple[int, bytes]:
    """Check one block of samples and pack it; returns ``(n_samples, blob)``.

    Raises
    ------
    StoreError
        A column is missing or unexpected, not one-dimensional, of another
        length than the others, empty, or (branch, cycle) not a valid integer.
    """
    missing = [c for c in SWEEP_RECORDED_COLUMNS if c not in columns]
    extra = sorted(set(columns) - set(SWEEP_RECORDED_COLUMNS))
    if missing or extra:
        raise StoreError(
            f"a sweep block needs exactly the columns {', '.join(SWEEP_RECORDED_COLUMNS)}"
            + (f"; missing: {', '.join(missing)}" if missing else "")
            + (f"; unexpected: {', '.join(extra)}" if extra else "")
        )
    arrays = {c: np.asarray(columns[c]) for c in SWEEP_RECORDED_COLUMNS}
    n = arrays["time_s"].shape[0] if arrays["time_s"].ndim == 1 else -1
    for name, a in arrays.items():
        if a.ndim != 1 or a.shape[0] != n:
            raise StoreError(f"sweep column {name!r} has shape {a.shape}; every column must be 1-D of the same length")
    if n == 0:
        raise StoreError("a sweep block must hold at least one sample")
    parts = []
    for name, dtype in BLOCK_DTYPES.items():
        a = arrays[name]
        if a.dtype.kind not in "biuf":
            raise StoreError(f"sweep column {name!r} must be numeric, got dtype {a.dtype}")
        if dtype.kind == "i":
            if a.dtype.kind == "f" and not (np.isfinite(a).all() and (a == np.round(a)).all()):
                raise StoreError(f"sweep column {name!r} must hold integers")
            lo, hi = (0, 1) if name == "branch" else (0, np.iinfo(dtype).max)
            if a.min() < lo or a.max() > hi:
                raise StoreError(f"sweep column {name!r} must hold values in [{lo}, {hi}]")
        parts.append(a.astype(dtype).tobytes())
    return n, b"".join(parts)


def decode_block(n: int, blob: bytes) -> dict[str, np.ndarray]:
    """Inverse of :func:`encode_block` (floats as float64, integers as int64)."""
    out, offset = {}, 0
    for name, dtype in BLOCK_DTYPES.items():
        a = np.frombuffer(blob, dtype=dtype, count=n, offset=offset)
        offset += n * dtype.itemsize
        out[name] = a.astype(np.int64 if dtype.kind == "i" else np.float64)
    if offset != len(blob):
        raise StoreError(f"a stored sweep block is {len(blob)} bytes, expected {offset} for {n} samples")
    return out


class SweepRepository:
    """Sweeps and their sample blocks. Safe to call from any thread (the loop's included)."""

    def __init__(self, db: Database):
        self._db = db
        # storage faults of this process's sweeps: what the API reports even when the disk took no record of it
        self._faults: dict[str, str] = {}
        self._unstored: dict[str, SweepRecord] = {}  # sweeps the database never took (see remember_unstored)
        self._faults_lock = threading.Lock()

    def mark_fault(self, sweep_id: str, message: str) -> bool:
        """A write of a running sweep failed: the sweep is ``failed`` with ``message``, from now on.

        Kept in memory first, so that :meth:`get` and :meth:`list` (the API
        and the CSV) report it even when the database cannot take the update
        (a full disk); then written if it can be. Never raises.

        Returns
        -------
        bool
            True if the database holds the mark too.
        """
        with self._faults_lock:
            self._faults[sweep_id] = message
        try:
            with self._db.transaction() as conn:
                conn.execute(
                    "UPDATE sweeps SET state = 'failed', message = ? WHERE sweep_id = ? AND state = 'running'",
                    (message, sweep_id),
                )
        except (sqlite3.Error, StoreError):
            return False
        return True

    def remember_unstored(
        self, sweep_id: str, params: dict, design_id: str | None, model_desc: object, message: str
    ) -> None:
        """A sweep runs that the database could not register (a full disk): serve it as ``failed``, from memory.

        :meth:`get`, :meth:`list` and :meth:`read_columns` (no samples) then
        answer for it until the service stops, so that the API and the CSV
        say what happened instead of "no such sweep". Calling it again
        updates the message (e.g. with the loop's verdict).
        """
        rec = SweepRecord(sweep_id, "failed", dict(params), design_id, model_desc, time.time(), None, message, {}, 0, 0)
        with self._faults_lock:
            if (old := self._unstored.get(sweep_id)) is not None:
                rec = replace(old, message=message, finished_at=time.time())
            self._unstored[sweep_id] = rec
            self._faults[sweep_id] = message

    def _overlay(self, rec: SweepRecord) -> SweepRecord:
        with self._faults_lock:
            fault = self._faults.get(rec.sweep_id)
        if fault is None:
            return rec
        if rec.state == "running":
            return replace(rec, state="failed", message=fault, summary={**rec.summary, "storage_fault": fault})
        if "storage_fault" not in rec.summary:  # the verdict's own write may have failed on the same full disk
            return replace(rec, summary={**rec.summary, "storage_fault": fault})
        return rec

    def create(self, sweep_id: str, params: dict | BaseModel, design_id: str | None, model_desc: object) -> SweepRecord:
        """Register a sweep that starts recording now (state ``running``).

        Parameters
        ----------
        params : dict or SweepRequest
            The request, as accepted by the service.
        design_id : str or None
            The design loaded when the sweep started.
        model_desc : str or dict
            What the sweep ran on (simulated model or hardware target), JSON-serialisable.
        """
        if isinstance(params, BaseModel):
            params = params.model_dump(mode="json")
        with self._db.inserting("sweep", sweep_id) as conn:
            conn.execute(
                f"INSERT INTO sweeps ({_COLUMNS}) VALUES (?, 'running', ?, ?, ?, ?, NULL, '', '{{}}', 0, 0)",
                (sweep_id, to_json(params, "sweep params"), design_id, to_json(model_desc, "model_desc"), time.time()),
            )
        return self.get(sweep_id)

    def append_block(self, sweep_id: str, block_index: int, columns: dict[str, np.ndarray]) -> None:
        """Commit one block of samples (returns once it is durable on disk).

        ``block_index`` must be the next one (0, 1, 2, ...): a gap means a
        block was lost upstream, which is refused rather than stored silently.

        Raises
        ------
        UnknownIdError
            No such sweep.
        StoreError
            The sweep is not running, the index is not the next one, or the
            columns are malformed (see :func:`encode_block`).
        """
        n, blob = encode_block(columns)
        with self._db.transaction() as conn:
            row = conn.execute("SELECT state, n_blocks FROM sweeps WHERE sweep_id = ?", (sweep_id,)).fetchone()
            if row is None:
                raise UnknownIdError(f"no sweep with id {sweep_id!r}")
            if row["state"] != "running":
                raise StoreError(f"sweep {sweep_id} is {row['state']}: no more blocks can be added")
            if block_index != row["n_blocks"]:
                raise StoreError(f"sweep {sweep_id}: expected block {row['n_blocks']}, got block {block_index}")
            conn.execute(
                "INSERT INTO sweep_blocks (sweep_id, block_index, n_samples, data) VALUES (?, ?, ?, ?)",
                (sweep_id, block_index, n, blob),
            )
            # in the block's own transaction: the n_samples the API reports is what is durably on disk (the
            # samples a crash cannot lose), never samples still buffered by the recorder or queued to the writer
            conn.execute(
                "UPDATE sweeps SET n_blocks = n_blocks + 1, n_samples = n_samples + ? WHERE sweep_id = ?",
                (n, sweep_id),
            )

    def finish(self, sweep_id: str, state: SweepState, message: str = "", summary: dict | None = None) -> SweepRecord:
        """Close a running sweep as ``done``, ``failed`` or ``interrupted``.

        ``summary`` holds results such as ``max_slope_hz_per_m`` (non-finite
        values are stored as null).
        """
        if state == "running":
            raise StoreError("finish() needs a final state: done, failed or interrupted")
        with self._db.transaction() as conn:
            row = conn.execute("SELECT state FROM sweeps WHERE sweep_id = ?", (sweep_id,)).fetchone()
            if row is None:
                raise UnknownIdError(f"no sweep with id {sweep_id!r}")
            with self._faults_lock:
                faulted = sweep_id in self._faults
            # a sweep failed by a storage fault still gets its verdict and summary (its state stays failed)
            if row["state"] != "running" and not (faulted and row["state"] == "failed"):
                raise StoreError(f"sweep {sweep_id} is already {row['state']}")
            conn.execute(
                "UPDATE sweeps SET state = ?, message = ?, summary = ?, finished_at = ? WHERE sweep_id = ?",
                (state, message, to_json(summary or {}, "sweep summary"), time.time(), sweep_id),
            )
        return self.get(sweep_id)

    def get(self, sweep_id: str) -> SweepRecord:
        rows = self._db.query(f"SELECT {_COLUMNS} FROM sweeps WHERE sweep_id = ?", (sweep_id,))
        if not rows:
            with self._faults_lock:
                if (unstored := self._unstored.get(sweep_id)) is not None:
                    return unstored
            raise UnknownIdError(f"no sweep with id {sweep_id!r}")
        return self._overlay(_record(rows[0]))

    def list(self, limit: int = 100) -> list[SweepRecord]:
        """The most recent sweeps first."""
        rows = self._db.query(f"SELECT {_COLUMNS} FROM sweeps ORDER BY created_at DESC, sweep_id LIMIT ?", (limit,))
        with self._faults_lock:
            unstored = list(self._unstored.values())
        records = [self._overlay(_record(r)) for r in rows] + unstored
        records.sort(key=lambda r: (-r.created_at, r.sweep_id))
        return records[:limit]

    def read_columns(
        self, sweep_id: str, names: tuple[str, ...] | None = None, stop: int | None = None
    ) -> dict[str, np.ndarray]:
        """Every recorded sample of a sweep, column by column, in block order.

        A sweep with no block yet gives empty columns. Works in any state, so
        the blocks of an interrupted sweep stay readable. ``names``: only
        these columns (default all); ``stop``: only the blocks before this
        index (default all).
        """
        self.get(sweep_id)  # an unknown id is an error, not an empty sweep
        names = tuple(BLOCK_DTYPES) if names is None else names
        parts: dict[str, list[np.ndarray]] = {name: [] for name in names}
        for block in self.iter_blocks(sweep_id, stop=stop):  # one block decoded at a time: only `names` are kept
            for name in names:
                parts[name].append(block[name])
        return {
            name: np.concatenate(parts[name])
            if parts[name]
            else np.zeros(0, np.int64 if BLOCK_DTYPES[name].kind == "i" else np.float64)
            for name in names
        }

    def block_count(self, sweep_id: str) -> int:
        """Blocks stored so far (raises UnknownIdError for an unknown sweep)."""
        self.get(sweep_id)
        rows = self._db.query("SELECT COUNT(*) AS n FROM sweep_blocks WHERE sweep_id = ?", (sweep_id,))
        return int(rows[0]["n"])

    def iter_blocks(self, sweep_id: str, start: int = 0, stop: int | None = None, batch: int = 16):
        """The decoded blocks ``start`` .. ``stop - 1`` (default: to the last), in order.

        Reads ``batch`` blocks per query, each query complete before its
        blocks are yielded: the generator may be resumed on another thread
        (a streamed response) and never holds more than one batch.
        """
        index = start
        while stop is None or index < stop:
            hi = index + batch if stop is None else min(index + batch, stop)
            rows = self._db.query(
                "SELECT n_samples, data FROM sweep_blocks WHERE sweep_id = ? AND block_index >= ? "
                "AND block_index < ? ORDER BY block_index",
                (sweep_id, index, hi),
            )
            for r in rows:
                yield decode_block(r["n_samples"], r["data"])
            if len(rows) < hi - index:
                return  # no more blocks
            index = hi

    def interrupt_running(self) -> int:
        """Mark sweeps a previous process left ``running`` as ``interrupted``; returns how many."""
        with self._db.transaction() as conn:
            return conn.execute(
                "UPDATE sweeps SET state = 'interrupted', finished_at = ?, "
                "message = 'interrupted by a service restart; the blocks recorded before it are kept'"
                " || CASE WHEN message != '' THEN '; ' || message ELSE '' END "
                "WHERE state = 'running'",
                (time.time(),),
            ).rowcount
