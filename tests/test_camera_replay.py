"""camera_replay: the core's schedule (pure), and the shell as a real process publishing a feed
over loopback Zenoh, refusing a broken one and staying up for the next.

Synthetic feeds come from tests/test_feed.py's writer: the format is the contract here.
"""

from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from handover.services.camera_replay.replay import Replay
from handover.shared import topics
from handover.shared.bus import Bus, free_port, wait_for
from handover.shared.feed import BODY_TOPIC, FeedWriter, open_feed
from handover.shared.messages import BodyFrame, CameraInfo, DepthFrame, Truth
from handover.shared.settings import BusSettings, Settings
from tests.test_feed import PERIOD_NS, T0, frame_messages, rewrite, write_feed

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def small_feed(tmp_path_factory):
    path = tmp_path_factory.mktemp("replay") / "small.mcap"
    write_feed(path, frames=10, width=64, height=48)
    return path


# --------------------------------------------------------------------------------------------
# The core


def test_schedule_follows_recorded_log_times(small_feed):
    with open_feed(small_feed) as reader:
        recorded = list(reader)
        ems = list(Replay(reader, speed=1.0))
    assert len(ems) == len(recorded) == 40
    for em, it in zip(ems, recorded):
        assert em.at_s == pytest.approx((it.log_time_ns - T0) / 1e9)
        assert em.message.stamp_ns == it.message.stamp_ns  # stamps as recorded
        assert em.loop == 0
    assert [e.at_s for e in ems] == sorted(e.at_s for e in ems)
    by_topic = {type(m.message): m.topic for m in ems}
    assert by_topic == {CameraInfo: topics.CAMERA_INFO, DepthFrame: topics.DEPTH, BodyFrame: topics.BODY, Truth: topics.TRUTH}
    depth = [e for e in ems if e.topic is topics.DEPTH]
    assert [e.frame_index for e in depth] == list(range(10)) == [e.message.seq for e in depth]
    assert depth[-1].at_s == pytest.approx(9 * PERIOD_NS / 1e9)


def test_speed_scales_the_schedule(small_feed):
    with open_feed(small_feed) as reader:
        normal = [e.at_s for e in Replay(reader, speed=1.0)]
        fast = Replay(reader, speed=2.5)
        assert fast.duration_s == pytest.approx(9 * PERIOD_NS / 1e9 / 2.5)
        assert [e.at_s for e in fast] == pytest.approx([t / 2.5 for t in normal])
    with pytest.raises(ValueError):
        Replay(reader, speed=0)


def test_loop_continues_time_and_stamps(small_feed):
    with open_feed(small_feed) as reader:
        replay = Replay(reader, loop=True)
        ems = list(itertools.islice(replay, 40 * 3))
    period_ns = 10 * PERIOD_NS  # 9 frame intervals + the gap back to the first frame
    assert replay.loop_period_ns == pytest.approx(period_ns, abs=2)
    depth = [e for e in ems if e.topic is topics.DEPTH]
    assert [e.loop for e in depth] == [0] * 10 + [1] * 10 + [2] * 10
    assert [e.frame_index for e in depth] == list(range(10)) * 3
    stamps = [e.message.stamp_ns for e in depth]
    assert stamps[:10] == [T0 + i * PERIOD_NS for i in range(10)]
    assert stamps[10] == T0 + replay.loop_period_ns and np.all(np.diff(stamps) > 0)
    gaps = np.diff([e.at_s for e in depth])
    assert gaps == pytest.approx(np.full(29, PERIOD_NS / 1e9), abs=1e-6)


def test_no_truth_topic_without_truth(tmp_path):
    path = tmp_path / "unlabelled.mcap"
    write_feed(path, frames=3, width=32, height=24, truth=False)
    with open_feed(path) as reader:
        assert not reader.has_truth
        assert {e.topic for e in Replay(reader)} == {topics.DEPTH, topics.CAMERA_INFO, topics.BODY}


# --------------------------------------------------------------------------------------------
# The shell, as a process on loopback Zenoh


