"""Which trial records the panel takes: only the tasker's, checked, and at a tasker's pace.

Why. On an open bus any peer can publish on ``trial``: 1,100 forged records once replaced every
real one in Table I (the panel evicted the oldest past ``panel.trials_kept``). The bus's access
control now stops that where it is on; on its own side, whatever the bus, the panel checks:

- records come only from the tasker (its ``handover/<cell>/trial`` topic, the one subscription
  the shell makes for them, and its ``tasker/trials`` backlog; no HTTP route adds one), and each
  must be the tasker's work:
  :func:`problem` checks the cell, the id's form (``trial-<run_id>-<n>`` or ``trial-<n>``, as
  ``services/tasker/core.py`` makes it), the counts against each other and against the rates,
  the times against each other, and bounds on every free-form field;
- the trial must have been *announced*: a TaskerState on ``tasker/state`` named its id while it
  ran (the tasker does, ten times a second), so records published on their own are refused;
- at most ``panel.trials_burst`` at once and ``panel.trials_rate_hz`` on average (a trial lasts
  seconds; a flood is not a tasker), and at most ``panel.trials_kept`` in all: a full ledger
  refuses new records instead of evicting old ones, so a flood can never displace a real one;
- the first record of an id wins (``ledger.py``).

A panel that was down when a trial ended never heard its record (the tasker puts each once), so
the shell also asks the tasker's ``tasker/trials`` queryable for its latest records, at start and
every ``panel.catch_up_s``: those are *vouched* for (the ACL lets only the tasker's user serve
it), so they skip the announcement and the rate, and pass every other check.

Every refusal is counted by reason (:data:`REASONS`, in ``/api/trials`` and the heartbeat) and
the first of each reason is logged with what was wrong: nothing is refused silently.

**What these checks still allow on a bus without access control** (``handover up`` and compose
close it: only the tasker's user may put on ``trial`` or serve ``tasker/trials``,
handover.shared.access): a peer that imitates the tasker (publishes a TaskerState naming an id, then a well-formed record of it, at
the tasker's pace) is still believed; it can add plausible false trials up to the rate and the
total cap, and fill the ledger so that real trials are refused (counted as ``full``); a storm of
forged TaskerStates can push the running trial out of the announced ids the store keeps, so
its record is refused (``unannounced``). It cannot replace or remove a stored record, nor bury
real ones in a burst.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Callable

from handover.shared.messages import TRIAL_ID_PATTERN, TrialRecord
from handover.shared.settings import PanelSettings

TRIAL_ID = re.compile(TRIAL_ID_PATTERN)
MAX_SCENARIO = 200
MAX_COUNT = 1_000_000
MAX_SECONDS = 86_400.0
"""No trial lasts a day; a count or a time beyond these is no tasker's."""
RATE_TOLERANCE = 1e-6

REASONS: tuple[str, ...] = ("cell", "invalid", "unannounced", "duplicate", "conflict", "full", "rate", "unsaved")
"""Why a record was not (newly) stored. ``duplicate``: the same record again, harmless; ``unsaved``:
taken into Table I but the SQLite write failed (it will not survive a restart)."""


