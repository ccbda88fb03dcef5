"""The classifier core on the bundled recording, and the reasons it gives when it cannot classify."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from handover.services.classifier.arch import INPUT_NAMES
from handover.services.classifier.core import SIDES, Classifier
from handover.services.classifier.features import gravity_aligned, network_inputs
from handover.services.classifier.model import DEFAULT_MODEL, GraspModel
from handover.shared.body import HAND_JOINTS
from handover.shared.feed import open_feed
from handover.shared.geometry import matrix_pose, pose_matrix, quat_xyzw
from handover.shared.handcrop import crop_hand
from handover.shared.messages import BodyFrame, DepthFrame, Truth

FEED = DEFAULT_MODEL.parents[1] / "data" / "hold-pinch-side.mcap"


@pytest.fixture(scope="module")
def frames():
    with open_feed(FEED) as reader:
        seq = list(reader.frames())
    return seq[-1].info, [{DepthFrame: f.depth, BodyFrame: f.body, Truth: f.truth} for f in seq]


@pytest.fixture(scope="module")
def core():
    return Classifier(GraspModel.load(DEFAULT_MODEL))


def test_the_held_block_is_classified_on_the_recording(core, frames):
    info, seq = frames
    hits = 0
    for f in seq:
        est = {e.side: e for e in core.classify(f[DepthFrame], f[BodyFrame], info)}
        assert set(est) == {"left", "right"}
        truth = {h.side: h for h in f[Truth].hands}["right"]
        right = est["right"]
        assert right.status == "ok", right.reason
        assert len(right.probabilities) == 7 and abs(sum(right.probabilities) - 1) < 1e-6 and right.entropy >= 0
        assert np.linalg.norm(np.subtract(right.hand_position, truth.hand_position)) < 0.06
        hits += right.label == truth.label
        if right.hand_has_obj:
            assert right.grasp_pose is not None and right.hand_pose is not None
    assert hits >= 0.9 * len(seq), f"{hits}/{len(seq)} frames labelled {truth.label}"


def test_no_body_means_no_hand(core, frames):
    info, seq = frames
    f = seq[0]
    out = core.classify(f[DepthFrame], BodyFrame(stamp_ns=f[DepthFrame].stamp_ns, bodies=[]), info)
    assert [(e.side, e.status, e.label) for e in out] == [("left", "no_hand", None), ("right", "no_hand", None)]
    assert all("no body" in e.reason for e in out)


def _body_with(f, **change):
    body = f[BodyFrame].bodies[0]
    arrays = {"positions": body.positions.copy(), "confidence": body.confidence.copy()}
    for k, fn in change.items():
        fn(arrays[k])
    return BodyFrame(stamp_ns=f[BodyFrame].stamp_ns, bodies=[body.model_copy(update=arrays)])


def test_unseen_far_and_empty_hands_say_why(core, frames):
    info, seq = frames
    f = seq[5]
    low = core.classify(f[DepthFrame], _body_with(f, confidence=lambda c: c.__setitem__(15, 0)), info)
    assert {e.side: e.status for e in low}["right"] == "low_confidence"
    behind = core.classify(f[DepthFrame], _body_with(f, positions=lambda p: p.__setitem__(15, [0.0, 0.0, -0.5])), info)
    assert {e.side: e.status for e in behind}["right"] == "out_of_range"
    blank = f[DepthFrame].model_copy(update={"depth": np.zeros_like(f[DepthFrame].depth)})
    empty = core.classify(blank, f[BodyFrame], info)
    assert {e.status for e in empty} == {"too_few_points"}
    assert all(e.label is None and e.probabilities is None for e in low + behind + empty if e.status != "ok")


def test_a_frame_that_contradicts_its_camera_info_is_refused(core, frames):
    info, seq = frames
    small = info.model_copy(update={"width": 320})
    with pytest.raises(ValueError, match="camera info says 320x576"):
        core.classify(seq[0][DepthFrame], seq[0][BodyFrame], small)


def test_the_network_ignores_the_order_of_neighbours(core, frames):
    """The sampler gives each centroid's neighbours in index order, not np.argpartition's (the
    order the model was trained with): the network max-pools over them, so its logits must not
    change when each row of neighbours is shuffled (bit for bit where this was written; to
    rounding here, as another CPU's kernels may vectorise a row's tail differently)."""
    info, seq = frames
    R = pose_matrix(info.base_from_camera)[:3, :3]
    rng = np.random.default_rng(0)
    for f in seq[::3]:
        crops = []
        for side in SIDES:
            hand = f[BodyFrame].bodies[0].positions[HAND_JOINTS[side][1]].astype(np.float64)
            c = crop_hand(f[DepthFrame].depth, info.fx, info.fy, info.cx, info.cy, hand, rng=rng)
            crops.append(gravity_aligned(c.sample, R))
        inputs = network_inputs(np.stack(crops))
        shuffled = [rng.permuted(a, axis=-1) if name.startswith("neighbours") else a for name, a in zip(INPUT_NAMES, inputs)]
        assert any(not np.array_equal(a, b) for a, b in zip(inputs, shuffled))
        np.testing.assert_allclose(core.model.logits(shuffled), core.model.logits(inputs), rtol=0, atol=1e-5)


def test_published_poses_are_quat_xyzw():
    """matrix_pose (the hand and grasp poses of every estimate) converts its one matrix on Python
    floats: it must give the batched quat_xyzw's quaternion, half turns and near-identity
    included (the same bits where this was written; to 1e-15 here, as numpy's norm may sum in
    another order on another CPU)."""
    rng = np.random.default_rng(0)
    axes = rng.normal(size=(300, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    R = np.concatenate([
        Rotation.random(2000, random_state=0).as_matrix(),
        Rotation.from_rotvec(axes * np.pi).as_matrix(),
        Rotation.from_rotvec(axes * 1e-7).as_matrix(),
        [np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])],
    ])
    T = np.tile(np.eye(4), (len(R), 1, 1))
    T[:, :3, :3], T[:, :3, 3] = R, rng.normal(size=(len(R), 3))
    for Ti, qi in zip(T, quat_xyzw(R)):
        pose = matrix_pose(Ti)
        np.testing.assert_allclose(pose.orientation, qi, rtol=0, atol=1e-15)
        assert pose.position == tuple(Ti[:3, 3].tolist())


def test_the_held_block_is_measured_on_the_recording(frames):
    from handover.shared.settings import ClassifierSettings

    info, seq = frames
    core = Classifier(GraspModel.load(DEFAULT_MODEL))
    measured = 0
    for f in seq:
        right = {e.side: e for e in core.classify(f[DepthFrame], f[BodyFrame], info)}["right"]
        truth = {h.side: h for h in f[Truth].hands}["right"]
        if right.object_pose is None:
            continue
        measured += 1
        assert np.linalg.norm(np.subtract(right.object_pose.position, truth.object_pose[:3])) < 0.025
        assert all(0.015 < v < 0.09 for v in right.object_size) and right.object_sigma_m >= 0 and right.object_points >= 30
    # most frames: the faces a finger covers unevenly are refused (block.FILL_MIN; 8 of these 30,
    # whose fits were as good as the others, 1.2-1.35 cm off)
    assert measured >= 0.7 * len(seq)
    off = Classifier(GraspModel.load(DEFAULT_MODEL), ClassifierSettings(measure_block=False))
    right = {e.side: e for e in off.classify(seq[0][DepthFrame], seq[0][BodyFrame], info)}["right"]
    assert right.status == "ok" and right.object_pose is None and right.object_size is None


def test_the_bench_worker_times_the_whole_frame_and_the_crop_alone():
    """`handover classifier bench`'s one-thread worker on the real path: a time per frame for
    crop + inference, and one per hand cut for the crop alone (its ``crop`` figure)."""
    from handover.services.classifier.bench import worker_frames

    out = worker_frames(str(DEFAULT_MODEL), str(FEED), 12)
    assert len(out["times_ms"]) == 12 and min(out["times_ms"]) > 0
    assert len(out["crop_ms_per_hand"]) == 12 and min(out["crop_ms_per_hand"]) > 0
    assert np.median(out["crop_ms_per_hand"]) < np.median(out["times_ms"])  # a part of the frame's work
