"""The speed limit near the person (issue 14): the executive draws it from the hands it sees,
every robot backend plays its trajectory slower where the gripper closes on a hand, and the
arm never leaves the planned path for it.

The rule under test (handover.shared.motion.SpeedWarp, TaskerState.speed_limit): the speed at
which the gripper closes on the nearest perceived hand stays under a cap that falls with the
separation, from ``speed_far_m_s`` at ``speed_far_m`` to ``speed_near_m_s`` within
``speed_near_m``; moving away is never slowed.
"""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from handover.services.planner.timing import parameterize
from handover.services.robot_sim.core import RobotSim
from handover.shared.messages import RobotCommand, SpeedLimit
from handover.shared.motion import GRIPPER_RADIUS_M, SPEED_RATE, SpeedWarp, closing_speeds, sample
from handover.shared.panda import Q_HOME, tcp_jacobian, tcp_pose
from handover.shared.settings import TaskerSettings
from tests.test_franka_core import connected, tick
from tests.test_tasker_core import Hand, World, planner  # noqa: F401  (the fixture)

GOAL = Q_HOME + np.array([0.5, 0.3, -0.3, 0.4, 0.3, -0.3, 0.5])
TOL = 0.02
"""m/s: the caps hold at the plan's samples; between them the speed may differ by this much."""


def limit_near(q, offset=0.05, **kw) -> SpeedLimit:
    """A hand ``offset`` beyond where the TCP is at ``q`` (along base x)."""
    p = tcp_pose(q)[:3, 3] + np.array([offset, 0.0, 0.0])
    ramp = dict(near_m=0.10, far_m=0.50, near_speed_m_s=0.25, far_speed_m_s=1.85) | kw
    return SpeedLimit(points=[tuple(p)], **ramp)


def excess(limit: SpeedLimit, q, dq) -> float:
    """How far the gripper at (q, dq) closes on the limit's nearest point faster than its cap."""
    twist = tcp_jacobian(q, "local_world_aligned") @ dq
    caps, closing = closing_speeds(limit, tcp_pose(q)[:3, 3][None], twist[None, :3],
                                   np.array([GRIPPER_RADIUS_M * np.linalg.norm(twist[3:])]))
    return float(closing[0] - caps[0])


def play(traj, warp: SpeedWarp, dt=0.001):
    """Run the warp to the plan's end: (robot seconds taken, [(q, dq)] along the way)."""
    t, P, V = np.asarray(traj.times), np.asarray(traj.positions), np.asarray(traj.velocities)
    took, out = 0.0, []
    while warp.tau < t[-1] - t[0]:
        tau = warp.advance(dt)
        took += dt
        q, v = sample(t, P, V, t[0] + tau)
        out.append((q, v * warp.scale))
        assert took < 60, "the warp never reached the plan's end"
    return took, out


def test_a_warp_keeps_the_closing_speed_under_the_cap_and_the_arm_on_the_path():
    traj = parameterize(np.array([Q_HOME, GOAL]))
    limit = limit_near(GOAL)
    free, _ = play(traj, SpeedWarp.of(traj))
    assert free == pytest.approx(traj.times[-1], abs=0.002)  # no limit: the plan's own timing
    slow, states = play(traj, SpeedWarp.of(traj, limit))
    assert slow > 1.5 * free  # it ends 5 cm from the hand, so it came in slowly
    assert max(excess(limit, q, dq) for q, dq in states) < TOL
    # the same path, only slower: every state lies on the planned segment Q_HOME -> GOAL
    d = GOAL - Q_HOME
    for q, _ in states[::50]:
        s = float((q - Q_HOME) @ d / (d @ d))
        assert np.abs(Q_HOME + s * d - q).max() < 1e-6
    # the unlimited plan closes on that hand faster than the cap, or this test would prove nothing
    t, P, V = np.asarray(traj.times), np.asarray(traj.positions), np.asarray(traj.velocities)
    assert max(excess(limit, P[k], V[k]) for k in range(len(t))) > 0.3


def test_leaving_the_hand_is_not_slowed_and_the_scale_changes_no_faster_than_its_rate():
    away = parameterize(np.array([GOAL, Q_HOME]))
    took, _ = play(away, SpeedWarp.of(away, limit_near(GOAL)))
    assert took == pytest.approx(away.times[-1], abs=0.01)
    traj = parameterize(np.array([Q_HOME, GOAL]))
    warp = SpeedWarp.of(traj)
    scales = []
    for k in range(200):
        if k == 50:  # a hand appears beside the goal mid-motion
            warp.limit(limit_near(GOAL))
        warp.advance(0.001)
        scales.append(warp.scale)
    assert min(scales) < 0.99 and np.abs(np.diff(scales)).max() <= SPEED_RATE * 0.001 + 1e-12


