"""Persistence: SQLite (WAL) in the data directory for tokens, jobs, runs, logs and audit.

Frames and figures are files beside the database (``runs/<run id>/``). One connection shared
under a lock: the writes are small and few (a job's rows, log lines in batches), and WAL lets
readers proceed while a write commits. Everything survives a restart; a job that was running
when the server died is marked failed with that reason at the next start.
"""

from __future__ import annotations

import hashlib
import json
import secrets
import sqlite3
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROLES = ("observer", "operator", "planner", "admin")

SCHEMA = """
CREATE TABLE IF NOT EXISTS tokens (
    id TEXT PRIMARY KEY, hash TEXT UNIQUE NOT NULL, role TEXT NOT NULL, label TEXT NOT NULL,
    created REAL NOT NULL, revoked REAL
);
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY, spec TEXT NOT NULL, state TEXT NOT NULL, phase TEXT NOT NULL,
    reason TEXT NOT NULL, created REAL NOT NULL, updated REAL NOT NULL, started REAL,
    ended REAL, run_id TEXT, owner TEXT, idempotency_key TEXT UNIQUE
);
CREATE TABLE IF NOT EXISTS runs (
    id TEXT PRIMARY KEY, job_id TEXT NOT NULL, started REAL NOT NULL, ended REAL,
    state TEXT NOT NULL, summary TEXT NOT NULL, directory TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS logs (
    id INTEGER PRIMARY KEY AUTOINCREMENT, wall REAL NOT NULL, t_s REAL NOT NULL,
    level TEXT NOT NULL, message TEXT NOT NULL, state TEXT NOT NULL, job_id TEXT
);
CREATE TABLE IF NOT EXISTS audit (
    id INTEGER PRIMARY KEY AUTOINCREMENT, wall REAL NOT NULL, actor TEXT NOT NULL,
    role TEXT NOT NULL, action TEXT NOT NULL, detail TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS logs_level ON logs(level);
"""

LEVELS = {"DEBUG": 10, "INFO": 20, "WARNING": 30, "ERROR": 40}


def hash_token(token: str) -> str:
    """SHA-256 of a token: tokens are random 256-bit strings, so a fast hash is enough."""
    return hashlib.sha256(token.encode()).hexdigest()


@dataclass(frozen=True)
class TokenInfo:
    """A stored token (never the token itself)."""

    token_id: str
    role: str
    label: str
    created: float
    revoked: float | None


