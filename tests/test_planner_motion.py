"""RRT-Connect, the approach cone, time parameterization, the full grasp plan."""

import math

import numpy as np
import pytest

from handover.services.planner import rrt
from handover.services.planner.approach import in_cone
from handover.services.planner.core import Q_DROP, Planner
from handover.services.planner.handover_scenes import handover_request
from handover.services.planner.scene import to_primitives
from handover.services.planner.timing import parameterize
from handover.shared.geometry import matrix_pose
from handover.shared.messages import Box, PlanRequest, Pose
from handover.shared.panda import A_MAX, Q_HOME, Q_MAX, Q_MIN, V_MAX, CollisionScene, tcp_pose

FINE_M = 0.002
"""Recheck resolution: five times finer than the planner's own."""


def _wall_scene():
    """A wall between two configurations: the straight segment is blocked."""
    wall = np.eye(4)
    wall[:3, 3] = [0.45, 0.0, 0.45]
    return CollisionScene(boxes=[(wall, (0.3, 0.04, 0.5))])


def _blocked_pair(scene):
    a, b = Q_HOME.copy(), Q_HOME.copy()
    a[0], b[0] = -1.0, 1.0
    assert not scene.collides(a) and not scene.collides(b)
    assert not rrt.segment_free(scene, a, b)
    return a, b


def test_lever_bound_holds():
    rng = np.random.default_rng(0)
    for _ in range(200):
        q = rng.uniform(Q_MIN, Q_MAX)
        dq = rng.normal(0, 0.01, 7)
        moved = np.linalg.norm(tcp_pose(np.clip(q + dq, Q_MIN, Q_MAX))[:3, 3] - tcp_pose(q)[:3, 3])
        assert moved <= rrt.sweep_bound(q, np.clip(q + dq, Q_MIN, Q_MAX)) + 1e-9
    assert rrt.joint_step(0.01) < 0.01  # far finer than OMPL's default 1% of the extent


def test_rrt_connect_path_is_collision_free_at_fine_resolution():
    scene = _wall_scene()
    a, b = _blocked_pair(scene)
    res = rrt.plan(scene, a, b, 5.0, seed=0)
    assert res.ok and not res.direct, res.reason
    np.testing.assert_allclose(res.path[0], a)
    np.testing.assert_allclose(res.path[-1], b)
    assert rrt.path_free(scene, res.path, FINE_M)


def test_start_in_collision_is_a_reason():
    scene = _wall_scene()
    bad = next(q for q in np.random.default_rng(0).uniform(Q_MIN, Q_MAX, (500, 7)) if scene.collides(q))
    res = rrt.plan(scene, bad, Q_HOME, 0.5)
    assert not res.ok and "start configuration in collision" in res.reason


def _crate_at(q) -> Box:
    """A 16 cm box around the TCP at ``q``: the arm there is in collision."""
    T = np.eye(4)
    T[:3, 3] = tcp_pose(q)[:3, 3]
    return Box(name="crate", pose=matrix_pose(T), size=(0.16, 0.16, 0.16))


def test_a_planner_failure_carries_its_code_beside_the_words():
    p = Planner()
    turned = Q_HOME.copy()
    turned[0] = -1.2
    crate = _crate_at(Q_HOME)
    start = p.plan(PlanRequest(stamp_ns=1, request_id="s", kind="joint", q_start=tuple(Q_HOME), q_goal=tuple(turned),
                               obstacles=[crate]))
    assert not start.ok and start.failure == "start_in_collision"
    assert "start configuration in collision" in start.error
    goal = p.plan(PlanRequest(stamp_ns=1, request_id="g", kind="joint", q_start=tuple(turned), q_goal=tuple(Q_HOME),
                              obstacles=[crate]))
    assert not goal.ok and goal.failure == "goal_in_collision" and "goal configuration in collision" in goal.error
    # a grasp whose start touches the scene is refused before any candidate is looked at
    req = handover_request(np.random.default_rng(11), "pinch-side")
    grasp = p.plan(req.model_copy(update={"obstacles": [*req.obstacles, _crate_at(np.asarray(req.q_start))]}))
    assert not grasp.ok and grasp.failure == "start_in_collision" and not grasp.candidates
    assert "start configuration in collision" in grasp.error
    # a block out of the arm's reach: no candidate is feasible
    far = req.model_copy(update={"obstacles": [], "object_pose": Pose(position=(2.5, 0.0, 0.3)),
                                 "hand_pose": Pose(position=(2.45, 0.0, 0.3))})
    out = p.plan(far)
    assert not out.ok and out.failure == "no_feasible_goal" and not any(c.outcome == "ok" for c in out.candidates)
    ok = p.plan(PlanRequest(stamp_ns=1, request_id="o", kind="joint", q_start=tuple(Q_HOME), q_goal=tuple(turned)))
    assert ok.ok and ok.failure is None


