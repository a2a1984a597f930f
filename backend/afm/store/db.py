"""The service's SQLite database: connections, transactions, schema migrations.

One file (``DATA_DIR/afm.sqlite3``) in WAL mode: readers never block the
writer, so a large read (a long sweep exported as CSV) does not delay the
loop thread committing the next block. Each thread gets its own connection
(sqlite3 connections must not be shared by concurrent threads); writes are
serialised by SQLite itself (``BEGIN IMMEDIATE`` plus a busy timeout).

The schema is versioned: ``schema_version`` holds the number of migrations
applied, and :data:`MIGRATIONS` lists them in order. Opening a database
applies the missing ones, each in its own transaction, so an old file is
brought up to date and a failed migration leaves it at the previous version.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import sqlite3
import threading
import weakref
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from afm.documents import plain_data
from afm.errors import AFMError


class StoreError(AFMError):
    """The database cannot do what was asked (closed, in use, inconsistent request)."""


class UnknownIdError(StoreError):
    """No record has this id (the service answers 404)."""


def _v1_designs_and_jobs(conn: sqlite3.Connection) -> None:
    conn.execute(
        """CREATE TABLE designs (
            design_id TEXT PRIMARY KEY,
            name TEXT NOT NULL,
            created_at REAL NOT NULL,
            source TEXT NOT NULL CHECK (source IN ('bundled', 'job')),
            meets_specs INTEGER NOT NULL,
            c1_order INTEGER NOT NULL,
            c2_order INTEGER NOT NULL,
            summary TEXT NOT NULL,
            document TEXT NOT NULL
        )"""
    )
    conn.execute(
        """CREATE TABLE jobs (
            job_id TEXT PRIMARY KEY,
            kind TEXT NOT NULL,
            state TEXT NOT NULL CHECK (state IN ('queued', 'running', 'done', 'failed', 'cancelled')),
            progress REAL NOT NULL DEFAULT 0,
            message TEXT NOT NULL DEFAULT '',
            result_id TEXT REFERENCES designs (design_id),
            created_at REAL NOT NULL,
            finished_at REAL,
            spec TEXT NOT NULL
        )"""
    )
    conn.execute("CREATE INDEX jobs_created ON jobs (created_at)")


def _v2_events(conn: sqlite3.Connection) -> None:
    conn.execute(
        """CREATE TABLE events (
            event_id INTEGER PRIMARY KEY AUTOINCREMENT,
            time REAL NOT NULL,
            kind TEXT NOT NULL,
            origin TEXT NOT NULL,
            message TEXT NOT NULL,
            detail TEXT NOT NULL DEFAULT '{}'
        )"""
    )
    conn.execute("CREATE INDEX events_kind_time ON events (kind, time)")


def _v3_sweeps(conn: sqlite3.Connection) -> None:
    conn.execute(
        """CREATE TABLE sweeps (
            sweep_id TEXT PRIMARY KEY,
            state TEXT NOT NULL CHECK (state IN ('running', 'done', 'failed', 'interrupted')),
            params TEXT NOT NULL,
            design_id TEXT,
            model_desc TEXT NOT NULL,
            created_at REAL NOT NULL,
            finished_at REAL,
            message TEXT NOT NULL DEFAULT '',
            summary TEXT NOT NULL DEFAULT '{}',
            n_blocks INTEGER NOT NULL DEFAULT 0,
            n_samples INTEGER NOT NULL DEFAULT 0
        )"""
    )
    conn.execute(
        """CREATE TABLE sweep_blocks (
            sweep_id TEXT NOT NULL REFERENCES sweeps (sweep_id) ON DELETE CASCADE,
            block_index INTEGER NOT NULL,
            n_samples INTEGER NOT NULL,
            data BLOB NOT NULL,
            PRIMARY KEY (sweep_id, block_index)
        )"""
    )


def _v4_settings(conn: sqlite3.Connection) -> None:
    # small persistent settings of the service, e.g. the design last loaded into the live loop
    conn.execute("CREATE TABLE settings (key TEXT PRIMARY KEY, value TEXT NOT NULL)")


#: ordered schema migrations; version N means the first N have been applied.
#: Never edit a released one: append a new function instead.
MIGRATIONS: tuple[Callable[[sqlite3.Connection], None], ...] = (
    _v1_designs_and_jobs,
    _v2_events,
    _v3_sweeps,
    _v4_settings,
)
SCHEMA_VERSION = len(MIGRATIONS)


def schema_version(conn: sqlite3.Connection) -> int:
    """Number of migrations applied to the database behind ``conn`` (0: empty file)."""
    has_table = conn.execute("SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'schema_version'").fetchone()
    if not has_table:
        return 0
    row = conn.execute("SELECT version FROM schema_version").fetchone()
    return int(row[0]) if row else 0


def migrate(conn: sqlite3.Connection, target: int = SCHEMA_VERSION) -> list[int]:
    """Apply the missing migrations up to ``target``, one transaction each.

    ``conn`` must be in autocommit mode (``isolation_level=None``).

    Returns
    -------
    list of int
        The versions reached, in order (empty when already up to date).

    Raises
    ------
    StoreError
        The file was written by a newer version of the software.
    """
    current = schema_version(conn)
    if current > SCHEMA_VERSION:
        raise StoreError(
            f"the database has schema version {current}, newer than this software's {SCHEMA_VERSION}; "
            "upgrade afm or point --data at another folder"
        )
    applied = []
    for version in range(current + 1, target + 1):
        conn.execute("BEGIN IMMEDIATE")
        try:
            MIGRATIONS[version - 1](conn)
            conn.execute("CREATE TABLE IF NOT EXISTS schema_version (version INTEGER NOT NULL)")
            conn.execute("DELETE FROM schema_version")
            conn.execute("INSERT INTO schema_version (version) VALUES (?)", (version,))
            conn.execute("COMMIT")
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        applied.append(version)
    return applied


class _Connection(sqlite3.Connection):
    """A connection that can be weakly referenced (the base type cannot)."""


def connect(path: str | Path) -> sqlite3.Connection:
    """A connection configured as every part of the store expects.

    Autocommit mode (transactions are explicit), rows as :class:`sqlite3.Row`,
    foreign keys on, ``synchronous=FULL`` so that a committed block survives
    a power cut too, and a busy timeout so that two writers wait for each
    other instead of failing.
    """
    conn = sqlite3.connect(path, isolation_level=None, check_same_thread=False, factory=_Connection)
    conn.row_factory = sqlite3.Row
    conn.execute("PRAGMA foreign_keys = ON")
    conn.execute("PRAGMA synchronous = FULL")
    conn.execute("PRAGMA busy_timeout = 10000")
    return conn


class Database:
    """The open database file: per-thread connections and explicit transactions.

    Parameters
    ----------
    path : Path
        The SQLite file (created if missing). A lock file beside it
        (``<path>.lock``) makes sure only one process owns the data at a
        time: a second service on the same folder would otherwise mark the
        first one's running sweeps as interrupted.

    Raises
    ------
    StoreError
        The folder is locked by another process, or the file is not a
        database this version can use.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._lock_fd = _acquire_lock(self.path.with_name(self.path.name + ".lock"))
        self._local = threading.local()
        self._all: weakref.WeakSet[sqlite3.Connection] = weakref.WeakSet()
        self._guard = threading.Lock()
        self._closed = False
        try:
            conn = self.connection()
            mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
            if mode != "wal":
                raise StoreError(f"{self.path}: cannot switch the database to WAL mode (got {mode!r})")
            check_integrity(conn, self.path)
            migrate(conn)
        except sqlite3.DatabaseError as exc:
            self.close()
            if _read_only(self.path):
                raise StoreError(_read_only_message(self.path)) from None
            raise StoreError(f"{self.path} is not a usable SQLite database: {exc}") from None
        except BaseException:
            self.close()
            raise

    def connection(self) -> sqlite3.Connection:
        """This thread's connection (opened on first use).

        A thread's connection is dropped with the thread (thread-local), so
        the short-lived worker threads of the web server do not accumulate
        open files.
        """
        conn = getattr(self._local, "conn", None)
        if conn is None:
            with self._guard:
                if self._closed:
                    raise StoreError("the store is closed")
                conn = connect(self.path)
                self._all.add(conn)
            self._local.conn = conn
            self._local.depth = 0
        return conn

    @contextmanager
    def inserting(self, what: str, record_id: str) -> Iterator[sqlite3.Connection]:
        """A transaction for inserting ``record_id``: a duplicate id is a :class:`StoreError`."""
        try:
            with self.transaction() as conn:
                yield conn
        except sqlite3.IntegrityError as exc:
            raise StoreError(f"cannot store {what} {record_id!r}: {exc}") from None

    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """``with db.transaction() as conn:`` runs its body atomically.

        Nested uses in the same thread join the outer transaction, so a
        repository method can be composed with others into one commit.
        """
        conn = self.connection()
        if self._local.depth:
            self._local.depth += 1
            try:
                yield conn
            finally:
                self._local.depth -= 1
            return
        conn.execute("BEGIN IMMEDIATE")
        self._local.depth = 1
        try:
            yield conn
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        else:
            conn.execute("COMMIT")
        finally:
            self._local.depth = 0

    def query(self, sql: str, params: tuple = ()) -> list[sqlite3.Row]:
        """Rows of a read-only statement, on this thread's connection."""
        return self.connection().execute(sql, params).fetchall()

    def close(self) -> None:
        """Close every connection and release the folder lock (idempotent)."""
        with self._guard:
            if self._closed:
                return
            self._closed = True
            for conn in list(self._all):
                conn.close()
        self._local = threading.local()
        os.close(self._lock_fd)


