"""The classifier core on the bundled recording, and the reasons it gives when it cannot classify."""

import numpy as np
import pytest

from services.classifier.core import Classifier
from services.classifier.model import DEFAULT_MODEL, GraspModel
from shared.feed import open_feed
from shared.messages import BodyFrame, DepthFrame, Truth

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
