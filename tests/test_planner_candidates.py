"""Grasp candidates: ten rotations with standoffs, collision and occlusion outcomes."""

import math

import numpy as np
import pytest

from handover.services.planner.candidates import (THETA_Y, THETA_Z, Candidate, candidate_poses, evaluate, simple_grasp)
from handover.services.planner.core import Planner
from handover.shared.geometry import matrix_pose
from handover.services.planner.handover_scenes import handover_request
from handover.services.planner.ik import IKSolver
from handover.services.planner.scene import build_scene, sight_line
from handover.shared.messages import Box, Sphere


def test_ten_rotations_with_correct_standoffs():
    Tc = simple_grasp([0.5, 0.1, 0.3])
    poses = candidate_poses(Tc, 0.12)
    assert len(poses) == 10
    assert {(round(ty, 6), round(tz, 6)) for ty, tz, _, _ in poses} == {
        (round(ty, 6), round(tz, 6)) for ty in THETA_Y for tz in THETA_Z}
    assert sorted(set(round(t, 6) for t in THETA_Y)) == sorted(round(x * math.pi / 8, 6) for x in (-2, -1, 0, 1, 2))
    for ty, tz, Tg, Ts in poses:
        np.testing.assert_allclose(Tg[:3, 3], Tc[:3, 3], atol=1e-12)  # rotation about the TCP
        # the standoff is 12 cm back along the candidate's own approach axis, same orientation
        np.testing.assert_allclose(Ts[:3, 3], Tg[:3, 3] - 0.12 * Tg[:3, 2], atol=1e-12)
        np.testing.assert_allclose(Ts[:3, :3], Tg[:3, :3], atol=1e-12)
        # the tilt is about the closing axis: the closing axis is unchanged up to the flip
        assert abs(abs(Tg[:3, 1] @ Tc[:3, 1]) - 1) < 1e-9
        assert math.isclose(math.acos(np.clip(Tg[:3, 2] @ Tc[:3, 2], -1, 1)), abs(ty), abs_tol=1e-9)


def _single(req, index=7):
    planner = Planner()
    base = planner.base_grasp(req)
    ty, tz, Tg, Ts = candidate_poses(base, planner.settings.standoff_m)[index]
    scene = build_scene(list(req.obstacles), planner.settings.padding_m,
                        _camera(req), np.array(req.object_pose.position))
    return evaluate(Candidate(index, ty, tz, Tg, Ts), np.array(req.q_start), IKSolver(seed=0), scene), Tg, Ts


def _camera(req):
    from handover.services.planner.scene import camera_position
    return camera_position(req)


def _feasible_request():
    rng = np.random.default_rng(5)
    for _ in range(20):
        req = handover_request(rng, "pinch-top")
        res = Planner().plan(req)
        if res.ok:
            return req, res
    raise AssertionError("no feasible handover scene in 20 draws")


def test_an_obstacle_on_a_candidate_marks_it_in_collision():
    req, res = _feasible_request()
    k = res.chosen
    cand = res.candidates[k]
    assert cand.outcome == "ok"
    # a ball on the chosen standoff pose, then on the wrist link above the grasp
    stand = cand.standoff_pose.position
    blocked = req.model_copy(update={"obstacles": list(req.obstacles) + [Sphere(name="ball", center=stand, radius=0.03)]})
    out, _, _ = _single(blocked, k)
    assert out.outcome == "in_collision", out.detail
    out_free, _, _ = _single(req, k)
    assert out_free.outcome == "ok", out_free.detail


def test_occluding_candidates_are_rejected():
    req, res = _feasible_request()
    k = res.chosen
    _, Tg, Ts = _single(req, k)
    # a camera placed right behind the standoff, looking along the approach at the block:
    # the arm stands in its line of sight
    eye = Ts[:3, 3] - 0.35 * Tg[:3, 2]
    cam = np.eye(4)
    cam[:3, 3] = eye
    obstacles = [o for o in req.obstacles if o.name != "camera"] + [Box(name="camera", pose=matrix_pose(cam), size=(0.02, 0.02, 0.02))]
    out, _, _ = _single(req.model_copy(update={"obstacles": obstacles}), k)
    assert out.outcome == "occludes_camera", out.detail


def test_sight_line_stops_short_of_the_block():
    a, b, r = sight_line(np.zeros(3), np.array([1.0, 0, 0]), 0.06, 0.01)
    assert np.isclose(b[0], 0.94) and np.isclose(a[0], 0.06) and r == 0.01
    assert sight_line(np.zeros(3), np.array([0.05, 0, 0]), 0.06, 0.01) is None


