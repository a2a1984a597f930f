"""Issue 10, item 4: a full disk is a fault the sweep, its CSV and the events report, not a log line.

The disk is really full: the data folder is a 4 MB tmpfs (the issue's
reproduction), so SQLite's writes fail with SQLITE_FULL ("database or disk
is full") as they would on a full partition. No part is mocked.
"""

from __future__ import annotations

import asyncio
import json
import threading
import time
from pathlib import Path

import httpx
import pytest
from websockets.sync.client import connect

from afm.service.live import EventHub, Writer
from afm.service.retract import write_audit
from afm.store import Store
from afm_shared.sweep_csv import read_sweep_csv
from afm_ui.backend_client import parse_message
from afm_ui.state import notification_for
from tests.aio import run_in_own_loop
from tests.security.conftest import small_filesystem
from tests.service.conftest import serve_cli, wait_loop

pytestmark = pytest.mark.slow

FULL = "database or disk is full"


class EventStream:
    """The events of ``/ws/telemetry``, collected on a thread until :meth:`close`."""

    def __init__(self, url: str):
        self.events: list[dict] = []
        self._ws = connect(url.replace("http", "ws") + "/ws/telemetry?rate_hz=10", compression=None)
        self._ws.recv()  # the hello: subscribed from here on
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            for text in self._ws:
                msg = json.loads(text)
                if msg["type"] == "event":
                    self.events.append(msg)
        except Exception:  # closed by close()
            return

    def kinds(self) -> list[str]:
        return [e["kind"] for e in self.events]

    def wait_for(self, kind: str, timeout_s: float = 60) -> dict:
        deadline = time.monotonic() + timeout_s
        while True:
            for e in list(self.events):
                if e["kind"] == kind:
                    return e
            assert time.monotonic() < deadline, f"no {kind} event; seen {self.kinds()}"
            time.sleep(0.05)

    def close(self) -> None:
        self._ws.close()
        self._thread.join(10)


def test_a_full_disk_ends_the_sweep_failed_with_the_reason_in_the_api_the_csv_and_the_events(small_disk):
    # the case: 5 cycles recorded at 50 kHz (~314 000 samples, 18 MB) into a 4 MB data folder
    with serve_cli(small_disk) as svc, svc.client("operator") as op:
        stream = EventStream(svc.url)
        try:
            op.post("/api/loop/land", json={}).raise_for_status()
            wait_loop(op, lambda s: s["mode"] == "in_contact_region")
            r = op.post(
                "/api/sweeps", json={"omega_rad_s": 5.0, "amplitude_m": 150e-9, "cycles": 5, "record_rate_hz": 50000}
            )
            assert r.status_code == 202, r.text
            sid = r.json()["sweep_id"]
            stream.wait_for("sweep_done")
        finally:
            stream.close()
        # at once: the fault is announced while the sweep runs, before the loop reports its end
        kinds = stream.kinds()
        assert "storage_fault" in kinds and kinds.index("storage_fault") < kinds.index("sweep_done"), kinds
        fault = stream.events[kinds.index("storage_fault")]
        assert fault["detail"]["reason"] == FULL and fault["detail"]["sweep_id"] == sid
        assert FULL in fault["message"] and sid in fault["message"]
        assert kinds.count("storage_fault") <= 2  # the sweep's, perhaps the audit log's: not one per block
        # the UI parses it and raises a red notification that stays until dismissed
        ui_event = parse_message(json.dumps(fault))
        assert notification_for(ui_event) == ("Storage fault: not recorded", fault["message"], "red")

        # failed from the fault on (whether or not the full disk took the loop's verdict after it)
        s = op.get(f"/api/sweeps/{sid}").json()
        assert s["state"] == "failed", s
        assert s["message"].startswith("storage fault: " + FULL)
        stored = s["n_samples"]
        print(f"\n4 MB data folder: {stored} samples stored of the sweep's ~314 000; {s['message']}")
        assert 0 < stored < 5 * 2 * 3.14159 / 5.0 * 50000 / 2  # well short of the sweep

        csv = op.get(f"/api/sweeps/{sid}.csv")
        assert csv.status_code == 200
        meta, cols = read_sweep_csv(csv.text)
        assert meta["state"] == "failed" and meta["partial"] == "true"
        assert FULL in meta["message"] and FULL in meta["storage_fault"]
        assert len(cols["time_s"]) == stored  # the stored beginning, without a gap
        listed = {x["sweep_id"]: x for x in op.get("/api/sweeps").json()}
        assert listed[sid]["state"] == "failed"

        # the disk is still full: a new sweep runs (202) and fails at its first block, with the reason
        wait_loop(op, lambda s: s["mode"] == "in_contact_region")
        r = op.post("/api/sweeps", json={"omega_rad_s": 5.0, "amplitude_m": 150e-9, "cycles": 1})
        assert r.status_code == 202, r.text
        sid2 = r.json()["sweep_id"]
        deadline = time.monotonic() + 30
        while (s2 := op.get(f"/api/sweeps/{sid2}").json())["state"] == "running":
            assert time.monotonic() < deadline, s2
            time.sleep(0.1)
        assert s2["state"] == "failed" and FULL in s2["message"] and s2["n_samples"] == 0
        meta2, cols2 = read_sweep_csv(op.get(f"/api/sweeps/{sid2}.csv").text)
        assert meta2["partial"] == "true" and len(cols2["time_s"]) == 0


