"""The block measured from the crop (services/classifier/block.py): rendered crops of known boxes."""

from pathlib import Path

import numpy as np
import pytest

from handover.services.classifier.block import (
    BLOCK_MARGIN,
    BLOCK_RANGE,
    FINGER_REACH,
    MAX_FINGER_POINTS,
    BlockFit,
    fit_block,
    hand_points,
)
from handover.services.classifier.model import DEFAULT_MODEL, GraspModel
from handover.shared.handcrop import crop_hand
from handover.world.camera import NFOV_UNBINNED, Primitives, render_depth
from handover.world.scene import look_at

INTR = NFOV_UNBINNED.intrinsics()


def _rot(axis, deg):
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.radians(deg) * np.asarray(axis, float)).as_matrix()


def _scene(block_c, block_R, block_size, palm=True):
    """A palm-sized slab (the hand) under a block, in the camera frame; the wrist frame of the
    slab has z out of the palm towards the block."""
    Rw = block_R
    T_wrist = np.eye(4)
    T_wrist[:3, :3] = Rw
    # the palm slab lies 1.5 cm + half the block below the block's centre along the wrist z
    palm_c = np.asarray(block_c) - Rw[:, 2] * (block_size[2] / 2 + 0.0125)
    T_wrist[:3, 3] = palm_c - Rw[:, 0] * 0.07
    box_c = [block_c] + ([palm_c] if palm else [])
    box_R = [block_R] + ([Rw] if palm else [])
    box_h = [np.asarray(block_size) / 2] + ([np.array([0.09, 0.045, 0.0125])] if palm else [])
    prims = Primitives(box_c=np.array(box_c), box_R=np.array(box_R), box_h=np.array(box_h))
    z = render_depth(prims, INTR)
    depth = np.where(z > 0, np.rint(z * 1000), 0).astype(np.uint16)
    return depth, T_wrist, palm_c


@pytest.mark.parametrize("size,tilt", [((0.04, 0.04, 0.04), 0.0), ((0.03, 0.05, 0.035), 25.0), ((0.055, 0.03, 0.045), -35.0)])
def test_a_rendered_block_is_measured_to_a_few_millimetres(size, tilt):
    # the camera looks down at 35 degrees at a block 0.7 m away; the block is turned about the
    # palm normal so two or three of its faces show
    T_cam = look_at((0.0, -0.45, 0.55), (0.0, 0.0, 0.0))  # camera in a frame where the block is at the origin
    R_block_world = _rot((0, 0, 1), 30.0 + tilt)
    T_cw = np.linalg.inv(T_cam)
    c = T_cw[:3, :3] @ np.zeros(3) + T_cw[:3, 3]
    R = T_cw[:3, :3] @ R_block_world
    depth, T_wrist, palm_c = _scene(c, R, size)
    crop = crop_hand(depth, INTR.fx, INTR.fy, INTR.cx, INTR.cy, palm_c, 0.15, 512, np.random.default_rng(0))
    assert crop.ok
    nominal = c + R[:, 0] * 0.01 - R[:, 1] * 0.01  # the class's nominal place, 1.4 cm off
    fit = fit_block(crop.points + crop.center, T_wrist, nominal)
    assert fit is not None
    assert np.linalg.norm(fit.T[:3, 3] - c) < 0.006, fit.T[:3, 3] - c
    # the axes: each fitted axis is one of the block's (up to sign)
    A = np.abs(fit.T[:3, :3].T @ R)
    assert np.all(A.max(axis=1) > 0.98)
    order = A.argmax(axis=1)
    assert np.all(np.abs(fit.size - np.asarray(size)[order]) < 0.005), (fit.size, np.asarray(size)[order])
    assert fit.hidden_axis is None and fit.sigma_m < 0.005


