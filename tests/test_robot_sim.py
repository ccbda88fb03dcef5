"""The robot stand-in's core: limits, smooth stops, gripper feedback, the holding decision."""

from __future__ import annotations

import numpy as np
import pytest

from handover.services.planner.timing import parameterize
from handover.services.robot_sim.core import RobotSim
from handover.shared.geometry import matrix_pose
from handover.shared.messages import RobotCommand, Trajectory, Truth, TruthHand
from handover.shared.panda import A_MAX, Q_HOME, Q_MAX, Q_MIN, V_MAX, tcp_pose
from handover.shared.settings import RobotSimSettings

RATE = 100.0
SLACK = RobotSimSettings().limit_slack
GOAL = Q_HOME + np.array([0.9, 0.4, -0.5, 0.5, 0.6, -0.4, 0.8])


def cmd(kind="trajectory", **kw) -> RobotCommand:
    cmd.n = getattr(cmd, "n", 0) + 1
    return RobotCommand(stamp_ns=0, command_id=f"c{cmd.n}", kind=kind, **kw)


def run(sim: RobotSim, seconds: float, dt: float = 1 / RATE):
    qs, dqs = [sim.q.copy()], [sim.dq.copy()]
    for _ in range(round(seconds / dt)):
        sim.step(dt)
        qs.append(sim.q.copy())
        dqs.append(sim.dq.copy())
    return np.array(qs), np.array(dqs)


def test_a_planned_trajectory_runs_within_the_limits_and_ends_on_its_goal():
    traj = parameterize(np.array([Q_HOME, Q_HOME + 0.5 * (GOAL - Q_HOME), GOAL]), trajectory_id="t1")
    for dt in (1 / RATE, 1 / 1000):
        sim = RobotSim()
        ack = sim.command(cmd(trajectory=traj))
        assert ack.accepted, ack.reason
        qs, dqs = run(sim, traj.duration + 0.05, dt)
        assert np.all(np.abs(dqs) <= V_MAX * (1 + SLACK))
        acc = np.abs(np.diff(dqs, axis=0)) / dt
        assert np.all(acc <= A_MAX * (1 + SLACK)), acc.max(axis=0) / A_MAX
        assert np.all(qs >= Q_MIN) and np.all(qs <= Q_MAX)
        assert np.allclose(sim.q, GOAL) and sim.mode == "idle"
        st = sim.state(5)
        assert st.trajectory_id == "t1" and st.trajectory_progress == 1.0
        assert st.mode == "idle" and max(abs(v) for v in st.dq) == 0.0
    # it moved at a sizeable fraction of the limits, so the check above means something
    assert np.abs(dqs).max(axis=0).max() > 0.5 * V_MAX.min()


def _traj(P, V, t, tid="bad") -> Trajectory:
    return Trajectory(trajectory_id=tid, times=np.asarray(t, float), positions=np.asarray(P, float), velocities=np.asarray(V, float))


@pytest.mark.parametrize("case, needle", [
    ("outside", "outside"),
    ("velocity", "V_MAX"),
    ("teleport", "over V_MAX"),
    ("acceleration", "A_MAX"),
    ("start", "starts"),
    ("moving end", "at rest"),
])
def test_a_trajectory_that_breaks_a_limit_is_refused_with_the_reason(case, needle):
    q = Q_HOME.copy()
    t = [0.0, 0.5, 1.0]
    P = np.array([q, q, q])
    V = np.zeros((3, 7))
    if case == "outside":
        P[1, 3] = Q_MAX[3] + 0.1
    elif case == "velocity":
        V[1, 0] = V_MAX[0] * 1.5
    elif case == "teleport":
        P[1, 0] += 2.0
    elif case == "acceleration":
        t = [0.0, 0.01, 0.02]
        P[1, 0] += 0.011
        P[2, 0] += 0.022
        V[1, 0] = 2.0  # 0 -> 2 rad/s in 10 ms: 200 rad/s^2
    elif case == "start":
        P = P + 0.05
    elif case == "moving end":
        V[2, 0] = 0.5
    sim = RobotSim()
    before = sim.state(0)
    c = cmd(trajectory=_traj(P, V, t))
    ack = sim.command(c)
    assert not ack.accepted and needle in ack.reason
    run(sim, 0.5)
    st = sim.state(0)
    assert st.rejected_command_id == c.command_id and needle in st.rejected_reason
    assert st.q == before.q and st.mode == "idle" and st.last_command_id == ""


