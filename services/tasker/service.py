"""The tasker shell: the executive at ``tasker.tick_hz`` (10 Hz) on the bus.

Inputs are "latest value" slots filled on Zenoh's threads, each stamped with the monotonic
time it arrived (the executive judges staleness by arrival, not by the sender's stamp: a replayed
recording's stamps are from the day it was recorded). Control messages queue up and are all
handed to the next tick. Each tick runs in the main thread on an absolute schedule
(``t0 + k / tick_hz``, so lateness does not accumulate), builds the Observation, calls
``Executive.tick`` and sends what comes back.

Time: the core runs on the monotonic clock (``now`` is ``time.monotonic()``, and it stamps what it
sends with that ``now``), because its timeouts must not jump when the time base does. The shell
restamps every outgoing message into the run's one time base (``ctx.clock``,
handover.shared.clock): the recording's time while a feed is replayed, wall time live.

Plans never block the tick: a PlanRequest goes to one worker thread, which queries the planner's
queryable and puts the reply (or the query's error) on a queue the next tick drains. The core
keeps at most one request outstanding and gives up on one that is not answered in time.

Records: each finished trial's record is put once on ``trial``; the last TRIAL_BACKLOG_MAX, as
published, also answer the ``tasker/trials`` queryable, from which a panel that was down when
one was put catches up (services/panel).

The journal (services/tasker/journal.py): the trial under way is kept in a small file
(``tasker.journal_file``) after every tick where it changed, and removed once its record is out. A
tasker that starts and finds one (its predecessor died mid-trial) publishes that trial's record
as ``interrupted`` (on ``trial`` and into the backlog, once a robot state says its session is
routed, at most RECOVERED_WAIT_S after start), then removes it. A journal that does not parse is
refused, named and set aside; one that cannot be written is off, said in the heartbeat; neither
stops the executive. A deliberate stop (SIGTERM) removes the journal: only a death leaves one.

Status detail: the operator, the trial, tick count, tick jitter p50 / p99 / max (ms, lateness
of each tick against its slot over the last ``JITTER_WINDOW`` ticks), tick compute time p99,
trials finished, the journal (its file, or why it is off), trials recovered from it, and the core's
counters.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from collections import deque

import numpy as np

from handover.services.tasker.core import Executive, Observation, PlanReply, Seen
from handover.services.tasker.journal import REASON, JournalError, TrialJournal, cut_off_record, journal_path, open_trial
from handover.shared import topics
from handover.shared.bus import BusError
from handover.shared.codec import DecodeError
from handover.shared.messages import (
    TRIAL_BACKLOG_MAX,
    Control,
    PlanRequest,
    RobotCommand,
    TaskerState,
    TrialBacklog,
    TrialRecord,
)
from handover.shared.runtime import ServiceContext, percentiles_ms, service_main

NAME = "tasker"
JITTER_WINDOW = 600
"""Ticks kept for the jitter percentiles (a minute at 10 Hz)."""
MAX_LAG_TICKS = 5
"""Fallen this many ticks behind (a stalled machine): restart the schedule rather than burst."""
RECOVERED_WAIT_S = 2.0
"""A dead tasker's trial is published once a robot state has arrived (this session's routes are up:
a put in the first instants after joining may reach no one) or this long after start."""

log = logging.getLogger("handover.tasker")


class Inputs:
    """Latest-value slots with arrival times, filled by Zenoh callbacks."""

    def __init__(self, ctx: ServiceContext):
        self._lock = threading.Lock()
        self.estimates: dict[str, Seen] = {}
        self.body = self.robot = self.truth = None
        self.camera = None
        self.controls: list[Control] = []
        bus = ctx.bus
        bus.subscribe(topics.GRASP, self._estimate)
        bus.subscribe(topics.BODY, lambda m: self._set("body", m))
        bus.subscribe(topics.ROBOT_STATE, lambda m: self._set("robot", m))
        bus.subscribe(topics.TRUTH, lambda m: self._set("truth", m))
        bus.subscribe(topics.CAMERA_INFO, lambda m: self._set("camera", m, stamped=False))
        bus.subscribe(topics.CONTROL, self._control)

    def _estimate(self, est) -> None:
        with self._lock:
            self.estimates[est.side] = Seen(est, time.monotonic())

    def _set(self, name: str, msg, stamped: bool = True) -> None:
        with self._lock:
            setattr(self, name, Seen(msg, time.monotonic()) if stamped else msg)

    def _control(self, c: Control) -> None:
        with self._lock:
            self.controls.append(c)

    def observation(self, replies: list[PlanReply]) -> Observation:
        with self._lock:
            controls, self.controls = self.controls, []
            return Observation(estimates=dict(self.estimates), body=self.body, camera=self.camera, robot=self.robot,
                               truth=self.truth, plan_replies=replies, controls=controls)


class PlanWorker:
    """One thread that sends PlanRequests to the planner and queues the replies."""

    def __init__(self, ctx: ServiceContext):
        self._ctx = ctx
        self.requests: queue.Queue[PlanRequest] = queue.Queue()
        self.replies: queue.Queue[PlanReply] = queue.Queue()
        self.latencies: deque[float] = deque(maxlen=200)
        threading.Thread(target=self._run, name="tasker-plans", daemon=True).start()

    def _run(self) -> None:
        ctx = self._ctx
        slack = ctx.settings.tasker.plan_reply_slack_s
        while not ctx.stop.is_set():
            try:
                req = self.requests.get(timeout=0.2)
            except queue.Empty:
                continue
            t0 = time.monotonic()
            try:
                res = ctx.bus.query(topics.PLAN, req, timeout=req.time_budget_s + slack)
                reply = PlanReply(req.request_id, res)
            except BusError as exc:
                reply = PlanReply(req.request_id, None, str(exc))
            except DecodeError as exc:  # a reply that does not decode: counted, the executive retries
                ctx.bus.counters.error("PlanResult", f"{type(exc).__name__}: {exc}", decode_error=False)
                reply = PlanReply(req.request_id, None, f"{type(exc).__name__}: {exc}")
            self.latencies.append(time.monotonic() - t0)
            self.replies.put(reply)

    def drain(self) -> list[PlanReply]:
        out = []
        while True:
            try:
                out.append(self.replies.get_nowait())
            except queue.Empty:
                return out


def _base36(n: int) -> str:
    digits = "0123456789abcdefghijklmnopqrstuvwxyz"
    out = ""
    while True:
        n, r = divmod(n, 36)
        out = digits[r] + out
        if n == 0:
            return out


def setup(ctx: ServiceContext):
    cfg = ctx.settings.tasker
    # a run id of this process's own (its start time, base 36): trial ids stay unique across restarts
    core = Executive(cfg, cell=ctx.settings.cell, method=cfg.method, scenario=cfg.scenario, run_id=_base36(time.time_ns() // 1_000_000))
    inputs = Inputs(ctx)
    worker = PlanWorker(ctx)
    lateness: deque[float] = deque(maxlen=JITTER_WINDOW)
    compute: deque[float] = deque(maxlen=JITTER_WINDOW)
    last = {"operator": "", "trial": ""}

    def detail() -> dict:
        late = np.asarray(lateness, dtype=float) * 1e3
        comp = np.asarray(compute, dtype=float) * 1e3
        return {"operator": last["operator"], "trial": last["trial"] or None, "ticks": core.tick_count,
                "method": core.method, **percentiles_ms("tick_jitter", late),
                "tick_jitter_max_ms": round(float(late.max()), 2) if late.size else None,
                **percentiles_ms("tick_compute", comp, (99,)),
                "trials_done": len(core.records), "journal": journal.status, "trials_recovered": recovered["n"],
                "journal_refused": recovered["refused"], **core.counts}

    ctx.detail_fn = detail
    period = 1.0 / cfg.tick_hz
    # the records as published, for a panel that was down when one was put on ``trial`` (put once)
    backlog: deque[TrialRecord] = deque(maxlen=TRIAL_BACKLOG_MAX)
    ctx.bus.queryable(topics.TRIALS, lambda q: TrialBacklog(stamp_ns=ctx.clock.now_ns(), cell=ctx.settings.cell,
                                                            records=list(backlog.copy())))  # copy: atomic beside append
    journal = TrialJournal(journal_path(ctx.settings), ctx.settings.cell)
    recovered = {"record": None, "n": 0, "refused": None}
    try:
        entry = journal.load()
    except JournalError as exc:  # refused, set aside: the tasker runs on without it
        entry = None
        recovered["refused"] = str(exc)[:200]
        log.error("journal refused: %s", exc)
        ctx.bus.counters.error("journal", str(exc), decode_error=False, code="journal")
    if entry is not None:
        rec = cut_off_record(entry, 0)  # stamped when published: by then the clock follows the replay's
        log.warning("trial %s was under way when tasker pid %d stopped (%.1f s in): its record says %s (%s)",
                    entry.trial_id, entry.pid, entry.duration_s, rec.outcome, REASON)
        recovered["record"] = rec
    started = time.monotonic()

    def publish_recovered() -> None:
        rec = recovered["record"]
        if rec is None or (inputs.robot is None and time.monotonic() - started < RECOVERED_WAIT_S):
            return
        rec = rec.model_copy(update={"stamp_ns": ctx.clock.now_ns()})
        backlog.append(rec)  # as every record: the backlog holds what was put, the same bytes
        ctx.bus.publish(topics.TRIAL, rec)
        recovered["record"], recovered["n"] = None, recovered["n"] + 1
        journal.clear()

    start_ns: dict[str, int] = {}  # the open trial's start in the run's time base, reckoned once

    def keep_journal(now: float) -> None:
        if recovered["record"] is not None:
            return  # the file still holds the dead tasker's trial until its record is out (2 s at most)
        t = core.trial
        if t is None:
            start_ns.clear()
            journal.keep(None)
            return
        if t.trial_id not in start_ns:
            start_ns.clear()
            start_ns[t.trial_id] = ctx.clock.now_ns() - int((time.monotonic() - t.started) * 1e9)
        method = core.goal.method if core.goal is not None else core.method  # as Executive.finish names it
        journal.keep(open_trial(t, now, cell=ctx.settings.cell, method=method, scenario=core.scenario,
                                started_ns=start_ns[t.trial_id], pid=os.getpid()))

    def send(msgs) -> None:
        for m in msgs:
            # the core stamped it with its monotonic ``now``: the same instant in the run's time base
            m = m.model_copy(update={"stamp_ns": ctx.clock.at_monotonic_ns(m.stamp_ns)})
            if isinstance(m, RobotCommand):
                ctx.bus.publish(topics.ROBOT_COMMAND, m)
            elif isinstance(m, PlanRequest):
                worker.requests.put(m)
            elif isinstance(m, TaskerState):
                ctx.bus.publish(topics.TASKER_STATE, m)
            elif isinstance(m, TrialRecord):
                log.info("trial %s ended: %s (%.1f s)", m.trial_id, m.outcome, m.trial_duration_s or 0.0)
                backlog.append(m)
                ctx.bus.publish(topics.TRIAL, m)

    def loop() -> None:
        t0 = time.monotonic()
        k = 0
        while not ctx.stop.is_set():
            slot = t0 + k * period
            wait = slot - time.monotonic()
            if wait > 0 and ctx.stop.wait(wait):
                break
            now = time.monotonic()
            if now - slot > MAX_LAG_TICKS * period:  # stalled: start a new schedule
                t0, k, slot = now, 0, now
            lateness.append(now - slot)
            try:
                publish_recovered()
            except Exception as exc:  # noqa: BLE001 - never the executive's end: tried again next tick
                ctx.bus.counters.error("journal", f"publishing the recovered trial: {type(exc).__name__}: {exc}", decode_error=False)
            try:
                out = core.tick(inputs.observation(worker.drain()), now)
            except Exception as exc:  # a bug on odd input must not end the loop: count it, go on
                ctx.bus.counters.error("tick", f"{type(exc).__name__}: {exc}", decode_error=False)
                log.exception("tick %d failed", core.tick_count)
                out = []
            send(out)  # a finished trial's record is out before its journal goes
            try:
                keep_journal(now)
            except Exception as exc:  # noqa: BLE001 - a journal bug must not stop the executive either
                ctx.bus.counters.error("journal", f"{type(exc).__name__}: {exc}", decode_error=False)
            compute.append(time.monotonic() - now)
            st = out[-1] if out and isinstance(out[-1], TaskerState) else None
            if st is not None:
                last["operator"], last["trial"] = st.operator, st.trial_id
                ctx.state = st.operator
            k += 1
        # a deliberate stop (SIGTERM, SIGINT): the journal is for deaths the tasker cannot speak
        # for. Left behind, the next start on this cell (another run, another day) would put this
        # session's last trial into that run's records; so it goes, and a trial under way now ends
        # without a record, as a run's last trial always did (a dead predecessor's stays if its
        # record is not out yet)
        if recovered["record"] is None:
            if core.trial is not None:
                log.info("stopping with trial %s under way: it gets no record", core.trial.trial_id)
            journal.clear()

    return loop


def main(argv: list[str] | None = None) -> int:
    return service_main(NAME, setup, argv)