def test_a_block_seen_face_on_gets_its_hidden_depth_guessed_and_a_wider_sigma():
    # the camera straight along the block's x axis: one face, 4 x 4 cm, its depth unseen
    size = (0.05, 0.04, 0.04)
    c = np.array([0.0, 0.0, 0.7])
    R = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])  # block x along the optical axis
    depth, T_wrist, _ = _scene(c, R, size, palm=False)
    crop = crop_hand(depth, INTR.fx, INTR.fy, INTR.cx, INTR.cy, c - np.array([0, 0, 0.03]), 0.15, 512, np.random.default_rng(0))
    # the wrist frame's z along the block's z so that "off the palm" keeps the block
    T_wrist[:3, 3] = c - R[:, 2] * 0.05
    fit = fit_block(crop.points + crop.center, T_wrist, c)
    assert fit is not None and fit.hidden_axis == 0
    # the seen face measured, the depth set to the mean of the seen sides (4 cm), the centre
    # half of it behind the face
    assert abs(abs(fit.T[:3, 0] @ [0, 0, 1]) - 1) < 1e-3
    assert fit.size[0] == pytest.approx(0.04, abs=0.003)
    assert sorted(fit.size[1:]) == pytest.approx([0.04, 0.04], abs=0.004)
    face_z = c[2] - 0.025
    assert fit.T[2, 3] == pytest.approx(face_z + 0.02, abs=0.003)
    assert fit.sigma_m >= (BLOCK_RANGE[1] - BLOCK_RANGE[0]) / np.sqrt(12) / 2


def _box_gap(P, c, R, size):
    """Distance of each point to a box (0 inside)."""
    local = (np.asarray(P) - c) @ R
    return np.linalg.norm(np.maximum(np.abs(local) - 0.5 * np.asarray(size), 0.0), axis=1)


def test_the_fingers_on_the_block_are_found_and_the_block_itself_is_not():
    # a block on the palm with a fingertip (a 8 mm capsule) lying across its front face's upper
    # edge, where a pinch's fingertip sits; the camera looks down at the front face
    T_cam = look_at((0.0, -0.45, 0.55), (0.0, 0.0, 0.0))
    T_cw = np.linalg.inv(T_cam)
    size = np.array([0.04, 0.04, 0.04])
    R = T_cw[:3, :3] @ _rot((0, 0, 1), 30.0)
    c = T_cw[:3, 3]
    _, _, palm_c = _scene(c, R, size)
    front = -R[:, 1] if (R[:, 1] @ c) > 0 else R[:, 1]  # the face turned to the camera, along block y
    a = c + front * (0.02 + 0.008) + R[:, 2] * 0.012 - R[:, 0] * 0.03
    b = a + R[:, 0] * 0.06
    prims = Primitives(cap_a=np.array([a]), cap_b=np.array([b]), cap_r=np.array([0.008]),
                       box_c=np.array([c, palm_c]), box_R=np.array([R, R]),
                       box_h=np.array([size / 2, [0.09, 0.045, 0.0125]]))
    z = render_depth(prims, INTR)
    depth = np.where(z > 0, np.rint(z * 1000), 0).astype(np.uint16)
    crop = crop_hand(depth, INTR.fx, INTR.fy, INTR.cx, INTR.cy, palm_c, 0.15, 2048, np.random.default_rng(0))
    points = crop.points + crop.center
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, c
    fit = BlockFit(T, size, 0.002, 300, None)  # the block as fitted right (fit_block's own tests judge the fit)
    H = hand_points(points, fit)
    assert 0 < len(H) <= MAX_FINGER_POINTS
    # the finger is found: some points lie on its axis (within its radius), all along it
    from handover.world.robot import point_segment_distances

    on_finger = point_segment_distances(H, a[None], b[None])[:, 0] < 0.008
    assert on_finger.sum() >= 3
    along = (H[on_finger] - a) @ R[:, 0]
    assert along.max() - along.min() > 0.03
    # and nothing of the block: no point inside it (moved behind the surface it saw, a point may
    # come nearer the block than BLOCK_MARGIN, not into it), none beyond the reach of its surface
    gap = _box_gap(H, c, R, size)
    assert np.all(gap > 0.0) and np.all(gap <= FINGER_REACH + 0.01)
    # the visible surface itself (not moved) keeps BLOCK_MARGIN, up to the thinning's averaging
    assert np.median(_box_gap(hand_points(points, fit, depth=0.0), c, R, size)) > BLOCK_MARGIN
    # without the finger, what is near the block is the palm under it, and nothing on the finger's place
    depth2, _, _ = _scene(c, R, size)
    crop2 = crop_hand(depth2, INTR.fx, INTR.fy, INTR.cx, INTR.cy, palm_c, 0.15, 2048, np.random.default_rng(0))
    H2 = hand_points(crop2.points + crop2.center, fit)
    assert not (point_segment_distances(H2, a[None], b[None])[:, 0] < 0.008).any()


