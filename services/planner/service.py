"""The planner service: a Zenoh queryable on ``planner/plan``, PlanRequest -> PlanResult.

Why a worker thread. Zenoh calls the queryable on its own thread, and a plan takes up to the
request's time budget. The Planner owns pinocchio scratch data that must not be shared
between threads, so one worker thread owns the one Planner and takes jobs from a bounded
queue; the Zenoh thread only enqueues and waits for its answer (``Bus.queryable`` replies
with what the handler returns). When ``queue_depth`` requests already wait, a new one is
answered at once with ``ok=False, failure="busy"`` rather than left to time out. Semantically
bad requests (the core raises ValueError) are re-raised on the Zenoh thread, so the bus
replies with an error that names the problem; undecodable ones never reach us (the bus
answers them with the decode error).

Figures in the heartbeat's ``detail``: requests, ok and failed counts, bad requests, busy
refusals, and plan latency percentiles (p50/p95/p99, ms) over the last ``WINDOW`` plans.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections import deque
from concurrent.futures import Future

import numpy as np

from handover.services.planner import rrt
from handover.services.planner.core import Planner
from handover.shared import topics
from handover.shared.messages import PlanRequest, PlanResult
from handover.shared.runtime import ServiceContext, percentiles_ms, service_main
from handover.shared.telemetry import Telemetry, open_telemetry

NAME = "planner"
WINDOW = 500
"""Plans kept for the latency percentiles."""
REPLY_SLACK_S = 2.0
"""How much longer than a request's budget the Zenoh thread waits for the worker."""

log = logging.getLogger("handover.planner")


class PlannerWorker:
    """One thread that owns a Planner and serves a bounded queue of requests."""

    def __init__(self, planner: Planner, depth: int, stop: threading.Event, telemetry: Telemetry | None = None):
        self.planner = planner
        self.telemetry = telemetry or Telemetry(NAME)
        self._queue: queue.Queue[tuple[PlanRequest, Future]] = queue.Queue(maxsize=depth)
        self._stop = stop
        self._lock = threading.Lock()
        self.latencies: deque[float] = deque(maxlen=WINDOW)
        self.counts = {"requests": 0, "ok": 0, "failed": 0, "bad": 0, "busy": 0}
        self._thread = threading.Thread(target=self._run, name="planner-worker", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                request, future = self._queue.get(timeout=0.2)
            except queue.Empty:
                continue
            if not future.set_running_or_notify_cancel():
                continue
            try:
                result = self.planner.plan(request)
            except Exception as exc:  # ValueError: bad request; anything else: a bug, reported
                future.set_exception(exc)
                with self._lock:
                    self.counts["bad" if isinstance(exc, ValueError) else "failed"] += 1
                continue
            with self._lock:
                self.latencies.append(result.planning_time_s)
                self.counts["ok" if result.ok else "failed"] += 1
            future.set_result(result)
            self.telemetry.planned(request, result, self.planner.settings.approach_cone_deg)  # after the reply; off: no work

    def handle(self, request: PlanRequest) -> PlanResult:
        """The queryable's handler (runs on a Zenoh thread)."""
        with self._lock:
            self.counts["requests"] += 1
        future: Future = Future()
        try:
            self._queue.put_nowait((request, future))
        except queue.Full:
            with self._lock:
                self.counts["busy"] += 1
            return PlanResult(stamp_ns=request.stamp_ns, cell=request.cell, request_id=request.request_id, ok=False,
                              failure="busy", error=f"busy: {self._queue.maxsize} requests already waiting")
        budget = min(request.time_budget_s, self.planner.settings.max_budget_s)
        return future.result(timeout=budget * (self._queue.maxsize + 1) + REPLY_SLACK_S)

    def detail(self) -> dict:
        with self._lock:
            lat = np.array(self.latencies) * 1000.0
            out: dict = dict(self.counts)
        out.update(percentiles_ms("plan", lat, (50, 95, 99)))
        out["queued"] = self._queue.qsize()
        return out


def setup(ctx: ServiceContext):
    """Wire a Planner to the bus: the worker, the queryable, the heartbeat figures. The sphere
    model's compiled kernel is compiled (or loaded from numba's cache) first, so that the first
    request does not wait for it (a cold compile takes several seconds)."""
    if rrt.FAST_DEFAULT:
        seconds = rrt.warm_fast()
        if seconds is not None:
            log.info("sphere kernel ready in %.2f s", seconds)
    worker = PlannerWorker(Planner(ctx.settings.planner), ctx.settings.planner.queue_depth, ctx.stop,
                           open_telemetry(ctx.settings, NAME))
    ctx.bus.queryable(topics.PLAN, worker.handle)
    ctx.detail_fn = worker.detail
    log.info("planner ready: standoff %.2f m, motion resolution %.3f m, budget cap %.1f s",
             ctx.settings.planner.standoff_m, ctx.settings.planner.motion_resolution_m,
             ctx.settings.planner.max_budget_s)
    return None


def main(argv: list[str] | None = None) -> int:
    return service_main(NAME, setup, argv)
