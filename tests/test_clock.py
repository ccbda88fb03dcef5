"""One time base (issue 15): the clock alone, then one run of the real services on loopback.

The run: all six services in a peer mesh. Five run live first (no replay): each stamps wall
time. Then camera_replay joins and replays the bundled recording in a loop at half speed: from its
first heartbeat every service stamps in the recording's time (November 2023; just before the
recording's start until its first frame), and once it plays every message, from every service,
lies within two seconds of where the camera's frames say the recording is. A service's stamps go
back once at most: the step from the live base to the recording's.
"""

from __future__ import annotations

import signal
import threading
import time
from collections import defaultdict
from itertools import pairwise

import httpx

from handover.services.classifier.model import DEFAULT_MODEL
from handover.shared import topics
from handover.shared.bus import Bus, wait_for
from handover.shared.clock import STEP_S, Clock
from handover.shared.messages import ServiceStatus
from tests.conftest import free_port, loopback_settings, start_service

FEED = DEFAULT_MODEL.parents[1] / "data" / "hold-pinch-side.mcap"
RECORDED = 1_700_000_000_000_000_000
"""The bundled recording's first stamp (2023-11-14)."""
SPEED = 0.5
TOLERANCE_S = 2.0


class FakeTime:
    def __init__(self, mono_ns: int = 5_000_000_000, wall_ns: int = 1_800_000_000_000_000_000):
        self.mono, self.wall = mono_ns, wall_ns

    def advance(self, s: float) -> None:
        self.mono += int(s * 1e9)
        self.wall += int(s * 1e9)


def test_live_the_clock_is_wall_time_and_runs_on_the_monotonic_clock():
    t = FakeTime()
    c = Clock(lambda: t.mono, lambda: t.wall)
    assert c.now_ns() == t.wall and c.source == "wall"
    t.advance(2.5)
    t.wall -= 3_000_000_000  # NTP steps the wall clock back: the base does not follow
    assert c.now_ns() == t.wall + 3_000_000_000