def test_a_hand_without_a_block_measures_nothing():
    c = np.array([0.0, 0.0, 0.7])
    R = look_at((0.0, -0.45, 0.55), (0.0, 0.0, 0.0))[:3, :3].T
    depth, T_wrist, palm_c = _scene(c, R, (0.04, 0.04, 0.04))
    # erase the block: render the palm alone
    prims = Primitives(box_c=np.array([palm_c]), box_R=np.array([R]), box_h=np.array([[0.09, 0.045, 0.0125]]))
    z = render_depth(prims, INTR)
    depth = np.where(z > 0, np.rint(z * 1000), 0).astype(np.uint16)
    crop = crop_hand(depth, INTR.fx, INTR.fy, INTR.cx, INTR.cy, palm_c, 0.15, 512, np.random.default_rng(0))
    assert crop.ok and fit_block(crop.points + crop.center, T_wrist, c) is None


def test_the_measured_block_on_unseen_subjects_beats_the_nominal_place_at_the_median():
    from handover.services.classifier.training.evaluate import evaluate_block

    r = evaluate_block(GraspModel.load(DEFAULT_MODEL), first_subject=10, subjects=1, per_class=2)
    # some crops are measured (faces that fingers cover are refused: they fall back on the
    # nominal place), the measured ones and the place the tasker uses beat the nominal place
    assert r["measured"] >= 0.3 * r["n"]
    assert r["position_cm"]["p50"] < r["nominal_position_cm"]["p50"]
    assert r["used_position_cm"]["p50"] < r["nominal_position_cm"]["p50"]
    assert r["size_mm"]["p50"] < 10.0


def test_a_face_the_points_do_not_fill_is_fingers_and_measures_nothing(monkeypatch):
    # two crops the closed-loop bench captured with the world's truth (seed 0, attentive; see
    # tests/data/block_crops.npz): a 2.5 cm block hidden in a pinch, where RANSAC's front face
    # lies on the fingers, and a 3.4 x 4.9 x 3.8 cm block seen whole
    from handover.services.classifier import block

    data = np.load(Path(__file__).parent / "data" / "block_crops.npz")

    def fit(name):
        return fit_block(data[f"{name}_points"].astype(float), data[f"{name}_T_wrist"], data[f"{name}_nominal"])

    def error(f, name):
        return float(np.linalg.norm(f.T[:3, 3] - data[f"{name}_T_true"][:3, 3]))

    face = fit("face")
    assert face is not None and face.fill >= block.FILL_MIN and error(face, "face") < 0.006
    assert fit("fingers") is None
    monkeypatch.setattr(block, "FILL_MIN", 0.0)  # without the rule: a box on the fingers, cm off
    fingers = fit("fingers")
    assert fingers is not None and fingers.fill < 0.3 and error(fingers, "fingers") > 0.03


def test_the_block_evaluation_renders_in_the_mode_it_is_given():
    from handover.services.classifier.training.evaluate import evaluate_block

    net = GraspModel.load(DEFAULT_MODEL)
    r = evaluate_block(net, first_subject=10, subjects=1, per_class=1, depth_mode="WFOV_2X2BINNED")
    assert r["depth_mode"] == "WFOV_2X2BINNED" and r["n"] > 0
    with pytest.raises(ValueError, match="unknown depth mode"):
        evaluate_block(net, first_subject=10, subjects=1, per_class=1, depth_mode="NFOV_4X4")