def test_in_cone():
    apex, axis = np.array([0.5, 0, 0.3]), np.array([0, 0, -1.0])
    assert in_cone(apex + [0, 0, 0.1], apex, axis, math.radians(10), 0.1)
    assert in_cone(apex + [0.01, 0, 0.1], apex, axis, math.radians(10), 0.1)
    assert not in_cone(apex + [0.03, 0, 0.1], apex, axis, math.radians(10), 0.1)
    assert not in_cone(apex + [0, 0, -0.02], apex, axis, math.radians(10), 0.1)


def _check_limits(traj):
    t, p, v = traj.times, traj.positions, traj.velocities
    assert np.all(np.diff(t) > 0)
    assert np.all(p >= Q_MIN - 1e-9) and np.all(p <= Q_MAX + 1e-9)
    assert np.all(np.abs(v) <= V_MAX * (1 + 1e-6))
    fd_v = np.diff(p, axis=0) / np.diff(t)[:, None]
    assert np.all(np.abs(fd_v) <= V_MAX * (1 + 1e-6)), (np.abs(fd_v) / V_MAX).max()
    mid = 0.5 * (t[1:] + t[:-1])
    fd_a = np.diff(fd_v, axis=0) / np.diff(mid)[:, None]
    assert np.all(np.abs(fd_a) <= A_MAX * (1 + 1e-6)), (np.abs(fd_a) / A_MAX).max()
    np.testing.assert_allclose(v[0], 0, atol=1e-12)
    np.testing.assert_allclose(v[-1], 0, atol=1e-12)


def test_time_parameterization_respects_limits_and_follows_the_segments():
    rng = np.random.default_rng(2)
    path = rng.uniform(Q_MIN, Q_MAX, (5, 7))
    traj = parameterize(path, dt=0.005)
    _check_limits(traj)
    for w in path:  # passes every waypoint
        assert np.min(np.linalg.norm(traj.positions - w, axis=1)) < 1e-9
    # each sample lies on the straight segment between consecutive waypoints
    seg = [np.argmin(np.linalg.norm(traj.positions - w, axis=1)) for w in path]
    for (i, j), a, b in zip(zip(seg[:-1], seg[1:]), path[:-1], path[1:]):
        d = (b - a) / np.linalg.norm(b - a)
        for p in traj.positions[i:j + 1]:
            off = p - a
            assert np.linalg.norm(off - (off @ d) * d) < 1e-9


def test_time_parameterization_limits_jerk_at_the_controllers_rate():
    """Sampled at a Franka controller's 1 kHz, the acceleration changes by at most J_MAX per
    millisecond (the ramps the controller needs); with the jerk unbounded it jumps from rest to
    full acceleration within one cycle, which a real arm refuses."""
    from handover.shared.panda import J_MAX

    path = np.stack([Q_HOME, Q_HOME + np.array([0.6, -0.4, 0.5, -0.6, 0.7, 0.5, -0.8])])
    dt = 0.001

    def worst(traj) -> float:
        t, v = np.asarray(traj.times), np.asarray(traj.velocities)
        a = np.diff(v, axis=0) / np.diff(t)[:, None]  # mean acceleration over each 1 ms cycle
        return float((np.abs(np.diff(a, axis=0)) / (J_MAX * dt)).max())

    limited, unbounded = parameterize(path, dt=dt), parameterize(path, dt=dt, max_jerk=None)
    _check_limits(limited)
    assert worst(limited) <= 1.0 + 1e-6
    assert worst(unbounded) > 1.5  # the check can fail: the unbounded profile jumps
    assert limited.times[-1] - unbounded.times[-1] < 0.02  # the ramps cost milliseconds


