"""MoveIt YAML: round trip, a hand-written MBM-format problem loads and solves, MBM bench;
cylinders are checked as cylinders (not as the capsules that contain them)."""

import numpy as np
import pytest
import yaml

from handover.services.planner import moveit
from handover.services.planner.bench import run_mbm
from handover.services.planner.core import Planner
from handover.services.planner.geometry import rot_x
from handover.services.planner.mbm import generate, generate_problem
from handover.services.planner.rrt import plan, segment_free
from handover.services.planner.scene import to_primitives
from handover.shared.geometry import matrix_pose
from handover.shared.messages import Capsule, Cylinder, PlanRequest
from handover.shared.panda import Q_HOME, tcp_pose

HAND_WRITTEN_SCENE = """
name: wall
fixed_frame_transforms:
- header: {frame_id: panda_link0}
  child_frame_id: shelf_frame
  transform:
    translation: {x: 0.45, y: 0.0, z: 0.0}
    rotation: {x: 0, y: 0, z: 0, w: 1}
world:
  collision_objects:
  - header: {frame_id: shelf_frame}
    id: wall
    pose:
      position: {x: 0, y: 0, z: 0.45}
      orientation: {x: 0, y: 0, z: 0, w: 1}
    primitives:
    - type: 1
      dimensions: [0.3, 0.04, 0.5]
    primitive_poses:
    - position: {x: 0, y: 0, z: 0}
      orientation: {x: 0, y: 0, z: 0, w: 1}
    operation: 0
  - header: {frame_id: panda_link0}
    id: can
    primitives:
    - type: 3
      dimensions: [0.2, 0.03]
    - type: 2
      dimensions: [0.04]
    primitive_poses:
    - position: {x: 0.5, y: 0.5, z: 0.1}
      orientation: {x: 0, y: 0, z: 0, w: 1}
    - position: {x: -0.4, y: -0.5, z: 0.6}
      orientation: {x: 0, y: 0, z: 0, w: 1}
    operation: 0
"""

HAND_WRITTEN_REQUEST = """
group_name: panda_arm
start_state:
  joint_state:
    name: [panda_joint1, panda_joint2, panda_joint3, panda_joint4, panda_joint5, panda_joint6, panda_joint7, panda_finger_joint1]
    position: [-1.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785, 0.04]
goal_constraints:
- joint_constraints:
  - {joint_name: panda_joint1, position: 1.0}
  - {joint_name: panda_joint2, position: -0.785}
  - {joint_name: panda_joint3, position: 0.0}
  - {joint_name: panda_joint4, position: -2.356}
  - {joint_name: panda_joint5, position: 0.0}
  - {joint_name: panda_joint6, position: 1.571}
  - {joint_name: panda_joint7, position: 0.785}
"""


def test_hand_written_problem_loads_and_solves():
    prims = moveit.parse_scene(yaml.safe_load(HAND_WRITTEN_SCENE))
    assert [(p.object_id, p.type) for p in prims] == [("wall", 1), ("can", 3), ("can", 2)]
    np.testing.assert_allclose(prims[0].pose[:3, 3], [0.45, 0.0, 0.45])  # frame, object pose, primitive pose
    problem = moveit.parse_request(yaml.safe_load(HAND_WRITTEN_REQUEST))
    np.testing.assert_allclose(problem.start[0], -1.0)
    np.testing.assert_allclose(problem.goal[0], 1.0)
    scene = to_primitives(moveit.to_obstacles(prims)).scene()
    assert not segment_free(scene, problem.start, problem.goal)  # the wall is in the way
    res = plan(scene, problem.start, problem.goal, 5.0, seed=0)
    assert res.ok and not res.direct, res.reason


def test_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    for name in ("table_pick", "shelf"):
        prims, qs, qg = generate_problem(name, rng)
        sp, rp = moveit.write_problem(tmp_path / name, 3, prims, qs, qg)
        assert sp.name == "scene0003.yaml" and rp.name == "request0003.yaml"
        back = moveit.load_scene(sp)
        assert [(p.object_id, p.type, p.dimensions) for p in back] == [(p.object_id, p.type, p.dimensions) for p in prims]
        for a, b in zip(back, prims):
            np.testing.assert_allclose(a.pose, b.pose, atol=1e-12)
        problem = moveit.load_request(rp)
        np.testing.assert_allclose(problem.start, qs, atol=1e-15)
        np.testing.assert_allclose(problem.goal, qg, atol=1e-15)
        assert moveit.problem_pairs(tmp_path / name) == [(sp, rp)]
        scene = to_primitives(moveit.to_obstacles(back)).scene()
        assert not scene.collides(problem.start) and not scene.collides(problem.goal)


