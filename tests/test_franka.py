"""The Franka driver as a real process against franky-sim (a simulated FR3 speaking libfranka's
protocol, headless), over real Zenoh sessions on loopback: trajectories executed and tracked,
refusals with the reason in RobotState, estop to standing still, a robot that restarts.

franky-sim runs its 1 kHz loop in Python: on a busy two-core machine it runs at a third of real
time or less (the driver's ``robot_clock_rate``), and the driver follows plans on the robot's
clock. So the waits here count franky-sim's time (:meth:`Rig.wait`), and how closely the arm
tracks a plan is a figure for ``handover franka bench --json``; these tests check that it
follows the plan at all, and that the driver's own figure agrees with what the bus shows."""

from __future__ import annotations

import signal
import threading
import time

import numpy as np
import pytest

from handover.frankysim import STILL_RAD_S, FrankySim, available, driver_env
from handover.services.planner.timing import parameterize
from handover.shared import topics
from handover.shared.bus import Bus, wait_for
from handover.shared.messages import RobotCommand, RobotState, Trajectory
from handover.shared.motion import sample
from handover.shared.panda import FR3_LIMITS, FR3_Q_MAX, PANDA_LIMITS, Q_MAX
from tests.conftest import free_port, loopback_settings, start_service



@pytest.fixture(autouse=True, scope="module")
def _franky_sim_runs():
    """franky-sim is a dev dependency (.ci/run installs it): where it cannot run, these tests fail
    with the reason rather than skip, since a skipped test proves nothing."""
    why = available()
    assert why is None, f"franky-sim cannot run here: {why}"

LIMITS = FR3_LIMITS.scaled(1.0, PANDA_LIMITS)
"""What the driver checks for an FR3 (franky caps it at the Panda's numbers)."""
OFFSET = np.array([0.5, 0.3, -0.3, 0.4, 0.3, -0.3, 0.5])
FOLLOWS_RAD = 0.25
"""Behind or ahead of the plan by less than half the largest joint's swing: the arm follows it
(franky-sim's arm lags by a few centiradians, more when it runs slower than real time)."""
SLOWEST_PACE = 0.05
"""franky-sim seconds per wall second below which the waits give up (it is stuck, not slow)."""
WALL_CAP_S = 120.0
"""However slow franky-sim runs, a wait gives up after this much wall time."""


class Rig:
    """franky-sim, the franka service on it, and this test's bus session watching both."""

    def __init__(self, cell: str):
        self.cell = cell
        self.sim = FrankySim().start()
        self.port = free_port()
        self.proc = start_service("franka", cell, self.port, capture=True, HANDOVER_FRANKA__RECONNECT_S="0.5",
                                  HANDOVER_FRANKA__GRIPPER_TIMEOUT_S="2", **driver_env(self.sim.host))
        self.bus = Bus(loopback_settings(connect=[self.port], cell=cell), "test")
        self.lock = threading.Lock()
        self.states: list[tuple[float, RobotState]] = []
        self.status = None
        self.n = 0
        self.bus.subscribe(topics.ROBOT_STATE, self._on_state)
        self.bus.subscribe(topics.STATUS, lambda s: setattr(self, "status", s), service="franka")
        assert wait_for(lambda: len(self.states) > 20, 60), "the franka service publishes no RobotState"

    def _on_state(self, s: RobotState) -> None:
        with self.lock:
            self.states.append((time.monotonic(), s))

    @property
    def last(self) -> RobotState:
        with self.lock:
            return self.states[-1][1]

    def pace(self) -> float:
        """franky-sim's seconds per wall second lately, as the driver measures it (1 until it says)."""
        d = self.status.detail if self.status is not None else {}
        return max(SLOWEST_PACE, float(d.get("robot_clock_rate") or 1.0))

    def wait(self, predicate, robot_s: float) -> bool:
        """``wait_for`` on the robot's clock: ``robot_s`` of franky-sim's time, however much slower
        than real time it runs, within WALL_CAP_S."""
        t0 = last = time.monotonic()
        spent = 0.0
        while not predicate():
            now = time.monotonic()
            spent, last = spent + (now - last) * self.pace(), now
            if spent > robot_s or now - t0 > WALL_CAP_S:
                return predicate()
            time.sleep(0.01)
        return True

    def why(self) -> str:
        """The last RobotState and what the driver says of itself: a failed wait's message."""
        d = self.status.detail if self.status is not None else {}
        keys = ("robot_clock_rate", "rate_hz", "mode", "connection", "robot_error", "last_refusal", "gripper_errors")
        return f"{self.last} | driver: " + ", ".join(f"{k}={d.get(k)}" for k in keys)

    def since(self, k: int) -> list[tuple[float, RobotState]]:
        with self.lock:
            return self.states[k:]

    def send(self, kind: str, **kw) -> str:
        self.n += 1
        cid = f"{kind}-{self.n}"
        self.bus.publish(topics.ROBOT_COMMAND, RobotCommand(stamp_ns=0, cell=self.cell, command_id=cid, kind=kind, **kw))
        return cid

    def plan(self, *goals, limits=LIMITS) -> Trajectory:
        self.n += 1
        return parameterize(np.array([np.array(self.last.q), *goals]), max_velocity=limits.v_max,
                            max_acceleration=limits.a_max, trajectory_id=f"traj-{self.n}")

    def close(self) -> None:
        self.bus.close()
        self.proc.send_signal(signal.SIGTERM)
        try:
            code = self.proc.wait(timeout=5)
            assert code == 0, f"the franka service exited with {code}: {self.proc.stderr.read()[-2000:]}"
        finally:
            self.sim.stop()


