"""A joint plan that starts beside a hand leaves it along a straight line first (planner.leave)."""

import numpy as np
import pytest

from handover.services.planner.core import Q_DROP, Planner
from handover.services.planner.leave import _near, leave_line, nearest_hand
from handover.services.planner.ik import IKSolver
from handover.shared.geometry import matrix_pose
from handover.shared.messages import Box, Capsule, PlanRequest, Sphere
from handover.shared.panda import Q_HOME, gripper_min_distance, tcp_pose
from handover.shared.settings import PlannerSettings

TCP = tcp_pose(Q_HOME)[:3, 3]


def _hand(dx: float = 0.045) -> list:
    """A hand beside the gripper at home: a palm capsule across it ``dx`` in front (+x) of the
    TCP, a fingertip sphere, and the block it holds below the palm."""
    a, b = TCP + [dx, -0.05, 0.0], TCP + [dx, 0.05, 0.0]
    T = np.eye(4)
    T[:3, 3] = TCP + [dx + 0.04, 0.0, -0.03]
    return [Capsule(name="hand_right", a=tuple(a), b=tuple(b), radius=0.018),
            Sphere(name="fingers", center=tuple(TCP + [dx + 0.01, 0.04, -0.03]), radius=0.008),
            Box(name="block", pose=matrix_pose(T), size=(0.04, 0.04, 0.04))]


def _tcp_distance(obstacles, q) -> float:
    return nearest_hand(obstacles, tcp_pose(q)[:3, 3])[1]


def test_nearest_points_of_each_kind():
    p = np.zeros(3)
    c, d = _near(Sphere(center=(0.1, 0, 0), radius=0.02), p)
    assert d == pytest.approx(0.08) and np.allclose(c, [0.1, 0, 0])
    c, d = _near(Capsule(a=(0.1, -1, 0), b=(0.1, 1, 0), radius=0.01), p)
    assert d == pytest.approx(0.09) and np.allclose(c, [0.1, 0, 0])
    T = np.eye(4)
    T[:3, 3] = (0.2, 0.0, 0.0)
    c, d = _near(Box(pose=matrix_pose(T), size=(0.1, 0.1, 0.1)), p)
    assert d == pytest.approx(0.15) and np.allclose(c, [0.15, 0, 0])
    # only the hand's obstacles and the block count
    assert nearest_hand([Sphere(name="torso", center=(0.01, 0, 0), radius=0.01)], p) is None


def test_a_joint_plan_beside_a_hand_starts_straight_away_from_it():
    hand = _hand()
    s = PlannerSettings()
    assert _tcp_distance(hand, Q_HOME) < s.leave_m
    res = Planner(s).plan(PlanRequest(stamp_ns=1, request_id="j", kind="drop", q_start=tuple(Q_HOME), obstacles=hand))
    assert res.ok, res.error
    q = np.asarray(res.trajectory.positions)
    d = np.array([_tcp_distance(hand, qi) for qi in q])
    first = int(np.argmax(d >= s.leave_m - 2e-3))
    assert first > 0 and d[first] >= s.leave_m - 2e-3
    assert np.all(np.diff(d[: first + 1]) >= -1e-4)  # the distance to the hand only grows until then
    # ... along a straight TCP line, the orientation held
    p = np.array([tcp_pose(qi)[:3, 3] for qi in q[: first + 1]])
    u = (p[-1] - p[0]) / np.linalg.norm(p[-1] - p[0])
    off = (p - p[0]) - np.outer((p - p[0]) @ u, u)
    assert np.abs(off).max() < 3e-3
    assert u[0] < 0  # away from the hand in front of it
    # the gripper never enters the unpadded hand on the way
    caps = [(np.array(o.a), np.array(o.b), o.radius) for o in hand if isinstance(o, Capsule)]
    sph = [(np.array(o.center), o.radius) for o in hand if isinstance(o, Sphere)]
    assert all(gripper_min_distance(tcp_pose(qi), 0.08, caps, sph) > 0 for qi in q)
    np.testing.assert_allclose(q[-1], Q_DROP, atol=1e-9)


def test_no_line_when_no_hand_is_near_or_leaving_is_off():
    far = _hand(dx=0.35)
    ik = IKSolver(4, 0)
    assert leave_line(ik, far, 0.005, Q_HOME, 0.15, 0.01) is None
    assert leave_line(ik, [o for o in _hand() if o.name == "torso"], 0.005, Q_HOME, 0.15, 0.01) is None
    # leave_m = 0: the plain joint plan, whose first step need not move away from the hand
    hand = _hand()
    res = Planner(PlannerSettings(leave_m=0.0)).plan(
        PlanRequest(stamp_ns=1, request_id="j", kind="drop", q_start=tuple(Q_HOME), obstacles=hand))
    assert res.ok
    line = leave_line(ik, hand, 0.005, Q_HOME, 0.15, 0.01)
    assert line is not None and _tcp_distance(hand, line[-1]) >= 0.15 - 2e-3