def test_canonical_grasp_of_a_feasible_result_holds_the_block():
    req, res = _feasible_request()
    cand = res.candidates[res.chosen]
    g = np.array(cand.grasp_pose.position)
    assert np.linalg.norm(g - np.array(req.object_pose.position)) < 0.03
    # the standoff is the configured distance back along the approach
    assert math.isclose(np.linalg.norm(np.array(cand.standoff_pose.position) - g), Planner().settings.standoff_m, abs_tol=1e-6)


def test_bad_requests_name_the_problem():
    rng = np.random.default_rng(1)
    req = handover_request(rng, "pinch-side")
    p = Planner()
    with pytest.raises(ValueError, match="empty-hand"):
        p.plan(req.model_copy(update={"label": "waiting"}))
    with pytest.raises(ValueError, match="needs label"):
        p.plan(req.model_copy(update={"label": None}))
    with pytest.raises(ValueError, match="hand_pose"):
        p.plan(req.model_copy(update={"hand_pose": None}))
    with pytest.raises(ValueError, match="joint 4"):
        p.plan(req.model_copy(update={"q_start": (0, 0, 0, 0.5, 0, 1, 0)}))
    far = req.object_pose.model_copy(update={"position": (0.1, 0.9, 0.3)})
    with pytest.raises(ValueError, match="block"):
        p.plan(req.model_copy(update={"object_pose": far}))


def test_the_path_ends_with_a_straight_lead_in_and_a_shorter_one_when_the_full_one_is_blocked():
    """Under blocks held from above (lifting, pinch-top) the full 12 cm lead-in from below
    often ends in the table; the planner then tries 6 cm before giving up the lead-in. Every
    chosen lead-in is straight: the TCP's last stretch to the standoff lies on the approach
    axis."""
    from handover.shared.panda import tcp_pose

    planner = Planner()
    rng = np.random.default_rng(3)
    used = set()
    for _ in range(12):
        res = planner.plan(handover_request(rng, "lifting"))
        if not res.ok:
            continue
        chosen = next(c for c in res.candidates if c.index == res.chosen)
        lead = next((m for m in (0.12, 0.06) if f"then {m:.2f} m straight in" in chosen.detail), None)
        if lead is None:
            continue
        used.add(lead)
        Ts, Tg = _pose(chosen.standoff_pose), _pose(chosen.grasp_pose)
        axis = (Tg[:3, 3] - Ts[:3, 3]) / np.linalg.norm(Tg[:3, 3] - Ts[:3, 3])
        path = np.asarray(res.trajectory.positions)
        tcp = np.array([tcp_pose(q)[:3, 3] for q in path])
        back = (Ts[:3, 3] - tcp) @ axis  # how far before the standoff, along the approach
        k = len(tcp)  # the trailing samples that lie less than the lead-in before the standoff
        while k > 0 and -1e-3 <= back[k - 1] <= lead - 0.005:
            k -= 1
        tail = tcp[k:]
        assert len(tail) >= 2 and back[k:].max() > lead - 0.02  # the whole lead-in, not a piece
        off = (tail - Ts[:3, 3]) - np.outer((tail - Ts[:3, 3]) @ axis, axis)
        assert np.linalg.norm(off, axis=1).max() < 0.003
    assert used == {0.12, 0.06}


def _pose(p):
    from handover.shared.geometry import pose_matrix

    return pose_matrix(p)


def test_the_widened_set_is_ranked_by_departure_and_leaves_out_the_ten():
    from handover.services.planner.candidates import departure, rotations, widened_poses

    Tc = simple_grasp([0.5, 0.1, 0.3])
    wide = widened_poses(Tc, 0.10, 0.06)
    deps = [w.departure for w in wide]
    assert all(b >= a - 1e-9 for a, b in zip(deps[:-1], deps[1:])) and deps[0] == pytest.approx(0.0)
    for w in wide:  # the departure is the rotation from the canonical frame, half-turn symmetric
        assert departure(w.grasp[:3, :3], Tc[:3, :3]) == pytest.approx(w.departure)
        np.testing.assert_allclose(w.grasp[:3, 3], Tc[:3, 3], atol=1e-12)  # still about the TCP
        np.testing.assert_allclose(w.standoff[:3, 3], w.grasp[:3, 3] - w.standoff_m * w.grasp[:3, 2], atol=1e-12)
        assert not (w.standoff_m == 0.10 and w.theta_x == 0.0 and (w.theta_y, w.theta_z) in set(rotations()))
    # at equal departure the full standoff comes first; no turn of pi/2 (it would close on the held faces)
    for a, b in zip(wide[:-1], wide[1:]):
        if round(a.departure, 9) == round(b.departure, 9):
            assert a.standoff_m >= b.standoff_m
    assert max(deps) <= 3 * math.pi / 8 + 1e-9
    for w in wide:
        assert abs(abs(w.grasp[:3, 1] @ Tc[:3, 1]) - 1) < 1 - math.cos(math.pi / 4) + 1e-9


