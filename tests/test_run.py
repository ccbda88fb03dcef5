"""``run_feed``: every process on a recorded feed over loopback Zenoh, and the trials it yields.

The feed is cached_feed("present-on-open-palm", 0): a person brings the block over the table and
holds it out on an open palm for 6 s (7.5 s in all; recorded into the cache on first use, about
20 s here). The planner's sight-line margin is set to 0.10 m for the run: with this feed's
camera (beside the robot, 30 degrees above the block) the default 0.06 m counts the gripper's own
fingers around the block as occluding it, and every top grasp is refused (see the report).
"""

from __future__ import annotations

import time

import pytest

from handover.run import run_feed
from handover.shared.settings import Settings
from tests.conftest import LOOP_FEED_TIMEOUT, await_playing, free_port_block, loop_feed

DROP_XY = (0.30, -0.42)
"""Where the planner's drop configuration puts the TCP (handover.services.planner.core.Q_DROP)."""


pytestmark = LOOP_FEED_TIMEOUT


@pytest.fixture(scope="module")
def feed():
    return loop_feed()


@pytest.fixture(scope="module")
def feed12():
    return loop_feed(12.0)


def _base_port() -> int:
    """Six consecutive free ports: the launcher's layout (a router port per service)."""
    return free_port_block(6)


def test_a_recorded_handover_completes_and_its_trial_record_arrives(feed, cell):
    settings = Settings(cell=cell, launcher={"base_port": _base_port()}, planner={"sight_margin_m": 0.10})
    lines = []
    t0 = time.monotonic()
    records = run_feed(feed, "ours", settings, progress=lines.append, settle_s=15.0)
    wall = time.monotonic() - t0
    assert records, "no TrialRecord arrived:\n" + "\n".join(lines[-15:])
    first = records[0]
    assert first["outcome"] == "success", "\n".join(lines[-15:])
    assert first["method"] == "ours" and first["scenario"] == feed.stem
    assert first["grasp_successes"] == 1 and first["grasp_success_rate"] == 1.0
    assert first["plans_reached"] >= 1 and first["planning_success_rate"] > 0
    assert 0 < first["action_execution_s"] <= first["total_execution_s"] <= first["trial_duration_s"] < 7.5
    assert first["contacts_measured"] and first["hand_contacts"] == 0
    x, y, z = first["object_position"]  # the block lies on the table below the drop pose
    assert abs(x - DROP_XY[0]) < 0.04 and abs(y - DROP_XY[1]) < 0.04 and 0.0 < z < 0.05
    assert wall < 60, f"run took {wall:.1f} s"
    assert any("replay finished" in line for line in lines)


def _join(settings, name: str, timeout_s: float = 30.0):
    """A session on the run's router, once the launcher (started on another thread) has opened it."""
    from handover.shared.bus import Bus, BusError

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return Bus(settings, name)
        except BusError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def test_the_classifier_killed_mid_approach_stops_the_robot_and_the_handover_still_completes(cell, feed12):
    """The fault test: SIGKILL the classifier while the tasker follows its plan. Within 0.5 s the
    robot stops or backs off; the launcher restarts the classifier; the handover completes. A
    12 s version of the feed (the hold goes on), so there is time left after the restart."""
    import os
    import signal
    import threading

    from handover.launcher import endpoints, joining
    from handover.shared import topics
    from handover.shared.bus import Bus, wait_for

    path = feed12
    base = _base_port()
    settings = Settings(cell=cell, launcher={"base_port": base}, planner={"sight_margin_m": 0.10})
    out: dict = {}
    runner = threading.Thread(target=lambda: out.setdefault("records", run_feed(path, "ours", settings, settle_s=15.0)))
    runner.start()
    eps = endpoints(base)
    watch = joining(settings, [eps[n] for n in ("tasker", "robot_sim", "classifier")])  # the router's cli user
    ops, robot, status = [], [], {}
    with _join(watch, "fault-test") as bus:
        bus.subscribe(topics.TASKER_STATE, lambda s: ops.append((time.monotonic(), s.operator)))
        progress: list[float] = []
        bus.subscribe(topics.ROBOT_STATE, lambda s: (robot.append((time.monotonic(), s.mode)), progress.append(s.trajectory_progress)))
        bus.subscribe(topics.STATUS, lambda s: status.__setitem__(s.service, s))
        await_playing(status)  # the 60 s below count from the first frame
        # kill mid-approach: following the plan with most of the trajectory still to go (a kill in
        # its last moments would race the trajectory's own end)
        assert wait_for(lambda: ops and ops[-1][1] == "follow plan" and robot and robot[-1][1] == "executing" and progress[-1] < 0.5, 60), ops[-5:]
        pid = status["classifier"].pid
        t_kill = time.monotonic()
        os.kill(pid, signal.SIGKILL)
        assert wait_for(lambda: any(t > t_kill and m != "executing" for t, m in robot)
                        or any(t > t_kill and o in ("wait for human", "avoid human") for t, o in ops), 2.0)
        reacted = min([t for t, m in robot if t > t_kill and m != "executing"]
                      + [t for t, o in ops if t > t_kill and o in ("wait for human", "avoid human")])
        assert reacted - t_kill <= 0.5, f"the robot reacted {reacted - t_kill:.2f} s after the kill"
        # and the executive, with no fresh perception, waits for the person or backs off: its
        # perception timeout (0.3 s) and a tick after the kill, whatever the robot did first
        assert wait_for(lambda: any(t > t_kill and o in ("wait for human", "avoid human") for t, o in ops), 1.0)
        assert wait_for(lambda: status.get("classifier") is not None and status["classifier"].pid != pid, 30)
        jitter = status["tasker"].detail
    runner.join(timeout=90)
    records = out.get("records")
    assert records and records[0]["outcome"] == "success", records
    print(f"reaction {reacted - t_kill:.3f} s; tasker tick jitter p50 {jitter['tick_jitter_p50_ms']} ms, "
          f"p99 {jitter['tick_jitter_p99_ms']} ms, max {jitter['tick_jitter_max_ms']} ms")
