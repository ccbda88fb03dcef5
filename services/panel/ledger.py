"""The finished trials on disk: one SQLite file, so a restarted panel shows the same Table I.

Why SQLite (the standard library's ``sqlite3``): one file, atomic inserts, readable with the
``sqlite3`` command line, and no server. The file is ``panel.trials_db``, by default
``<cache_dir>/runs/panel-<cell>.sqlite3`` (:func:`trials_path`; ``runs/`` is where the demo
already keeps its recordings), created with its folder on first use.

Records are keyed by trial id (the tasker makes them unique across its restarts:
``trial-<run_id>-<n>``). **The first record of an id wins**: :meth:`TrialLedger.add` is an
``INSERT OR IGNORE``, so a later record of the same id never replaces it, even from another
process sharing the file; it is answered ``duplicate`` when it says the same and ``conflict``
when it differs, and the caller counts either. The whole record is kept as its JSON, read back
through the very ``TrialRecord`` model, so a row that no longer validates (a file from another
version, a hand edit) is reported and skipped on load, never dropped from the file.

:func:`open_ledger` never fails the panel: a file that cannot be opened (no permission, not a
database, written by a newer schema) leaves the panel on an in-memory ledger whose
``problem`` says why, shown in the heartbeat, so the E-STOP stays served.
"""

from __future__ import annotations

import logging
import sqlite3
import threading
from pathlib import Path
from typing import Literal

from pydantic import ValidationError

from handover.shared.messages import TrialRecord
from handover.shared.settings import Settings

log = logging.getLogger("handover.panel")

SCHEMA_VERSION = 1
MEMORY = ":memory:"
SCHEMA = """
CREATE TABLE IF NOT EXISTS trials (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,  -- arrival order: Table I lists trials oldest first
    trial_id TEXT NOT NULL UNIQUE,
    method TEXT NOT NULL,
    outcome TEXT NOT NULL,
    stamp_ns INTEGER NOT NULL,
    received_ns INTEGER NOT NULL,           -- on the panel's clock
    record TEXT NOT NULL                    -- the TrialRecord as JSON (the source of truth)
)
"""
Added = Literal["stored", "duplicate", "conflict"]


class LedgerError(RuntimeError):
    """The file cannot be used as the panel's ledger; the message says why."""


def runs_dir(settings: Settings) -> Path:
    """``<cache root>/runs`` (``Settings.cache_root``)."""
    return settings.cache_root() / "runs"


def trials_path(settings: Settings) -> Path:
    """The panel's SQLite file: ``panel.trials_db``, else ``<runs>/panel-<cell>.sqlite3``."""
    return settings.panel.trials_db or runs_dir(settings) / f"panel-{settings.cell}.sqlite3"


class TrialLedger:
    """Finished trials in SQLite, first record per id wins. Thread-safe (Zenoh threads write)."""

    def __init__(self, path: Path | str = MEMORY):
        self.path = str(path)
        self.problem: str | None = None
        """Why this ledger is not the configured file (set by :func:`open_ledger`)."""
        self._lock = threading.Lock()
        self._db: sqlite3.Connection | None = None
        try:
            if self.path != MEMORY:
                Path(self.path).parent.mkdir(parents=True, exist_ok=True)
            self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
            version = self._db.execute("PRAGMA user_version").fetchone()[0]
            if version > SCHEMA_VERSION:
                self._db.close()
                self._db = None
                raise LedgerError(f"{self.path} has schema {version}, newer than this panel's {SCHEMA_VERSION}")
            self._db.execute(SCHEMA)
            self._db.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
        except (sqlite3.Error, OSError) as exc:
            if self._db is not None:
                self._db.close()
            raise LedgerError(f"cannot use {self.path} for the trials: {type(exc).__name__}: {exc}") from None

    @property
    def persistent(self) -> bool:
        return self.path != MEMORY

    def load(self) -> tuple[list[TrialRecord], list[str]]:
        """Every stored record, oldest first, and a line per row that no longer validates."""
        with self._lock:
            rows = self._db.execute("SELECT seq, trial_id, record FROM trials ORDER BY seq").fetchall()
        records, problems = [], []
        for seq, trial_id, text in rows:
            try:
                records.append(TrialRecord.model_validate_json(text))
            except ValidationError as exc:
                err = exc.errors()[0]
                problems.append(f"row {seq} ({trial_id!r}): {'.'.join(map(str, err['loc'])) or 'record'}: {err['msg']}")
        return records, problems

    def add(self, t: TrialRecord, received_ns: int) -> Added:
        """Store ``t`` unless its id is stored already (then say whether it is the same record)."""
        with self._lock:
            cur = self._db.execute(
                "INSERT OR IGNORE INTO trials (trial_id, method, outcome, stamp_ns, received_ns, record) VALUES (?, ?, ?, ?, ?, ?)",
                (t.trial_id, t.method, t.outcome, t.stamp_ns, received_ns, t.model_dump_json()),
            )
            if cur.rowcount == 1:
                return "stored"
            (text,) = self._db.execute("SELECT record FROM trials WHERE trial_id = ?", (t.trial_id,)).fetchone()
        try:
            same = TrialRecord.model_validate_json(text) == t
        except ValidationError:
            same = False
        return "duplicate" if same else "conflict"

    def count(self) -> int:
        with self._lock:
            return self._db.execute("SELECT COUNT(*) FROM trials").fetchone()[0]

    def close(self) -> None:
        with self._lock:
            self._db.close()


def open_ledger(settings: Settings) -> TrialLedger:
    """The configured ledger, or an in-memory one whose ``problem`` says why not (logged)."""
    path = trials_path(settings)
    try:
        return TrialLedger(path)
    except LedgerError as exc:
        log.error("trials will not survive a restart: %s", exc)
        ledger = TrialLedger(MEMORY)
        ledger.problem = str(exc)
        return ledger