def test_a_sweep_the_full_store_cannot_even_register_is_served_failed_from_memory(tmp_path):
    from afm.service.live import SweepRecorder

    with small_filesystem(tmp_path / "disk", "1m") as disk:
        store = Store.open(disk / "afm.sqlite3")
        writer = Writer()
        hub = EventHub(store, writer)
        try:
            _fill(disk / "ballast")
            # small inserts still fit in the pages the database already has; sooner or later one does not
            for i in range(10000):
                rec = SweepRecorder(store, writer, f"s{i}", _params(), None, "test", events=hub)
                rec.open()
                if rec.fault is not None:
                    break
            assert rec.fault is not None and "nothing of it is stored" in rec.fault and FULL in rec.fault
            got = store.sweeps.get(rec.sweep_id)
            assert got.state == "failed" and got.n_samples == 0
            assert rec.sweep_id in {r.sweep_id for r in store.sweeps.list(limit=10)}
            assert len(store.sweeps.read_columns(rec.sweep_id)["time_s"]) == 0
            rec.done("done", "", {})
            writer.flush()
            assert store.sweeps.get(rec.sweep_id).message == rec.fault + "; the loop reported: done"
        finally:
            writer.close()
            store.close()


def test_the_store_keeps_the_fault_after_a_restart_when_it_could_write_it(tmp_path):
    """The mark is in the database as soon as the disk takes it: a restart does not make the sweep complete."""
    from afm.service.live import SweepRecorder

    with small_filesystem(tmp_path / "disk", "1m") as disk:
        store = Store.open(disk / "afm.sqlite3")
        writer = Writer()
        hub = EventHub(store, writer)
        rec = SweepRecorder(store, writer, "s1", _params(), None, "test", events=hub)
        rec.open()
        ballast = disk / "ballast"
        _fill(ballast)  # the disk is full from here on
        import numpy as np

        n = 20000
        cols = {
            "time_s": np.arange(n) * 2e-5, "z_ref_m": np.zeros(n), "z_m": np.zeros(n), "delta_f_hz": np.zeros(n),
            "u_v": np.zeros(n), "branch": np.zeros(n, np.int8), "cycle": np.zeros(n, np.int32),
        }  # fmt: skip
        rec.block(cols)
        writer.flush()
        assert rec.fault is not None and FULL in rec.fault
        live = store.sweeps.get("s1")
        assert live.state == "failed" and live.message == rec.fault
        ballast.unlink()  # space again: the verdict goes in, still failed, the loop's word after the fault
        rec.done("done", "", {})
        writer.close()
        hub_events = store.events.page(10, None, "storage_fault")
        store.close()
        again = Store.open(disk / "afm.sqlite3")
        try:
            rec2 = again.sweeps.get("s1")
            assert rec2.state == "failed" and rec2.message.startswith(rec.fault)
            assert "the loop reported: done" in rec2.message
        finally:
            again.close()
        assert [e.kind for e in hub_events] in ([], ["storage_fault"])


def test_writer_reports_a_failed_write_to_whoever_submitted_it(tmp_path):
    writer = Writer()
    try:
        errors: list[BaseException] = []

        def fail() -> None:
            raise OSError(28, "No space left on device")

        fut = writer.submit(fail, on_error=errors.append)
        assert isinstance(fut.exception(10), OSError) and errors and errors[0] is fut.exception()
        assert writer.submit(lambda: 42).result(10) == 42  # the writes after it still run
    finally:
        writer.close()
    late = writer.submit(lambda: 1)
    assert "stopped" in str(late.exception(0))


