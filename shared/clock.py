"""The one time base every service stamps its messages in: the recording's time while a feed
is replayed, wall time live.

Why one base. ``stamp_ns`` used to be monotonic time in the tasker (seconds since boot, so 1970
on a date axis), the recording's time in whatever came from the feed and wall time in the robot
(issue 15): the panel showed "12:32 AM" beside "sent at 3:07 AM", and rerun's ``stamp`` timeline
spanned 1970 to 2026. A grasp estimate and the robot state it led to could not be put side by
side. Now every shell asks its process's :class:`Clock` (``ServiceContext.clock``), and the cores
stay clock-free: they receive ``now`` from the shell, as before.

The design: follow the camera. What the camera sees defines "now" for everything that reacts to
it, so the camera's stamps are the base and every other service follows them:

- *Live* (no replay on the bus) the clock is wall time: ``time.time_ns()`` read once at start and
  advanced by the monotonic clock, so it never steps back when NTP adjusts the wall clock and is
  still comparable across processes and hosts that keep their clocks in sync.
- *Replaying*, camera_replay anchors its own clock on every depth frame it publishes: at the
  frame's scheduled instant the clock reads the frame's recorded stamp, and between frames it
  runs at ``replay.speed`` (recorded seconds per real second). Its heartbeat (``status/camera_replay``,
  once a second) is stamped on that clock and says the rate (``detail.clock_rate``). Every other
  service (the runner subscribes for it, :func:`handover.shared.runtime.run_service`) re-anchors
  its clock on each such heartbeat: the heartbeat's stamp at its arrival, then the monotonic
  time since, times the rate. A follower is behind the camera by the heartbeat's transit
  (milliseconds on one host) and never by more than a second's drift of its own oscillator.

Before the first frame. When camera_replay starts with a file, its clock starts in the
recording's time already, just before the recording's first stamp by the longest wait before the
first frame (``start_delay_s``, plus ``await_timeout_s`` when it awaits services): the first frame
then moves it forward, never back. A run that starts the replay together with the others (the
demo) sets ``replay.clock_wait_s``, and every other service waits that long at start for the
camera's first heartbeat, so even its first stamps (its heartbeat, its first robot state, its
telemetry's first event) are on the recording's day, and rerun's ``stamp`` timeline spans the run,
not years.

Why not the alternatives. Stamping the recording onto wall time at the start of a replay (the
replay rewriting every stamp) would make the feed's stamps disagree with the recording itself
(its truth, its log times, what Foxglove shows of the same file). Every service subscribing to
the depth frames just to read a clock would cost the robot and the planner 20 MB/s. The heartbeat
is there anyway, small, once a second, and carries the speed.

Monotonic, with two documented steps. Between re-anchorings the clock runs on the monotonic
clock; a re-anchoring that would move it back by less than :data:`STEP_S` (transit jitter) holds
it where it is until time catches up, so stamps never decrease within a process. A difference of
more than :data:`STEP_S` is a new time base, taken at once and counted (``steps``): a replay
starting (wall time to the recording's day) or a new version of the file starting from its
beginning. Looping is no step: each pass's stamps are shifted past the previous pass
(:mod:`handover.services.camera_replay.replay`). The cores' own timing (staleness, timeouts) is
measured on the monotonic clock, so a step changes stamps, never behaviour.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

STEP_S = 1.0
"""A re-anchoring further than this from the running clock is a new time base (a step)."""
SOURCE = "camera_replay"
"""The service whose heartbeat every other service's clock follows while it replays."""
RATE_KEY = "clock_rate"
"""The key in camera_replay's heartbeat detail that gives its clock's rate (the replay speed)."""


class Clock:
    """One process's time base; thread-safe. ``now_ns()`` is what a shell stamps with."""

    def __init__(self, monotonic_ns: Callable[[], int] = time.monotonic_ns, wall_ns: Callable[[], int] = time.time_ns):
        self._mono = monotonic_ns
        self._lock = threading.Lock()
        m = monotonic_ns()
        self._anchor_mono, self._anchor_ns, self._rate = m, wall_ns(), 1.0
        self._last = 0
        self.source = "wall"
        """What the base is: ``wall`` (live), or the name of what it follows (``recording``)."""
        self.steps = 0
        """How many times the base changed by more than STEP_S (a replay started, a file restarted)."""

    def _value(self, mono: int) -> int:
        return self._anchor_ns + int((mono - self._anchor_mono) * self._rate)

    def now_ns(self) -> int:
        """The time now in this process's base, never less than a value it returned before
        (except across a step)."""
        return self.at_monotonic_ns(self._mono())

    def at_monotonic_ns(self, mono_ns: int) -> int:
        """The base time of a monotonic instant (e.g. the tick a core was handed), with the
        same never-backwards guarantee as :meth:`now_ns`."""
        with self._lock:
            v = max(self._value(int(mono_ns)), self._last)
            self._last = v
            return v

    def anchor(self, stamp_ns: int, at_mono_ns: int | None = None, rate: float = 1.0, source: str = "recording") -> bool:
        """From now on, the monotonic instant ``at_mono_ns`` (default: now) reads ``stamp_ns``
        and the clock runs at ``rate``. Returns True when this was a step (a new time base)."""
        m = self._mono() if at_mono_ns is None else int(at_mono_ns)
        rate = float(rate) if rate and rate > 0 else 1.0
        with self._lock:
            step = abs(int(stamp_ns) - self._value(m)) > STEP_S * 1e9
            self._anchor_mono, self._anchor_ns, self._rate = m, int(stamp_ns), rate
            self.source = source
            if step:
                self.steps += 1
                self._last = 0  # a new base: the guard starts again
            return step

    def follow(self, status) -> bool:
        """Re-anchor on camera_replay's heartbeat (a ServiceStatus), as it arrives; True on a step."""
        detail = status.detail or {}
        rate = detail.get(RATE_KEY)
        source = "recording" if detail.get("clock") == "recording" else "wall"
        return self.anchor(status.stamp_ns, rate=rate if isinstance(rate, (int, float)) else 1.0, source=source)

    @property
    def rate(self) -> float:
        return self._rate


_process: Clock | None = None
_process_lock = threading.Lock()


def process_clock() -> Clock:
    """This process's clock: the one its shell (ServiceContext.clock) and its telemetry share."""
    global _process
    with _process_lock:
        if _process is None:
            _process = Clock()
        return _process