class Harness:
    """A test-side bus session listening on loopback, and a camera_replay process joining it."""

    def __init__(self, feed_path: Path, **env):
        here, there = free_port(), free_port()
        cell = f"replay{uuid.uuid4().hex[:8]}"  # a cell of its own: nothing else on the bus
        self.bus = Bus(Settings(cell=cell, bus=BusSettings(listen=[f"tcp/127.0.0.1:{here}"])), "panel")
        self.depth: list[tuple[float, DepthFrame]] = []
        self.statuses: list = []
        self._lock = threading.Lock()
        self.bus.subscribe(topics.DEPTH, self._on_depth)
        self.bus.subscribe(topics.STATUS, self._on_status, service="camera_replay")
        self.env = {
            **{k: v for k, v in os.environ.items() if not k.startswith("HANDOVER_")},
            "HANDOVER_CELL": cell,
            "HANDOVER_BUS__LISTEN": f'["tcp/127.0.0.1:{there}"]',
            "HANDOVER_BUS__CONNECT": f'["tcp/127.0.0.1:{here}"]',
            "HANDOVER_BUS__MULTICAST_SCOUTING": "false",
            "HANDOVER_HEARTBEAT_S": "0.2",
            "HANDOVER_REPLAY__FILE": str(feed_path),
            "HANDOVER_REPLAY__START_DELAY_S": "1.0",
            "HANDOVER_REPLAY__POLL_S": "0.2",
            **env,
        }
        self.env = {k: v for k, v in self.env.items() if v is not None}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "handover.services.camera_replay"], cwd=ROOT, env=self.env,
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )

    def _on_depth(self, msg: DepthFrame) -> None:
        with self._lock:
            self.depth.append((time.monotonic(), msg))

    def _on_status(self, msg) -> None:
        with self._lock:
            self.statuses.append(msg)

    def last_status(self):
        with self._lock:
            return self.statuses[-1] if self.statuses else None

    def wait_state(self, predicate, timeout: float):
        ok = wait_for(lambda: (s := self.last_status()) is not None and predicate(s), timeout)
        assert ok, f"status never matched; last {self.last_status()!r}; output:\n{self.output()}"
        return self.last_status()

    def output(self) -> str:
        if self.proc.poll() is None:
            return "(still running)"
        return self.proc.stdout.read()

    def stop(self) -> float:
        t = time.monotonic()
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout=5)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
            self.bus.close()
        return time.monotonic() - t


def test_service_publishes_every_frame_at_30_fps(tmp_path):
    path = tmp_path / "feed.mcap"
    written = write_feed(path, frames=60, truth=False)
    stamps = [m.stamp_ns for m in written if isinstance(m, DepthFrame)]
    h = Harness(path)
    try:
        h.wait_state(lambda s: s.state == "playing", timeout=15)
        playing = h.wait_state(lambda s: s.state == "playing" and s.detail["frame"] >= 30, timeout=5)
        done = h.wait_state(lambda s: s.state == "finished", timeout=10)
        assert wait_for(lambda: len(h.depth) >= 60, 2)
        time.sleep(0.2)
        assert h.proc.poll() is None
    finally:
        stopped_in = h.stop()
    assert h.proc.returncode == 0 and stopped_in < 2.0

    got = h.depth
    assert len(got) == 60, "every frame, once"
    assert [m.seq for _, m in got] == list(range(60))
    assert [m.stamp_ns for _, m in got] == stamps  # the recorded stamps
    assert all(m.depth.shape == (576, 640) and m.depth.dtype == np.uint16 for _, m in got)
    np.testing.assert_array_equal(got[17][1].depth, written[3 * 17 + 1].depth)
    arrivals = np.array([t for t, _ in got])
    rate = (len(arrivals) - 1) / (arrivals[-1] - arrivals[0])
    assert rate == pytest.approx(30.0, rel=0.15)  # loose: CI shares two cores with other work
    assert float(np.max(np.abs((arrivals - arrivals[0]) - np.arange(60) * PERIOD_NS / 1e9))) < 0.25

    d = playing.detail
    assert d["file"] == str(path) and d["frames"] == 60 and d["target_hz"] == pytest.approx(30.0, rel=1e-3)
    assert d["rate_hz"] == pytest.approx(30.0, rel=0.3)
    assert done.detail["frame"] == 59 and done.detail["published"] == 60
    assert done.detail["position_s"] == pytest.approx(59 * PERIOD_NS / 1e9, abs=1e-3)
    assert done.last_error is None and done.msgs_out >= 60 * 3


