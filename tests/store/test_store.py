"""The store on a real SQLite file: migrations, recovery after a crash, sweeps, jobs, events."""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from afm.store import SCHEMA_VERSION, Store, StoreError, UnknownIdError
from afm.store.db import connect, migrate, schema_version
from afm.store.sweeps import BLOCK_DTYPES
from afm_shared.schemas import SWEEP_RECORDED_COLUMNS

PARAMS = {"omega_rad_s": 2.0, "amplitude_m": 2e-7, "cycles": 3, "center_m": None, "detrend": True}


def block(n: int, start: int = 0) -> dict[str, np.ndarray]:
    t = (start + np.arange(n)) * 1e-3
    return {
        "time_s": t,
        "z_ref_m": 1e-7 * np.sin(t),
        "z_m": 1e-7 * np.sin(t) + 1e-10,
        "delta_f_hz": -0.5 * t,
        "u_v": 3.0 + t,
        "branch": (np.arange(n) % 2).astype(np.int64),
        "cycle": np.full(n, start // 100, dtype=np.int64),
    }


@pytest.fixture
def db_path(tmp_path):
    return tmp_path / "afm.sqlite3"


@pytest.fixture
def store(db_path):
    s = Store.open(db_path)
    yield s
    s.close()


def test_new_database_is_at_the_latest_version_in_wal_mode(store, db_path):
    conn = sqlite3.connect(db_path)
    assert schema_version(conn) == SCHEMA_VERSION == 4
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    conn.close()


def test_opening_a_version_1_database_migrates_it_and_keeps_its_data(db_path):
    # a data folder written by the first release: designs and jobs only
    conn = connect(db_path)
    assert migrate(conn, target=1) == [1]
    conn.execute(
        "INSERT INTO designs VALUES ('d1', 'old', 1.0, 'job', 1, 5, 5, ?, ?)", (json.dumps(["line"]), '{"x": 1}')
    )
    conn.execute("INSERT INTO jobs VALUES ('j1', 'design', 'done', 1.0, 'done', 'd1', 1.0, 2.0, '{}')")
    conn.close()

    store = Store.open(db_path)
    try:
        assert schema_version(store.db.connection()) == SCHEMA_VERSION
        assert store.designs.get("d1").meta.summary == ["line"]
        assert store.designs.document("d1") == '{"x": 1}'
        assert store.jobs.get("j1").result_id == "d1"
        # the tables added by later migrations work
        store.sweeps.create("s1", PARAMS, "d1", "sim")
        assert store.log_event("test", "after migration") > 0
        store.settings.set("loop.design_id", "d1")
        assert store.settings.get("loop.design_id") == "d1" and store.settings.get("missing", 7) == 7
    finally:
        store.close()


def test_a_database_from_newer_software_is_refused(db_path):
    conn = connect(db_path)
    migrate(conn)
    conn.execute("UPDATE schema_version SET version = ?", (SCHEMA_VERSION + 1,))
    conn.close()
    with pytest.raises(StoreError, match="newer than this software"):
        Store.open(db_path)


def test_a_second_process_cannot_open_the_same_data(store, db_path):
    with pytest.raises(StoreError, match="in use by another afm process"):
        Store.open(db_path)


def test_a_file_that_is_not_a_database_is_refused_clearly(db_path):
    db_path.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(StoreError, match="not a usable SQLite database"):
        Store.open(db_path)


def test_sweep_blocks_round_trip_in_order(store):
    store.sweeps.create("s1", PARAMS, "paper-default", {"kind": "sim", "model": 23})
    blocks = [block(50, 0), block(30, 50), block(1, 80)]
    for i, b in enumerate(blocks):
        store.sweeps.append_block("s1", i, b)
    got = store.sweeps.read_columns("s1")
    assert tuple(got) == SWEEP_RECORDED_COLUMNS
    for name in SWEEP_RECORDED_COLUMNS:
        np.testing.assert_array_equal(got[name], np.concatenate([b[name] for b in blocks]))
    assert got["time_s"].dtype == np.float64 and got["branch"].dtype == np.int64
    rec = store.sweeps.get("s1")
    assert (rec.state, rec.n_blocks, rec.n_samples, rec.model_desc) == ("running", 3, 81, {"kind": "sim", "model": 23})


def test_blocks_are_compact_binary(store):
    store.sweeps.create("s1", PARAMS, None, "sim")
    store.sweeps.append_block("s1", 0, block(1000))
    size = store.db.query("SELECT length(data) AS n FROM sweep_blocks")[0]["n"]
    assert size == 1000 * sum(dt.itemsize for dt in BLOCK_DTYPES.values()) == 1000 * (5 * 8 + 1 + 4)


def test_finish_records_state_and_summary(store):
    store.sweeps.create("s1", PARAMS, None, "sim")
    store.sweeps.append_block("s1", 0, block(10))
    rec = store.sweeps.finish("s1", "done", "3 cycles", {"max_slope_hz_per_m": np.float64(-1.5e7), "bad": np.nan})
    assert rec.state == "done" and rec.finished_at is not None and rec.message == "3 cycles"
    assert rec.summary == {"max_slope_hz_per_m": -1.5e7, "bad": None}  # JSON has no NaN
    s = rec.to_summary()
    assert (s.max_slope_hz_per_m, s.n_samples, s.cycles, s.omega_rad_s) == (-1.5e7, 10, 3, 2.0)
    with pytest.raises(StoreError, match="already done"):
        store.sweeps.finish("s1", "failed")
    with pytest.raises(StoreError, match="is done: no more blocks"):
        store.sweeps.append_block("s1", 1, block(10))


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda b: b.pop("u_v"), "missing: u_v"),
        (lambda b: b.update(extra=np.zeros(5)), "unexpected: extra"),
        (lambda b: b.update(z_m=np.zeros(4)), "'z_m' has shape"),
        (lambda b: b.update(z_m=np.zeros((5, 1))), "'z_m' has shape"),
        (lambda b: b.update(branch=np.full(5, 2)), "'branch' must hold values in"),
        (lambda b: b.update(cycle=np.full(5, 0.5)), "'cycle' must hold integers"),
        (lambda b: b.update(u_v=np.array(["a"] * 5)), "'u_v' must be numeric"),
    ],
)
def test_malformed_blocks_are_refused_and_nothing_is_stored(store, change, message):
    store.sweeps.create("s1", PARAMS, None, "sim")
    b = block(5)
    change(b)
    with pytest.raises(StoreError, match=message):
        store.sweeps.append_block("s1", 0, b)
    assert store.sweeps.get("s1").n_blocks == 0


