"""The robot stand-in as a real process: RobotState at >= 100 Hz, commands, refusals with reasons."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np

from handover.services.planner.timing import parameterize
from handover.shared import topics
from handover.shared.bus import Bus, wait_for
from handover.shared.messages import RobotCommand, Trajectory
from handover.shared.panda import Q_HOME, Q_MAX
from tests.conftest import free_port, loopback_settings


def test_robot_sim_publishes_state_at_100_hz_runs_commands_and_refuses_bad_ones(cell):
    port = free_port()
    env = dict(os.environ, HANDOVER_CELL=cell, HANDOVER_BUS__LISTEN=f'["tcp/127.0.0.1:{port}"]', HANDOVER_HEARTBEAT_S="0.3")
    proc = subprocess.Popen([sys.executable, "-m", "handover.services.robot_sim"], env=env)
    bus = Bus(loopback_settings(connect=[port], cell=cell), "test")
    states, status = [], {}
    try:
        bus.subscribe(topics.ROBOT_STATE, lambda s: states.append((time.monotonic(), s)))
        bus.subscribe(topics.STATUS, lambda s: status.__setitem__(s.service, s), service="robot_sim")
        assert wait_for(lambda: len(states) > 50, 20)
        n0, t0 = len(states), time.monotonic()
        time.sleep(2.0)
        rate = (len(states) - n0) / (time.monotonic() - t0)
        assert rate >= 95, f"RobotState at {rate:.1f} Hz"
        assert np.allclose(states[-1][1].q, Q_HOME) and states[-1][1].mode == "idle"

        # a trajectory outside the joint limits is refused, with the reason, and nothing moves
        bad = Q_HOME.copy()
        bad[3] = Q_MAX[3] + 0.2
        traj = Trajectory(trajectory_id="bad", times=np.array([0.0, 1.0]), positions=np.array([Q_HOME, bad]),
                          velocities=np.zeros((2, 7)))
        bus.publish(topics.ROBOT_COMMAND, RobotCommand(stamp_ns=0, cell=cell, command_id="bad-1", kind="trajectory", trajectory=traj))
        assert wait_for(lambda: states[-1][1].rejected_command_id == "bad-1", 5)
        assert "outside" in states[-1][1].rejected_reason and np.allclose(states[-1][1].q, Q_HOME)
        assert wait_for(lambda: "bad-1" in (status.get("robot_sim").last_error or ""), 5)
        assert status["robot_sim"].detail["refused"] == 1

        # a good one runs to its end; the gripper closes with feedback
        goal = Q_HOME + np.array([0.3, 0.2, 0.0, 0.2, 0.0, -0.2, 0.3])
        good = parameterize(np.array([Q_HOME, goal]), trajectory_id="good")
        bus.publish(topics.ROBOT_COMMAND, RobotCommand(stamp_ns=0, cell=cell, command_id="go-1", kind="trajectory", trajectory=good))
        assert wait_for(lambda: states[-1][1].mode == "executing", 5)
        assert wait_for(lambda: states[-1][1].mode == "idle" and states[-1][1].trajectory_progress == 1.0, 10)
        assert np.allclose(states[-1][1].q, goal, atol=1e-9)
        bus.publish(topics.ROBOT_COMMAND, RobotCommand(stamp_ns=0, cell=cell, command_id="g-1", kind="gripper", gripper_width=0.0))
        assert wait_for(lambda: states[-1][1].gripper_moving, 5)
        assert wait_for(lambda: states[-1][1].gripper_width == 0.0 and not states[-1][1].gripper_moving, 5)

        # garbage is counted, not fatal
        bus.put_raw(topics.ROBOT_COMMAND.key(cell), b"not a command")
        assert wait_for(lambda: status["robot_sim"].decode_errors.get("RobotCommand", 0) >= 1, 5)
        assert proc.poll() is None
    finally:
        bus.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=5) == 0


def test_robot_sim_stops_a_trajectory_when_the_executive_falls_silent(cell):
    """The watchdog in the shell: TaskerState messages keep a trajectory going; when they stop
    (the tasker killed mid-trial), the arm stops within ``watchdog_s`` plus its stop."""
    from handover.shared.messages import TaskerState

    port = free_port()
    env = dict(os.environ, HANDOVER_CELL=cell, HANDOVER_BUS__LISTEN=f'["tcp/127.0.0.1:{port}"]', HANDOVER_ROBOT_SIM__WATCHDOG_S="0.5")
    proc = subprocess.Popen([sys.executable, "-m", "handover.services.robot_sim"], env=env)
    bus = Bus(loopback_settings(connect=[port], cell=cell), "tasker")
    states = []
    try:
        bus.subscribe(topics.ROBOT_STATE, states.append)
        assert wait_for(lambda: len(states) > 20, 20)
        for k in range(5):  # the executive is alive
            bus.publish(topics.TASKER_STATE, TaskerState(stamp_ns=0, cell=cell, tick=k, operator="follow plan"))
            time.sleep(0.1)
        start, goal = Q_HOME.copy(), Q_HOME.copy()
        goal[0] = 2.5  # a few seconds of motion
        traj = parameterize(np.array([start, goal]), trajectory_id="long")
        assert traj.duration > 1.0
        bus.publish(topics.TASKER_STATE, TaskerState(stamp_ns=0, cell=cell, tick=6, operator="follow plan"))
        bus.publish(topics.ROBOT_COMMAND, RobotCommand(stamp_ns=0, cell=cell, command_id="go-1", kind="trajectory", trajectory=traj))
        assert wait_for(lambda: states[-1].mode == "executing", 5)
        # ...and now it says nothing more: stopped well before the trajectory's end
        assert wait_for(lambda: "watchdog" in states[-1].rejected_reason, 5)
        assert wait_for(lambda: states[-1].mode == "idle", 5)
        assert states[-1].trajectory_progress < 1.0 and not np.allclose(states[-1].q, goal)
        assert proc.poll() is None
    finally:
        bus.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=5) == 0


def test_robot_sim_stops_a_trajectory_at_once_when_the_executives_session_ends(cell):
    """The fast path beside the watchdog: the tasker's liveliness token vanishing (here its
    session closes; tests/test_faults.py SIGKILLs the real one) stops a running trajectory within
    0.5 s, long before the watchdog's 1.0 s, with its own reason."""
    from handover.shared.messages import TaskerState

    port = free_port()
    env = dict(os.environ, HANDOVER_CELL=cell, HANDOVER_BUS__LISTEN=f'["tcp/127.0.0.1:{port}"]', HANDOVER_HEARTBEAT_S="0.3")
    proc = subprocess.Popen([sys.executable, "-m", "handover.services.robot_sim"], env=env)
    watcher = Bus(loopback_settings(connect=[port], cell=cell), "test")
    tasker = None
    states, status, heard = [], {}, []
    try:
        watcher.subscribe(topics.ROBOT_STATE, lambda s: states.append((time.monotonic(), s)))
        watcher.subscribe(topics.STATUS, lambda s: status.__setitem__(s.service, s), service="robot_sim")
        assert wait_for(lambda: len(states) > 20, 20)
        tasker = Bus(loopback_settings(connect=[port], cell=cell), "tasker")  # robot_sim listens by now
        tasker.subscribe(topics.ROBOT_STATE, heard.append)
        assert wait_for(lambda: len(heard) > 5, 20), "the stand-in tasker never reached robot_sim"
        tasker.declare_alive()
        start, goal = Q_HOME.copy(), Q_HOME.copy()
        goal[0] = 2.5  # a few seconds of motion
        traj = parameterize(np.array([start, goal]), trajectory_id="long")
        tasker.publish(topics.TASKER_STATE, TaskerState(stamp_ns=0, cell=cell, tick=1, operator="follow plan"))
        tasker.publish(topics.ROBOT_COMMAND, RobotCommand(stamp_ns=0, cell=cell, command_id="go-1", kind="trajectory", trajectory=traj))
        assert wait_for(lambda: states[-1][1].mode == "executing", 5)
        for k in range(3):  # alive and speaking: the trajectory goes on
            tasker.publish(topics.TASKER_STATE, TaskerState(stamp_ns=0, cell=cell, tick=2 + k, operator="follow plan"))
            time.sleep(0.1)
        assert states[-1][1].mode == "executing"
        t_gone = time.monotonic()
        tasker.close()  # its token goes with its session
        assert wait_for(lambda: states[-1][1].mode != "executing", 5)
        stopped = next((t, s) for t, s in states if t > t_gone and s.mode != "executing")
        print(f"robot_sim began to stop {stopped[0] - t_gone:.3f} s after the executive's session ended")
        assert stopped[0] - t_gone <= 0.5, f"{stopped[0] - t_gone:.2f} s"
        assert stopped[1].rejected_reason.startswith("executive gone"), stopped[1].rejected_reason
        assert wait_for(lambda: states[-1][1].mode == "idle", 5)
        assert states[-1][1].trajectory_progress < 1.0 and not np.allclose(states[-1][1].q, goal)
        assert wait_for(lambda: status.get("robot_sim") is not None
                        and status["robot_sim"].detail.get("executive_gone_stops") == 1, 5), status.get("robot_sim")
        assert status["robot_sim"].detail["watchdog_stops"] == 0 and status["robot_sim"].detail["executive_sessions_ended"] == 1
        assert proc.poll() is None
    finally:
        if tasker is not None:
            tasker.close()
        watcher.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=5) == 0
