"""The thin shell every service shares: join the bus, say alive, beat, stop cleanly.

A service's ``service.py`` builds its core and hands :func:`run_service` a ``setup`` function
that wires the core to the bus (subscriptions, queryables) and may return a loop to run in the
main thread. The runner owns what is the same everywhere:

- the bus session and the liveliness token ``handover/<cell>/alive/<service>``;
- a :class:`~handover.shared.messages.ServiceStatus` heartbeat every ``heartbeat_s`` (uptime, traffic,
  decode errors per kind, the last error, plus the service's own ``detail`` figures);
- SIGTERM and SIGINT: the stop event is set, the loop returns, the process's telemetry ends its
  stream (flushed, disconnected: a live viewer sees the stream end, not a broken connection), the
  session closes, the process exits 0 well within 2 s;
- the process's clock (:mod:`handover.shared.clock`, ``ctx.clock``): every service stamps in one
  time base, wall time live and the recording's time while camera_replay replays, because every
  service but camera_replay follows camera_replay's heartbeat (and, when the run starts the
  replay with it, waits up to ``replay.clock_wait_s`` at start for the first one). Heartbeats
  say which base they are in (``detail.clock``: ``wall`` or ``recording``) and how many times it
  stepped (``clock_steps``).
"""

from __future__ import annotations

import logging
import os
import queue
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from handover.shared import topics
from handover.shared.bus import Bus
from handover.shared.clock import RATE_KEY, SOURCE, Clock, process_clock
from handover.shared.cpu import one_blas_thread
from handover.shared.messages import ServiceStatus
from handover.shared.settings import Settings, load_settings, settings_errors, unknown_settings

log = logging.getLogger("handover.runtime")


def percentiles_ms(name: str, values_ms, ps: tuple[int, ...] = (50, 99), digits: int = 2) -> dict[str, float | None]:
    """Heartbeat figures ``{name}_p{p}_ms`` over a window of millisecond values (None while the
    window is empty): one definition, so every service's latencies read the same on the panel."""
    a = np.asarray(values_ms, dtype=float)
    return {f"{name}_p{p}_ms": round(float(np.percentile(a, p)), digits) if a.size else None for p in ps}


@dataclass
class ServiceContext:
    """What ``setup`` gets: the bus, the settings, the stop event and a place for figures."""

    name: str
    settings: Settings
    bus: Bus
    stop: threading.Event
    started: float = field(default_factory=time.monotonic)
    clock: Clock = field(default_factory=process_clock)
    """The time base this service stamps what it publishes in (handover.shared.clock)."""
    state: str = "running"
    detail: dict[str, float | int | str | None] = field(default_factory=dict)
    """Service-specific figures published in every heartbeat (latency percentiles, position)."""
    detail_fn: Callable[[], dict] | None = None
    """Called at each heartbeat to refresh ``detail`` (keep it cheap)."""

    def status(self) -> ServiceStatus:
        c = self.bus.counters
        detail = dict(self.detail)
        if self.detail_fn is not None:
            detail.update(self.detail_fn())
        detail.update({"clock": self.clock.source, RATE_KEY: self.clock.rate, "clock_steps": self.clock.steps})
        return ServiceStatus(
            stamp_ns=self.clock.now_ns(),
            cell=self.settings.cell,
            service=self.name,
            pid=os.getpid(),
            uptime_s=time.monotonic() - self.started,
            state=self.state,
            msgs_in=c.msgs_in,
            msgs_out=c.msgs_out,
            decode_errors=dict(c.decode_errors),
            last_error=c.last_error,
            detail=detail,
        )


Setup = Callable[[ServiceContext], Callable[[], None] | None]


MAX_LAG_PERIODS = 5
"""A fixed-rate loop fallen this many periods behind (a stalled machine) restarts its schedule
rather than bursting to catch up."""


def paced(stop: threading.Event, period: float, max_lag_periods: int = MAX_LAG_PERIODS):
    """Yield once every ``period`` seconds on the monotonic clock until ``stop`` is set: the
    control loops of the robot backends (robot_sim, franka) share this schedule."""
    next_at = time.monotonic()
    while not stop.is_set():
        yield
        next_at += period
        wait = next_at - time.monotonic()
        if wait < -max_lag_periods * period:
            next_at = time.monotonic()
        elif wait > 0:
            stop.wait(wait)


def tick_rate(ticks) -> float:
    """Ticks per second over the monotonic times in ``ticks`` (0 with fewer than two)."""
    t = list(ticks)
    return (len(t) - 1) / (t[-1] - t[0]) if len(t) > 1 and t[-1] > t[0] else 0.0


class CommandInbox:
    """Robot commands from the bus, queued for the next control step; a full queue drops the
    command and counts it (``dropped``), as every robot backend must."""

    def __init__(self, ctx: ServiceContext, depth: int = 256):
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._ctx = ctx
        self.dropped = 0
        ctx.bus.subscribe(topics.ROBOT_COMMAND, self._put)

    def _put(self, cmd) -> None:
        try:
            self._queue.put_nowait(cmd)
        except queue.Full:
            self.dropped += 1
            self._ctx.bus.counters.error("RobotCommand", "command queue full: dropped", decode_error=False)

    def drain(self):
        """The commands waiting, oldest first."""
        while True:
            try:
                yield self._queue.get_nowait()
            except queue.Empty:
                return