def test_block_indices_must_follow_each_other(store):
    store.sweeps.create("s1", PARAMS, None, "sim")
    store.sweeps.append_block("s1", 0, block(5))
    with pytest.raises(StoreError, match="expected block 1, got block 2"):
        store.sweeps.append_block("s1", 2, block(5))
    with pytest.raises(StoreError, match="expected block 1, got block 0"):
        store.sweeps.append_block("s1", 0, block(5))
    with pytest.raises(StoreError, match="cannot store sweep 's1'"):
        store.sweeps.create("s1", PARAMS, None, "sim")  # ids are unique
    with pytest.raises(UnknownIdError):
        store.sweeps.append_block("nope", 0, block(5))
    with pytest.raises(UnknownIdError):
        store.sweeps.read_columns("nope")


def test_running_sweeps_are_interrupted_at_reopen_and_their_blocks_kept(db_path):
    store = Store.open(db_path)
    store.sweeps.create("s1", PARAMS, None, "sim")
    store.sweeps.append_block("s1", 0, block(20))
    store.sweeps.create("s2", PARAMS, None, "sim")
    store.sweeps.finish("s2", "done")
    store.close()  # the process "dies" with s1 still recording

    store = Store.open(db_path)
    try:
        s1 = store.sweeps.get("s1")
        assert s1.state == "interrupted" and "restart" in s1.message
        assert store.sweeps.get("s2").state == "done"
        np.testing.assert_array_equal(store.sweeps.read_columns("s1")["time_s"], block(20)["time_s"])
        assert [s.sweep_id for s in store.sweeps.list()] == ["s2", "s1"]
        assert store.events.list(kind="recovery")[0].detail == {"sweeps": 1, "jobs": 0}
    finally:
        store.close()