def test_bad_moveit_input_names_the_problem():
    bad = yaml.safe_load(HAND_WRITTEN_SCENE)
    bad["world"]["collision_objects"][0]["primitives"][0]["type"] = 4
    with pytest.raises(ValueError, match="'wall'.*cone"):
        moveit.parse_scene(bad)
    bad = yaml.safe_load(HAND_WRITTEN_SCENE)
    bad["world"]["collision_objects"][1]["header"]["frame_id"] = "nowhere"
    with pytest.raises(ValueError, match="unknown frame 'nowhere'"):
        moveit.parse_scene(bad)
    req = yaml.safe_load(HAND_WRITTEN_REQUEST)
    req["goal_constraints"][0]["joint_constraints"].pop()
    with pytest.raises(ValueError, match="panda_joint7"):
        moveit.parse_request(req)
    req["group_name"] = "manipulator"
    with pytest.raises(ValueError, match="group_name"):
        moveit.parse_request(req)


def test_short_mbm_bench_runs(tmp_path):
    counts = generate(tmp_path, per_set=2, seed=1)
    assert counts == {"table_pick": 2, "shelf": 2, "box": 2, "cage": 2}
    seen = []
    out = run_mbm(tmp_path, time_limit_s=1.0, progress=lambda d, t: seen.append((d, t)))
    assert set(out["sets"]) == set(counts) and out["overall"]["problems"] == 8
    assert seen[-1] == (8, 8)
    assert out["overall"]["success_rate"] >= 0.75
    for s in out["sets"].values():
        assert s["p50_ms"] is None or s["p50_ms"] <= s["p95_ms"] <= s["max_ms"]


# -- cylinders ---------------------------------------------------------------------------------

RADIUS, LENGTH, GAP = 0.05, 0.2, 0.02
"""A can 5 cm in radius, 20 cm long, its flat end 2 cm from the arm: inside the 5 cm cap the
capsule of the same axis would add."""


def _can_beside_the_hand(R: np.ndarray) -> moveit.Primitive:
    """A cylinder primitive, axis R's z, whose flat end (the +z one) is GAP from the arm at
    Q_HOME: placed on the line through the TCP, then slid along its axis until the signed
    distance is GAP (the flat face is the nearest feature, so sliding changes it one for one)."""
    axis = R[:, 2]
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = tcp_pose(Q_HOME)[:3, 3] - axis * (LENGTH / 2 + 0.3)
    prim = moveit.Primitive("can", moveit.CYLINDER, (LENGTH, RADIUS), T)
    for _ in range(3):
        d = to_primitives(moveit.to_obstacles([prim])).scene().min_distance(Q_HOME)
        prim.pose[:3, 3] += axis * (d - GAP)
    return prim


def _capsule_of(prim: moveit.Primitive) -> Capsule:
    """What the old importer made of a cylinder: the capsule of the same axis and radius."""
    h, r = prim.dimensions
    c, axis = prim.pose[:3, 3], prim.pose[:3, 2] * (h / 2)
    return Capsule(name=prim.object_id, a=tuple(c - axis), b=tuple(c + axis), radius=r)


@pytest.mark.parametrize("R", [np.eye(3), rot_x(np.pi / 2)[:3, :3]], ids=["upright below the hand", "lying beside the fingers"])
def test_an_arm_beside_a_cylinders_flat_end_is_free(R):
    can = _can_beside_the_hand(R)
    [ob] = moveit.to_obstacles([can])
    assert isinstance(ob, Cylinder) and (ob.length, ob.radius) == (LENGTH, RADIUS)
    scene = to_primitives([ob]).scene()
    assert scene.names == ("cylinder[0]",)
    assert scene.min_distance(Q_HOME) == pytest.approx(GAP, abs=1e-4)
    assert not scene.collides(Q_HOME)
    old = to_primitives([_capsule_of(can)]).scene()
    assert old.collides(Q_HOME), "the capsule's cap reaches the arm: the test must tell the two apart"
    # the gripper-alone pre-check sees the cylinder too, and padding grows its ends
    T_tcp = tcp_pose(Q_HOME)
    assert not to_primitives([ob]).gripper_check().touches(T_tcp, 0.08)
    assert to_primitives([_capsule_of(can)]).gripper_check().touches(T_tcp, 0.08)
    assert to_primitives([ob], padding=GAP + 0.01).scene().collides(Q_HOME)


def test_a_cylinder_obstacle_travels_in_a_plan_request_and_is_planned_around():
    can = _can_beside_the_hand(np.eye(3))
    [ob] = moveit.to_obstacles([can])
    turned = Q_HOME.copy()
    turned[0] = -1.2
    req = PlanRequest(stamp_ns=1, request_id="c", kind="joint", q_start=tuple(Q_HOME), q_goal=tuple(turned), obstacles=[ob])
    back = PlanRequest.model_validate_json(req.model_dump_json())
    assert isinstance(back.obstacles[0], Cylinder) and back.obstacles[0] == ob
    res = Planner().plan(back)
    assert res.ok, res.error


def test_cylinder_pose_round_trips_through_the_message():
    T = rot_x(0.4)
    T[:3, 3] = (0.5, -0.2, 0.3)
    [ob] = moveit.to_obstacles([moveit.Primitive("can", moveit.CYLINDER, (0.3, 0.04), T)])
    np.testing.assert_allclose(to_primitives([ob]).cylinders[0][0], T, atol=1e-12)
    np.testing.assert_allclose(matrix_pose(T).position, ob.pose.position)
