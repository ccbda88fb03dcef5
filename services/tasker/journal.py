"""The tasker's journal of the trial under way: a killed tasker's trial still gets its record.

Why. A trial's bookkeeping (services/tasker/trial.py) lives in the tasker's memory, and its
TrialRecord is put once, when the trial ends. A tasker killed mid-trial (SIGKILL, a crash, the
machine's OOM killer) took the trial with it: no record ever said that trial had happened, and
Table I silently counted one trial fewer (issue 13, tests/test_faults.py). So the shell writes the
open trial to a small JSON file while it runs, and the tasker that starts next (the launcher
restarts it) publishes that trial's record with the outcome ``interrupted``, then clears the file.

What is written (:class:`OpenTrial`): the trial's id, cell, method and scenario, when it started
(the run's time base), and its counters and durations as of the last write; the record built
from it (:func:`cut_off_record`) has the same metrics a finished trial's would have up to that
moment, with ``trial_duration_s`` a lower bound (the time between the last write and the death is
not known, at most ``PERIOD_S``) and no ``action_execution_s`` (no trial that ends so succeeded).

When (:meth:`TrialJournal.keep`, after every tick): at the trial's start, whenever its id,
method or counters change, and at least every ``PERIOD_S`` for its durations; the file is
removed once the trial's record has been published (publish first, then clear: a death between
the two gives a second record of the same id, which the panel answers ``duplicate`` and keeps
once, rather than none). Each write goes to a temporary file renamed over the journal, so a
death mid-write leaves the old journal or the new one, never half of one. No fsync: the file has
to outlive the process, not the machine (a power cut takes the arm's trial anyway). A deliberate
stop (SIGTERM) removes the journal too: left behind, the next start of that cell's tasker (another
run, another day) would put this session's last trial into that run's records.

Trial ids stay unique: each tasker process makes its own (``trial-<run_id>-<n>``, its start time),
and the recovered record keeps the dead one's.

Never fatal. A journal that does not parse, is too big, or names another cell is refused with its
name and the reason (:class:`JournalError`), moved aside to ``<name>.refused`` for a person to
read, and the tasker runs on. A journal that cannot be written turns the journal off with the
reason in the heartbeat (``journal``), never the executive.
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from handover.services.tasker.trial import Trial, rate
from handover.shared.messages import Method, TrialRecord

log = logging.getLogger("handover.tasker")

VERSION = 1
PERIOD_S = 1.0
"""Longest time between two writes of an open trial (its durations; counters are written when they change)."""
MAX_BYTES = 64 * 1024
"""A journal is a few hundred bytes: anything this big is not one."""
OUTCOME = "interrupted"
REASON = "the tasker stopped mid-trial"


class JournalError(ValueError):
    """A journal file that cannot be used; the message names the file and says why."""


class OpenTrial(BaseModel):
    """One trial under way, as journaled."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    version: Literal[1] = VERSION
    cell: str = Field(min_length=1, max_length=64)
    trial_id: str = Field(min_length=1, max_length=200)
    method: Method
    scenario: str = Field(default="", max_length=200)
    pid: int = Field(ge=0, description="the tasker process that wrote it")
    started_ns: int = Field(ge=0, description="the trial's start, in the run's time base")
    duration_s: float = Field(ge=0, description="the trial's duration at the last write")
    execution_s: float | None = Field(default=None, ge=0, description="since the first follow-plan execution, at the last write")
    plans_followed: int = Field(default=0, ge=0)
    plans_reached: int = Field(default=0, ge=0)
    grasp_attempts: int = Field(default=0, ge=0)
    grasp_successes: int = Field(default=0, ge=0)
    hand_contacts: int = Field(default=0, ge=0)
    replans: int = Field(default=0, ge=0)
    backoffs: int = Field(default=0, ge=0)
    contacts_measured: bool = False
    ticks: int = Field(default=0, ge=0)

    def same_but_time(self, other: OpenTrial | None) -> bool:
        """Equal to ``other`` but for what only time changes (durations, ticks)."""
        moving = {"duration_s", "execution_s", "ticks"}
        return other is not None and self.model_dump(exclude=moving) == other.model_dump(exclude=moving)


def open_trial(trial: Trial, now: float, *, cell: str, method: str, scenario: str, started_ns: int, pid: int) -> OpenTrial:
    """The journal entry of ``trial`` at ``now`` (the executive's clock, as ``trial.started``)."""
    return OpenTrial(
        cell=cell, trial_id=trial.trial_id, method=method, scenario=scenario, pid=pid, started_ns=max(0, int(started_ns)),
        duration_s=max(0.0, now - trial.started),
        execution_s=None if trial.first_follow is None else max(0.0, now - trial.first_follow),
        plans_followed=trial.plans_followed, plans_reached=trial.plans_reached, grasp_attempts=trial.grasp_attempts,
        grasp_successes=trial.grasp_successes, hand_contacts=trial.hand_contacts,
        replans=max(0, trial.plan_requests - 1), backoffs=trial.backoffs, contacts_measured=trial.contacts_measured,
        ticks=trial.ticks,
    )