def test_the_shallow_grasps_back_out_to_the_least_depth_and_rank_after_the_deep_ones():
    from handover.services.planner import core
    from handover.services.planner.candidates import rotations, widened_poses
    from handover.shared import taxonomy

    rng = np.random.default_rng(8)
    req = handover_request(rng, "on-open-palm", block_size=(0.038, 0.038, 0.038))
    p = Planner()
    base, block, T_obj = p.base_grasp(req), p.block(req), _pose(req.object_pose)
    back = core._shallower(base, block, T_obj)
    assert back == pytest.approx(0.015 - taxonomy.GRASP_DEPTH_MIN)  # a 3.8 cm block: 1.5 cm deep, out to 7 mm
    assert core._shallower(base, None, T_obj) == 0.0  # no block known: no depth to change
    wide = widened_poses(base, 0.10, 0.06, back)
    shallow = [w for w in wide if w.shallow_m > 0]
    assert sorted((w.theta_y, w.theta_z) for w in shallow) == sorted(rotations())
    for w in shallow:  # each of the ten, moved back along its own approach, the TCP 7 mm past the face
        deep = taxonomy.extent_along(block[0], block[1], w.grasp[:3, 2])
        past = 0.5 * deep - (T_obj[:3, 3] - w.grasp[:3, 3]) @ w.grasp[:3, 2]
        if w.theta_y == 0.0:
            assert past == pytest.approx(taxonomy.GRASP_DEPTH_MIN, abs=1e-9)
        np.testing.assert_allclose(w.grasp[:3, 3], (base @ translation_back(w, back))[:3, 3], atol=1e-9)
    # the canonical orientation's shallow grasp comes before any turned candidate, after the deep ones
    first = next(i for i, w in enumerate(wide) if w.shallow_m > 0)
    assert wide[first].departure == pytest.approx(0.0)
    assert all(w.departure == pytest.approx(0.0) for w in wide[:first])
    plain, deep = widened_poses(base, 0.10, 0.06), [w for w in wide if w.shallow_m == 0]
    assert len(plain) == len(deep) and all(np.array_equal(a.grasp, b.grasp) for a, b in zip(plain, deep))


def translation_back(w, d):
    from handover.services.planner.geometry import rot_y, rot_z, translation

    return rot_y(w.theta_y) @ rot_z(w.theta_z) @ translation(0.0, 0.0, -d)


def test_the_widened_set_is_tried_only_when_the_ten_fail_and_stops_at_the_first_plan():
    planner = Planner()
    rng = np.random.default_rng(3)
    # a block offered at 25 cm in a pinch-top grasp: one of the ten plans, nothing more is looked at
    res = planner.plan(handover_request(rng, "pinch-top", height=0.25))
    assert res.ok and len(res.candidates) == 10 and res.chosen < 10
    # a lifting block 20 cm over the table: every one of the ten, from below, ends in the table
    # or the hand; the widened set finds one, and nothing after it is evaluated. (Every path to
    # the widened candidates that are feasible here swings within 20 cm of the palm outside
    # their approach: with the executive's keep-out the request is refused for it, and without
    # it the widening itself is what this test looks at.)
    req = handover_request(rng, "lifting", height=0.20)
    kept = planner.plan(req)
    assert not kept.ok and any(c.outcome == "plan_failed" and "passes within 0.20 m of a hand" in c.detail
                               for c in kept.candidates)
    res = planner.plan(req.model_copy(update={"keep_out": None}))
    assert res.ok, res.error
    ten = [c for c in res.candidates if c.index < 10]
    assert len(ten) == 10 and all(c.outcome != "ok" or "chosen" not in c.detail for c in ten)
    assert res.chosen >= 10 and res.candidates[-1].index == res.chosen
    wide = [c for c in res.candidates if c.index >= 10]
    assert [c.index for c in wide] == list(range(10, 10 + len(wide)))
    assert all("widened" in c.detail for c in wide)


