"""The camera_replay shell: plays a recorded feed onto the bus at its recorded rate.

It stands in for the Azure Kinect driver and its body tracker: depth frames, camera info, body
frames (and truth, for labelled recordings) go out on ``handover.shared.topics`` DEPTH, CAMERA_INFO,
BODY and TRUTH with the recorded stamps, on the schedule the core
(:mod:`handover.services.camera_replay.replay`) computes, at ``replay.speed`` times the recorded rate,
once or with ``replay.loop``.

The shell owns time and the bus: it waits on its monotonic clock in slices of at most 50 ms so a
stop is honoured at once, and publishes from the main loop (no Zenoh callbacks here). It watches
``replay.file``: each new version of the file (mtime, size, inode) is opened, verified and
played; a file that breaks the contract is refused with the reason (``state`` = "refused: ...",
``last_error``), and the service stays up, so the next version of the file plays without a
restart. No file configured: the state is "no feed" and nothing is published.

Time: this service defines the run's time base while it replays (handover.shared.clock). At each
depth frame's scheduled instant its clock reads the frame's recorded stamp, and runs at
``replay.speed`` between frames; its heartbeat carries that clock, and every other service
follows it. Before the first frame the clock already reads the recording's time, just before its
start (:func:`preroll`). After a recording ends the clock runs on at real speed from where it stopped.
Telemetry: each published message goes to :meth:`Telemetry.feed` (camera pose and pinhole model,
depth image, bodies).

Status detail: the file, the frame index and count, the position and duration in recorded
seconds, the measured depth publish rate over the last second, the target rate, the pass (with
``loop``), and how many frames went out more than 20 ms late.
"""

from __future__ import annotations

import logging
import os
import time
from collections import deque
from pathlib import Path

from handover.services.camera_replay.replay import Replay
from handover.shared.feed import FeedError, feed_start_ns, open_feed
from handover.shared.health import HealthMonitor
from handover.shared.messages import DepthFrame
from handover.shared.runtime import ServiceContext, service_main
from handover.shared.telemetry import Telemetry, open_telemetry

NAME = "camera_replay"
WAIT_SLICE_S = 0.05
"""Longest sleep between checks of the stop event."""
LATE_S = 0.020
"""A frame published this much after its slot counts as late."""
RATE_WINDOW_S = 1.0
PREROLL_MARGIN_S = 1.0
"""Added to the longest wait before the first frame (opening the file, the first heartbeat out)."""

log = logging.getLogger("handover.camera_replay")