@pytest.mark.parametrize("times", [[0.0, float("nan"), 1.0], [0.0, 0.5, float("inf")], [0.0, 0.5, 0.5], [0.0, 0.7, 0.5]])
def test_a_trajectory_with_bad_times_is_refused_by_the_message_and_by_the_robot(times):
    """NaN, inf, repeated or decreasing times: the message refuses them, and so does the robot
    when a trajectory reaches it unvalidated (it used to run NaN times and die of them)."""
    q = Q_HOME.copy()
    P, V = np.array([q, q, q]), np.zeros((3, 7))
    with pytest.raises(ValueError, match="non-finite|increase strictly"):
        _traj(P, V, times)
    raw = Trajectory.model_construct(trajectory_id="raw", times=np.asarray(times, float), positions=P, velocities=V)
    sim = RobotSim()
    c = RobotCommand.model_construct(stamp_ns=0, cell="cell0", command_id="raw-1", kind="trajectory", trajectory=raw,
                                     gripper_width=None, gripper_speed=0.1, estop=False, reset=False)
    ack = sim.command(c)
    assert not ack.accepted and ("non-finite" in ack.reason or "increase strictly" in ack.reason)
    run(sim, 0.5)
    assert sim.mode == "idle" and np.allclose(sim.q, q)


def test_the_watchdog_stops_a_trajectory_when_the_executive_goes_silent():
    start, goal = Q_HOME.copy(), Q_HOME.copy()
    start[0], goal[0] = -2.5, 2.5  # joint 1 across most of its range: a few seconds
    traj = parameterize(np.array([start, goal]), trajectory_id="long")
    assert traj.duration > 1.5
    # the executive speaks every 0.1 s: the trajectory runs to its end
    sim = RobotSim(RobotSimSettings(watchdog_s=0.5), q0=start)
    sim.executive_alive()
    assert sim.command(cmd(trajectory=traj)).accepted
    for _ in range(round((traj.duration + 0.1) / 0.1)):
        sim.executive_alive()
        run(sim, 0.1)
    assert np.allclose(sim.q, goal) and sim.counts["watchdog_stops"] == 0
    # the executive dies 0.3 s in: the arm stops (smoothly) soon after the watchdog's 0.5 s
    sim = RobotSim(RobotSimSettings(watchdog_s=0.5), q0=start)
    sim.executive_alive()
    assert sim.command(cmd(trajectory=traj)).accepted
    run(sim, 0.3)
    sim.executive_alive()
    qs, dqs = run(sim, 1.2)
    assert sim.counts["watchdog_stops"] == 1 and sim.mode == "idle"
    assert not np.allclose(sim.q, goal) and "watchdog" in sim.state(0).rejected_reason
    stopped = int(np.argmax(np.abs(dqs).max(axis=1) == 0.0))
    assert 0.5 <= stopped / RATE <= 1.0  # it moved on for the watchdog's 0.5 s, then stopped within its stop
    acc = np.abs(np.diff(dqs, axis=0)) * RATE
    assert np.all(acc <= A_MAX * (1 + SLACK) + 1e-6)  # a smooth stop, not a jerk
    # never heard from an executive (a test, a tool driving the arm): no watchdog
    sim = RobotSim(RobotSimSettings(watchdog_s=0.5), q0=start)
    assert sim.command(cmd(trajectory=traj)).accepted
    run(sim, traj.duration + 0.05)
    assert np.allclose(sim.q, goal) and sim.counts["watchdog_stops"] == 0