def test_record_returns_a_warning_when_the_audit_write_fails_and_none_when_it_is_written(tmp_path):
    with small_filesystem(tmp_path / "disk", "1m") as disk:
        store = Store.open(disk / "afm.sqlite3")
        writer = Writer()
        hub = EventHub(store, writer)
        try:
            assert hub.record("retract", "retract requested: test", origin="alice") is None
            assert store.events.page(1, None, "retract")[0].origin == "alice"
            _fill(disk / "ballast")
            # a large detail needs new pages: the full disk refuses them
            warning = hub.record("retract", "retract requested: x", origin="bob", detail={"pad": "x" * 200_000})
            assert warning is not None and "the command ran" in warning and FULL in warning
        finally:
            writer.close()
            store.close()


def _params() -> dict:
    return {"omega_rad_s": 5.0, "amplitude_m": 1.5e-7, "cycles": 1, "center_m": None, "record_rate_hz": 50000.0}


def _fill(path: Path) -> None:
    """Take every free byte of the filesystem ``path`` is on (a real ENOSPC when it is full)."""
    with open(path, "wb", buffering=0) as f:
        try:
            while True:
                f.write(b"\0" * 65536)
        except OSError:
            pass
        try:
            while True:
                f.write(b"\0")
        except OSError:
            pass


def test_record_says_when_the_write_did_not_finish_in_time_and_the_retracts_wait_does_not_block_the_loop(tmp_path):
    store = Store.open(tmp_path / "afm.sqlite3")
    writer = Writer()
    hub = EventHub(store, writer)
    busy = threading.Event()
    try:
        writer.submit(busy.wait)  # the writer is stuck on an earlier write (a stalled disk)
        warning = hub.record("retract", "retract requested: stuck", origin="alice", timeout_s=0.2)
        assert warning is not None and "not written within 0.2 s" in warning and "queued" in warning

        async def from_the_event_loop() -> tuple[str | None, int]:
            ticks = 0

            async def tick() -> None:
                nonlocal ticks
                while True:
                    ticks += 1
                    await asyncio.sleep(0)

            ticker = asyncio.create_task(tick())
            late = await write_audit(hub, "land", "landing", "alice", {})
            ticker.cancel()
            return late, ticks

        (state, note), ticks = run_in_own_loop(from_the_event_loop())
        assert state == "pending" and "not on disk yet" in note and ticks > 10  # the loop ran while it waited
        busy.set()
        writer.flush()
        # nothing was lost: both records went in once the writer was free again
        assert {e.kind for e in store.events.page(10, None, None)} >= {"retract", "land"}
        state, _ = run_in_own_loop(write_audit(hub, "selector", "selector on force", "alice", {}))
        assert state in ("written", "pending")
        writer.flush()
        assert "selector" in {e.kind for e in store.events.page(10, None, None)}
    finally:
        busy.set()
        writer.close()
        store.close()


def test_commands_run_on_a_full_disk_and_their_answers_say_the_record_failed(tmp_path):
    """Land answered 500 while the tip was landing; retract answered 500 although it ran, and was not logged."""
    with small_filesystem(tmp_path / "disk", "8m") as disk, serve_cli(disk / "data") as svc, svc.client("op") as op:
        _fill(disk / "ballast")
        # the database's free pages take a few more rows; then every audit write fails
        for _ in range(5000):
            r = httpx.post(f"{svc.url}/api/loop/retract", json={"reason": "x" * 200}, timeout=30)
            assert r.status_code == 200 and r.json()["accepted"] and r.json()["delivered"], r.text
            if r.json()["audit"] == "failed":
                break
        else:
            pytest.fail("the audit log never filled the disk")
        assert any(FULL in w for w in r.json()["warnings"]), r.json()
        deadline = time.monotonic() + 60  # the last of those retracts may still be settling
        while (r := op.post("/api/loop/land", json={"protocol": "protocol-ii"})).status_code == 409:
            assert "retract" in r.text and time.monotonic() < deadline, r.text
            time.sleep(0.1)
        assert r.status_code == 202, r.text  # the command ran ...
        assert FULL in r.headers.get("X-AFM-Warning", ""), r.headers  # ... and the answer says its record did not
        wait_loop(op, lambda st: st["mode"] == "approaching")
        r = httpx.post(f"{svc.url}/api/loop/retract", timeout=30)
        assert r.status_code == 200 and r.json()["audit"] in ("failed", "pending")
        wait_loop(op, lambda st: st["mode"] in ("retracting", "retracted"))