def _version(path: Path) -> tuple[int, int, int] | None:
    """What identifies one version of the file (None: no file)."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return (st.st_mtime_ns, st.st_size, st.st_ino)


class Player:
    """The replay loop of one service process."""

    def __init__(self, ctx: ServiceContext):
        self.ctx = ctx
        self.cfg = ctx.settings.replay
        self.path: Path | None = self.cfg.file
        self.frame = -1
        self.frames = 0
        self.position_s = 0.0
        self.duration_s = 0.0
        self.target_hz = 0.0
        self.passes = 0
        self.late = 0
        self.published = 0
        self.monitor: HealthMonitor | None = None
        """Liveliness of the services ``replay.await_services`` names (None: await none)."""
        self._sent: deque[float] = deque()
        self.telemetry = Telemetry(NAME)
        """Disabled until setup opens the configured one."""

    # -- status ---------------------------------------------------------------------------------

    def rate_hz(self) -> float:
        """Depth frames per second published over the last second."""
        now = time.monotonic()
        sent = list(self._sent)
        recent = [t for t in sent if now - t <= RATE_WINDOW_S]
        if len(recent) < 2 or recent[-1] <= recent[0]:
            return 0.0
        return (len(recent) - 1) / (recent[-1] - recent[0])

    def detail(self) -> dict:
        return {
            "file": str(self.path) if self.path is not None else None,
            "frame": self.frame,
            "frames": self.frames,
            "position_s": round(self.position_s, 3),
            "duration_s": round(self.duration_s, 3),
            "rate_hz": round(self.rate_hz(), 2),
            "target_hz": round(self.target_hz, 2),
            "speed": self.cfg.speed,
            "loop": self.passes,
            "late": self.late,
            "published": self.published,
        }

    def refuse(self, reason: str) -> None:
        self.ctx.state = f"refused: {reason}"
        self.ctx.bus.counters.last_error = f"feed: {reason}"
        log.error("refused %s", reason)
        self.telemetry.event(f"refused: {reason}", "ERROR")

    # -- the loop ---------------------------------------------------------------------------------

    def run(self) -> None:
        stop = self.ctx.stop
        if self.path is None:
            self.ctx.state = "no feed"
            log.info("no replay.file configured: idle")
            stop.wait()
            return
        seen: object = ()  # never a real version, so the first look always tries
        while not stop.is_set():
            current = _version(self.path)
            if current != seen:
                seen = current
                if current is None:
                    self.refuse(f"{self.path}: no such file")
                else:
                    self.play_file()
            stop.wait(self.cfg.poll_s)

    def play_file(self) -> None:
        ctx = self.ctx
        ctx.state = "opening"
        try:
            reader = open_feed(self.path, cell=ctx.settings.cell)
        except FeedError as exc:
            self.refuse(str(exc))
            return
        except Exception as exc:  # a bug must not take the service down with the bad file
            log.exception("opening %s failed", self.path)
            self.refuse(f"{self.path}: {type(exc).__name__}: {exc}")
            return
        with reader:
            s = reader.summary
            log.info("playing %s", s.format())
            self.telemetry.event(f"playing {self.path.name}: {s.frames} frames, {s.duration_s:.1f} s")
            self.frames = s.frames
            self.frame = -1
            self.position_s = 0.0
            self.duration_s = s.duration_s
            self.target_hz = s.fps * self.cfg.speed
            self.passes = 0
            try:
                outcome = self.play(Replay(reader, self.cfg.speed, self.cfg.loop))
            except FeedError as exc:
                self.refuse(str(exc))
                return
            except Exception as exc:
                log.exception("replay of %s failed", self.path)
                self.refuse(f"{self.path}: {type(exc).__name__}: {exc}")
                return
        ctx.state = outcome

    def play(self, replay: Replay) -> str:
        """Publish every emission at its time; returns the state to report afterwards."""
        ctx, stop = self.ctx, self.ctx.stop
        version = _version(self.path)
        if self.monitor is not None:  # the services that must hear the first frame join first
            wanted, deadline = set(self.cfg.await_services), time.monotonic() + self.cfg.await_timeout_s
            ctx.state = "waiting for " + ", ".join(sorted(wanted))
            while missing := wanted - self.monitor.alive():
                if stop.wait(0.1):
                    return "stopped"
                if time.monotonic() > deadline:
                    log.warning("playing without %s: not alive after %.0f s", sorted(missing), self.cfg.await_timeout_s)
                    break
        if self.cfg.start_delay_s and stop.wait(self.cfg.start_delay_s):
            return "stopped"
        ctx.state = "playing"
        clock = ctx.clock
        t0 = time.monotonic()
        next_check = t0 + self.cfg.poll_s
        for em in replay:
            target = t0 + em.at_s
            while True:
                now = time.monotonic()
                if now >= next_check:
                    next_check = now + self.cfg.poll_s
                    if _version(self.path) != version:
                        return "file changed"  # run() sees the new version and plays it
                remaining = target - now
                if remaining <= 0:
                    break
                if stop.wait(min(remaining, WAIT_SLICE_S)):
                    return "stopped"
            if stop.is_set():
                return "stopped"
            if now - target > LATE_S:
                self.late += 1
            if isinstance(em.message, DepthFrame) and clock.anchor(em.message.stamp_ns, int(target * 1e9), self.cfg.speed):
                log.info("time base: the recording's time (%d steps)", clock.steps)
            ctx.bus.publish(em.topic, em.message)
            self.telemetry.feed(em.message)  # off: returns at once
            if isinstance(em.message, DepthFrame):
                self._sent.append(time.monotonic())
                while len(self._sent) > 4 * 120:
                    self._sent.popleft()
                self.published += 1
                self.frame = em.frame_index
                self.passes = em.loop
                self.position_s = replay.position_s(em)
                self.telemetry.latency("replay_lag_ms", (now - target) * 1e3, em.message.stamp_ns)
        clock.anchor(clock.now_ns(), rate=1.0)  # the recording's day goes on at real speed, no step
        return "finished"


def preroll(ctx: ServiceContext, path: Path | None) -> None:
    """Start the clock in the recording's time: at most the longest wait before the first frame
    (``start_delay_s``, plus ``await_timeout_s`` when it awaits services) before the recording's
    first stamp. The first frame then moves the clock forward, never back, and what the run
    stamps before it lies just before the recording on the same time line, not in another year."""
    if path is None or _version(path) is None:
        return
    try:  # the summary's statistics: play_file verifies the whole file once, not twice
        start_ns = feed_start_ns(path)
        if start_ns is None:
            with open_feed(path, cell=ctx.settings.cell) as reader:
                start_ns = reader.summary.start_ns
    except Exception:  # a bad file is refused, with its reason, when it is played
        return
    cfg = ctx.settings.replay
    wait_s = cfg.start_delay_s + (cfg.await_timeout_s if cfg.await_services else 0.0) + PREROLL_MARGIN_S
    ctx.clock.anchor(start_ns - int(wait_s * 1e9))


def setup(ctx: ServiceContext):
    player = Player(ctx)
    preroll(ctx, player.path)
    player.telemetry = open_telemetry(ctx.settings, NAME)
    if player.cfg.await_services:
        player.monitor = HealthMonitor(ctx.bus)
    ctx.detail_fn = player.detail
    ctx.state = "starting" if player.path is not None else "no feed"
    return player.run


def main(argv: list[str] | None = None) -> int:
    return service_main(NAME, setup, argv)
