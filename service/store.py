"""Durable job and result store of the service (SQLite, one file).

A job row holds the rig, state (``queued``/``running``/``done``/``failed``),
parameters, progress in [0, 1], timestamps (UNIX seconds, float), the error
message of a failed job and the engine's result document (JSON).  The file
survives restarts: :class:`Store` opened on an existing file marks jobs that a
previous process left ``queued``/``running`` as ``failed`` (the work is lost,
not the record), and every finished result stays queryable.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from pathlib import Path

from .errors import ServiceError

__all__ = ["Store"]

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    job_id   TEXT PRIMARY KEY,
    rig      TEXT NOT NULL,
    state    TEXT NOT NULL,
    params   TEXT NOT NULL,
    progress REAL NOT NULL DEFAULT 0,
    message  TEXT NOT NULL DEFAULT '',
    created  REAL NOT NULL,
    started  REAL,
    finished REAL,
    error    TEXT,
    result   TEXT
);
CREATE INDEX IF NOT EXISTS jobs_rig_created ON jobs (rig, created);
"""
_COLUMNS = ("job_id", "rig", "state", "params", "progress", "message", "created", "started", "finished",
            "error", "result")


class Store:
    """Thread-safe SQLite store of calibration jobs; ``path`` ``":memory:"`` for a throw-away one."""

    def __init__(self, path: str | Path):
        self.path = str(path)
        try:
            if self.path != ":memory:":
                Path(self.path).parent.mkdir(parents=True, exist_ok=True)
            self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=NORMAL")
            self._db.executescript(_SCHEMA)
        except sqlite3.Error as exc:
            raise ServiceError(f"store {self.path}: cannot open SQLite database ({exc})") from None
        self._lock = threading.Lock()
        self.recovered = self._recover()

    def _recover(self) -> int:
        with self._lock:
            cur = self._db.execute(
                "UPDATE jobs SET state='failed', finished=?, error=? WHERE state IN ('queued','running')",
                (time.time(), "the service stopped before this job finished"))
            return cur.rowcount

    def close(self) -> None:
        with self._lock:
            self._db.close()

    # ---- writes ------------------------------------------------------------------------------
    def create(self, job_id: str, rig: str, params: dict) -> dict:
        with self._lock:
            self._db.execute("INSERT INTO jobs (job_id, rig, state, params, created) VALUES (?,?,?,?,?)",
                             (job_id, rig, "queued", json.dumps(params), time.time()))
        return self.get(job_id)

    def update(self, job_id: str, **fields) -> None:
        bad = set(fields) - set(_COLUMNS[2:])
        if bad:
            raise ServiceError(f"store: unknown job field {sorted(bad)[0]!r}")
        if "result" in fields and fields["result"] is not None:
            fields["result"] = json.dumps(fields["result"], allow_nan=False)
        if "params" in fields:
            fields["params"] = json.dumps(fields["params"])
        sets = ", ".join(f"{k}=?" for k in fields)
        with self._lock:
            self._db.execute(f"UPDATE jobs SET {sets} WHERE job_id=?", (*fields.values(), job_id))

    def delete_rig(self, rig: str) -> int:
        with self._lock:
            return self._db.execute("DELETE FROM jobs WHERE rig=?", (rig,)).rowcount

    # ---- reads -------------------------------------------------------------------------------
    @staticmethod
    def _row(row) -> dict | None:
        if row is None:
            return None
        d = dict(zip(_COLUMNS, row))
        d["params"] = json.loads(d["params"])
        d["result"] = json.loads(d["result"]) if d["result"] is not None else None
        return d

    def get(self, job_id: str) -> dict | None:
        with self._lock:
            row = self._db.execute(f"SELECT {', '.join(_COLUMNS)} FROM jobs WHERE job_id=?", (job_id,)).fetchone()
        return self._row(row)

    def latest(self, rig: str, finished_only: bool = True) -> dict | None:
        cond = "AND state IN ('done','failed')" if finished_only else ""
        with self._lock:
            row = self._db.execute(f"SELECT {', '.join(_COLUMNS)} FROM jobs WHERE rig=? {cond} "
                                   f"ORDER BY created DESC, rowid DESC LIMIT 1", (rig,)).fetchone()
        return self._row(row)

    def history(self, rig: str, limit: int = 20) -> list[dict]:
        with self._lock:
            rows = self._db.execute(f"SELECT {', '.join(_COLUMNS)} FROM jobs WHERE rig=? "
                                    f"ORDER BY created DESC, rowid DESC LIMIT ?", (rig, int(limit))).fetchall()
        return [self._row(r) for r in rows]

    def active(self, rig: str) -> list[dict]:
        with self._lock:
            rows = self._db.execute(f"SELECT {', '.join(_COLUMNS)} FROM jobs WHERE rig=? AND state IN "
                                    f"('queued','running') ORDER BY created", (rig,)).fetchall()
        return [self._row(r) for r in rows]
