"""The planner's fast paths (issue 20) answer as the slow ones they replaced.

Compiled kinematics against pinocchio (forward kinematics, log6, Jlog6, the IK loop), the
compiled on-the-line test of the approach against its Python statement, the compiled broad
phase of the gripper check against coal alone, and the scenes built from shared shapes against
CollisionScene; and a whole grasp request with the compiled IK against the same with
pinocchio's.
"""

from __future__ import annotations

import math

import coal
import numpy as np
import pinocchio as pin
import pytest

from handover.services.planner import approach, kinematics, rrt
from handover.services.planner.candidates import feasible_goals
from handover.services.planner.core import Planner
from handover.services.planner.handover_scenes import handover_request
from handover.services.planner.ik import POS_TOL, ROT_TOL, IKSolver
from handover.services.planner.scene import (
    BLOCK,
    GripperCheck,
    SceneOfShapes,
    SceneWithout,
    build_scene,
    camera_position,
    to_primitives,
)
from handover.shared.panda import (
    GRIPPER_WIDTH_MAX,
    Q_MAX,
    Q_MIN,
    CollisionScene,
    load_panda,
    obstacle_shapes,
    tcp_pose,
)
from handover.shared.settings import PlannerSettings
from handover.shared.taxonomy import HOLDING_CLASSES


def _random_q(rng, n):
    return rng.uniform(Q_MIN, Q_MAX, size=(n, 7))


# --- compiled kinematics against pinocchio -----------------------------------------------------


def test_compiled_forward_kinematics_is_pinocchio_s():
    rng = np.random.default_rng(0)
    for q in _random_q(rng, 300):
        assert np.abs(kinematics.tcp_pose(q) - tcp_pose(q)).max() < 1e-12


def _rotations(rng):
    """Random rotations, near-identity ones and ones within a hair of a half turn (log3's
    Taylor and singular branches)."""
    out = [pin.SE3.Random().rotation for _ in range(200)]
    for scale in (0.0, 1e-9, 1e-6, 1e-3):
        out += [pin.exp3(rng.normal(size=3) * scale) for _ in range(20)]
    for gap in (1e-9, 1e-6, 1e-4, 1e-2):
        for _ in range(20):
            axis = rng.normal(size=3)
            out.append(pin.exp3(axis / np.linalg.norm(axis) * (math.pi - gap)))
    return out


def test_compiled_log6_and_jlog6_are_pinocchio_s_on_every_branch():
    rng = np.random.default_rng(1)
    w, A, C = np.empty(3), np.empty((3, 3)), np.empty((3, 3))
    for R in _rotations(rng):
        M = pin.SE3(R, rng.normal(size=3))
        Rc, p = np.ascontiguousarray(M.rotation), M.translation.copy()
        err = np.empty(6)
        kinematics._log6(Rc, p, err, w)
        assert np.abs(err - pin.log6(M).vector).max() < 1e-9
        J = np.empty((6, 6))
        kinematics._jlog6(Rc, p, J, w, A, C)
        assert np.abs(J - pin.Jlog6(M)).max() < 1e-7 * max(1.0, np.abs(pin.Jlog6(M)).max())


def test_compiled_ik_agrees_with_pinocchio_s_loop_on_random_reachable_poses():
    """Same seeds, same loop: the same outcome, the same number of iterations and the same
    solution within far less than the IK's tolerance; every solution inside the joint limits
    and at the target."""
    rng = np.random.default_rng(2)
    fast, slow = IKSolver(6, 0), IKSolver(6, 0, compiled=False)
    reached = 0
    for i in range(150):
        q = rng.uniform(Q_MIN, Q_MAX)
        T = tcp_pose(q)
        seed = q + rng.normal(size=7) * (0.05 if i % 3 == 0 else 0.6)
        fast.reseed(i)
        slow.reseed(i)
        a, b = fast.solve(T, [seed]), slow.solve(T, [seed])
        assert (a.ok, a.iterations) == (b.ok, b.iterations)
        assert a.position_error == pytest.approx(b.position_error, abs=1e-9)
        if not a.ok:
            continue
        reached += 1
        assert np.abs(a.q - b.q).max() < 1e-8
        assert np.all(a.q >= Q_MIN) and np.all(a.q <= Q_MAX)
        T_got = tcp_pose(a.q)
        assert np.linalg.norm(T_got[:3, 3] - T[:3, 3]) < 2 * POS_TOL
        assert np.linalg.norm(pin.log3(T_got[:3, :3].T @ T[:3, :3])) < 2 * ROT_TOL
    assert reached > 120