def cut_off_record(entry: OpenTrial, stamp_ns: int) -> TrialRecord:
    """The TrialRecord of a journaled trial whose tasker died: outcome ``interrupted``, its metrics
    as of the journal's last write (the same definitions as Trial.record)."""
    return TrialRecord(
        stamp_ns=stamp_ns, cell=entry.cell, trial_id=entry.trial_id, method=entry.method, scenario=entry.scenario,
        outcome=OUTCOME, planning_success_rate=rate(entry.plans_reached, entry.plans_followed),
        grasp_success_rate=rate(entry.grasp_successes, entry.grasp_attempts), action_execution_s=None,
        total_execution_s=entry.execution_s, trial_duration_s=entry.duration_s,
        plans_followed=entry.plans_followed, plans_reached=entry.plans_reached, grasp_attempts=entry.grasp_attempts,
        grasp_successes=entry.grasp_successes, hand_contacts=entry.hand_contacts, replans=entry.replans,
        backoffs=entry.backoffs, contacts_measured=entry.contacts_measured, ticks=entry.ticks,
    )


def parse(data: bytes, name: str, cell: str) -> OpenTrial:
    """The entry in ``data`` (the file ``name`` of cell ``cell``); JournalError says why not."""
    if len(data) > MAX_BYTES:
        raise JournalError(f"{name}: {len(data)} bytes, more than a journal's {MAX_BYTES}: not a trial journal")
    try:
        raw = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise JournalError(f"{name}: not JSON ({type(exc).__name__}: {exc})") from None
    if not isinstance(raw, dict):
        raise JournalError(f"{name}: a JSON {type(raw).__name__}, not an object")
    if raw.get("version") != VERSION:
        raise JournalError(f"{name}: journal version {raw.get('version')!r}, this tasker reads {VERSION}")
    try:
        entry = OpenTrial.model_validate(raw)
    except ValidationError as exc:
        err = exc.errors()[0]
        raise JournalError(f"{name}: {'.'.join(map(str, err['loc'])) or 'entry'}: {err['msg']}") from None
    if entry.cell != cell:
        raise JournalError(f"{name}: written for cell {entry.cell!r}, this tasker serves {cell!r}")
    return entry


class TrialJournal:
    """The journal file of one cell's tasker: read at start, kept after every tick."""

    def __init__(self, path: Path, cell: str, period_s: float = PERIOD_S, clock=time.monotonic):
        self.path = Path(path)
        self.cell = cell
        self.period_s = period_s
        self._clock = clock
        self.problem: str | None = None
        """Why the journal is off (a write failed); None while it works."""
        self._written: OpenTrial | None = None
        self._written_at = -float("inf")
        self.writes = 0

    # -- start ----------------------------------------------------------------------------------

    def load(self) -> OpenTrial | None:
        """The trial a dead tasker left open, or None (no journal). A journal that cannot be used
        raises JournalError (its name and why) after it is moved aside to ``<name>.refused``."""
        try:
            data = self.path.read_bytes()
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise JournalError(f"{self.path}: cannot read it ({type(exc).__name__}: {exc})") from None
        try:
            return parse(data, str(self.path), self.cell)
        except JournalError:
            try:
                os.replace(self.path, self.path.with_name(self.path.name + ".refused"))
            except OSError:
                pass
            raise

    # -- every tick -----------------------------------------------------------------------------

    def keep(self, entry: OpenTrial | None) -> None:
        """After a tick: journal ``entry`` (the trial under way) when it changed or its last write is
        ``period_s`` old; ``None`` (no trial, its record published): remove the journal."""
        if entry is None:
            if self._written is not None:
                self.clear()
            return
        now = self._clock()
        if entry.same_but_time(self._written) and now - self._written_at < self.period_s:
            return
        if self.problem is not None and self._written_at > now - 10 * self.period_s:
            return  # off after a failure: try again now and then, not every tick
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_text(entry.model_dump_json())
            os.replace(tmp, self.path)
        except OSError as exc:
            try:
                tmp.unlink(missing_ok=True)
            except OSError:
                pass
            if self.problem is None:
                log.error("cannot journal trial %s to %s (%s: %s): a tasker killed now leaves it without a record",
                          entry.trial_id, self.path, type(exc).__name__, exc)
            self.problem = f"cannot write {self.path}: {type(exc).__name__}: {exc}"[:200]
            self._written_at = now
            return
        if self.problem is not None:
            log.info("journaling trials to %s again", self.path)
        self.problem = None
        self._written, self._written_at = entry, now
        self.writes += 1

    def clear(self) -> None:
        """Remove the journal (the trial's record is out)."""
        self._written, self._written_at = None, -float("inf")
        try:
            self.path.unlink(missing_ok=True)
        except OSError as exc:
            self.problem = f"cannot remove {self.path}: {type(exc).__name__}: {exc}"[:200]
            log.error("%s: a restarted tasker would publish its trial a second time", self.problem)

    @property
    def status(self) -> str:
        """The heartbeat's ``journal``: the file, or why the journal is off."""
        return f"off ({self.problem})" if self.problem else str(self.path)


def journal_path(settings) -> Path:
    """``tasker.journal_file``, else ``<cache root>/runs/tasker-<cell>.trial.json`` (beside the
    panel's ledger)."""
    return settings.tasker.journal_file or settings.cache_root() / "runs" / f"tasker-{settings.cell}.trial.json"
