"""The panel's state: the latest of everything it hears on the bus, read by the HTTP surface.

:class:`PanelStore` is plain Python with no session, thread or clock of its own: the shell
(``service.py``) hands it every message it hears (``on_grasp``, ``on_tasker``...), and it keeps
the latest of each plus the operator timeline and the finished trials, under one lock, with a
version number that moves on every change (what the event stream watches). Liveliness and
heartbeats stay with the health monitor (:class:`HealthSource`), which the store reads when it
builds a document. :func:`aggregate` turns finished trials into the paper's Table I.

Finished trials live in a :class:`~handover.services.panel.ledger.TrialLedger` (SQLite; the
shell hands in the configured file, tests and bare stores get one in memory) and are loaded
from it at construction, so a restarted panel shows the same Table I. Which records are taken
is :class:`~handover.services.panel.intake.TrialIntake`'s decision: the first of an id wins,
floods are capped, and every refusal is counted by reason.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Iterable
from typing import Protocol

from handover.services.panel.intake import TrialIntake
from handover.services.panel.ledger import TrialLedger
from handover.services.panel.models import (
    CONFIG_SECTIONS,
    METHODS,
    OUTCOMES,
    ClassColor,
    ConfigValues,
    CurrentTrial,
    Feed,
    Grasp,
    MethodRow,
    OperatorChange,
    Readiness,
    ServiceHealthOut,
    Status,
    TelemetryInfo,
    Trials,
)
from handover.shared.clock import process_clock
from handover.shared.messages import Control, GraspEstimate, RobotState, ServiceStatus, TaskerState, TrialRecord
from handover.shared.settings import Settings
from handover.shared.taxonomy import GRASP_CLASSES
from handover.shared.telemetry import CLASS_COLORS, Telemetry

log = logging.getLogger("handover.panel")
ANNOUNCED_KEPT = 256
"""Trial ids named by TaskerStates that are remembered (the tasker names one at a time; the bound
keeps forged states from growing the panel without end)."""


class HealthSource(Protocol):
    """What the store needs of handover.shared.health.HealthMonitor."""

    def snapshot(self, expected: tuple[str, ...] = ...) -> list: ...

    def alive(self) -> set[str]: ...


def aggregate(trials: Iterable[TrialRecord]) -> list[MethodRow]:
    """Table I per method. Rates are pooled over trials (sum of successes over sum of tries),
    so a trial with many replans weighs what it did; a trial that reports only a rate (no
    counts) is averaged in when no trial of the method has counts. Times are means of the trials
    that measured them."""
    rows = []
    by: dict[str, list[TrialRecord]] = {m: [] for m in METHODS}
    for t in trials:
        by.setdefault(t.method, []).append(t)

    def mean(xs):
        xs = [x for x in xs if x is not None]
        return sum(xs) / len(xs) if xs else None

    def pooled(ts, num, den, rate):
        d = sum(getattr(t, den) for t in ts)
        if d:
            return sum(getattr(t, num) for t in ts) / d
        return mean(getattr(t, rate) for t in ts)

    for method, ts in by.items():
        outcomes = {o: 0 for o in OUTCOMES}
        for t in ts:
            outcomes[t.outcome] += 1
        rows.append(MethodRow(
            method=method,
            trials=len(ts),
            successes=outcomes["success"],
            planning_success_rate=pooled(ts, "plans_reached", "plans_followed", "planning_success_rate"),
            grasp_success_rate=pooled(ts, "grasp_successes", "grasp_attempts", "grasp_success_rate"),
            action_execution_s=mean(t.action_execution_s for t in ts),
            total_execution_s=mean(t.total_execution_s for t in ts),
            trial_duration_s=mean(t.trial_duration_s for t in ts),
            hand_contacts=sum(t.hand_contacts for t in ts),
            replans=sum(t.replans for t in ts),
            backoffs=sum(t.backoffs for t in ts),
            outcomes=outcomes,
        ))
    return rows


class PanelStore:
    """The latest of everything the panel hears. Thread-safe: Zenoh threads write, HTTP reads."""

    def __init__(self, settings: Settings, health: HealthSource, telemetry: Telemetry | None = None,
                 ledger: TrialLedger | None = None, intake: TrialIntake | None = None, clock: Callable[[], int] | None = None):
        self.settings = settings
        self.clock = clock or process_clock().now_ns
        """``now_ns`` in the run's one time base (handover.shared.clock): the page's "now" is on the
        same axis as the stamps it shows."""
        self.cfg = settings.panel
        self.health = health
        self.telemetry = telemetry or Telemetry("panel")
        self._lock = threading.Lock()
        self.version = 0
        self._grasp: dict[str, GraspEstimate] = {}
        self._latest_grasp: GraspEstimate | None = None
        self._tasker: TaskerState | None = None
        self._timeline: deque[OperatorChange] = deque(maxlen=self.cfg.timeline_length)
        self._trial_first: OrderedDict[str, int] = OrderedDict()
        self._robot: RobotState | None = None
        self.ledger = ledger or TrialLedger()
        self.intake = intake or TrialIntake(self.cfg, settings.cell)
        self._trials: dict[str, TrialRecord] = {}
        records, problems = self.ledger.load()
        for t in records:
            self._trials.setdefault(t.trial_id, t)
        for line in problems:
            log.warning("trial ledger %s: skipped %s", self.ledger.path, line)
        self.unreadable = len(problems)
        self.trials_version = 0
        self.config = ConfigValues(**{
            name: model.model_validate(getattr(settings, name).model_dump(include=set(model.model_fields)))
            for name, model in CONFIG_SECTIONS.items()
        })

    def _bump(self) -> None:
        self.version += 1

    # -- fed by the bus ---------------------------------------------------------------------------

    def on_status(self, _status: ServiceStatus) -> None:
        """Heartbeats are kept by the health monitor; the store only notes that something moved."""
        with self._lock:
            self._bump()

    def on_alive(self, _service: str, _alive: bool) -> None:
        with self._lock:
            self._bump()

    def on_grasp(self, e: GraspEstimate) -> None:
        with self._lock:
            self._grasp[e.side] = e
            self._latest_grasp = e
            self._bump()

    def on_tasker(self, s: TaskerState) -> None:
        with self._lock:
            last = self._timeline[-1].operator if self._timeline else None
            if s.operator != last:
                self._timeline.append(OperatorChange(stamp_ns=s.stamp_ns, tick=s.tick, operator=s.operator, note=s.note))
            if s.trial_id and s.trial_id not in self._trial_first:
                self._trial_first[s.trial_id] = s.stamp_ns
                while len(self._trial_first) > ANNOUNCED_KEPT:
                    self._trial_first.popitem(last=False)
            elif s.trial_id:
                self._trial_first.move_to_end(s.trial_id)  # the running trial stays among the kept
            self._tasker = s
            self._bump()
        self.telemetry.operator(s)

    def on_robot(self, r: RobotState) -> None:
        with self._lock:
            self._robot = r
            self._bump()
        self.telemetry.robot_state(r)

    def announced(self, trial_id: str) -> bool:
        """Whether a TaskerState named ``trial_id`` (among the last :data:`ANNOUNCED_KEPT`)."""
        with self._lock:
            return trial_id in self._trial_first

    def on_trial(self, t: TrialRecord) -> str | None:
        """Take a finished trial from the tasker's topic; None when stored, else the counted reason."""
        return self._take(t, vouched=False)

    def catch_up(self, records: list[TrialRecord]) -> int:
        """Take the tasker's latest records from its ``tasker/trials`` reply (see intake.py): the
        ones not held yet, vouched for; returns how many were newly stored."""
        with self._lock:
            new = [t for t in records if t.trial_id not in self._trials]
        return sum(self._take(t, vouched=True) is None for t in new)

    def _take(self, t: TrialRecord, vouched: bool) -> str | None:
        with self._lock:
            why = self.intake.admit(t, t.trial_id in self._trial_first, self._trials.get(t.trial_id), len(self._trials),
                                    vouched=vouched)
            if why is None:
                try:
                    added = self.ledger.add(t, time.time_ns())
                except Exception as exc:  # a full disk must not cost the record its place in Table I
                    added, unsaved = "stored", ("unsaved", f"{type(exc).__name__}: {exc}")
                else:
                    unsaved = None
                if added != "stored":  # another writer of the file had it: the file's record wins
                    why = (added, f"{t.trial_id} is in {self.ledger.path} already")
                else:
                    self._trials[t.trial_id] = t
                    self.trials_version += 1
                    self._bump()
                    why = unsaved
            first = why is not None and self.intake.count(*why)
        if why is not None and first:
            log.warning("trial record %r %s (%s): %s; later ones of this reason are only counted", t.trial_id[:80],
                        "shown but not saved" if why[0] == "unsaved" else "refused", why[0], why[1])
        if why is not None:
            if why[0] != "unsaved":
                return why[0]
        self.telemetry.trial(t)
        return None

    def on_control(self, c: Control) -> None:
        self.telemetry.control(c)

    # -- read by the API ------------------------------------------------------------------------

    def status(self) -> Status:
        services = []
        feed = Feed(state=None)
        for h in self.health.snapshot():
            services.append(ServiceHealthOut(
                service=h.service, alive=h.alive, status=h.status,
                heard_s_ago=None if h.heard_s_ago is None else round(h.heard_s_ago, 3),
            ))
            if h.service == "camera_replay" and h.status is not None:
                feed = Feed(state=h.status.state, detail=dict(h.status.detail))
        tel = self.settings.telemetry
        with self._lock:
            t = self._tasker
            trial = None
            if t is not None and t.trial_id:
                first = self._trial_first.get(t.trial_id, t.stamp_ns)
                trial = CurrentTrial(trial_id=t.trial_id, method=t.method, first_seen_ns=first,
                                     elapsed_s=max(0.0, (t.stamp_ns - first) * 1e-9), running=t.running,
                                     paused=t.paused, estopped=t.estopped)
            return Status(
                cell=self.settings.cell,
                now_ns=self.clock(),
                version=self.version,
                services=services,
                feed=feed,
                grasp=Grasp(latest=self._latest_grasp, by_side=dict(self._grasp), classes=list(GRASP_CLASSES)),
                tasker=t,
                timeline=list(self._timeline),
                robot=self._robot,
                trial=trial,
                trials_finished=len(self._trials),
                telemetry=TelemetryInfo(
                    enabled=self.telemetry.enabled, sink=tel.sink,
                    recording_id=(tel.recording_id or f"handover-{self.settings.cell}") if tel.sink != "off" else None,
                    viewer_url=tel.viewer_url,
                ),
                class_colors=[ClassColor(name=n, color=c) for n, c in CLASS_COLORS.items()],
            )

    def trials(self) -> Trials:
        with self._lock:
            records = list(self._trials.values())
            refused = {k: v for k, v in self.intake.refused.items() if v}
        return Trials(trials=records, table=aggregate(records), refused=refused, persisted=self.ledger.persistent)

    def readiness(self, bus_up: bool) -> Readiness:
        alive = self.health.alive()
        missing = [s for s in self.cfg.required if s not in alive]
        return Readiness(ready=bus_up and not missing, bus=bus_up, required=list(self.cfg.required),
                         alive=sorted(alive), missing=missing)