def problem(t: TrialRecord, cell: str) -> tuple[str, str] | None:
    """``(reason, what)`` when ``t`` cannot be the tasker's record for ``cell``, else None.

    pydantic has already checked every field's type and bound on decoding; these are the
    relations between fields that a record built by ``services/tasker/trial.py`` always keeps."""
    if t.cell != cell:
        return "cell", f"cell {t.cell!r} is not this panel's {cell!r}"
    if not TRIAL_ID.match(t.trial_id):
        return "invalid", f"trial_id {t.trial_id[:80]!r} is not trial-<run_id>-<n>"
    if len(t.scenario) > MAX_SCENARIO or not t.scenario.isprintable():
        return "invalid", f"scenario is not a short printable name ({len(t.scenario)} characters)"
    for name in ("plans_followed", "plans_reached", "grasp_attempts", "grasp_successes", "hand_contacts", "replans",
                 "backoffs", "ticks"):
        if getattr(t, name) > MAX_COUNT:
            return "invalid", f"{name} {getattr(t, name)} is beyond {MAX_COUNT}"
    if t.plans_reached > t.plans_followed:
        return "invalid", f"plans_reached {t.plans_reached} > plans_followed {t.plans_followed}"
    if t.grasp_successes > t.grasp_attempts:
        return "invalid", f"grasp_successes {t.grasp_successes} > grasp_attempts {t.grasp_attempts}"
    for rate, k, n in (("planning_success_rate", t.plans_reached, t.plans_followed),
                       ("grasp_success_rate", t.grasp_successes, t.grasp_attempts)):
        value = getattr(t, rate)
        if n and value is not None and abs(value - k / n) > RATE_TOLERANCE:
            return "invalid", f"{rate} {value} is not {k}/{n}"
    if t.hand_contacts and not t.contacts_measured:
        return "invalid", "hand_contacts counted but contacts_measured is false"
    times = [(n, getattr(t, n)) for n in ("action_execution_s", "total_execution_s", "trial_duration_s")]
    for name, value in times:
        if value is not None and value > MAX_SECONDS:
            return "invalid", f"{name} {value} s is beyond a day"
    present = [(n, v) for n, v in times if v is not None]
    for (a, va), (b, vb) in zip(present, present[1:]):
        if va > vb + 1e-6:
            return "invalid", f"{a} {va} s exceeds {b} {vb} s"
    if t.object_position is not None and not all(math.isfinite(v) and abs(v) < 100 for v in t.object_position):
        return "invalid", "object_position is not within 100 m of the robot"
    return None


class TokenBucket:
    """``burst`` at once, then ``rate_hz`` on average; the clock is handed in (tests drive it)."""

    def __init__(self, rate_hz: float, burst: int, clock: Callable[[], float] = time.monotonic):
        self.rate_hz, self.burst, self.clock = rate_hz, burst, clock
        self._tokens = float(burst)
        self._at = clock()

    def take(self) -> bool:
        now = self.clock()
        self._tokens = min(self.burst, self._tokens + (now - self._at) * self.rate_hz)
        self._at = now
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            return True
        return False


class TrialIntake:
    """The acceptance policy and its counts; :class:`~handover.services.panel.store.PanelStore`
    asks :meth:`admit` under its lock before it stores a record."""

    def __init__(self, cfg: PanelSettings, cell: str, clock: Callable[[], float] = time.monotonic):
        self.cfg, self.cell = cfg, cell
        self.bucket = TokenBucket(cfg.trials_rate_hz, cfg.trials_burst, clock)
        self.refused: dict[str, int] = {r: 0 for r in REASONS}
        self.first: dict[str, str] = {}
        """The first refusal of each reason, with what was wrong (the log says it once too)."""

    def admit(self, t: TrialRecord, announced: bool, known: TrialRecord | None, stored: int,
              vouched: bool = False) -> tuple[str, str] | None:
        """None when ``t`` may be stored, else ``(reason, what)``. ``known``: the record held for
        its id; ``stored``: how many are held. The rate is spent only on records that pass the rest.
        ``vouched``: the tasker's own reply on ``tasker/trials`` (only the tasker's user may serve
        it): neither the announcement nor the rate applies, the rest does."""
        why = problem(t, self.cell)
        if why is None and known is not None:
            why = ("duplicate", "the same record again") if known == t else ("conflict", "a different record of a stored id (the first wins)")
        if why is None and not announced and not vouched:
            why = "unannounced", "no TaskerState named this trial while it ran"
        if why is None and stored >= self.cfg.trials_kept:
            why = "full", f"{stored} trials held (panel.trials_kept); new ones are refused, old ones kept"
        if why is None and not vouched and not self.bucket.take():
            why = "rate", f"more than {self.cfg.trials_burst} at once or {self.cfg.trials_rate_hz:g}/s on average"
        return why

    def count(self, reason: str, what: str) -> bool:
        """Count a refusal; True the first time this reason occurs (so the caller logs it once)."""
        self.refused[reason] += 1
        if reason in self.first:
            return False
        self.first[reason] = what
        return True