@pytest.fixture(scope="module")
def rig():
    r = Rig("tf" + str(free_port()))
    yield r
    r.close()


def test_state_flows_at_100_hz_and_a_trajectory_is_executed_and_tracked(rig):
    k, t0 = len(rig.states), time.monotonic()
    time.sleep(2.0)
    rate = (len(rig.states) - k) / (time.monotonic() - t0)
    # state flows, with no stall; the 100 Hz figure is the bench's (rate.mean_hz): a clean
    # clone's run on a slow 2-core machine saw 93.2 Hz over these 2 s
    assert rate >= 50, f"RobotState at {rate:.1f} Hz"
    assert rig.last.mode == "idle" and rig.last.error == "" and 0.0 <= rig.last.gripper_width <= 0.08
    start = np.array(rig.last.q)
    goal = start + OFFSET
    traj = rig.plan(goal)
    k = len(rig.states)
    cid = rig.send("trajectory", trajectory=traj)
    assert rig.wait(lambda: rig.last.last_command_id == cid and rig.last.mode == "executing", 5), rig.why()
    assert rig.wait(lambda: rig.last.mode == "idle", traj.duration + 5), rig.why()
    end = rig.last
    assert end.trajectory_id == traj.trajectory_id and end.trajectory_progress == 1.0 and end.rejected_command_id != cid
    assert np.abs(np.array(end.q) - goal).max() <= 0.005  # landed on the last sample (settle_tolerance_rad)
    t, P, V = (np.asarray(a) for a in (traj.times, traj.positions, traj.velocities))
    errs, moved, last = [], 0.0, -1.0
    for _t, s in rig.since(k):
        if s.mode == "executing" and s.trajectory_id == traj.trajectory_id and s.trajectory_progress > last:
            last = s.trajectory_progress
            errs.append(np.abs(np.array(s.q) - sample(t, P, V, s.trajectory_progress * t[-1])[0]).max())
            moved = max(moved, float(np.abs(np.array(s.q) - start).max()))
    assert len(errs) >= 0.8 * traj.duration * 100 and moved > 0.4  # seen along the whole plan, which moved the arm
    assert max(errs) < FOLLOWS_RAD, f"tracking error {max(errs):.3f} rad at franky-sim's {rig.pace():.2f}x real time"
    assert wait_for(lambda: rig.status.detail.get("tracking_trajectory") == traj.trajectory_id and rig.status.detail["completed"] >= 1, 3)
    d = rig.status.detail
    assert 0 < d["tracking_rms_rad"] <= d["tracking_max_rad"] and d["completed"] >= 1 and d["connected"] == 1
    assert d["tracking_max_rad"] >= max(errs) - 1e-4, (d, max(errs))  # the driver's figure, every tick, holds what the bus saw
    back = rig.plan(start)
    rig.send("trajectory", trajectory=back)
    assert rig.wait(lambda: rig.last.trajectory_id == back.trajectory_id and rig.last.mode == "idle"
                    and rig.last.trajectory_progress == 1.0, back.duration + 6), rig.why()


def test_a_trajectory_outside_the_limits_is_refused_with_the_reason_in_robot_state(rig):
    q = np.array(rig.last.q)
    far = q.copy()
    far[0] = FR3_Q_MAX[0] + 0.05  # inside the Panda's range, outside the FR3's
    assert far[0] < Q_MAX[0]
    cid = rig.send("trajectory", trajectory=rig.plan(far, limits=PANDA_LIMITS))
    assert wait_for(lambda: rig.last.rejected_command_id == cid, 5), rig.why()
    reason = rig.last.rejected_reason
    assert "joint 1" in reason and "outside" in reason and "fr3" in reason, reason
    fast = rig.plan(q + np.array([0.6, 0, 0, 0, 0, 0, 0]), limits=PANDA_LIMITS)  # the Panda's 15 rad/s^2: too much for an FR3
    cid = rig.send("trajectory", trajectory=fast)
    assert wait_for(lambda: rig.last.rejected_command_id == cid, 5), rig.why()
    assert "A_MAX 10.00 (fr3" in rig.last.rejected_reason, rig.last.rejected_reason
    time.sleep(0.3)
    assert rig.last.mode == "idle" and np.abs(np.array(rig.last.q) - q).max() < 0.01  # nothing moved (but the wrist's hum)
    assert wait_for(lambda: cid in (rig.status.last_error or ""), 5)
    rig.bus.put_raw(topics.ROBOT_COMMAND.key(rig.cell), b"not a command")  # garbage is counted, not fatal
    assert wait_for(lambda: rig.status.decode_errors.get("RobotCommand", 0) >= 1, 5)
    assert rig.proc.poll() is None


