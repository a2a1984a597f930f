"""Persistent state of the service: one SQLite file in the data folder.

``Store.open(path)`` opens (creating or migrating) the database and repairs
what a previous process left unfinished; the repositories are attributes::

    store = Store.open(data_dir / "afm.sqlite3")
    store.sweeps.create("s1", params, "paper-default", "simulator")
    store.sweeps.append_block("s1", 0, columns)
    store.log_event("retract", "operator retract", origin="alice")
    store.close()
"""

from __future__ import annotations

from pathlib import Path

from afm.store.db import SCHEMA_VERSION, Database, StoreError, UnknownIdError
from afm.store.designs import BUNDLED_DESIGN_ID, DesignMeta, DesignRecord, DesignRepository
from afm.store.events import EventRecord, EventRepository
from afm.store.jobs import JobRecord, JobRepository
from afm.store.settings_kv import SettingsRepository
from afm.store.sweeps import SweepRecord, SweepRepository


class Store:
    """The database and its repositories (``designs``, ``jobs``, ``sweeps``, ``events``, ``settings``).

    Thread-safe: every thread uses its own connection.
    """

    def __init__(self, db: Database):
        self.db = db
        self.designs = DesignRepository(db)
        self.jobs = JobRepository(db)
        self.sweeps = SweepRepository(db)
        self.events = EventRepository(db)
        self.settings = SettingsRepository(db)

    @classmethod
    def open(cls, path: str | Path) -> Store:
        """Open the store at ``path`` and settle what a previous process left behind.

        Sweeps still ``running`` become ``interrupted`` (their blocks stay
        readable); jobs still ``queued`` or ``running`` become ``failed``
        ("interrupted by a service restart"): their worker process died with
        the service that ran them. Both are logged as events.

        The file is checked first (``PRAGMA quick_check``): a damaged
        database is refused at start, with what is wrong, rather than served
        until a read of the damaged pages fails.

        Raises
        ------
        StoreError
            Another process holds the folder, the folder is read-only, or the file is damaged or not a
            database this version can use.
        """
        store = cls(Database(path))
        n_sweeps = store.sweeps.interrupt_running()
        n_jobs = store.jobs.interrupt_unfinished()
        if n_sweeps or n_jobs:
            store.log_event(
                "recovery",
                f"{n_sweeps} sweep(s) marked interrupted, {n_jobs} job(s) marked failed after a restart",
                detail={"sweeps": n_sweeps, "jobs": n_jobs},
            )
        return store

    def log_event(
        self, kind: str, message: str, *, origin: str = "service", detail: dict | None = None, at: float | None = None
    ) -> int:
        """Append to the audit log (see :meth:`EventRepository.log`)."""
        return self.events.log(kind, message, origin=origin, detail=detail, at=at)

    def close(self) -> None:
        self.db.close()


__all__ = [
    "BUNDLED_DESIGN_ID",
    "SCHEMA_VERSION",
    "DesignMeta",
    "DesignRecord",
    "EventRecord",
    "JobRecord",
    "Store",
    "StoreError",
    "SweepRecord",
    "UnknownIdError",
]