#: problems of ``PRAGMA quick_check`` quoted in the refusal (a damaged file may have thousands)
QUICK_CHECK_SHOWN = 3


def check_integrity(conn: sqlite3.Connection, path: Path) -> None:
    """``PRAGMA quick_check`` at open: a damaged file is refused with what is wrong, not served until a 500.

    Raises
    ------
    StoreError
        The check found problems (the first few are quoted) or could not read the file.
    """
    try:
        rows = [r[0] for r in conn.execute(f"PRAGMA quick_check({QUICK_CHECK_SHOWN})").fetchall()]
    except sqlite3.DatabaseError as exc:
        rows = [str(exc)]
    if rows == ["ok"]:
        return
    raise StoreError(
        f"the database {path} is damaged (PRAGMA quick_check: {'; '.join(rows)}): the service does not start on "
        "it. Restore it from a backup, or move it away (with its -wal and -shm files) to start with an empty "
        "database; `sqlite3 afm.sqlite3 .recover` may save what is readable"
    )


def _read_only(path: Path) -> bool:
    folder = path.parent
    return (folder.is_dir() and not os.access(folder, os.W_OK)) or (path.exists() and not os.access(path, os.W_OK))


def _read_only_message(path: Path) -> str:
    return (
        f"the data folder {path.parent} is read-only: the service writes its database ({path.name}) there; "
        "make the folder and its files writable by this user, or use another folder (--data)"
    )


def _acquire_lock(path: Path) -> int:
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
    except OSError as exc:
        if _read_only(path.with_suffix("")) or exc.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
            raise StoreError(_read_only_message(path.with_suffix(""))) from None
        raise StoreError(f"cannot create the lock file {path}: {exc.strerror}") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise StoreError(
            f"{path.parent} is in use by another afm process (lock {path.name} is held); "
            "stop it or use another data folder"
        ) from None
    return fd


def to_json(value: object, what: str) -> str:
    """Serialise ``value`` for a JSON column.

    Numpy scalars and arrays become plain numbers and lists; non-finite
    numbers become ``null`` (JSON has no NaN, and a detail such as "max
    slope" may legitimately be undefined).

    Raises
    ------
    StoreError
        ``value`` holds something JSON cannot represent (the message names ``what``).
    """
    try:
        return json.dumps(plain_data(value), allow_nan=False, separators=(",", ":"))
    except (TypeError, ValueError) as exc:
        raise StoreError(f"{what} cannot be stored as JSON: {exc}") from None