def test_a_dead_executive_stops_the_trajectory_at_once_not_after_the_watchdog():
    """Its liveliness token deleted (killed, crashed, stopped): the same smooth stop as the
    watchdog's, at the next step, not watchdog_s later; a robot never told of an executive, or
    at rest, is left alone."""
    start, goal = Q_HOME.copy(), Q_HOME.copy()
    start[0], goal[0] = -2.5, 2.5
    traj = parameterize(np.array([start, goal]), trajectory_id="long")
    sim = RobotSim(RobotSimSettings(watchdog_s=1.0), q0=start)
    sim.executive_alive()
    assert not sim.executive_gone() and sim.counts["executive_gone_stops"] == 0  # at rest: nothing to stop
    assert sim.command(cmd(trajectory=traj)).accepted
    run(sim, 0.3)
    sim.executive_alive()
    moving = float(np.abs(sim.dq).max())
    assert moving > 0.1 and sim.mode == "executing"
    assert sim.executive_gone()
    assert sim.mode == "stopping" and sim.counts["executive_gone_stops"] == 1 and sim.counts["watchdog_stops"] == 0
    st = sim.state(0)
    assert st.rejected_reason.startswith("executive gone: its session ended") and st.rejected_command_id == sim.last_command_id
    _, dqs = run(sim, 1.0)
    stopped = int(np.argmax(np.abs(dqs).max(axis=1) == 0.0))
    assert sim.mode == "idle" and 0 < stopped / RATE < 0.5  # at rest well before the watchdog's 1.0 s would even fire
    acc = np.abs(np.diff(dqs, axis=0)) * RATE  # from the moving arm's velocity on
    assert np.all(acc <= A_MAX * (1 + SLACK) + 1e-6)  # the watchdog's smooth stop, not a jerk
    assert not np.allclose(sim.q, goal) and sim.counts["watchdog_stops"] == 0
    assert not sim.executive_gone() and sim.counts["executive_gone_stops"] == 1  # already stopped: once
    # never heard from an executive (a tool driving the arm): a token going is none of its business
    sim = RobotSim(RobotSimSettings(watchdog_s=1.0), q0=start)
    assert sim.command(cmd(trajectory=traj)).accepted
    run(sim, 0.3)
    assert not sim.executive_gone() and sim.mode == "executing"
    run(sim, traj.duration)
    assert np.allclose(sim.q, goal)


def test_franka_stops_for_a_dead_executive_as_robot_sim_does():
    """The same rule in the real arm's driver (both backends must keep robot_sim's interface)."""
    from tests.test_franka_core import cmd as fcmd
    from tests.test_franka_core import connected, plan, tick

    core, arm = connected(watchdog_s=1.0)
    traj = plan(Q_HOME + np.array([2.0, 0, 0, 0, 0, 0, 0]))
    arm.apply(core.command(fcmd(trajectory=traj))[1])
    tick(core, arm, 20, wall=arm.t)
    assert core.mode == "executing" and core.executive_gone() == []  # never heard from an executive: left alone
    core.executive_alive(arm.t)
    tick(core, arm, 10, wall=arm.t)
    actions = core.executive_gone()
    assert [type(a).__name__ for a in actions] == ["StopArm"] and not actions[0].estop
    assert core.mode == "stopping" and core.counts["executive_gone_stops"] == 1 and core.counts["watchdog_stops"] == 0
    assert core.rejected_reason.startswith("executive gone: its session ended")
    arm.apply(actions)
    tick(core, arm, 200, wall=arm.t)
    assert core.mode == "idle" and core.executive_gone() == [] and core.counts["executive_gone_stops"] == 1


def test_a_trajectory_while_moving_is_refused_and_estop_latches():
    traj = parameterize(np.array([Q_HOME, GOAL]), trajectory_id="t")
    sim = RobotSim()
    assert sim.command(cmd(trajectory=traj)).accepted
    run(sim, 0.2)
    ack = sim.command(cmd(trajectory=traj))
    assert not ack.accepted and "stop first" in ack.reason
    assert sim.command(cmd("stop", estop=True)).accepted
    run(sim, 1.0)
    assert sim.mode == "estopped"
    for c in (cmd("gripper", gripper_width=0.0), cmd(trajectory=parameterize(np.array([sim.q, Q_HOME]), trajectory_id="u"))):
        ack = sim.command(c)
        assert not ack.accepted and "estopped" in ack.reason
    assert sim.command(cmd("stop", reset=True)).accepted and sim.mode == "idle"
    assert sim.command(cmd("gripper", gripper_width=0.0)).accepted


def test_a_stop_decelerates_smoothly_within_a_max_along_the_motion():
    traj = parameterize(np.array([Q_HOME, GOAL]), trajectory_id="t")
    sim = RobotSim()
    sim.command(cmd(trajectory=traj))
    run(sim, 0.35)
    v0 = sim.dq.copy()
    assert np.abs(v0).max() > 1.0  # at speed
    q0 = sim.q.copy()
    assert sim.command(cmd("stop")).accepted and sim.mode == "stopping"
    dt = 1 / 1000
    _, dqs = run(sim, 1.0, dt)
    acc = np.abs(np.diff(dqs, axis=0)) / dt
    assert np.all(acc <= A_MAX * (1 + 1e-6))
    assert sim.mode == "idle" and np.all(sim.dq == 0)
    moving = np.nonzero(np.abs(dqs).max(axis=1) > 0)[0]
    t_stop = (moving[-1] + 1) * dt
    assert t_stop == pytest.approx(float(np.max(np.abs(v0) / A_MAX)), abs=2 * dt)
    # every joint slowed monotonically and the arm kept going the way it went
    speed = np.abs(dqs)
    assert np.all(np.diff(speed, axis=0) <= 1e-12)
    d = sim.q - q0
    assert float(d @ v0) / (np.linalg.norm(d) * np.linalg.norm(v0)) > 0.999
    assert np.allclose(d, 0.5 * v0 * t_stop, atol=1e-3)