def test_time_parameterization_refuses_bad_paths():
    with pytest.raises(ValueError, match="joint limits"):
        parameterize(np.stack([Q_HOME, Q_MAX + 0.1]))
    with pytest.raises(ValueError, match="shape"):
        parameterize(np.zeros((3, 6)))


def test_full_grasp_plan_is_feasible_limited_and_collision_free():
    rng = np.random.default_rng(11)
    planner = Planner()
    for _ in range(10):
        req = handover_request(rng, "pinch-side")
        res = planner.plan(req)
        if res.ok:
            break
    assert res.ok, res.error
    assert len(res.candidates) == 10 and res.chosen is not None
    _check_limits(res.trajectory)
    _check_limits(res.approach)
    prims = to_primitives(list(req.obstacles), planner.settings.padding_m)
    full = prims.scene()
    no_block = to_primitives(list(req.obstacles), planner.settings.padding_m, skip=("block",)).scene()
    assert rrt.path_free(full, res.trajectory.positions, FINE_M)
    assert rrt.path_free(no_block, res.approach.positions, FINE_M)
    np.testing.assert_allclose(res.trajectory.positions[0], req.q_start, atol=1e-9)
    np.testing.assert_allclose(res.trajectory.positions[-1], res.approach.positions[0], atol=1e-9)
    cand = res.candidates[res.chosen]
    g, s = np.array(cand.grasp_pose.position), np.array(cand.standoff_pose.position)
    axis = (g - s) / np.linalg.norm(g - s)
    for q in res.approach.positions:
        assert in_cone(tcp_pose(q)[:3, 3], g, axis, math.radians(planner.settings.approach_cone_deg), np.linalg.norm(g - s))
    np.testing.assert_allclose(tcp_pose(res.approach.positions[-1])[:3, 3], g, atol=1e-3)
    # the feasible goals are sorted by joint distance: the chosen one is the nearest feasible one
    assert cand.outcome == "ok"


def test_drop_and_joint_plans():
    rng = np.random.default_rng(4)
    req = handover_request(rng, "lifting")
    obstacles = [o for o in req.obstacles if o.name != "block"]
    p = Planner()
    drop = p.plan(PlanRequest(stamp_ns=1, request_id="d", kind="drop", q_start=tuple(Q_HOME), obstacles=obstacles))
    assert drop.ok, drop.error
    np.testing.assert_allclose(drop.trajectory.positions[-1], Q_DROP, atol=1e-9)
    T = tcp_pose(Q_DROP)
    assert T[2, 3] > 0.15 and T[1, 3] < -0.3 and T[2, 2] < -0.99  # over the table, beside, pointing down
    _check_limits(drop.trajectory)
    back = p.plan(PlanRequest(stamp_ns=1, request_id="j", kind="joint", q_start=tuple(Q_DROP), q_goal=tuple(Q_HOME),
                              obstacles=obstacles))
    assert back.ok and np.allclose(back.trajectory.positions[-1], Q_HOME)


def test_an_infeasible_grasp_says_what_the_person_could_do():
    """No candidate, widened ones included, fits under a lifting block held 8 cm over the table
    (the Panda's hand alone is 13 cm from the TCP to the flange): the advice is to raise it.
    A block out of the arm's reach: bring it closer. A feasible plan carries no advice."""
    p = Planner()
    low = p.plan(handover_request(np.random.default_rng(3), "lifting", height=0.08))
    assert not low.ok and low.failure == "no_feasible_goal"
    assert low.advice is not None and low.advice.startswith("raise the block") and "under" in low.advice
    assert len(low.candidates) > 10  # the widened set was tried before giving up
    req = handover_request(np.random.default_rng(11), "pinch-side")
    far = req.model_copy(update={"obstacles": [], "object_pose": Pose(position=(1.6, 0.0, 0.3)),
                                 "hand_pose": Pose(position=(1.7, 0.0, 0.3))})
    out = p.plan(far)
    assert not out.ok and out.advice is not None and out.advice.startswith("bring the block closer")
    ok = p.plan(handover_request(np.random.default_rng(3), "pinch-top", height=0.25))
    assert ok.ok and ok.advice is None
    # old payloads without the field still validate
    from handover.shared.messages import PlanResult
    assert PlanResult.model_validate({"stamp_ns": 0, "request_id": "x", "ok": False}).advice is None