def test_estop_leaves_the_arm_standing_still_until_a_reset(rig):
    start = np.array(rig.last.q)
    traj = rig.plan(start + np.array([1.0, 0.3, 0.0, 0.3, 0.0, 0.0, 0.0]))
    rig.send("trajectory", trajectory=traj)
    assert rig.wait(lambda: rig.last.trajectory_id == traj.trajectory_id and rig.last.trajectory_progress >= 0.4,
                    traj.duration + 5), rig.why()
    speed = float(np.abs(rig.last.dq).max())
    assert speed > 1.0, f"the arm was not under way ({speed:.2f} rad/s)"
    k = len(rig.states)
    rig.send("stop", estop=True)
    assert rig.wait(lambda: rig.last.mode == "estopped", 3), rig.why()
    assert max(abs(v) for v in rig.last.dq) < STILL_RAD_S
    stopped = np.array(rig.last.q)
    assert np.abs(stopped - np.array(traj.positions[-1])).max() > 0.1  # stopped on the way, not at the goal
    rig.wait(lambda: False, 0.5)
    after = [np.abs(np.array(s.q) - stopped).max() for _t, s in rig.since(k) if s.mode == "estopped"]
    assert max(after) < 0.005 and rig.last.mode == "estopped"  # it stays put
    modes = [s.mode for _t, s in rig.since(k)]
    assert "executing" not in modes[modes.index("estopped"):]
    cid = rig.send("trajectory", trajectory=rig.plan(start))
    assert wait_for(lambda: rig.last.rejected_command_id == cid, 5)
    assert rig.last.rejected_reason == "estopped: send a stop with reset first"
    rig.send("stop", reset=True)
    assert rig.wait(lambda: rig.last.mode == "idle", 5), rig.why()
    back = rig.plan(start)
    rig.send("trajectory", trajectory=back)
    assert rig.wait(lambda: rig.last.trajectory_id == back.trajectory_id and rig.last.mode == "idle"
                    and rig.last.trajectory_progress == 1.0, back.duration + 6), rig.why()


def test_the_gripper_moves_grasps_and_holding_is_its_own_grasp_result(rig):
    rig.send("gripper", gripper_width=0.08)
    assert rig.wait(lambda: rig.last.gripper_width > 0.075 and not rig.last.gripper_moving, 5), rig.why()
    assert not rig.last.gripper_holding
    rig.send("gripper", gripper_width=0.02, gripper_force=30.0)  # closing: a grasp
    assert rig.wait(lambda: rig.last.gripper_moving, 3), rig.why()
    assert rig.wait(lambda: not rig.last.gripper_moving, 5), rig.why()
    assert rig.last.gripper_holding and abs(rig.last.gripper_width - 0.02) < 0.005, rig.why()  # franky-sim's grasp succeeded there
    rig.send("gripper", gripper_width=0.08)
    assert rig.wait(lambda: not rig.last.gripper_holding and rig.last.gripper_width > 0.075 and not rig.last.gripper_moving, 5), rig.why()
    assert rig.status.detail["grasps_held"] >= 1 and rig.status.detail["gripper_errors"] == 0


def test_an_estop_during_a_grasp_stops_the_gripper_and_it_works_again_after_the_reset(rig):
    """The stop goes out beside the running grasp without holding up the driver. libfranka
    delivers it when it can (at once, or only once the grasp is done); franky-sim then never
    answers an interrupted grasp, so the driver gives it up after gripper_timeout_s (2 s here),
    connects the gripper anew, and the next command works."""
    rig.send("gripper", gripper_width=0.08)
    assert rig.wait(lambda: rig.last.gripper_width > 0.075 and not rig.last.gripper_moving, 5), rig.why()
    k = len(rig.states)
    rig.send("gripper", gripper_width=0.0, gripper_speed=0.02)
    assert rig.wait(lambda: rig.last.gripper_moving and rig.last.gripper_width < 0.075, 5), rig.why()
    rig.send("stop", estop=True)
    assert wait_for(lambda: rig.last.mode == "estopped", 1), rig.why()
    assert rig.wait(lambda: not rig.last.gripper_moving, 5), rig.why()  # answered, or given up 2 s after the stop
    gaps = np.diff([t for t, _s in rig.since(k)])
    assert gaps.max() < 0.15, f"RobotState stalled {gaps.max():.3f} s around the gripper's stop"
    rig.send("stop", reset=True)
    assert rig.wait(lambda: rig.last.mode == "idle", 5), rig.why()
    rig.send("gripper", gripper_width=0.08)
    assert rig.wait(lambda: rig.last.gripper_width > 0.075 and not rig.last.gripper_moving, 5), rig.why()
    assert rig.proc.poll() is None