def test_the_gripper_moves_at_the_commanded_speed_with_width_feedback():
    sim = RobotSim()
    assert sim.width == pytest.approx(0.08)
    sim.command(cmd("gripper", gripper_width=0.0, gripper_speed=0.05))
    widths = []
    for _ in range(200):
        sim.step(0.01)
        st = sim.state(0)
        widths.append((st.gripper_width, st.gripper_moving))
    assert widths[39][0] == pytest.approx(0.08 - 0.05 * 0.4, abs=1e-6) and widths[39][1]
    assert widths[-1] == (0.0, False) and not sim.state(0).gripper_holding  # nothing between the fingers
    sim.command(cmd("gripper", gripper_width=0.08, gripper_speed=0.1))
    run(sim, 0.4)
    assert sim.width == pytest.approx(0.04, abs=1e-6)
    run(sim, 0.5)
    assert sim.width == pytest.approx(0.08) and not sim.gripper_moving


def _truth_at(T_block: np.ndarray, holding: bool = True) -> Truth:
    pose = matrix_pose(T_block)
    return Truth(stamp_ns=0, hands=[TruthHand(side="right", label="pinch-side", holding=holding,
                                              hand_position=tuple(T_block[:3, 3] + [0.0, 0.0, -0.06]),
                                              object_pose=tuple(pose.position) + tuple(pose.orientation))])


@pytest.mark.parametrize("offset, held", [((0.0, 0.0, 0.0), True), ((0.0, 0.01, 0.005), True),
                                          ((0.06, 0.0, 0.0), False), ((0.0, 0.0, 0.05), False)])
def test_the_gripper_holds_the_block_only_when_it_is_between_the_fingers(offset, held):
    sim = RobotSim()
    T = tcp_pose(sim.q)
    B = T.copy()
    B[:3, 3] = T[:3, :3] @ np.array(offset) + T[:3, 3]  # offset in the TCP frame (x, closing y, approach z)
    sim.observe_truth(_truth_at(B))
    sim.command(cmd("gripper", gripper_width=0.0))
    run(sim, 1.0)
    st = sim.state(0)
    assert st.gripper_holding is held and st.object_attached is held
    assert st.gripper_width == pytest.approx(0.04 if held else 0.0, abs=1e-6)


def test_a_held_block_moves_with_the_gripper_and_drops_to_the_table_when_released():
    sim = RobotSim()
    T = tcp_pose(sim.q)
    sim.observe_truth(_truth_at(T))
    sim.command(cmd("gripper", gripper_width=0.0))
    run(sim, 1.0)
    assert sim.holding
    sim.observe_truth(_truth_at(T, holding=True))  # the recorded hand still "holds" it where it was
    traj = parameterize(np.array([Q_HOME, GOAL]), trajectory_id="carry")
    sim.command(cmd(trajectory=traj))
    run(sim, traj.duration + 0.05)
    T_end = tcp_pose(sim.q)
    assert np.allclose(sim.state(0).object_position, T_end[:3, 3], atol=1e-6)
    sim.command(cmd("gripper", gripper_width=0.08))
    run(sim, 0.6)
    st = sim.state(0)
    assert not st.object_attached and not st.gripper_holding
    x, y, z = st.object_position
    assert (x, y) == pytest.approx(tuple(T_end[:2, 3]), abs=1e-6) and 0.0 < z <= 0.04


def test_without_truth_or_with_stale_truth_the_gripper_closes_fully():
    sim = RobotSim()
    sim.command(cmd("gripper", gripper_width=0.0))
    run(sim, 1.0)
    assert sim.width == 0.0 and not sim.holding
    sim = RobotSim()
    sim.observe_truth(_truth_at(tcp_pose(sim.q)))
    run(sim, RobotSimSettings().truth_timeout_s + 0.1)  # the recording stopped long ago
    sim.command(cmd("gripper", gripper_width=0.0))
    run(sim, 1.0)
    assert sim.width == 0.0 and not sim.holding


def _sized_truth(T_block: np.ndarray, size) -> Truth:
    truth = _truth_at(T_block)
    truth.hands[0].object_size = tuple(size)
    return truth