def test_compiled_ik_refuses_and_reports_as_the_reference_does():
    """An accept that refuses the first two converged solutions: both solvers go on to the
    same third one and report the same refusals."""
    rng = np.random.default_rng(3)
    q = rng.uniform(Q_MIN, Q_MAX)
    T = tcp_pose(q)
    answers = []
    for compiled in (True, False):
        refused = []

        def accept(sol, refused=refused):
            if len(refused) < 2:
                refused.append(sol.copy())
                return f"refusal {len(refused)}"
            return None

        solver = IKSolver(8, 5, compiled=compiled)
        answers.append((solver.solve(T, [q, q + 0.01], accept=accept), refused))
    (a, ra), (b, rb) = answers
    assert a.ok and b.ok and a.rejected == b.rejected == ["refusal 1", "refusal 2"]
    assert a.iterations == b.iterations and np.abs(a.q - b.q).max() < 1e-8
    assert all(np.abs(x - y).max() < 1e-8 for x, y in zip(ra, rb, strict=True))


def test_compiled_ik_never_leaves_the_joint_limits_from_seeds_outside_them():
    rng = np.random.default_rng(4)
    solver = IKSolver(3, 0)
    for _ in range(60):
        T = tcp_pose(rng.uniform(Q_MIN, Q_MAX))
        seed = rng.uniform(Q_MIN - 1.0, Q_MAX + 1.0)
        res = solver.solve(T, [seed])
        if res.ok:
            assert np.all(res.q >= Q_MIN) and np.all(res.q <= Q_MAX)


def test_random_seeds_are_generator_uniform_bit_for_bit():
    """ik.solve draws its seeds as Q_MIN + range * random(), which is what
    Generator.uniform(Q_MIN, Q_MAX) computes: the same seeds as before, from the same stream."""
    a, b = np.random.default_rng(11), np.random.default_rng(11)
    for n in (1, 5, 6, 40):
        assert np.array_equal(a.uniform(Q_MIN, Q_MAX, size=(n, 7)), Q_MIN + (Q_MAX - Q_MIN) * b.random((n, 7)))
    assert a.random() == b.random()


# --- the approach's compiled line test --------------------------------------------------------


def test_compiled_line_test_agrees_with_the_python_statement():
    """Segments between IK solutions along real approach lines, and perturbed ones that leave
    the line or turn the hand: the compiled test and ``_tcp_ok`` point by point agree."""
    rng = np.random.default_rng(5)
    solver = IKSolver(6, 0)
    outcomes = []
    for _ in range(40):
        q0 = rng.uniform(Q_MIN, Q_MAX)
        T_standoff = tcp_pose(q0)
        T_grasp = T_standoff.copy()
        T_grasp[:3, 3] += T_standoff[:3, 2] * 0.1
        res = solver.solve(T_grasp, [q0], n_random=0)
        if not res.ok:
            continue
        start, goal = T_standoff[:3, 3].copy(), T_grasp[:3, 3].copy()
        axis = (goal - start) / np.linalg.norm(goal - start)
        cone = math.radians(10.0)
        for qb in (res.q, res.q + rng.normal(size=7) * 0.01, res.q + rng.normal(size=7) * 0.1):
            n = max(1, math.ceil(approach.sweep_bound(q0, qb) / approach.CHECK_STEP))
            python = all(approach._tcp_ok(q0 + (k / n) * (qb - q0), T_grasp, start, axis, 0.1, cone)
                         for k in range(1, n + 1))
            compiled = approach._segment_on_line(q0, qb, T_grasp, start, axis, 0.1, cone)
            assert compiled == python
            outcomes.append(compiled)
    assert True in outcomes and False in outcomes


# --- the gripper check's compiled broad phase -------------------------------------------------


def _coal_touches(prims, T_tcp, width):
    """The gripper against every obstacle with coal alone, no broad phase."""
    objects = [coal.CollisionObject(shape, coal.Transform3s(T[:3, :3].copy(), T[:3, 3].copy()))
               for _, shape, T in obstacle_shapes(prims.spheres, prims.capsules, prims.boxes, prims.cylinders)]
    for shape in load_panda().gripper:
        T = T_tcp @ shape.closed
        T[:3, 3] += width * (T_tcp[:3, :3] @ shape.slide)
        part = coal.CollisionObject(shape.geometry, coal.Transform3s(T[:3, :3].copy(), T[:3, 3].copy()))
        if any(coal.collide(part, obj, coal.CollisionRequest(), coal.CollisionResult()) for obj in objects):
            return True
    return False


def _poses_near_the_block(rng, req, n):
    centre = np.array(req.object_pose.position)
    for _ in range(n):
        R = pin.exp3(rng.normal(size=3) * 2.0)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, centre + rng.normal(size=3) * 0.06
        yield T