class PeerGone:
    """Watches one service's liveliness token (``alive/<service>``) and counts its deletions,
    for the robot backends' fast stop when the executive dies (robot_sim and franka share it).

    A deleted token means the peer's session ended (crash, SIGKILL, clean stop) or this process
    lost its way to it: either way nobody there supervises the arm. Zenoh calls back on its own
    thread, so the callback only counts; the control loop asks :meth:`take` each step."""

    def __init__(self, ctx: ServiceContext, service: str):
        self.service = service
        self._lock = threading.Lock()
        self._gone = 0
        self.deletions = 0
        """Deletions heard so far (the heartbeat's figure)."""
        ctx.bus.watch_alive(self._on_token)

    def _on_token(self, name: str, alive: bool) -> None:
        if name != self.service or alive:
            return
        with self._lock:
            self._gone += 1
            self.deletions += 1

    def take(self) -> bool:
        """Whether the token was deleted since the last call."""
        with self._lock:
            gone, self._gone = self._gone > 0, 0
            return gone


def stop_on_signals(stop: threading.Event | None = None) -> threading.Event:
    """An event that is set soon after SIGINT or SIGTERM.

    The Python-level handler does nothing: the interpreter writes the signal number to a
    wakeup pipe, and a watcher thread sets the event. Calling ``Event.set`` inside a signal
    handler can deadlock (the handler may interrupt the main thread inside that very event's
    lock, e.g. when SIGINT and SIGTERM arrive together), so nothing here runs in the handler.
    Call it from the main thread.
    """
    stop = stop or threading.Event()
    r, w = os.pipe()
    os.set_blocking(w, False)
    signal.set_wakeup_fd(w, warn_on_full_buffer=False)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: None)

    def watch() -> None:
        data = os.read(r, 16)
        log.info("%s received, stopping", signal.Signals(data[0]).name)
        stop.set()

    threading.Thread(target=watch, name="signal-watch", daemon=True).start()
    return stop


def configure_logging(level: str, name: str) -> None:
    logging.basicConfig(
        level=getattr(logging, level),
        format=f"%(asctime)s {name} %(levelname)s %(name)s: %(message)s",
    )


def run_service(name: str, settings: Settings, setup: Setup | None = None) -> int:
    """Run service ``name`` until SIGTERM/SIGINT; returns the process exit code."""
    if name not in topics.ALL_SERVICES:
        raise ValueError(f"unknown service {name!r}; expected one of {', '.join(topics.ALL_SERVICES)}")
    configure_logging(settings.log_level, name)
    one_blas_thread()  # six services share the cores: see handover.shared.cpu
    stop = stop_on_signals()

    bus = Bus(settings, name)
    ctx = ServiceContext(name=name, settings=settings, bus=bus, stop=stop)
    try:
        if name != SOURCE:  # one time base: follow the camera's clock while it replays
            heard = threading.Event()
            bus.subscribe(topics.STATUS, _follower(ctx, heard), service=SOURCE)
            wait_s = settings.replay.clock_wait_s
            if wait_s > 0 and not heard.wait(wait_s):
                # the replay starts with us: take its time base before the first stamp (a wall-time
                # start would put a run's first second years away on rerun's timeline)
                log.warning("no heartbeat from %s in %.1f s: stamping wall time until one comes", SOURCE, wait_s)
        loop = setup(ctx) if setup else None
        bus.declare_alive()
        beat = threading.Thread(target=_heartbeat, args=(ctx,), name=f"{name}-heartbeat", daemon=True)
        beat.start()
        log.info("%s up (cell %s, listen %s, connect %s)", name, settings.cell, settings.bus.listen, settings.bus.connect)
        if loop is not None:
            loop()
        stop.wait()
        beat.join(timeout=1.0)
    finally:
        stop.set()
        from handover.shared.telemetry import close_all

        close_all()  # before the process ends: a stream cut by exit is an h2 protocol error at the viewer
        bus.close()
    log.info("%s stopped", name)
    return 0


def _follower(ctx: ServiceContext, heard: threading.Event) -> Callable:
    def on_status(status: ServiceStatus) -> None:
        if ctx.clock.follow(status):
            log.info("time base is now %s's %s time (%d steps)", SOURCE, ctx.clock.source, ctx.clock.steps)
        heard.set()

    return on_status


def _heartbeat(ctx: ServiceContext) -> None:
    period = ctx.settings.heartbeat_s
    while not ctx.stop.is_set():
        try:
            ctx.bus.publish(topics.STATUS, ctx.status(), service=ctx.name)
        except Exception as exc:  # the heartbeat must outlive a bad detail value
            ctx.bus.counters.error("ServiceStatus", f"{type(exc).__name__}: {exc}", decode_error=False)
        ctx.stop.wait(period)


def service_main(name: str, setup: Setup | None = None, argv: list[str] | None = None) -> int:
    """Entry point of ``python -m services.<name>``: settings from env, .env and flags, then run."""
    import os
    import sys

    from pydantic import ValidationError
    from pydantic_settings import SettingsError

    prog = f"python -m handover.services.{name}"
    try:
        settings = load_settings(sys.argv[1:] if argv is None else argv, prog=prog)
    except (ValidationError, SettingsError) as exc:  # a bad HANDOVER_* value or .env line: say which, no traceback
        for line in settings_errors(exc):
            print(f"{prog}: {line}", file=sys.stderr)
        return 2
    for line in unknown_settings(os.environ):
        print(f"{prog}: warning: {line}", file=sys.stderr)
    from handover.shared.bus import BusError
    from handover.shared.telemetry import TelemetryError

    try:
        return run_service(name, settings, setup)
    except (BusError, TelemetryError) as exc:  # no bus to join, telemetry that cannot run: one line, no traceback
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 1