def test_fingers_over_the_free_side_advise_turning_the_hand():
    """A hand that covers the side of an on-open-palm block the gripper comes from (a slab of
    fingers over its top, all round): every candidate touches the hand, and the advice is to
    turn the hand, not to move the block."""
    from handover.shared.messages import Box as MBox

    p = Planner()
    req = handover_request(np.random.default_rng(5), "on-open-palm")
    T = np.eye(4)
    T[:3, 3] = np.array(req.object_pose.position) + (0.0, 0.0, 0.045)
    cover = MBox(name="hand_right", pose=matrix_pose(T), size=(0.16, 0.16, 0.05))
    out = p.plan(req.model_copy(update={"obstacles": [*req.obstacles, cover]}))
    assert not out.ok and out.advice is not None and out.advice.startswith("turn your hand"), out.advice


def test_the_approach_line_check_answers_as_a_scan_from_the_start_does():
    """approach._segment_on_line tries the middle points first; the answer must be the one a
    plain scan of every check point gives, on segments that stay on the line and ones that bow."""
    from handover.services.planner import approach as ap
    from handover.services.planner.ik import IKSolver

    ik = IKSolver()
    rng = np.random.default_rng(4)
    verdicts = []
    for _ in range(12):
        q0 = Q_HOME + rng.uniform(-0.3, 0.3, 7)
        T0 = tcp_pose(q0)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        T1 = T0.copy()
        T1[:3, 3] += 0.02 * axis  # one short step, as the reduction's shortest segments are
        r = ik.solve(T1, [q0], n_random=0)
        if not r.ok:
            continue
        for qb in (r.q, r.q + rng.normal(0, 0.05, 7)):  # the IK end on the line, and one pushed off it
            args = (q0, qb, T1, T0[:3, 3], axis, 0.02, math.radians(10.0))
            n = max(1, math.ceil(ap.sweep_bound(q0, qb) / ap.CHECK_STEP))
            scan = all(ap._tcp_ok(q0 + (k / n) * (qb - q0), *args[2:]) for k in range(1, n + 1))
            assert ap._segment_on_line(*args) == scan
            verdicts.append(scan)
    assert True in verdicts and False in verdicts


def test_plans_for_an_fr3_keep_to_its_limits_and_pass_its_check():
    """planner.robot_model=fr3: the FR3's joint range (within the kinematic model's) and its
    10 rad/s^2, 5,000 rad/s^3, so the Franka driver's FR3 check (shared/motion) takes every plan;
    the Panda's plans, at up to 20 rad/s^2, it refuses."""
    from handover.shared.motion import check_trajectory
    from handover.shared.panda import FR3_LIMITS, planning_limits
    from handover.shared.settings import PlannerSettings

    fr3, panda = Planner(PlannerSettings(robot_model="fr3")), Planner()
    lim = planning_limits("fr3")
    assert (lim.q_min >= FR3_LIMITS.q_min).all() and (lim.q_max <= FR3_LIMITS.q_max).all()
    assert (lim.q_min >= Q_MIN).all() and (lim.q_max <= Q_MAX).all()
    refused_panda = 0
    rng = np.random.default_rng(3)
    for k in range(6):
        req = handover_request(rng, ("on-open-palm", "pinch-top", "pinch-side")[k % 3])
        for planner in (fr3, panda):
            res = planner.plan(req)
            assert res.ok, res.error
            for traj in (res.trajectory, res.approach):
                P = np.asarray(traj.positions)
                why = check_trajectory(traj, P[0], np.zeros(7), 1e-6, 0.02, FR3_LIMITS)  # robot_sim's and the driver's slack
                if planner is fr3:
                    assert why is None, why
                    assert (P >= lim.q_min - 1e-9).all() and (P <= lim.q_max + 1e-9).all()
                else:
                    refused_panda += why is not None
    assert refused_panda > 0  # the Panda's timing is not the FR3's: this test can tell them apart
    with pytest.raises(ValueError, match="unknown robot model"):
        planning_limits("ur5")