@pytest.mark.parametrize("label", HOLDING_CLASSES)
def test_gripper_check_agrees_with_coal_alone(label):
    rng = np.random.default_rng(6)
    req = handover_request(rng, label)
    obstacles = list(req.obstacles)
    full = to_primitives(obstacles, 0.01)
    grasp = to_primitives(obstacles, 0.01, skip=(BLOCK,))
    scene = build_scene(obstacles, 0.01)
    hits = []
    for T in _poses_near_the_block(rng, req, 60):
        width = float(rng.uniform(0.0, GRIPPER_WIDTH_MAX))
        expect_full, expect_grasp = _coal_touches(full, T, width), _coal_touches(grasp, T, width)
        assert scene.gripper_full.touches(T, width) == expect_full
        assert scene.gripper_grasp.touches(T, width) == expect_grasp
        assert GripperCheck(grasp).touches(T, width) == expect_grasp
        hits.append(expect_full)
    assert True in hits and False in hits


# --- scenes built from shared shapes ----------------------------------------------------------


@pytest.mark.parametrize("label", ["pinch-side", "lifting"])
def test_scenes_of_shared_shapes_answer_as_collision_scenes(label):
    """PlanScene's full and grasp scenes against CollisionScenes built the usual way from the
    same primitives: the same names, self pairs, collisions and distances."""
    rng = np.random.default_rng(7)
    req = handover_request(rng, label)
    obstacles = list(req.obstacles)
    plan_scene = build_scene(obstacles, 0.01, camera_position(req), np.array(req.object_pose.position))
    pairs = ((plan_scene.full, to_primitives(obstacles, 0.01).scene()),
             (plan_scene.grasp, to_primitives(obstacles, 0.01, skip=(BLOCK,)).scene()))
    assert isinstance(plan_scene.full, SceneOfShapes) and isinstance(plan_scene.grasp, SceneWithout)
    assert plan_scene.full._self_pairs == pairs[0][1]._self_pairs
    for ours, theirs in pairs:
        assert ours.names == theirs.names
        hits = []
        for q in _random_q(rng, 200):
            width = float(rng.uniform(0.0, GRIPPER_WIDTH_MAX))
            assert ours.collides(q, width) == theirs.collides(q, width)
            hits.append(ours.collides(q, width))
        assert True in hits and False in hits
        for q in _random_q(rng, 10):
            assert ours.min_distance(q) == pytest.approx(theirs.min_distance(q), abs=1e-5)  # GJK's own tolerance
    # near the block, where the full and the grasp scenes differ, checks of both interleaved
    solver, differ = IKSolver(6, 0), 0
    full_ref, grasp_ref = pairs[0][1], pairs[1][1]
    for T in _poses_near_the_block(rng, req, 150):
        res = solver.solve(T, [np.asarray(req.q_start, dtype=float)])
        if not res.ok:
            continue
        width = float(rng.uniform(0.0, GRIPPER_WIDTH_MAX))
        a, b = plan_scene.grasp.collides(res.q, width), plan_scene.full.collides(res.q, width)
        assert (a, b) == (grasp_ref.collides(res.q, width), full_ref.collides(res.q, width))
        check = plan_scene.grasp.checker(width)
        assert check(res.q) == a and plan_scene.full.checker(width)(res.q) == b
        differ += a != b
    assert differ > 0  # the block did count in one and not in the other
    sight = CollisionScene(capsules=[plan_scene._line], include_self=False)
    for q in _random_q(rng, 100):
        assert plan_scene.sight.collides(q) == sight.collides(q)


# --- a whole request ----------------------------------------------------------------------------


def test_grasp_plans_with_the_compiled_ik_are_the_reference_ik_s():
    """Twenty handover scenes planned twice, once with pinocchio's IK loop: the same candidates
    feasible for the same reasons, the same one chosen, the same goal configurations."""
    rng = np.random.default_rng(8)
    # without the executive's keep-out: its verdict is on searched paths, and which candidate a
    # search reaches first turns on the last bits of the IK (here the IK alone is compared)
    requests = [handover_request(rng, HOLDING_CLASSES[i % len(HOLDING_CLASSES)], request_id=f"speed{i}")
                .model_copy(update={"keep_out": None}) for i in range(20)]
    fast, slow = Planner(PlannerSettings(seed=0)), Planner(PlannerSettings(seed=0))
    slow.ik = IKSolver(slow.settings.ik_seeds, slow.settings.seed, compiled=False)
    planned = 0
    for req in requests:
        a, b = fast.plan(req), slow.plan(req)
        assert (a.ok, a.chosen, a.failure) == (b.ok, b.chosen, b.failure)
        assert [c.outcome for c in a.candidates] == [c.outcome for c in b.candidates]
        if a.ok:
            planned += 1
            assert np.abs(np.asarray(a.approach.positions)[-1] - np.asarray(b.approach.positions)[-1]).max() < 1e-6
            assert np.abs(np.asarray(a.trajectory.positions)[-1] - np.asarray(b.trajectory.positions)[-1]).max() < 1e-6
    assert planned >= 18