def test_a_killed_writer_loses_no_acknowledged_block(db_path):
    # a separate process appends blocks, says which ones were acknowledged, and is killed mid-sweep
    script = textwrap.dedent(
        f"""
        import numpy as np
        from afm.store import Store
        s = Store.open({str(db_path)!r})
        s.sweeps.create("s1", {{"omega_rad_s": 1, "amplitude_m": 1e-7, "cycles": 1}}, None, "sim")
        cols = {{c: np.zeros(200) for c in {SWEEP_RECORDED_COLUMNS!r}}}
        i = 0
        while True:
            s.sweeps.append_block("s1", i, cols)
            print(i, flush=True)
            i += 1
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    acked = -1
    while acked < 20:
        acked = int(proc.stdout.readline())
    proc.kill()
    proc.wait()
    store = Store.open(db_path)
    try:
        rec = store.sweeps.get("s1")
        assert rec.state == "interrupted"
        assert rec.n_blocks >= acked + 1
        assert len(store.sweeps.read_columns("s1")["z_m"]) == rec.n_samples == 200 * rec.n_blocks
    finally:
        store.close()


def test_unfinished_jobs_fail_at_reopen(db_path):
    store = Store.open(db_path)
    store.jobs.create("running", "design", {})
    store.jobs.start("running")
    store.jobs.progress("running", 0.4, "c1 iteration 1")
    store.jobs.create("queued", "design", {})
    store.jobs.create("done", "design", {})
    store.jobs.finish("done", "cancelled", "cancelled by tests")
    store.close()

    store = Store.open(db_path)
    try:
        r = store.jobs.get("running")
        assert (r.state, r.message, r.progress) == ("failed", "interrupted by a service restart", 0.4)
        assert r.finished_at is not None
        assert store.jobs.get("queued").message == "interrupted by a service restart before it started"
        assert store.jobs.get("done").state == "cancelled"
    finally:
        store.close()


def test_job_progress_never_goes_back_and_finished_jobs_stay_finished(store):
    store.jobs.create("j", "design", {"name": "x"})
    store.jobs.start("j")
    store.jobs.progress("j", 0.5, "half")
    store.jobs.progress("j", 0.3, "later message")
    j = store.jobs.get("j")
    assert (j.progress, j.message, j.spec) == (0.5, "later message", {"name": "x"})
    store.jobs.finish("j", "done", "done", result_id=None)
    assert store.jobs.get("j").progress == 1.0
    with pytest.raises(StoreError, match="is done; it cannot become cancelled"):
        store.jobs.finish("j", "cancelled", "too late")
    with pytest.raises(StoreError, match="not a finished job state"):
        store.jobs.finish("j", "running", "no")


def test_a_failed_transaction_stores_nothing(store):
    from afm.store import DesignMeta

    meta = DesignMeta("n", True, 5, 5, [])
    with pytest.raises(StoreError, match="cannot store design 'd1': UNIQUE constraint failed"), store.db.transaction():
        store.designs.add("d1", "{}", meta, "job")
        store.designs.add("d1", "{}", meta, "job")  # duplicate id: the whole transaction rolls back
    assert not store.designs.exists("d1")


def test_events_keep_origin_and_detail(store):
    store.log_event("retract", "operator retract", origin="alice", detail={"z_m": np.float32(1.5), "df": np.inf})
    store.log_event("lease_acquired", "taken", origin="bob")
    ev = store.events.list(kind="retract")
    assert len(ev) == 1 and ev[0].origin == "alice" and ev[0].detail == {"z_m": 1.5, "df": None}
    assert [e.kind for e in store.events.list()] == ["lease_acquired", "retract"]
    with pytest.raises(StoreError, match="event detail cannot be stored as JSON"):
        store.log_event("x", "y", detail={"obj": object()})


def test_closed_store_refuses_work(db_path):
    store = Store.open(db_path)
    store.close()
    with pytest.raises(StoreError, match="closed"):
        store.designs.list()
    Store.open(db_path).close()  # and the lock was released