def _close_on(truth: Truth) -> RobotSim:
    """Close the gripper with the truth refreshed every 0.1 s, as a camera's would be (closing
    from 8 cm onto a small block takes longer than the truth stays fresh)."""
    sim = RobotSim()
    sim.command(cmd("gripper", gripper_width=0.0))
    for _ in range(10):
        sim.observe_truth(truth)
        run(sim, 0.1)
    return sim


@pytest.mark.parametrize("size", [(0.025, 0.025, 0.025), (0.06, 0.06, 0.06), (0.05, 0.025, 0.035)])
def test_the_fingers_stop_at_the_real_blocks_extent_along_the_closing_axis(size):
    """The truth's block, not a nominal 4 cm cube: a 2.5 cm, a 6 cm and an oblong block are held
    at their own extent across the pads (the TCP's y), and land on the table at their own height."""
    sim = RobotSim()
    T = tcp_pose(sim.q)
    st = _close_on(_sized_truth(T, size)).state(0)
    assert st.gripper_holding and st.object_attached
    assert st.gripper_width == pytest.approx(size[1], abs=1e-9)
    sim = _close_on(_sized_truth(T, size))
    sim.command(cmd("gripper", gripper_width=0.08))
    run(sim, 0.6)
    assert not sim.attached and sim.state(0).object_position[2] == pytest.approx(0.5 * size[2], abs=1e-9)


def test_a_turned_block_is_held_at_its_projected_extent():
    """Turned 30 degrees about the approach axis, a 6 x 2.5 cm face spans
    0.06 sin 30 + 0.025 cos 30 across the pads."""
    T = tcp_pose(RobotSim().q)
    a = np.radians(30.0)
    Rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    B = T.copy()
    B[:3, :3] = T[:3, :3] @ Rz
    st = _close_on(_sized_truth(B, (0.06, 0.025, 0.04))).state(0)
    assert st.gripper_holding and st.gripper_width == pytest.approx(0.06 * np.sin(a) + 0.025 * np.cos(a), abs=1e-9)


@pytest.mark.parametrize("size, offset_x, held", [
    ((0.025, 0.025, 0.025), 0.028, False),  # a 4 cm cube there would reach the pads: the real one does not
    ((0.025, 0.025, 0.025), 0.02, True),
    ((0.06, 0.06, 0.06), 0.035, True),  # a 4 cm cube would be out of reach: the real 6 cm one is between the pads
    ((0.06, 0.06, 0.06), 0.05, False),
])
def test_the_holding_decision_uses_the_real_block_and_closes_on_air_otherwise(size, offset_x, held):
    sim = RobotSim()
    T = tcp_pose(sim.q)
    B = T.copy()
    B[:3, 3] = T[:3, :3] @ np.array([offset_x, 0.0, 0.0]) + T[:3, 3]
    st = _close_on(_sized_truth(B, size)).state(0)
    assert st.gripper_holding is held and st.object_attached is held
    assert st.gripper_width == pytest.approx(size[1] if held else 0.0, abs=1e-9)


def test_a_block_size_must_be_positive_and_belong_to_a_block():
    with pytest.raises(ValueError, match="positive"):
        TruthHand(side="right", label="lifting", holding=True, hand_position=(0.5, 0.0, 0.3),
                  object_pose=(0.5, 0.0, 0.3, 0.0, 0.0, 0.0, 1.0), object_size=(0.04, 0.0, 0.04))
    with pytest.raises(ValueError, match="without object_pose"):
        TruthHand(side="right", label="waiting", holding=False, hand_position=(0.5, 0.0, 0.3), object_size=(0.04, 0.04, 0.04))


def test_a_new_robot_says_it_started_fresh_until_its_first_command():
    """A robot_sim the launcher restarted knows nothing of its predecessor's trajectory or grasp:
    it says so, rather than look like a healthy idle arm, until a command is accepted."""
    from handover.services.robot_sim.core import START_NOTICE

    sim = RobotSim()
    assert sim.state(0).error == START_NOTICE and "started fresh" in START_NOTICE
    refused = RobotCommand(stamp_ns=0, command_id="bad", kind="trajectory",
                           trajectory=Trajectory(trajectory_id="far", times=np.array([0.0, 0.01]),
                                                 positions=np.stack([Q_HOME, Q_HOME + 1.0]), velocities=np.zeros((2, 7))))
    assert not sim.command(refused).accepted and sim.state(0).error == START_NOTICE  # a refusal is no fresh start's end
    assert sim.command(cmd("gripper", gripper_width=0.04)).accepted
    assert sim.state(0).error == ""