# --- the exact checks along segments ------------------------------------------------------------


class _Recorder:
    """A scene whose checker records the states it is asked and says free."""

    def __init__(self):
        self.states = []

    def checker(self, width=GRIPPER_WIDTH_MAX):
        return lambda q: self.states.append(np.array(q)) or False

    def collides(self, q, width=GRIPPER_WIDTH_MAX):
        self.states.append(np.array(q))
        return False


def test_segment_free_checks_the_same_states_in_the_same_order_as_before():
    """qa + (k / n)(qb - qa) for k in bisection order, bit for bit."""
    rng = np.random.default_rng(9)
    for _ in range(30):
        qa, qb = _random_q(rng, 2)
        scene = _Recorder()
        assert rrt.segment_free(scene, qa, qb, 0.01, check_ends=False)
        n = max(1, math.ceil(rrt.sweep_bound(qa, qb) / 0.01))
        expected = [qa + (k / n) * (qb - qa) for k in rrt._bisection_order(n)]
        assert len(scene.states) == len(expected)
        assert all(np.array_equal(a, b) for a, b in zip(scene.states, expected, strict=True))


def test_the_approach_is_refused_exactly_when_a_segment_of_its_path_collides():
    """The approach checks each waypoint once and the segments without their ends: the same
    verdict as segment_free on every segment, on the candidates of real handover scenes with a
    ball put near each approach line (in the way of the arm or the fingers, or just beside)."""
    rng = np.random.default_rng(10)
    planner = Planner(PlannerSettings(seed=0))
    s = planner.settings
    verdicts = []
    for i in range(6):
        req = handover_request(rng, HOLDING_CLASSES[i % len(HOLDING_CLASSES)])
        obstacles = list(req.obstacles)
        scene = build_scene(obstacles, s.padding_m, camera_position(req), np.array(req.object_pose.position))
        q_start = np.asarray(req.q_start, dtype=float)
        for cand in feasible_goals(planner.base_grasp(req), q_start, planner.ik, scene, s.standoff_m):
            if not cand.feasible:
                continue
            prims = to_primitives(obstacles, s.padding_m, skip=(BLOCK,))
            middle = 0.5 * (cand.standoff[:3, 3] + cand.grasp[:3, 3])
            prims.spheres.append((tuple(middle + rng.normal(size=3) * 0.08), 0.015))
            target = prims.scene()
            ap = approach.straight_approach(planner.ik, target, cand.q_standoff, cand.standoff, cand.grasp,
                                            s.approach_step_m, s.approach_cone_deg, s.motion_resolution_m)
            if ap.path is None:
                continue
            free = all(rrt.segment_free(target, a, b, s.motion_resolution_m) for a, b in zip(ap.path[:-1], ap.path[1:]))
            assert ap.ok == free
            verdicts.append(free)
    assert True in verdicts and False in verdicts


def test_the_compiled_approach_line_is_the_step_by_step_one():
    """straight_approach with the compiled solver (one call for the dense line) and with the
    reference solver (ik.solve at every step): the same verdict, the same reason, the same path;
    on real candidates and on lines pushed out of reach or through a joint limit."""
    rng = np.random.default_rng(12)
    planner = Planner(PlannerSettings(seed=0))
    slow = IKSolver(6, 0, compiled=False)
    s = planner.settings
    reasons = set()
    for i in range(8):
        req = handover_request(rng, HOLDING_CLASSES[i % len(HOLDING_CLASSES)])
        scene = build_scene(list(req.obstacles), s.padding_m, camera_position(req), np.array(req.object_pose.position))
        q_start = np.asarray(req.q_start, dtype=float)
        for cand in feasible_goals(planner.base_grasp(req), q_start, planner.ik, scene, s.standoff_m):
            if not cand.feasible:
                continue
            far = cand.grasp.copy()
            far[:3, 3] += (cand.grasp[:3, 3] - cand.standoff[:3, 3]) * rng.uniform(2.0, 12.0)  # overshoot the grasp
            for T_goal in (cand.grasp, far):
                a = approach.straight_approach(planner.ik, scene.grasp, cand.q_standoff, cand.standoff, T_goal)
                b = approach.straight_approach(slow, scene.grasp, cand.q_standoff, cand.standoff, T_goal)
                assert (a.ok, a.reason) == (b.ok, b.reason)
                assert (a.path is None) == (b.path is None)
                if a.path is not None:
                    assert a.path.shape == b.path.shape and np.abs(a.path - b.path).max() < 1e-8
                reasons.add(a.reason.split(" ")[0] if a.reason else "ok")
    assert {"ok", "IK", "the"} <= reasons  # solved; IK lost the line; the arm would jump or the approach collides