class Store:
    """The server's database; thread-safe."""

    def __init__(self, data_dir: Path) -> None:
        self.data_dir = Path(data_dir)
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.runs_dir = self.data_dir / "runs"
        self.runs_dir.mkdir(exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(
            self.data_dir / "orchard-servo.sqlite3", check_same_thread=False, isolation_level=None
        )
        self._db.row_factory = sqlite3.Row
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=NORMAL")
        self._db.executescript(SCHEMA)

    def close(self) -> None:
        """Close the database (every write is already committed)."""
        with self._lock:
            self._db.close()

    def _execute(self, sql: str, args: tuple = ()) -> list[sqlite3.Row]:
        with self._lock:
            return self._db.execute(sql, args).fetchall()

    # ----- tokens -------------------------------------------------------------------------

    def create_token(self, role: str, label: str = "") -> tuple[str, TokenInfo]:
        """A new random token for a role: the token (shown once) and what is stored."""
        if role not in ROLES:
            raise ValueError(f"unknown role {role!r} (roles: {', '.join(ROLES)})")
        token = secrets.token_urlsafe(32)
        info = TokenInfo(uuid.uuid4().hex[:12], role, label or role, time.time(), None)
        self._execute(
            "INSERT INTO tokens VALUES (?, ?, ?, ?, ?, NULL)",
            (info.token_id, hash_token(token), role, info.label, info.created),
        )
        return token, info

    def resolve_token(self, token: str) -> TokenInfo | None:
        """The live (not revoked) token with this value, or None."""
        rows = self._execute(
            "SELECT * FROM tokens WHERE hash = ? AND revoked IS NULL", (hash_token(token),)
        )
        return _token(rows[0]) if rows else None

    def revoke_token(self, token_id: str) -> bool:
        """Revoke a token by id; False if there is no live token with that id."""
        with self._lock:
            cursor = self._db.execute(
                "UPDATE tokens SET revoked = ? WHERE id = ? AND revoked IS NULL",
                (time.time(), token_id),
            )
            return cursor.rowcount == 1

    def tokens(self) -> list[TokenInfo]:
        """Every token, newest first."""
        return [_token(r) for r in self._execute("SELECT * FROM tokens ORDER BY created DESC")]

    def has_tokens(self) -> bool:
        """Whether any live token exists."""
        return bool(self._execute("SELECT 1 FROM tokens WHERE revoked IS NULL LIMIT 1"))

    # ----- jobs ---------------------------------------------------------------------------

    def insert_job(self, job: dict) -> None:
        """Record a new job (keys as the jobs table; spec as a dict)."""
        self._execute(
            "INSERT INTO jobs (id, spec, state, phase, reason, created, updated, owner, "
            "idempotency_key) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (
                job["id"],
                json.dumps(job["spec"]),
                job["state"],
                job["phase"],
                job["reason"],
                job["created"],
                job["created"],
                job.get("owner"),
                job.get("idempotency_key"),
            ),
        )

    def update_job(self, job_id: str, **fields: Any) -> None:
        """Update some columns of a job (``updated`` is set to now)."""
        fields["updated"] = time.time()
        columns = ", ".join(f"{key} = ?" for key in fields)
        self._execute(f"UPDATE jobs SET {columns} WHERE id = ?", (*fields.values(), job_id))

    def job(self, job_id: str) -> dict | None:
        """One job, or None."""
        rows = self._execute("SELECT * FROM jobs WHERE id = ?", (job_id,))
        return _job(rows[0]) if rows else None

    def job_by_idempotency_key(self, key: str) -> dict | None:
        """The job started with this Idempotency-Key, or None."""
        rows = self._execute("SELECT * FROM jobs WHERE idempotency_key = ?", (key,))
        return _job(rows[0]) if rows else None

    def jobs(self, limit: int = 100, offset: int = 0) -> list[dict]:
        """Jobs, newest first."""
        rows = self._execute(
            "SELECT * FROM jobs ORDER BY created DESC LIMIT ? OFFSET ?", (limit, offset)
        )
        return [_job(r) for r in rows]

    def fail_interrupted_jobs(self, reason: str) -> int:
        """Mark jobs still queued or running as failed (the server died under them)."""
        with self._lock:
            cursor = self._db.execute(
                "UPDATE jobs SET state = 'failed', reason = ?, updated = ?, ended = ? "
                "WHERE state IN ('queued', 'running')",
                (reason, time.time(), time.time()),
            )
            return cursor.rowcount

    # ----- runs ---------------------------------------------------------------------------

    def insert_run(self, run_id: str, job_id: str, started: float, directory: Path) -> None:
        """Record a run that has begun."""
        self._execute(
            "INSERT INTO runs VALUES (?, ?, ?, NULL, 'running', '{}', ?)",
            (run_id, job_id, started, str(directory)),
        )

    def finish_run(self, run_id: str, state: str, summary: dict) -> None:
        """Record a run's end and summary."""
        self._execute(
            "UPDATE runs SET ended = ?, state = ?, summary = ? WHERE id = ?",
            (time.time(), state, json.dumps(summary), run_id),
        )

    def run(self, run_id: str) -> dict | None:
        """One run, or None."""
        rows = self._execute("SELECT * FROM runs WHERE id = ?", (run_id,))
        return _run(rows[0]) if rows else None

    def runs(self, limit: int = 100, offset: int = 0) -> list[dict]:
        """Runs, newest first."""
        rows = self._execute(
            "SELECT * FROM runs ORDER BY started DESC LIMIT ? OFFSET ?", (limit, offset)
        )
        return [_run(r) for r in rows]

    def fail_interrupted_runs(self, reason: str) -> None:
        """Runs that never finished (the server died) end as failed with that reason."""
        for run in self._execute("SELECT id FROM runs WHERE state = 'running'"):
            self.finish_run(run["id"], "FAILED", {"reason": reason})

    # ----- logs and audit -----------------------------------------------------------------

    def add_logs(self, entries: list[tuple[float, float, str, str, str, str | None]]) -> None:
        """Append log lines (wall time, loop time, level, message, state, job id)."""
        if not entries:
            return
        with self._lock:
            self._db.executemany(
                "INSERT INTO logs (wall, t_s, level, message, state, job_id) "
                "VALUES (?, ?, ?, ?, ?, ?)",
                entries,
            )

    def logs(
        self,
        level: str | None = None,
        since: float | None = None,
        query: str | None = None,
        limit: int = 100,
        before_id: int | None = None,
    ) -> list[dict]:
        """Log lines newest first: at or above ``level``, after wall time ``since``, containing
        ``query``, older than ``before_id`` (for paging)."""
        clauses, args = [], []
        if level is not None:
            levels = _levels_from(level)
            clauses.append(f"level IN ({','.join('?' * len(levels))})")
            args += levels
        if since is not None:
            clauses.append("wall > ?")
            args.append(since)
        if query:
            clauses.append("message LIKE ?")
            args.append(f"%{query}%")
        if before_id is not None:
            clauses.append("id < ?")
            args.append(before_id)
        where = f"WHERE {' AND '.join(clauses)}" if clauses else ""
        rows = self._execute(f"SELECT * FROM logs {where} ORDER BY id DESC LIMIT ?", (*args, limit))
        return [dict(r) for r in rows]

    def audit(self, actor: str, role: str, action: str, detail: str = "") -> None:
        """Record who did what."""
        self._execute(
            "INSERT INTO audit (wall, actor, role, action, detail) VALUES (?, ?, ?, ?, ?)",
            (time.time(), actor, role, action, detail),
        )

    def audit_entries(self, limit: int = 100) -> list[dict]:
        """Audit lines, newest first."""
        rows = self._execute("SELECT * FROM audit ORDER BY id DESC LIMIT ?", (limit,))
        return [dict(r) for r in rows]


def _levels_from(level: str) -> list[str]:
    threshold = LEVELS.get(level.upper())
    if threshold is None:
        raise ValueError(f"unknown log level {level!r} (levels: {', '.join(LEVELS)})")
    return [name for name, value in LEVELS.items() if value >= threshold]


def _token(row: sqlite3.Row) -> TokenInfo:
    return TokenInfo(row["id"], row["role"], row["label"], row["created"], row["revoked"])


def _job(row: sqlite3.Row) -> dict:
    job = dict(row)
    job["spec"] = json.loads(job["spec"])
    return job


def _run(row: sqlite3.Row) -> dict:
    run = dict(row)
    run["summary"] = json.loads(run["summary"])
    return run