def test_refused_file_leaves_the_service_up_for_the_next(tmp_path):
    good = tmp_path / "good.mcap"
    write_feed(good, frames=8, width=64, height=48)
    path = tmp_path / "feed.mcap"
    rewrite(good, path, drop=(BODY_TOPIC,))
    h = Harness(path, HANDOVER_REPLAY__START_DELAY_S="0.3")
    try:
        refused = h.wait_state(lambda s: s.state.startswith("refused"), timeout=15)
        assert str(path) in refused.state and BODY_TOPIC in refused.state and "missing" in refused.state
        assert BODY_TOPIC in refused.last_error
        time.sleep(0.5)
        assert h.proc.poll() is None and h.last_status().state.startswith("refused")
        assert h.depth == []

        # the next recording at the same path plays without a restart
        with FeedWriter(path) as w:
            for i in range(8):
                for msg in frame_messages(i, width=64, height=48, truth=False):
                    w.write(msg)
        h.wait_state(lambda s: s.state == "finished", timeout=10)
        assert wait_for(lambda: len(h.depth) == 8, 2)
        assert [m.seq for _, m in h.depth] == list(range(8))
    finally:
        stopped_in = h.stop()
    assert h.proc.returncode == 0 and stopped_in < 2.0


def test_loop_replays_and_stops_within_2_s_while_playing(tmp_path):
    path = tmp_path / "loop.mcap"
    write_feed(path, frames=6, width=64, height=48, truth=False)
    h = Harness(path, HANDOVER_REPLAY__LOOP="true", HANDOVER_REPLAY__SPEED="2", HANDOVER_REPLAY__START_DELAY_S="0")
    try:
        s = h.wait_state(lambda s: s.state == "playing" and s.detail["loop"] >= 2, timeout=15)
        assert s.detail["target_hz"] == pytest.approx(60.0, rel=1e-3)
    finally:
        stopped_in = h.stop()
    assert h.proc.returncode == 0 and stopped_in < 2.0
    stamps = [m.stamp_ns for _, m in h.depth]
    assert len(stamps) >= 13 and np.all(np.diff(stamps) > 0)  # looping keeps time moving forward


def test_no_feed_idles_and_stops_quickly(tmp_path):
    h = Harness(tmp_path, HANDOVER_REPLAY__FILE=None)
    try:
        s = h.wait_state(lambda s: True, timeout=15)
        assert s.state == "no feed" and s.detail["file"] is None
    finally:
        stopped_in = h.stop()
    assert h.proc.returncode == 0 and stopped_in < 2.0 and h.depth == []


def test_the_bundled_recording_plays_every_frame_at_30_fps():
    bundled = Path(__file__).resolve().parents[1] / "data" / "hold-pinch-side.mcap"
    with open_feed(bundled) as reader:
        stamps = [i.message.stamp_ns for i in reader if isinstance(i.message, DepthFrame)]
    h = Harness(bundled)
    try:
        h.wait_state(lambda s: s.state == "finished", timeout=30)
        assert wait_for(lambda: len(h.depth) >= len(stamps), 2)
    finally:
        h.stop()
    assert [m.stamp_ns for _, m in h.depth] == stamps and len(stamps) == 30
    arrivals = np.array([t for t, _ in h.depth])
    assert (len(arrivals) - 1) / (arrivals[-1] - arrivals[0]) == pytest.approx(30.0, rel=0.15)


def test_the_replay_waits_for_the_services_it_is_told_to_await(tmp_path):
    """replay.await_services: no frame before the named service's liveliness token is on the bus
    (the demo's short recording must reach a classifier that is up), then the whole recording."""
    import json

    path = tmp_path / "feed.mcap"
    write_feed(path, frames=6, width=64, height=48, truth=False)
    h = Harness(path, HANDOVER_REPLAY__AWAIT_SERVICES='["classifier"]', HANDOVER_REPLAY__START_DELAY_S="0")
    try:
        h.wait_state(lambda s: s.state == "waiting for classifier", timeout=15)
        time.sleep(1.0)
        assert h.depth == []  # nothing played while no classifier is alive
        there = json.loads(h.env["HANDOVER_BUS__LISTEN"])
        with Bus(Settings(cell=h.env["HANDOVER_CELL"], bus=BusSettings(connect=there)), "classifier") as classifier:
            classifier.declare_alive()
            h.wait_state(lambda s: s.state == "finished", timeout=10)
            assert wait_for(lambda: len(h.depth) == 6, 2)
    finally:
        h.stop()
    assert h.proc.returncode == 0
