"""SQLite persistence of sessions, their plans and their jobs, under one data directory.

Layout of a data directory (nothing else is ever written there, and no file name comes from a
request)::

    DATA_DIR/glossplan.sqlite3      the database (WAL journal: -wal and -shm files beside it)
    DATA_DIR/server.lock            held (flock) by the one process that uses the directory
    DATA_DIR/scratch/               temporary folders of exporters that can only write files
                                    (named glossplan-export-*; those left by a process that
                                    died are removed when a store opens, nothing else; must
                                    be a real directory: a link there is refused, never
                                    followed)

Tables:

- ``sessions(id, token_sha256, created)``: the token itself is never stored, only its SHA-256.
- ``steps(session_id, idx, name, inputs, summary, job_id, created)``: the plan, one row per
  completed step; ``inputs`` and ``summary`` are JSON (millimetres, as in case files).
- ``jobs(id, session_id, kind, step, inputs, status, message, error, created, updated,
  error_code, error_type)``: ``error_code`` and ``error_type`` of a failed job as
  :mod:`app.worker` sets them (added to a database of an older version when it opens; its
  older failed jobs read ``None`` there).

Durability: a step row is inserted in the same transaction that marks its job ``done``, with
``synchronous=FULL``, so a step is either saved and done or absent. Opening a store marks every
job still ``queued`` or ``running`` as ``interrupted``: those are jobs of a process that died
(the lock file guarantees that no other live process owns them).
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import shutil
import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import platformdirs

log = logging.getLogger(__name__)

DB_NAME = "glossplan.sqlite3"
LOCK_NAME = "server.lock"
SCRATCH_NAME = "scratch"
SCRATCH_PREFIX = "glossplan-export-"
"""Prefix of the temporary folders in ``scratch/``: a store removes only those (a data
directory may be an existing folder whose own ``scratch/`` holds someone's files)."""
LIVE_JOB_STATUSES = ("queued", "running")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS sessions (
    id TEXT PRIMARY KEY,
    token_sha256 TEXT NOT NULL,
    created REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS steps (
    session_id TEXT NOT NULL REFERENCES sessions(id),
    idx INTEGER NOT NULL,
    name TEXT NOT NULL,
    inputs TEXT NOT NULL,
    summary TEXT NOT NULL,
    job_id TEXT,
    created REAL NOT NULL,
    PRIMARY KEY (session_id, idx)
);
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY,
    session_id TEXT NOT NULL REFERENCES sessions(id),
    kind TEXT NOT NULL,
    step TEXT,
    inputs TEXT NOT NULL,
    status TEXT NOT NULL,
    message TEXT NOT NULL DEFAULT '',
    error TEXT,
    created REAL NOT NULL,
    updated REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS jobs_by_session ON jobs(session_id, created);
"""
_JOB_COLUMNS_ADDED = {"error_code": "TEXT", "error_type": "TEXT"}
"""Columns of ``jobs`` added after its first version (``ALTER TABLE ... ADD COLUMN`` on open)."""


class StoreError(RuntimeError):
    """The data directory cannot be used (locked by another process, not writable)."""


def default_data_dir() -> Path:
    """The user's data directory for glossplan (platformdirs)."""
    return Path(platformdirs.user_data_dir("glossplan", appauthor=False))


@dataclass(frozen=True)
class StepRecord:
    """One completed plan step: its name, its recorded inputs and its result summary (JSON
    values, millimetres)."""

    name: str
    inputs: dict
    summary: dict


@dataclass(frozen=True)
class JobRecord:
    id: str
    session_id: str
    kind: str
    step: str | None
    inputs: dict
    status: str
    message: str
    error: str | None
    created: float
    updated: float
    error_code: str | None = None
    error_type: str | None = None


class Store:
    """The database of one data directory. Thread-safe: one connection behind a lock.

    ``Store(data_dir)`` creates the directory if needed, takes its lock (raises
    :class:`StoreError` if another process holds it) and marks the jobs of a dead process
    ``interrupted`` (their count is :attr:`recovered_jobs`).
    """

    def __init__(self, data_dir: str | os.PathLike | None = None):
        self.data_dir = Path(data_dir) if data_dir is not None else default_data_dir()
        try:
            self.data_dir.mkdir(parents=True, exist_ok=True)
            if self.scratch_dir.is_symlink() or (
                self.scratch_dir.exists() and not self.scratch_dir.is_dir()
            ):
                raise StoreError(
                    f"cannot use data directory {self.data_dir}: {self.scratch_dir} must be a "
                    "plain directory, not a link or a file; remove it"
                )
            self.scratch_dir.mkdir(exist_ok=True)
            self._lock_file = open(self.data_dir / LOCK_NAME, "a+")  # noqa: SIM115
        except OSError as exc:
            raise StoreError(f"cannot use data directory {self.data_dir}: {exc}") from exc
        try:
            fcntl.flock(self._lock_file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._lock_file.close()
            raise StoreError(
                f"data directory {self.data_dir} is in use by another glossplan process"
            ) from None
        for leftover in self.scratch_dir.glob(SCRATCH_PREFIX + "*"):  # a process died mid-export
            if leftover.is_dir() and not leftover.is_symlink():
                shutil.rmtree(leftover, ignore_errors=True)
            else:
                leftover.unlink(missing_ok=True)  # a link goes, never what it points to
        self._lock = threading.Lock()
        try:
            self._conn = sqlite3.connect(
                self.data_dir / DB_NAME, check_same_thread=False, isolation_level=None
            )
            self._conn.execute("PRAGMA journal_mode=WAL")
            self._conn.execute("PRAGMA synchronous=FULL")
            self._conn.execute("PRAGMA foreign_keys=ON")
            self._conn.executescript(_SCHEMA)
            self._add_job_columns()
            self.recovered_jobs = self._recover()
        except sqlite3.Error as exc:  # not a database, a folder in its place, ...
            fcntl.flock(self._lock_file, fcntl.LOCK_UN)
            self._lock_file.close()
            raise StoreError(
                f"cannot use data directory {self.data_dir}: its database "
                f"{self.data_dir / DB_NAME} cannot be opened ({exc}); move it away to start "
                "with an empty one"
            ) from None

    @property
    def scratch_dir(self) -> Path:
        return self.data_dir / SCRATCH_NAME

    def close(self) -> None:
        with self._lock:
            self._conn.close()
            fcntl.flock(self._lock_file, fcntl.LOCK_UN)
            self._lock_file.close()

    def _transaction(self):
        return _Transaction(self._conn)

    def _add_job_columns(self) -> None:
        with self._lock, self._transaction() as c:
            have = {row[1] for row in c.execute("PRAGMA table_info(jobs)")}
            for name, kind in _JOB_COLUMNS_ADDED.items():
                if name not in have:
                    c.execute(f"ALTER TABLE jobs ADD COLUMN {name} {kind}")

    def _recover(self) -> int:
        with self._lock, self._transaction() as c:
            cur = c.execute(
                "UPDATE jobs SET status='interrupted', updated=?, "
                "message='the server stopped before this job finished' "
                f"WHERE status IN {LIVE_JOB_STATUSES}",
                (time.time(),),
            )
            return cur.rowcount

    # sessions

    def create_session(self, session_id: str, token_sha256: str) -> None:
        with self._lock, self._transaction() as c:
            c.execute(
                "INSERT INTO sessions(id, token_sha256, created) VALUES (?, ?, ?)",
                (session_id, token_sha256, time.time()),
            )

    def token_sha256(self, session_id: str) -> str | None:
        """The stored token digest of a session, or None if there is no such session."""
        with self._lock:
            row = self._conn.execute(
                "SELECT token_sha256 FROM sessions WHERE id=?", (session_id,)
            ).fetchone()
        return None if row is None else row[0]

    # plans

    def steps(self, session_id: str) -> list[StepRecord]:
        with self._lock:
            rows = self._conn.execute(
                "SELECT name, inputs, summary FROM steps WHERE session_id=? ORDER BY idx",
                (session_id,),
            ).fetchall()
        return [StepRecord(n, json.loads(i), json.loads(s)) for n, i, s in rows]

    def commit_step(
        self,
        session_id: str,
        index: int,
        record: StepRecord,
        job_id: str,
        now: float | None = None,
    ) -> None:
        """Save plan step ``index`` and mark its job done (at Unix time ``now``, default: now),
        atomically."""
        now = time.time() if now is None else now
        with self._lock, self._transaction() as c:
            c.execute(
                "INSERT INTO steps(session_id, idx, name, inputs, summary, job_id, created) "
                "VALUES (?, ?, ?, ?, ?, ?, ?)",
                (
                    session_id,
                    index,
                    record.name,
                    _dumps(record.inputs),
                    _dumps(record.summary),
                    job_id,
                    now,
                ),
            )
            c.execute(
                "UPDATE jobs SET status='done', message='done', updated=? WHERE id=?",
                (now, job_id),
            )

    def replace_plan(
        self, session_id: str, records: list[StepRecord], job_id: str, now: float | None = None
    ) -> None:
        """Replace the whole plan and mark the replay job done (at Unix time ``now``, default:
        now), atomically."""
        now = time.time() if now is None else now
        with self._lock, self._transaction() as c:
            c.execute("DELETE FROM steps WHERE session_id=?", (session_id,))
            c.executemany(
                "INSERT INTO steps(session_id, idx, name, inputs, summary, job_id, created) "
                "VALUES (?, ?, ?, ?, ?, ?, ?)",
                [
                    (session_id, i, r.name, _dumps(r.inputs), _dumps(r.summary), job_id, now)
                    for i, r in enumerate(records)
                ],
            )
            c.execute(
                "UPDATE jobs SET status='done', message='done', updated=? WHERE id=?",
                (now, job_id),
            )

    def delete_step(self, session_id: str, index: int) -> None:
        """Remove plan step ``index`` (the last one: undo)."""
        with self._lock, self._transaction() as c:
            c.execute("DELETE FROM steps WHERE session_id=? AND idx=?", (session_id, index))

    # jobs

    def add_job(self, job: JobRecord) -> None:
        with self._lock, self._transaction() as c:
            c.execute(
                "INSERT INTO jobs(id, session_id, kind, step, inputs, status, message, error, "
                "created, updated, error_code, error_type) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    job.id,
                    job.session_id,
                    job.kind,
                    job.step,
                    _dumps(job.inputs),
                    job.status,
                    job.message,
                    job.error,
                    job.created,
                    job.updated,
                    job.error_code,
                    job.error_type,
                ),
            )

    def update_job(
        self,
        job_id: str,
        status: str,
        message: str,
        error: str | None,
        error_code: str | None = None,
        error_type: str | None = None,
    ) -> None:
        with self._lock, self._transaction() as c:
            c.execute(
                "UPDATE jobs SET status=?, message=?, error=?, error_code=?, error_type=?, "
                "updated=? WHERE id=?",
                (status, message, error, error_code, error_type, time.time(), job_id),
            )

    def jobs(self, session_id: str) -> list[JobRecord]:
        """All jobs of a session, oldest first."""
        with self._lock:
            rows = self._conn.execute(
                "SELECT id, session_id, kind, step, inputs, status, message, error, created, "
                "updated, error_code, error_type FROM jobs WHERE session_id=? "
                "ORDER BY created, rowid",
                (session_id,),
            ).fetchall()
        return [_job_record(r) for r in rows]


def _job_record(row) -> JobRecord:
    """A stored job. Its inputs are a record of what it was asked, not of the plan: where they
    cannot be read back (a damaged row) they read as ``{}``, so the session's state and its
    other requests still answer (the row made every state read raise; a worker thread died
    on it and an undo answered 500 after it was done)."""
    try:
        inputs = json.loads(row[4])
    except (TypeError, ValueError, RecursionError):
        log.warning("job %s: its stored inputs are unreadable; read as {}", row[0])
        inputs = {}
    return JobRecord(
        id=row[0],
        session_id=row[1],
        kind=row[2],
        step=row[3],
        inputs=inputs,
        status=row[5],
        message=row[6],
        error=row[7],
        created=row[8],
        updated=row[9],
        error_code=row[10],
        error_type=row[11],
    )


def _dumps(value) -> str:
    return json.dumps(value, separators=(",", ":"), allow_nan=False)


class _Transaction:
    """``BEGIN IMMEDIATE`` ... ``COMMIT`` (``ROLLBACK`` on error) on an autocommit
    connection."""

    def __init__(self, conn: sqlite3.Connection):
        self._conn = conn

    def __enter__(self) -> sqlite3.Connection:
        self._conn.execute("BEGIN IMMEDIATE")
        return self._conn

    def __exit__(self, exc_type, exc, tb) -> None:
        self._conn.execute("ROLLBACK" if exc_type else "COMMIT")