def test_the_service_survives_franky_sim_restarting_and_says_so_in_its_status(cell):
    r = Rig(cell)
    try:
        assert wait_for(lambda: r.status is not None and r.status.detail.get("connected") == 1, 5)
        start = np.array(r.last.q)
        long = r.plan(start + np.array([2.0, 0.3, 0.0, 0.3, 0.0, 0.0, 0.0]))
        cid = r.send("trajectory", trajectory=long)
        assert r.wait(lambda: r.last.mode == "executing", 5), r.why()
        r.sim.stop(kill=True)  # the robot vanishes mid-motion, without a goodbye
        assert wait_for(lambda: r.status.state == "disconnected" and r.status.detail["connected"] == 0, 10), r.status
        assert r.status.detail["connection"].startswith("lost: ") and "connection lost" in (r.status.last_error or "")
        assert r.status.detail["last_refusal"].startswith(f"{long.trajectory_id}: connection to the robot lost")  # aborted
        time.sleep(0.5)
        n = len(r.states)
        time.sleep(0.5)
        assert len(r.states) == n  # no RobotState while there is no robot to describe
        refused = r.send("trajectory", trajectory=long)
        assert wait_for(lambda: refused in (r.status.last_error or "") and "not connected" in r.status.last_error, 5)
        assert r.proc.poll() is None
        r.sim.restart(kill=True)
        assert wait_for(lambda: r.status.detail.get("connected") == 1 and r.status.detail.get("reconnects") == 1, 20), r.status
        assert wait_for(lambda: len(r.states) > n + 50, 5)  # flowing again
        st = r.last
        assert st.rejected_command_id == refused and st.rejected_reason.startswith(f"not connected to the robot at {r.sim.host}")
        assert st.error.startswith("connection lost") and st.mode == "idle" and st.last_command_id == cid
        q = np.array(st.q)
        traj = r.plan(q + OFFSET)
        r.send("trajectory", trajectory=traj)  # and it drives the new robot
        assert r.wait(lambda: r.last.trajectory_id == traj.trajectory_id and r.last.mode == "idle"
                      and r.last.trajectory_progress == 1.0, traj.duration + 6), r.why()
        assert np.abs(np.array(r.last.q) - (q + OFFSET)).max() <= 0.005
        assert r.status.detail["connections_lost"] == 1
    finally:
        r.close()


def test_the_bench_measures_tracking_estop_and_rate_on_franky_sim():
    import json
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "handover.cli", "franka", "bench", "--estops", "2", "--estop-trials", "3", "--json"],
                         capture_output=True, text=True, timeout=280)
    assert out.returncode == 0, out.stderr[-2000:]
    r = json.loads(out.stdout)
    tr, es, rate = r["tracking"], r["estop"], r["rate"]
    assert len(tr["trajectories"]) == 4 and all(t["completed"] for t in tr["trajectories"]), tr["trajectories"]
    assert 0 < tr["rms_rad"] <= tr["max_rad"] < FOLLOWS_RAD and tr["states"] > 150  # how closely: the bench's figure to report
    assert tr["driver_last"]["tracking_rms_rad"] > 0
    assert es["n"] == 2 and es["missed"] == 0 and es["stayed_still"] == 2 and es["speed_at_estop_rad_s"] > 1.0
    assert es["to_stop_begun"]["p99_ms"] < es["to_standing_still"]["p50_ms"] < 2000
    assert rate["mean_hz"] >= 50 and rate["slowest_1s_window"] >= 50  # no stall; how close to 100 Hz is the figure it reports
    pe = r["panel_estop"]  # the panel's POST /api/estop through the launcher's router to the franka service
    assert pe["n"] == 3 and pe["missed"] == 0 and pe["stayed_still"] == 3 and pe["speed_at_estop_rad_s"] > 1.0, pe
    begun, still, least = pe["to_stop_begun"], pe["to_standing_still"], pe["physical_min"]
    assert 0 < begun["min_ms"] and begun["p99_ms"] < still["p50_ms"] < 2000, pe
    assert still["min_ms"] >= least["min_ms"] > 100, pe  # no stop beats the physics: ~2 rad/s at 10 rad/s^2 is 200 ms
    assert pe["target_met_stop_begun"] == (begun["p99_ms"] <= pe["target_p99_ms"] == 50.0)