def test_a_backwards_ramp_is_refused_as_a_message_and_becomes_a_step_from_settings():
    with pytest.raises(ValidationError, match="far_m"):
        SpeedLimit(points=[(0.5, 0.0, 0.3)], near_m=0.5, far_m=0.1, near_speed_m_s=0.25, far_speed_m_s=1.0)
    with pytest.raises(ValidationError, match="far_speed_m_s"):
        SpeedLimit(points=[(0.5, 0.0, 0.3)], near_m=0.1, far_m=0.5, near_speed_m_s=1.0, far_speed_m_s=0.25)
    # settings are valid one by one (the panel's config API takes each): a backwards ramp becomes
    # a step at speed_near_m in the executive's limit, never a message it cannot send
    from tests.test_tasker_core import Hand, World as _World
    from handover.services.planner.core import Planner

    w = _World(Planner(), [Hand()], TaskerSettings(speed_near_m=0.6, speed_far_m=0.2, speed_near_m_s=1.0, speed_far_m_s=0.25))
    w.run(1.0)
    lim = w.ex.speed_limit()
    assert lim is not None and lim.far_m > lim.near_m == 0.6 and lim.far_speed_m_s == lim.near_speed_m_s == 1.0


def _robot_sim_run(limit):
    sim = RobotSim()
    sim.executive_alive(limit)
    traj = parameterize(np.array([Q_HOME, GOAL]), trajectory_id="t")
    assert sim.command(RobotCommand(stamp_ns=0, command_id="c1", kind="trajectory", trajectory=traj)).accepted
    took, scales, worst = 0.0, [], -np.inf
    while sim.mode == "executing":
        sim.step(0.001)
        took += 0.001
        scales.append(sim.state(0).speed_scale)
        if limit is not None:
            worst = max(worst, excess(limit, sim.q, sim.dq))
        assert took < 30
    return sim, took, scales, worst, traj


def test_robot_sim_honours_the_limit_and_ends_where_the_plan_does():
    limit = limit_near(GOAL)
    sim, slow, scales, worst, traj = _robot_sim_run(limit)
    assert np.abs(sim.q - GOAL).max() < 1e-9 and sim.state(0).speed_scale == 1.0  # idle: as planned
    assert worst < TOL and min(scales) < 0.5
    _, free, free_scales, _, _ = _robot_sim_run(None)
    assert free == pytest.approx(traj.times[-1], abs=0.002) and min(free_scales) == 1.0
    assert slow > 1.5 * free


def test_the_franka_driver_honours_the_limit_as_robot_sim_does():
    traj = parameterize(np.array([Q_HOME, GOAL]), trajectory_id="t")
    took = {}
    for name, limit in (("free", None), ("limited", limit_near(GOAL))):
        core, arm = connected(model="panda")
        core.executive_alive(0.0, limit)
        ack, actions = core.command(RobotCommand(stamp_ns=0, command_id="c1", kind="trajectory", trajectory=traj))
        assert ack.accepted
        arm.apply(actions)
        scales, worst = [], -np.inf
        for k in range(3000):
            tick(core, arm)
            state = core.state(0)
            if state.mode != "executing":
                break
            scales.append(state.speed_scale)
            if limit is not None and state.trajectory_progress < 1.0:
                worst = max(worst, excess(limit, arm.q, arm.dq))
        took[name] = (k, min(scales))
        assert core.mode == "idle" and np.abs(arm.q - GOAL).max() <= core.settings.settle_tolerance_rad
        if limit is not None:
            assert worst < 0.05  # the stand-in lags its velocity commands by one 10 ms tick
    assert took["free"][1] == 1.0 and took["limited"][1] < 0.5
    assert took["limited"][0] > 1.5 * took["free"][0]


class LimitedWorld(World):
    """The tasker tests' lockstep world, with the executive's TaskerState reaching robot_sim (as
    the services and the bench pass it): the speed limit with it."""

    def tick(self):
        n = len(self.states)
        super().tick()
        for st in self.states[n:]:
            self.sim.executive_alive(st.speed_limit)


def _worst_closing(w: LimitedWorld, seconds: float) -> float:
    """Run the world to its first trial record; the worst excess, at any robot step, over the
    limit the default ramp draws around the hands the executive sees (whether or not the
    executive sent it)."""
    ramp, worst, step = TaskerSettings(), [-np.inf], w.sim.step

    def judged(dt):
        step(dt)
        hands = w.ex.perception.hands(w.ex.obs.camera)
        if w.sim.mode == "executing" and hands:
            lim = SpeedLimit(points=[tuple(p) for p in hands][:8], near_m=ramp.speed_near_m, far_m=ramp.speed_far_m,
                             near_speed_m_s=ramp.speed_near_m_s, far_speed_m_s=ramp.speed_far_m_s)
            worst[0] = max(worst[0], excess(lim, w.sim.q, w.sim.dq))
    w.sim.step = judged
    w.run(seconds, until=lambda w: w.records)
    return worst[0]


def test_a_handover_comes_in_under_the_limit_and_without_it_would_not_have(planner):  # noqa: F811
    w = LimitedWorld(planner, [Hand()], TaskerSettings(speed_limit=True))
    assert _worst_closing(w, 20.0) < TOL
    assert w.records and w.records[0].outcome == "success"
    limits = [s.speed_limit for s in w.states if s.speed_limit is not None]
    assert limits and all(lim.points for lim in limits)
    off = LimitedWorld(planner, [Hand()], TaskerSettings(speed_limit=False))
    assert _worst_closing(off, 20.0) > 0.1  # the plans alone close on the hand faster than allowed
    assert off.records and off.records[0].outcome == "success" and all(s.speed_limit is None for s in off.states)