def test_object_size_sets_the_opening_the_depth_and_the_block_obstacle():
    from handover.services.planner.candidates import opening
    from handover.shared import taxonomy

    rng = np.random.default_rng(8)
    small = handover_request(rng, "on-open-palm", block_size=(0.03, 0.03, 0.03))
    big = small.model_copy(update={"object_size": (0.05, 0.06, 0.045)})
    p = Planner()
    for req, size in ((small, (0.03, 0.03, 0.03)), (big, (0.05, 0.06, 0.045))):
        base = p.base_grasp(req)
        R, c = _pose(req.object_pose)[:3, :3], np.array(req.object_pose.position)
        deep = taxonomy.extent_along(R, np.array(size), base[:3, 2])
        # the TCP sits on the approach through the centre, min(1.5 cm, 40 %) past the near face
        back = (c - base[:3, 3]) @ base[:3, 2]
        assert back == pytest.approx(0.5 * deep - min(0.015, 0.4 * deep), abs=1e-9)
        assert np.linalg.norm(np.cross(c - base[:3, 3], base[:3, 2])) < 1e-9
        across = taxonomy.extent_along(R, np.array(size), base[:3, 1])
        assert opening(base, p.block(req)) == pytest.approx(across + 0.02)
    assert opening(p.base_grasp(big), p.block(big)) > opening(p.base_grasp(small), p.block(small))
    # the block obstacle takes the measured size
    from handover.services.planner.scene import with_block_size
    blk = next(o for o in with_block_size(list(big.obstacles), big.object_size) if o.name == "block")
    assert tuple(blk.size) == (0.05, 0.06, 0.045)
    # a block wider across every closing axis than the fingers open: refused, and said why
    huge = small.model_copy(update={"object_size": (0.09, 0.09, 0.09)})
    res = p.plan(huge)
    assert not res.ok and all(c.outcome == "in_collision" and "fingers open" in c.detail for c in res.candidates)
    assert "narrower side" in res.advice


def test_a_finger_on_the_faces_the_gripper_closes_on_refuses_the_grasp():
    # a fingertip on the block's face, across the closing axis: the open gripper clears it (its
    # fingers are 4 cm out), the closing pads would sweep into it
    from handover.services.planner.candidates import closing_touch, opening
    from handover.shared import taxonomy

    req, res = _feasible_request()
    k = res.chosen
    planner = Planner()
    block = planner.block(req)
    ty, tz, Tg, Ts = candidate_poses(planner.base_grasp(req), planner.settings.standoff_m)[k]
    across = opening(Tg, block) - taxonomy.GRASP_CLEARANCE
    assert across < 0.05  # room for the fingertip between the face and the open finger
    tip = Tg[:3, 3] + Tg[:3, 1] * (across / 2 + 0.04) / 2
    touched = req.model_copy(update={"obstacles": list(req.obstacles) + [Sphere(name="fingers", center=tuple(tip), radius=0.002)]})
    scene = build_scene(list(touched.obstacles), planner.settings.padding_m, _camera(touched), np.array(req.object_pose.position))
    assert not scene.gripper_grasp.touches(Tg, 0.08)  # the open gripper alone clears it
    w = closing_touch(scene.gripper_grasp, Tg, across, 0.08)
    assert w is not None and across <= w < 0.08
    out = evaluate(Candidate(k, ty, tz, Tg, Ts), np.array(req.q_start), IKSolver(seed=0), scene, block=block)
    assert out.outcome == "in_collision" and "closing fingers" in out.detail
    # the same finger behind the block, off the closing path, leaves the grasp as it was
    behind = Tg[:3, 3] + Tg[:3, 2] * (taxonomy.extent_along(block[0], block[1], Tg[:3, 2]) + 0.03)
    clear = req.model_copy(update={"obstacles": list(req.obstacles) + [Sphere(name="fingers", center=tuple(behind), radius=0.004)]})
    scene = build_scene(list(clear.obstacles), planner.settings.padding_m, _camera(clear), np.array(req.object_pose.position))
    assert closing_touch(scene.gripper_grasp, Tg, across, 0.08) is None
    assert evaluate(Candidate(k, ty, tz, Tg, Ts), np.array(req.q_start), IKSolver(seed=0), scene, block=block).outcome == "ok"


def test_the_gripper_check_answers_as_fresh_gripper_objects_do():
    # GripperCheck moves nine prebuilt coal objects and skips parts whose bounding sphere meets
    # no obstacle's box; the answer must be that of the gripper's shapes built anew at the pose
    import coal

    from handover.shared.panda import gripper_collision_objects

    req, _ = _feasible_request()
    planner = Planner()
    scene = build_scene(list(req.obstacles), planner.settings.padding_m, _camera(req), np.array(req.object_pose.position))
    check = scene.gripper_grasp
    base = planner.base_grasp(req)
    rng = np.random.default_rng(4)
    hits = 0
    for k in range(300):
        T = base @ candidate_poses(np.eye(4), 0.1)[k % 10][2]
        T = T.copy()
        T[:3, 3] += rng.normal(0, 0.03, 3)
        width = float(rng.uniform(0, 0.08))
        ref = any(coal.collide(part, obj, coal.CollisionRequest(), coal.CollisionResult())
                  for part in gripper_collision_objects(T, width) for obj in check._objects)
        assert check.touches(T, width) == ref
        hits += ref
    assert 10 < hits < 290  # both answers were tested
