"""Grasp classes and canonical grasp frames: at each holding class's canonical grasp the
Franka hand (its collision model, handover.shared.panda) keeps clear of the simulated hand and arm."""

import numpy as np
import pytest

from handover.shared.taxonomy import CANONICAL_FRAMES, EMPTY_CLASSES, GRASP_CLASSES, HOLDING_CLASSES, canonical_grasp, canonical_grasp_pose, holds_object
from handover.world.hand import subject
from handover.world.scene import random_scene


def test_classes():
    assert GRASP_CLASSES == ("on-open-palm", "pinch-bottom", "pinch-top", "pinch-side", "lifting", "waiting", "others")
    assert set(CANONICAL_FRAMES) == set(HOLDING_CLASSES)
    assert holds_object("lifting") and not holds_object("waiting")
    with pytest.raises(ValueError):
        holds_object("hug")


def test_grasp_pose_is_a_franka_tcp_frame():
    T = canonical_grasp_pose("on-open-palm", np.eye(4))
    R = T[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(R[:, 2], [0, 0, -1])  # from above, whatever the wrist
    # with a block pose, the closing axis lies on a block axis and the TCP is inside the block
    blk = np.eye(4)
    blk[:3, 3] = (0.07, 0.0, 0.04)
    g = canonical_grasp("pinch-side", np.eye(4), "left", blk, (0.03, 0.04, 0.05))
    assert np.isclose(np.max(np.abs(blk[:3, :3].T @ g.pose[:3, 1])), 1.0)
    local = np.abs(g.pose[:3, 3] - blk[:3, 3])
    assert np.all(local <= np.array([0.015, 0.02, 0.025]) + 1e-9)
    assert 0.03 <= g.width <= 0.08
    for label in EMPTY_CLASSES:
        with pytest.raises(ValueError, match="empty-hand"):
            canonical_grasp_pose(label, np.eye(4))
    with pytest.raises(ValueError, match="T_base_wrist"):
        canonical_grasp_pose("lifting", np.zeros((4, 4)))
    with pytest.raises(ValueError, match="side"):
        canonical_grasp_pose("lifting", np.eye(4), side="up")


def _rot(axis, angle):
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def test_the_five_canonical_frames_differ_in_the_camera_frame():
    """The class, not the wrist, sets the frame: for one hand and block the five classes give
    five different TCP frames, seen from a camera looking across the table; turning the wrist
    about its own axes (the tracker's orientation error, the block still where it was) moves
    none of them."""
    T_base_cam = np.eye(4)
    T_base_cam[:3, :3] = _rot((0, 0, 1), -0.6) @ np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    T_base_cam[:3, 3] = (-0.2, 0.5, 0.6)
    T_cam_base = np.linalg.inv(T_base_cam)
    wrist = np.eye(4)
    wrist[:3, :3] = _rot((0, 0, 1), np.pi)  # reaching towards the robot (-x), palm up
    wrist[:3, 3] = (0.75, 0.05, 0.30)
    blk = np.eye(4)
    blk[:3, 3] = wrist[:3, 3] + (-0.10, 0.01, 0.04)
    frames = {}
    for label in HOLDING_CLASSES:
        T = T_cam_base @ canonical_grasp_pose(label, wrist, "right", blk, (0.04, 0.04, 0.04))
        frames[label] = T[:3, :3]
        for axis in ((1, 0, 0), (0, 1, 0), (0, 0, 1)):
            turned = wrist.copy()
            turned[:3, :3] = wrist[:3, :3] @ _rot(axis, np.radians(25))
            T2 = T_cam_base @ canonical_grasp_pose(label, turned, "right", blk, (0.04, 0.04, 0.04))
            np.testing.assert_allclose(T2, T, atol=1e-9)
    for i, a in enumerate(HOLDING_CLASSES):
        for b in HOLDING_CLASSES[i + 1:]:
            Ra, Rb = frames[a], frames[b]
            # different approach, or the same approach with the fingers closing another way
            same_approach = Ra[:, 2] @ Rb[:, 2] > np.cos(np.radians(10))
            same_closing = abs(Ra[:, 1] @ Rb[:, 1]) > np.cos(np.radians(10))
            assert not (same_approach and same_closing), f"{a} and {b} share a frame"
    # in the base frame: from above, from below, from the side, as the taxonomy table says
    base = {label: T_base_cam[:3, :3] @ R for label, R in frames.items()}
    assert base["on-open-palm"][2, 2] < -0.99 and base["pinch-bottom"][2, 2] < -0.99
    assert base["lifting"][2, 2] > 0.99
    assert np.isclose(base["pinch-top"][2, 2], np.sqrt(0.5), atol=1e-6)
    assert abs(base["pinch-side"][2, 2]) < 1e-9
    # the side approaches come from the block's far side from the hand, towards the hand
    out = blk[:3, 3] - wrist[:3, 3]
    out[2] = 0.0
    assert base["pinch-side"][:, 2] @ out < 0 and base["pinch-top"][:, 2] @ out < 0


def test_the_left_hand_gets_the_same_frame_from_the_same_positions():
    wrist = np.eye(4)
    wrist[:3, 3] = (0.6, 0.0, 0.3)
    blk = np.eye(4)
    blk[:3, 3] = (0.5, 0.05, 0.32)
    for label in HOLDING_CLASSES:
        r = canonical_grasp(label, wrist, "right", blk)
        l = canonical_grasp(label, wrist, "left", blk)
        np.testing.assert_allclose(r.pose, l.pose, atol=1e-12)


@pytest.mark.parametrize("label", HOLDING_CLASSES)
def test_gripper_clears_the_hand_at_the_canonical_grasp(label):
    panda = pytest.importorskip("handover.shared.panda")
    rng = np.random.default_rng(40 + HOLDING_CLASSES.index(label))
    for k in range(4):
        side = ("right", "left")[k % 2]
        sc = random_scene(rng, subject(2, k), label, side)
        st = sc.hands[side]
        T_obj = sc.object_pose(side)
        g = canonical_grasp(label, st.T_base_wrist, side, T_obj, st.pose.block.size)
        skin = sc.hand_skin(side)
        caps = skin.capsule_list()
        # the forearm's first capsules too: the gripper must not touch the arm either
        wrist = st.T_base_wrist[:3, 3]
        elbow = sc.joints[13 if side == "right" else 6]
        f = (elbow - wrist) / np.linalg.norm(elbow - wrist)
        caps.append((wrist + 0.012 * f, wrist + 0.45 * (elbow - wrist), 0.028))
        d = panda.gripper_min_distance(g.pose, g.width, caps, skin.sphere_list())
        assert d > 0.0, f"{label} ({side}, subject {k}): gripper {d * 1000:.1f} mm into the hand"
        # and it does grasp the block: the TCP is inside it
        local = np.linalg.inv(T_obj) @ np.append(g.pose[:3, 3], 1.0)
        assert np.all(np.abs(local[:3]) <= st.pose.block.half + 1e-9)


def test_the_people_the_world_draws_do_not_depend_on_the_robots_grasp_depth(monkeypatch):
    from handover.shared import taxonomy
    from handover.world import poses
    from handover.world.hand import HandModel

    hand = HandModel(subject(0, 3))

    def draw():
        out = []
        for label in HOLDING_CLASSES:
            for k in range(6):
                p = poses.sample_pose(label, hand, "right", np.random.default_rng([7, HOLDING_CLASSES.index(label), k]))
                out.append((p.block.size.copy(), p.block.center.copy(), p.angles.copy()))
        return out

    before = draw()
    monkeypatch.setattr(taxonomy, "GRASP_DEPTH_MAX", 0.0)  # the robot's grasps at the face
    for (s0, c0, a0), (s1, c1, a1) in zip(before, draw()):
        np.testing.assert_array_equal(s0, s1)
        np.testing.assert_array_equal(c0, c1)
        np.testing.assert_array_equal(a0, a1)


def test_pinch_top_centres_its_pads_on_the_free_lower_half_and_clears_the_fingers_by_more(monkeypatch):
    """Pinch-top's ``aim``: the person's fingertips pinch the block's upper half, so the pads
    move down across the approach, onto the lower half, and stay on the block. Against the
    drawn hands (the world's hand model, not the tracker's), the fingers closed on the block
    then keep farther from the person's fingers than with the pads on the approach line through
    the block's centre."""
    import dataclasses

    from handover.shared import panda, taxonomy

    def clearances():
        rng = np.random.default_rng(7)
        out = []
        for k in range(24):
            side = ("right", "left")[k % 2]
            sc = random_scene(rng, subject(3, k), "pinch-top", side)
            st, T_obj = sc.hands[side], sc.object_pose(side)
            g = canonical_grasp("pinch-top", st.T_base_wrist, side, T_obj, st.pose.block.size)
            local = np.linalg.inv(T_obj) @ np.append(g.pose[:3, 3], 1.0)
            assert np.all(np.abs(local[:3]) <= st.pose.block.half + 1e-9), "the TCP left the block"
            across = taxonomy.extent_along(T_obj[:3, :3], np.asarray(st.pose.block.size), g.pose[:3, 1])
            skin = sc.hand_skin(side)
            out.append((panda.gripper_min_distance(g.pose, across, skin.capsule_list(), skin.sphere_list()),
                        g.pose[2, 3] - T_obj[2, 3]))
        return np.array(out)

    aimed = clearances()
    assert CANONICAL_FRAMES["pinch-top"].aim < 0 and np.all(aimed[:, 1] < 0)  # below the block's centre
    monkeypatch.setitem(taxonomy.CANONICAL_FRAMES, "pinch-top", dataclasses.replace(CANONICAL_FRAMES["pinch-top"], aim=0.0))
    centred = clearances()
    assert np.all(aimed[:, 1] <= centred[:, 1] + 1e-9)
    assert aimed[:, 0].min() > 0.0
    assert np.percentile(aimed[:, 0], 10) > np.percentile(centred[:, 0], 10) + 0.003
    assert np.median(aimed[:, 0]) > np.median(centred[:, 0]) + 0.003