def test_following_the_camera_steps_once_then_stays_monotonic():
    t = FakeTime()
    c = Clock(lambda: t.mono, lambda: t.wall)
    before = c.now_ns()
    assert c.anchor(RECORDED, rate=0.5) is True and c.steps == 1  # the replay started: a new base
    assert c.now_ns() == RECORDED < before
    t.advance(1.0)
    assert c.now_ns() == RECORDED + 500_000_000  # half speed
    # a heartbeat that arrives late says the camera is 10 ms behind: held, never backwards
    held = c.now_ns()
    assert c.anchor(held - 10_000_000, rate=0.5) is False
    assert c.now_ns() == held
    t.advance(0.1)
    assert c.now_ns() == held + 40_000_000  # 50 ms of recorded time less the 10 ms held
    # a new version of the file starts from its beginning: more than STEP_S back is a step
    t.advance(10.0)
    assert c.anchor(RECORDED, rate=1.0) is True and c.steps == 2
    assert c.now_ns() == RECORDED
    assert c.at_monotonic_ns(t.mono + 1_000_000_000) == RECORDED + 1_000_000_000
    assert not c.anchor(RECORDED + int(STEP_S * 1e9) // 2)  # within STEP_S of the running clock: no step


def test_follow_reads_the_heartbeat():
    t = FakeTime()
    c = Clock(lambda: t.mono, lambda: t.wall)
    beat = ServiceStatus(stamp_ns=RECORDED, service="camera_replay", pid=1, uptime_s=1.0,
                         detail={"clock": "recording", "clock_rate": 2.0})
    assert c.follow(beat)
    assert c.source == "recording" and c.rate == 2.0
    t.advance(0.25)
    assert c.now_ns() == RECORDED + 500_000_000


class Seen:
    """(arrival on the test's monotonic clock, stamp, the base it says, wall time at arrival) per
    source, from bus callbacks."""

    def __init__(self):
        self.lock = threading.Lock()
        self.by: dict[str, list[tuple[float, int, str, int]]] = defaultdict(list)
        self.depth: list[tuple[float, int]] = []

    def add(self, source: str, stamp_ns: int, base: str = "") -> None:
        with self.lock:
            self.by[source].append((time.monotonic(), stamp_ns, base, time.time_ns()))

    def on_depth(self, m) -> None:
        with self.lock:
            self.depth.append((time.monotonic(), m.stamp_ns))


def expected_recording_ns(depth: list[tuple[float, int]], at: float) -> int:
    """Where the recording was at test time ``at``: the latest depth frame before it, advanced at
    the replay's speed."""
    last = max((d for d in depth if d[0] <= at), default=None)
    assert last is not None
    return last[1] + int((at - last[0]) * SPEED * 1e9)


def test_every_service_stamps_in_one_time_base(cell):
    """Live first (five services, no replay: wall time), then camera_replay joins and replays the
    bundled recording in a loop at half speed: every service moves to the recording's time."""
    names = ["camera_replay", "classifier", "tasker", "robot_sim", "planner", "panel"]
    ports = {n: free_port() for n in names}
    p_test, p_http, token = free_port(), free_port(), "clock-test-token"
    bus = Bus(loopback_settings(listen=p_test, connect=list(ports.values()), cell=cell), "test")
    seen = Seen()
    bus.subscribe(topics.DEPTH, seen.on_depth)
    bus.subscribe(topics.STATUS, lambda s: seen.add(f"status/{s.service}", s.stamp_ns, str(s.detail.get("clock"))))
    bus.subscribe(topics.BODY, lambda m: seen.add("body", m.stamp_ns))
    bus.subscribe(topics.GRASP, lambda m: seen.add("grasp", m.stamp_ns))
    bus.subscribe(topics.TASKER_STATE, lambda m: seen.add("tasker/state", m.stamp_ns))
    bus.subscribe(topics.ROBOT_STATE, lambda m: seen.add("robot/state", m.stamp_ns))
    env = {
        "camera_replay": {"HANDOVER_REPLAY__FILE": str(FEED), "HANDOVER_REPLAY__LOOP": "true",
                          "HANDOVER_REPLAY__SPEED": str(SPEED), "HANDOVER_REPLAY__START_DELAY_S": "2.0"},
        "panel": {"HANDOVER_PANEL__PORT": str(p_http), "HANDOVER_PANEL__TOKEN": token},
    }
    procs = {}
    http = httpx.Client(base_url=f"http://127.0.0.1:{p_http}", timeout=5.0, headers={"Authorization": f"Bearer {token}"})

    def start(n):
        procs[n] = start_service(n, cell, ports[n], [ports[o] for o in names if o != n] + [p_test], **env.get(n, {}))

    try:
        live = names[1:]
        for n in live:
            start(n)
        assert wait_for(lambda: set(live) <= bus.alive(timeout=0.3), 90), f"alive: {bus.alive()}"
        time.sleep(1.5)
        live_end = time.monotonic()
        start("camera_replay")
        assert wait_for(lambda: len(seen.by["status/camera_replay"]) > 0, 30), "camera_replay does not beat"
        camera_up = min(a for a, *_ in seen.by["status/camera_replay"])
        assert wait_for(lambda: len(seen.depth) > 0, 60), "the replay never started"
        first_frame = seen.depth[0][0]
        time.sleep(3.0)  # the followers take each heartbeat of the camera (every 0.3 s here)
        # the panel: its "now" and a control's stamp are in the same base
        st = http.get("/api/status").json()
        asked = time.monotonic()
        reply = http.post("/api/control", json={"action": "set_method", "method": "ours"}).json()
        answered = time.monotonic()
        time.sleep(0.5)
        end = time.monotonic()
        for name, p in procs.items():
            assert p.poll() is None, f"{name} died"
    finally:
        http.close()
        bus.close()
        for p in procs.values():
            p.send_signal(signal.SIGTERM)
        for name, p in procs.items():
            assert p.wait(timeout=15) == 0, name

    depth = sorted(seen.depth)
    # the replay's own stamps: the recording's, shifted on each pass so they keep increasing
    stamps = [s for _, s in depth]
    assert stamps[0] == RECORDED and all(b > a for a, b in pairwise(stamps))
    assert stamps[-1] - stamps[0] > 1.2e9, "the replay did not loop"

    services = [f"status/{n}" for n in names]
    data = ["body", "grasp", "tasker/state", "robot/state"]
    for source in services + data:
        got = seen.by[source]
        replayed = [(a, s) for a, s, _, _ in got if first_frame + 1.5 < a <= end]
        assert replayed, f"{source}: nothing during the replay"
        for a, s in replayed:
            off = (s - expected_recording_ns(depth, a)) / 1e9
            assert abs(off) < TOLERANCE_S, f"{source}: stamp {s} is {off:+.3f} s from the recording's time"
        if source in services and source != "status/camera_replay":
            live = [(s, w) for a, s, _, w in got if a < live_end]
            assert live, f"{source}: no heartbeat while live"
            for s, w in live:  # live: wall time, within the tolerance of the wall clock at arrival
                assert abs(s - w) < TOLERANCE_S * 1e9, f"{source}: live stamp {s} is {(s - w) / 1e9:+.3f} s from wall time"
            # once the camera beats, before its first frame: already the recording's day, just
            # before its start (camera_replay's pre-roll), never back in wall time
            early = [s for a, s, _, _ in got if camera_up + 1.0 < a < first_frame - 0.1]
            assert all(RECORDED - 10e9 < s < RECORDED + 1e9 for s in early), (source, early[:3])
            ordered = [s for _, s, _, _ in sorted(got)]
            backs = sum(b < a for a, b in pairwise(ordered))
            assert backs <= 1, f"{source}: {backs} stamps went backwards (one step allowed: live to the replay)"
    # every heartbeat during the replay says which base it is in
    for source in services:
        late = [b for a, _, b, _ in seen.by[source] if first_frame + 1.5 < a <= end]
        assert late and set(late) == {"recording"}, (source, set(late))

    # the panel's page shows the same instants: its now and the control it sent
    assert abs(st["now_ns"] - expected_recording_ns(depth, asked)) < TOLERANCE_S * 1e9
    assert abs(reply["control"]["stamp_ns"] - expected_recording_ns(depth, answered)) < TOLERANCE_S * 1e9
