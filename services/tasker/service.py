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

Status detail: the operator, the trial, tick count, tick jitter p50 / p99 / max (ms, lateness
of each tick against its slot over the last ``JITTER_WINDOW`` ticks), tick compute time p99,
trials finished and the core's counters.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque

import numpy as np

from handover.services.tasker.core import Executive, Observation, PlanReply, Seen
from handover.shared import topics
from handover.shared.bus import BusError
from handover.shared.codec import DecodeError
from handover.shared.messages import (
    Control,
    PlanRequest,
    RobotCommand,
    TRIAL_BACKLOG_MAX,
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
                "trials_done": len(core.records), **core.counts}

    ctx.detail_fn = detail
    period = 1.0 / cfg.tick_hz
    # the records as published, for a panel that was down when one was put on ``trial`` (put once)
    backlog: deque[TrialRecord] = deque(maxlen=TRIAL_BACKLOG_MAX)
    ctx.bus.queryable(topics.TRIALS, lambda q: TrialBacklog(stamp_ns=ctx.clock.now_ns(), cell=ctx.settings.cell,
                                                            records=list(backlog.copy())))  # copy: atomic beside append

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
                out = core.tick(inputs.observation(worker.drain()), now)
            except Exception as exc:  # a bug on odd input must not end the loop: count it, go on
                ctx.bus.counters.error("tick", f"{type(exc).__name__}: {exc}", decode_error=False)
                log.exception("tick %d failed", core.tick_count)
                out = []
            send(out)
            compute.append(time.monotonic() - now)
            st = out[-1] if out and isinstance(out[-1], TaskerState) else None
            if st is not None:
                last["operator"], last["trial"] = st.operator, st.trial_id
                ctx.state = st.operator
            k += 1

    return loop


def main(argv: list[str] | None = None) -> int:
    return service_main(NAME, setup, argv)
