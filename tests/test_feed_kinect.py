"""Recordings of the Azure Kinect ROS driver (docs/kinect.md): the lens model in the crop, the
SDK's joint axes, the missing confidence, rosbag2 folders, the QoS the project's feeds carry,
and end to end: a driver-style recording of a simulated scene classified as well as the
project's own feed of the same scene. And the guard on all of it: the project's own feeds read
and crop exactly as before."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from handover.services.camera_replay.replay import Replay
from handover.services.classifier.core import Classifier
from handover.services.classifier.model import DEFAULT_MODEL, GraspModel
from handover.shared.body import (
    CONFIDENCE_LOW,
    CONFIDENCE_MEDIUM,
    CONFIDENCE_NONE,
    HAND_JOINTS,
    SDK_TO_WRIST,
    SDK_TPOSE_BASIS,
    WRIST_TPOSE,
    Joint,
    sdk_to_wrist_axes,
    wrist_frame,
    wrist_to_sdk_axes,
)
from handover.shared.feed import (
    BODY_TOPIC,
    BUNDLED_FEED,
    CAMERA_INFO_TOPIC,
    DEPTH_TOPIC,
    FEED_TOPICS,
    TF_STATIC_TOPIC,
    FeedError,
    FeedWriter,
    encode_camera_info,
    encode_image,
    encode_markers,
    encode_tf_static,
    feed_start_ns,
    msgdef,
    open_feed,
)
from handover.shared.feed.kinect import OCCLUSION_MARGIN_M, SOURCE_DRIVER, SOURCE_HANDOVER, infer_confidence
from handover.shared.feed.rosbag2 import METADATA_FILE
from handover.shared.geometry import quat_matrix, quat_xyzw
from handover.shared.handcrop import crop_hand, distort, lens_coefficients, project, ray_map, undistort
from handover.shared.messages import BodyFrame, CameraInfo, DepthFrame, GraspEstimate

KINECT_LENS = (0.5404, -0.0278, 6.0e-5, -4.0e-5, -0.0027, 0.8807, 0.1376, -0.0131)
"""k1, k2, p1, p2, k3, k4, k5, k6 of the order an Azure Kinect's factory calibration gives its
NFOV depth camera (about 16 % barrel at the image's border), as the driver writes them."""
KINECT_K = dict(fx=504.1, fy=504.3, cx=322.6, cy=290.4)
"""The real NFOV depth camera's intrinsics (640 x 576): its 75 x 65 degree view comes from the
lens, not from a shorter focal length like the simulator's ideal pinhole."""


# --------------------------------------------------------------------------------------------
# A driver-style recording of a project feed: what a real Kinect behind the driver records


def distorted_depth(depth: np.ndarray, info: CameraInfo, k: dict, lens) -> np.ndarray:
    """The depth image a camera with intrinsics ``k`` and ``lens`` takes of the scene in
    ``depth`` (an ideal pinhole image of ``info``'s intrinsics): each of its pixels looks along
    its undistorted ray and reads the depth (z) of the nearest ideal pixel on that ray."""
    h, w = depth.shape
    rx, ry = ray_map(k["fx"], k["fy"], k["cx"], k["cy"], w, h, lens)
    with np.errstate(invalid="ignore"):
        us = np.rint(info.fx * rx.astype(np.float64) + info.cx)
        vs = np.rint(info.fy * ry.astype(np.float64) + info.cy)
    ok = (us >= 0) & (us < w) & (vs >= 0) & (vs < h)
    out = np.zeros_like(depth)
    out[ok] = depth[vs[ok].astype(int), us[ok].astype(int)]
    return out


def write_driver_bag(src: Path, folder: Path, k: dict = KINECT_K, lens=KINECT_LENS, parts: int = 2, body_dt_ns: int = 15_000_000) -> Path:
    """``src`` (a project feed) as the Azure Kinect ROS driver + ``ros2 bag record`` write it:
    a rosbag2 folder of ``parts`` MCAP files and metadata.yaml, ``rational_polynomial`` camera
    info with ``lens`` (the depth images taken through it), hand orientations in the SDK's joint
    axes, markers without confidence, no project metadata, sequences 0, /tf_static once."""
    folder.mkdir(parents=True)
    with open_feed(src) as reader:
        frames = list(reader.frames())
    chunks = np.array_split(np.arange(len(frames)), parts)
    names = []
    for p, idx in enumerate(chunks):
        name = f"{folder.name}_{p}.mcap"
        names.append(name)
        with open(folder / name, "wb") as f:
            w = Writer(f, compression=CompressionType.ZSTD)
            w.start(profile="ros2", library="rosbag2 (test: driver style)")
            chan = {}
            for topic, type_name in FEED_TOPICS.items():
                sid = w.register_schema(type_name, "ros2msg", msgdef(type_name).encode())
                chan[topic] = w.register_channel(topic, "cdr", sid)
            for i in idx:
                fr = frames[i]
                t = fr.stamp_ns
                info = fr.info.model_copy(update={**k, "distortion_model": "rational_polynomial", "distortion": list(lens)})
                if i == 0:
                    w.add_message(chan[TF_STATIC_TOPIC], log_time=t, publish_time=t, data=encode_tf_static(info))
                w.add_message(chan[CAMERA_INFO_TOPIC], log_time=t, publish_time=t, data=encode_camera_info(info))
                depth = distorted_depth(fr.depth.depth, fr.info, k, lens)
                w.add_message(chan[DEPTH_TOPIC], log_time=t, publish_time=t, data=encode_image(fr.depth.model_copy(update={"depth": depth})))
                sdk = fr.body.model_copy(update={"bodies": [
                    b.model_copy(update={"orientations": wrist_to_sdk_axes(b.orientations)}) for b in fr.body.bodies
                ]})
                # the body tracker finishes after the image is out: its markers are logged later
                w.add_message(chan[BODY_TOPIC], log_time=t + body_dt_ns, publish_time=t + body_dt_ns, data=encode_markers(sdk, confidence=False))
            w.finish()
    (folder / METADATA_FILE).write_text(yaml.safe_dump({"rosbag2_bagfile_information": {
        "version": 5, "storage_identifier": "mcap", "relative_file_paths": names,
        "duration": {"nanoseconds": frames[-1].stamp_ns - frames[0].stamp_ns},
        "starting_time": {"nanoseconds_since_epoch": frames[0].stamp_ns},
        "message_count": 3 * len(frames) + 1, "compression_format": "", "compression_mode": "",
    }}))
    return folder


@pytest.fixture(scope="module")
def scene_feeds(tmp_path_factory):
    """The project's own feed of a simulated scene (grasp-changes from 2 s, 2 s: an open palm
    turning into a pinch from above), and the driver-style recording of the same scene."""
    from handover.world.episodes import record

    d = tmp_path_factory.mktemp("kinect")
    own = d / "own.mcap"
    record("grasp-changes", own, seed=0, duration=2.0, start=2.0, workers=2)
    return own, write_driver_bag(own, d / "driver")


# --------------------------------------------------------------------------------------------
# The lens


def test_lens_coefficients_read_the_ros_models():
    assert lens_coefficients("plumb_bob", []) is None
    assert lens_coefficients("plumb_bob", [0.0] * 5) is None
    assert lens_coefficients("rational_polynomial", [0.0] * 8) is None
    assert lens_coefficients("plumb_bob", [0.1, -0.2, 0.001, 0.002, 0.03]) == (0.1, -0.2, 0.001, 0.002, 0.03, 0.0, 0.0, 0.0)
    assert lens_coefficients("rational_polynomial", KINECT_LENS) == KINECT_LENS
    with pytest.raises(ValueError, match="equidistant.*not supported"):
        lens_coefficients("equidistant", [0.1, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="8 coefficients, got 5"):
        lens_coefficients("rational_polynomial", [0.1, 0, 0, 0, 0])


def test_undistort_inverts_the_kinect_lens_over_the_whole_image():
    u = (np.arange(640) - KINECT_K["cx"]) / KINECT_K["fx"]
    v = (np.arange(576) - KINECT_K["cy"]) / KINECT_K["fy"]
    U, V = np.meshgrid(u, v)
    x, y = undistort(U, V, KINECT_LENS)
    assert not np.isnan(x).any()
    X, Y = distort(x, y, KINECT_LENS)
    assert np.abs((X - U) * KINECT_K["fx"]).max() < 1e-6 and np.abs((Y - V) * KINECT_K["fy"]).max() < 1e-6
    # and it is a real correction: at the border a ray bends by tens of pixels
    assert np.abs(x - U).max() * KINECT_K["fx"] > 50
    # the other way round: ideal points inside the view come back
    rng = np.random.default_rng(0)
    xi, yi = rng.uniform(-0.7, 0.7, 1000), rng.uniform(-0.6, 0.6, 1000)
    bx, by = undistort(*distort(xi, yi, KINECT_LENS), KINECT_LENS)
    assert np.abs(bx - xi).max() < 1e-9 and np.abs(by - yi).max() < 1e-9


def test_rays_past_the_lens_models_reach_are_nan_not_garbage():
    """The simulator's wider pinhole asks for rays the Kinect's model folds back on: none."""
    rx, _ = ray_map(417.0, 452.0, 319.5, 287.5, 640, 576, KINECT_LENS)
    assert np.isnan(rx[0, 0]) and np.isfinite(rx[288, 320])
    assert np.nanmax(np.abs(rx)) < 2.0


def _scene(hand, intr):
    from handover.world.camera import Primitives, render_depth

    h = np.asarray(hand, float)
    prims = Primitives(
        cap_a=h[None] + [[-0.03, 0.0, 0.0]], cap_b=h[None] + [[0.04, 0.01, 0.0]], cap_r=np.array([0.045]),
        box_c=np.array([[0.0, 0.0, h[2] + 0.4]]), box_R=np.eye(3)[None], box_h=np.array([[3.0, 3.0, 0.01]]),
    )  # fmt: skip
    return np.rint(render_depth(prims, intr) * 1000).astype(np.uint16)


@pytest.mark.parametrize("hand", [(0.0, 0.0, 0.7), (0.32, -0.2, 0.8), (-0.3, 0.25, 0.9), (0.45, 0.3, 1.0)])
def test_a_distorted_image_crops_the_points_of_the_undistorted_one(hand):
    """The same scene through the Kinect's lens and through an ideal pinhole: the crop with the
    lens model finds points on the same surfaces (within the resampling's half pixel, ~1 mm);
    read as a pinhole, the distorted image puts the hand's points centimetres off. (Centroids
    differ by a millimetre or two even so: the two cameras sample the surface at different
    densities.)"""
    from scipy.spatial import cKDTree

    from handover.world.camera import NFOV_UNBINNED

    intr = NFOV_UNBINNED.intrinsics()
    ideal = _scene(hand, intr)
    info = CameraInfo(stamp_ns=0, width=640, height=576, fx=intr.fx, fy=intr.fy, cx=intr.cx, cy=intr.cy)
    bent = distorted_depth(ideal, info, KINECT_K, KINECT_LENS)
    a = crop_hand(ideal, intr.fx, intr.fy, intr.cx, intr.cy, hand)
    b = crop_hand(bent, **KINECT_K, hand_xyz=hand, lens=KINECT_LENS)
    naive = crop_hand(bent, **KINECT_K, hand_xyz=hand)
    assert a.ok and b.ok and naive.ok
    pa, pb, pn = (c.points.astype(np.float64) for c in (a, b, naive))
    assert 0.75 < b.n_valid / a.n_valid < 1.4
    assert np.linalg.norm(pa.mean(0) - pb.mean(0)) < 0.004
    assert np.percentile(cKDTree(pa).query(pb)[0], 95) < 0.002 and np.percentile(cKDTree(pb).query(pa)[0], 95) < 0.002
    if hand[0] != 0.0:  # off centre the lens matters
        assert np.median(cKDTree(pa).query(pn)[0]) > 0.005 and np.linalg.norm(pa.mean(0) - pn.mean(0)) > 0.015


def test_no_lens_and_a_zero_lens_crop_bit_identically_on_the_project_feed():
    """The guard: a pinhole (no coefficients, or all zero, of either model) takes the pinhole
    path, so every crop of a simulated feed is the same bits as before the lens existed."""
    zero_lenses = [lens_coefficients("plumb_bob", []), lens_coefficients("plumb_bob", [0.0] * 5),
                   lens_coefficients("rational_polynomial", [0.0] * 8), (0.0,) * 8]
    n = 0
    with open_feed(BUNDLED_FEED) as r:
        for f in list(r.frames())[::3]:
            i = f.info
            for b in f.body.bodies:
                for j in (Joint.HAND_LEFT, Joint.HAND_RIGHT):
                    ref = crop_hand(f.depth.depth, i.fx, i.fy, i.cx, i.cy, b.positions[j], rng=np.random.default_rng(1))
                    for lens in zero_lenses:
                        c = crop_hand(f.depth.depth, i.fx, i.fy, i.cx, i.cy, b.positions[j], rng=np.random.default_rng(1), lens=lens)
                        assert (c.status, c.reason, c.box) == (ref.status, ref.reason, ref.box)
                        assert np.array_equal(c.points, ref.points)
                        assert (c.sample is None and ref.sample is None) or np.array_equal(c.sample, ref.sample)
                        n += 1
    assert n >= 40


# --------------------------------------------------------------------------------------------
# The SDK's joint axes


def _sdk_hand_axes(side: str, distal: np.ndarray, palmar: np.ndarray) -> np.ndarray:
    """A hand's joint axes as the Body Tracking SDK defines them (Microsoft's joint coordinate
    figure): right hand x proximal, y palmar; left hand x distal, y dorsal; z = x x y."""
    x = -distal if side == "right" else distal
    y = palmar if side == "right" else -palmar
    return np.column_stack([x, y, np.cross(x, y)])


def _rot(rng) -> np.ndarray:
    q = rng.normal(size=4)
    return quat_matrix(q / np.linalg.norm(q))


@pytest.mark.parametrize("side", ["left", "right"])
def test_a_hand_in_sdk_axes_converts_to_the_wrist_frame(side):
    """Any hand pose, written in the SDK's documented axes, comes out as the wrist frame:
    x towards the fingers, z out of the palm, y = z x x."""
    rng = np.random.default_rng(7)
    wrist_j, hand_j, tip_j, _ = HAND_JOINTS[side]
    for _ in range(20):
        R = _rot(rng)
        distal, palmar = R[:, 0], R[:, 2]
        q = np.tile([0.0, 0.0, 0.0, 1.0], (32, 1)).astype(np.float32)
        for j in (wrist_j, hand_j, tip_j):
            q[j] = quat_xyzw(_sdk_hand_axes(side, distal, palmar))
        out = sdk_to_wrist_axes(q)
        for j in (wrist_j, hand_j, tip_j):
            W = quat_matrix(out[j])
            np.testing.assert_allclose(W[:, 0], distal, atol=1e-6)  # x to the fingers
            np.testing.assert_allclose(W[:, 2], palmar, atol=1e-6)  # z out of the palm
            np.testing.assert_allclose(W[:, 1], np.cross(palmar, distal), atol=1e-6)
        T = wrist_frame(np.zeros((32, 3)), out, side)
        np.testing.assert_allclose(T[:3, 0], distal, atol=1e-6)
        others = [j for j in range(32) if j not in SDK_TO_WRIST]
        assert np.array_equal(out[others], q[others])  # joints outside the hands pass through


def test_the_t_pose_of_microsofts_sample_is_the_wrist_frames_t_pose():
    """In a T-pose facing the camera, palms down, the SDK's hand joints have the bases of
    Microsoft's Unity sample (right: the camera's axes); converted, they are the wrist frame of
    that pose (x along the arm outwards, z down out of the palm)."""
    for side in ("left", "right"):
        j = HAND_JOINTS[side][0]
        q = np.tile([0.0, 0.0, 0.0, 1.0], (32, 1))
        q[j] = quat_xyzw(SDK_TPOSE_BASIS[f"{side}_hand"])
        W = quat_matrix(sdk_to_wrist_axes(q)[j])
        np.testing.assert_allclose(W, WRIST_TPOSE[side], atol=1e-6)
        assert W[0, 0] == pytest.approx(1.0 if side == "left" else -1.0, abs=1e-6)  # the person's left is the camera's +x
        np.testing.assert_allclose(W[:, 2], [0.0, 1.0, 0.0], atol=1e-6)  # palm down: the camera's +y
    np.testing.assert_array_equal(SDK_TPOSE_BASIS["right_hand"], np.eye(3))
    for B in SDK_TPOSE_BASIS.values():
        assert np.linalg.det(B) == pytest.approx(1.0)


def test_sdk_conversion_round_trips():
    rng = np.random.default_rng(3)
    q = np.array([quat_xyzw(_rot(rng)) for _ in range(32)], np.float32)
    back = sdk_to_wrist_axes(wrist_to_sdk_axes(q))
    for a, b in zip(back, q):
        assert abs(abs(float(np.dot(a, b))) - 1.0) < 1e-6
    with pytest.raises(ValueError, match=r"\(32, 4\)"):
        sdk_to_wrist_axes(np.zeros((31, 4)))


def test_the_project_feed_reads_bit_identically():
    """The project's own feed: detected as such, nothing converted. Every body frame's
    orientations and confidence are the marker values as recorded, the camera as recorded."""
    from mcap_ros2.reader import read_ros2_messages

    raw = {}
    for m in read_ros2_messages(str(BUNDLED_FEED), topics=[BODY_TOPIC]):
        mk = m.ros_msg.markers
        raw[m.log_time_ns] = (
            np.array([[k.pose.orientation.x, k.pose.orientation.y, k.pose.orientation.z, k.pose.orientation.w] for k in mk], np.float32),
            np.array([int(k.text.split("=")[1]) for k in mk], np.uint8),
            np.array([[k.pose.position.x, k.pose.position.y, k.pose.position.z] for k in mk], np.float32),
        )
    with open_feed(BUNDLED_FEED) as r:
        assert r.source == SOURCE_HANDOVER and r.summary.source == SOURCE_HANDOVER
        n = 0
        for it in r.items([BODY_TOPIC, CAMERA_INFO_TOPIC]):
            if isinstance(it.message, CameraInfo):
                assert (it.message.distortion_model, it.message.distortion) == ("plumb_bob", [])
                continue
            ori, conf, pos = raw[it.log_time_ns]
            (b,) = it.message.bodies
            assert np.array_equal(b.orientations, ori) and np.array_equal(b.confidence, conf) and np.array_equal(b.positions, pos)
            n += 1
    assert n == 30


# --------------------------------------------------------------------------------------------
# The confidence the driver does not record


def test_confidence_is_inferred_from_the_depth_image():
    fx = fy = 500.0
    cx, cy = 320.0, 288.0
    depth = np.full((576, 640), 1000, np.uint16)  # a wall at 1 m
    depth[:, :40] = 0  # no reading along the left border
    depth[200:260, 400:460] = 600  # something 0.4 m in front of anything at 1 m
    def px(u, v, z):
        return [(u - cx) / fx * z, (v - cy) / fy * z, z]
    joints = np.array([
        px(320, 288, 1.01),  # on the wall: observed
        px(430, 230, 1.0),  # behind the box: hidden
        px(430, 230, 0.62),  # on the box itself: observed
        px(20, 288, 1.0),  # where the camera reads nothing: not seen
        px(-50, 288, 1.0),  # outside the image
        px(320, 288, 4.5),  # beyond the mode's range
        px(320, 288, 1.0 - OCCLUSION_MARGIN_M * 0.5),  # floating a little in front: observed
    ])
    conf = infer_confidence(joints, depth, fx, fy, cx, cy, None, (0.5, 3.86))
    assert conf.tolist() == [CONFIDENCE_MEDIUM, CONFIDENCE_LOW, CONFIDENCE_MEDIUM, CONFIDENCE_LOW, CONFIDENCE_NONE,
                             CONFIDENCE_NONE, CONFIDENCE_MEDIUM]
    # only the rows asked for are judged against the depth image (the reader: the hands)
    assert infer_confidence(joints, depth, fx, fy, cx, cy, None, (0.5, 3.86), checked=[0]).tolist()[1] == CONFIDENCE_MEDIUM
    # no depth frame to judge by: the projection alone
    assert infer_confidence(joints, None, fx, fy, cx, cy, None, (0.5, 3.86)).tolist()[5] == CONFIDENCE_NONE
    # through the lens: the joint's pixel is where the lens puts it
    joint = np.array([[0.5, 0.0, 1.0]])
    (u,), _ = project(joint, fx, fy, cx, cy, KINECT_LENS)
    assert abs(u - (fx * 0.5 + cx)) > 15
    d2 = np.full((576, 640), 1000, np.uint16)
    d2[:, int(u) - 3:int(u) + 4] = 500  # a pole in front of where the lens images the joint
    assert infer_confidence(joint, d2, fx, fy, cx, cy, KINECT_LENS)[0] == CONFIDENCE_LOW
    assert infer_confidence(joint, d2, fx, fy, cx, cy, None)[0] == CONFIDENCE_MEDIUM


def test_the_hidden_hand_rule_fires_on_a_driver_recording(scene_feeds, tmp_path):
    """The tasker's hidden-hand rule needs LOW, which no driver marker carries. Hide the hand
    behind a board in a driver-style recording: the reader infers LOW and the rule fires; on
    the frames where nothing hides it, it does not."""
    from handover.services.tasker.perception import hidden_by_tracker

    own, _ = scene_feeds
    with open_feed(own) as r:
        frames = list(r.frames())[:6]
    hidden = tmp_path / "hidden.mcap"
    with FeedWriter(hidden) as w:
        for k, f in enumerate(frames):
            depth = f.depth.depth.copy()
            if k % 2:  # a board 0.25 m in front of the palm covers it
                hand = f.body.bodies[0].positions[Joint.HAND_RIGHT].astype(float)
                (u,), (v,) = project(hand[None], f.info.fx, f.info.fy, f.info.cx, f.info.cy)
                depth[max(0, int(v) - 40):int(v) + 40, max(0, int(u) - 40):int(u) + 40] = int((hand[2] - 0.25) * 1000)
            w.write(f.info)
            w.write(f.depth.model_copy(update={"depth": depth}))
            w.write(f.body)
    driver = write_driver_bag(hidden, tmp_path / "hidden_bag", parts=1)
    with open_feed(driver) as r:
        assert r.source == SOURCE_DRIVER
        got = [f.body for f in r.frames()]
    assert len(got) == 6
    for k, body in enumerate(got):
        est = GraspEstimate(stamp_ns=body.stamp_ns, source_stamp_ns=body.stamp_ns, side="right", body_id=body.bodies[0].body_id, status="too_few_points")
        assert hidden_by_tracker(body, "right", est) == bool(k % 2), k
        assert body.bodies[0].confidence[Joint.HAND_RIGHT] == (CONFIDENCE_LOW if k % 2 else CONFIDENCE_MEDIUM)


def test_a_body_frame_logged_before_its_depth_frame_waits_for_it(scene_feeds, tmp_path):
    """Markers logged before the image they belong to (or an empty marker array, nobody
    tracked): judged against their own depth frame all the same, released right after it; the
    empty one passes straight through."""
    own, _ = scene_feeds
    with open_feed(own) as r:
        frames = list(r.frames())[:5]
    src = tmp_path / "src.mcap"
    with FeedWriter(src) as w:
        for k, f in enumerate(frames):
            w.write(f.info)
            w.write(f.depth)
            w.write(f.body if k != 2 else f.body.model_copy(update={"bodies": []}))
    late = write_driver_bag(src, tmp_path / "late", parts=1)
    early = write_driver_bag(src, tmp_path / "early", parts=1, body_dt_ns=-5_000_000)

    def bodies(folder):
        out, seen_depth = [], set()
        with open_feed(folder) as r:
            for it in r.items():
                if isinstance(it.message, DepthFrame):
                    seen_depth.add(it.message.stamp_ns)
                elif isinstance(it.message, BodyFrame):
                    if it.message.bodies:
                        assert it.message.stamp_ns in seen_depth
                    out.append(it.message)
        return out

    a, b = bodies(late), bodies(early)
    assert len(a) == len(b) == 5 and not a[2].bodies and not b[2].bodies
    for x, y in zip(a, b):
        for p, q in zip(x.bodies, y.bodies):
            assert np.array_equal(p.confidence, q.confidence)
    conf = a[0].bodies[0].confidence
    assert conf[Joint.HAND_RIGHT] == CONFIDENCE_MEDIUM  # the presented palm, seen
    assert (conf == CONFIDENCE_MEDIUM).sum() > 16  # the torso and the arms in view


# --------------------------------------------------------------------------------------------
# rosbag2 folders


def test_a_rosbag2_folder_reads_as_its_files_together(scene_feeds, tmp_path):
    own, folder = scene_feeds
    with open_feed(folder) as r:
        assert len(r.files) == 2 and r.source == SOURCE_DRIVER
        assert r.summary.frames == 60 and r.summary.topics[TF_STATIC_TOPIC].count == 1
        assert feed_start_ns(folder) == r.summary.start_ns  # the earliest of its files'
        depth_seqs = [it.message.seq for it in r.items([DEPTH_TOPIC])]
        info = next(it.message for it in r.items([CAMERA_INFO_TOPIC]))
    assert depth_seqs == list(range(60))  # rosbag2's zero sequences: the index across both files
    assert info.distortion_model == "rational_polynomial" and tuple(info.distortion) == KINECT_LENS
    # the same recording as one bare file reads the same
    one = write_driver_bag(own, tmp_path / "one", parts=1)
    with open_feed(folder) as a, open_feed(one / "one_0.mcap") as b:
        for x, y in zip(a.items(), b.items(), strict=True):
            assert x.topic == y.topic and x.log_time_ns == y.log_time_ns
            if isinstance(x.message, DepthFrame):
                assert np.array_equal(x.message.depth, y.message.depth)
            elif isinstance(x.message, BodyFrame):
                for p, q in zip(x.message.bodies, y.message.bodies):
                    assert np.array_equal(p.orientations, q.orientations) and np.array_equal(p.confidence, q.confidence)


def test_camera_replay_plays_a_rosbag2_folder(scene_feeds):
    _, folder = scene_feeds
    with open_feed(folder) as r:
        em = list(Replay(r, speed=2.0))
    kinds = [type(e.message).__name__ for e in em]
    assert kinds.count("DepthFrame") == 60 and kinds.count("BodyFrame") == 60 and kinds.count("CameraInfo") == 60
    assert all(b.at_s >= a.at_s for a, b in zip(em, em[1:], strict=False))
    assert em[-1].at_s == pytest.approx((r.summary.end_ns - r.summary.start_ns) / 1e9 / 2.0)


def test_bad_bag_folders_are_refused_naming_the_file(scene_feeds, tmp_path):
    _, folder = scene_feeds
    sq = tmp_path / "sq"
    sq.mkdir()
    (sq / "sq_0.db3").write_bytes(b"SQLite format 3\0")
    (sq / METADATA_FILE).write_text(yaml.safe_dump({"rosbag2_bagfile_information": {
        "version": 5, "storage_identifier": "sqlite3", "relative_file_paths": ["sq_0.db3"]}}))
    with pytest.raises(FeedError, match=r"sq_0\.db3: sqlite3 .*ros2 bag convert"):
        open_feed(sq)
    bare = tmp_path / "bare"
    bare.mkdir()
    with pytest.raises(FeedError, match="without metadata.yaml is not a rosbag2 bag"):
        open_feed(bare)
    lost = tmp_path / "lost"
    shutil.copytree(folder, lost)
    (lost / "driver_1.mcap").unlink()
    with pytest.raises(FeedError, match=r"driver_1\.mcap: listed in metadata.yaml but missing"):
        open_feed(lost)
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / METADATA_FILE).write_text("- just a list\n")
    with pytest.raises(FeedError, match="not a rosbag2 metadata file"):
        open_feed(junk)
    # a broken part is named, not the folder
    broken = tmp_path / "broken"
    shutil.copytree(folder, broken)
    (broken / "driver_1.mcap").write_bytes((broken / "driver_1.mcap").read_bytes()[:1000])
    with pytest.raises(FeedError, match=r"driver_1\.mcap: truncated"):
        open_feed(broken)


def test_an_unsupported_lens_is_refused_naming_the_file(tmp_path):
    with open_feed(BUNDLED_FEED) as r:
        f = next(r.frames())
    bad = tmp_path / "fisheye.mcap"
    with FeedWriter(bad) as w:
        w.write(f.info.model_copy(update={"distortion_model": "equidistant", "distortion": [0.1, 0.0, 0.0, 0.0]}))
        w.write(f.depth)
        w.write(f.body)
    with pytest.raises(FeedError, match=r"fisheye\.mcap: /depth/camera_info: .*'equidistant' is not supported"):
        open_feed(bad)


# --------------------------------------------------------------------------------------------
# QoS for ros2 bag play


def test_the_project_feeds_carry_the_qos_ros2_bag_play_needs(scene_feeds):
    own, _ = scene_feeds
    with open(own, "rb") as f:
        channels = make_reader(f).get_summary().channels.values()
    seen = set()
    for ch in channels:
        profiles = yaml.safe_load(ch.metadata["offered_qos_profiles"])
        assert isinstance(profiles, list) and len(profiles) == 1
        (p,) = profiles
        assert p["reliability"] == 1  # RMW_QOS_POLICY_RELIABILITY_RELIABLE
        assert p["durability"] == (1 if ch.topic == TF_STATIC_TOPIC else 2)  # TRANSIENT_LOCAL (latched) / VOLATILE
        assert p["history"] == 1 and p["depth"] >= 1  # KEEP_LAST
        assert set(p) >= {"deadline", "lifespan", "liveliness", "liveliness_lease_duration", "avoid_ros_namespace_conventions"}
        seen.add(ch.topic)
    assert seen == set(FEED_TOPICS)
    # the camera info's plumb_bob carries its five (zero) coefficients
    with open_feed(own) as r:
        info = next(it.message for it in r.items([CAMERA_INFO_TOPIC]))
    assert info.distortion_model == "plumb_bob" and info.distortion == [0.0] * 5


def test_rosbags_reads_the_latched_tf_static(scene_feeds):
    """A third-party rosbag2 reader sees the same QoS (rosbags, when installed)."""
    rosbags = pytest.importorskip("rosbags.rosbag2")
    from rosbags.interfaces import QosDurability

    own, _ = scene_feeds
    with rosbags.Reader(own) as reader:
        qos = {c.topic: c.ext.offered_qos_profiles for c in reader.connections}
    assert qos[TF_STATIC_TOPIC][0].durability == QosDurability.TRANSIENT_LOCAL
    assert qos[DEPTH_TOPIC][0].durability == QosDurability.VOLATILE


# --------------------------------------------------------------------------------------------
# End to end


def test_a_driver_recording_is_classified_as_well_as_our_own_feed(scene_feeds):
    """The same simulated scene, recorded by the project and as the Azure Kinect ROS driver
    would (another camera model with the Kinect's lens, SDK joint axes, no confidence, a
    rosbag2 folder of two files): the classifier's readings agree.

    What "agree" means. The presenting (right) hand, the one the tasker acts on, gets the same
    label on >= 95 % of frames and nearly the same probabilities. The other hand hangs relaxed
    at the side, where the model is unsure (top probability ~0.6, entropy up to 1.5 nats) and
    its label flips between "others" and "waiting" from frame to frame in our own feed as well;
    there what must agree is what the tasker does with a reading: the entropy gate's verdict
    (``uncertain``), whether the hand holds a block, and every label the gate lets through."""
    from handover.services.tasker.perception import uncertain
    from handover.shared.settings import TaskerSettings

    own, folder = scene_feeds
    gate = TaskerSettings()
    model = GraspModel.load(DEFAULT_MODEL)
    a_core, b_core = Classifier(model), Classifier(model)
    with open_feed(own) as ra, open_feed(folder) as rb:
        fa, fb = list(ra.frames()), list(rb.frames())
    assert len(fa) == len(fb) == 60
    n = {"hands": 0, "status": 0, "held": 0, "gate": 0, "holding": 0, "passed": 0, "passed_same": 0, "right": 0, "right_same": 0}
    tv_right, labels = [], set()
    for x, y in zip(fa, fb):
        assert x.stamp_ns == y.stamp_ns
        ea = {e.side: e for e in a_core.classify(x.depth, x.body, x.info)}
        eb = {e.side: e for e in b_core.classify(y.depth, y.body, y.info)}
        for side, a in ea.items():
            b = eb[side]
            n["hands"] += 1
            n["status"] += a.status == b.status
            if a.status != "ok" or b.status != "ok":
                continue
            if a.hand_has_obj or b.hand_has_obj:  # the gate decides only for a hand that holds a block (tasker core: `has and ...`)
                n["held"] += 1
                n["gate"] += uncertain(a, gate) == uncertain(b, gate)
            n["holding"] += a.hand_has_obj == b.hand_has_obj
            if not uncertain(a, gate):
                n["passed"] += 1
                n["passed_same"] += a.label == b.label
            if side == "right":
                n["right"] += 1
                n["right_same"] += a.label == b.label
                labels.add(a.label)
                tv_right.append(0.5 * np.abs(np.subtract(a.probabilities, b.probabilities)).sum())
                # the wrist frame (the grasp pose's base) comes through the SDK axes intact
                pa, pb = a.hand_pose, b.hand_pose
                assert np.allclose(pa.position, pb.position, atol=0.01)
                assert abs(float(np.dot(pa.orientation, pb.orientation))) > 0.999
        # the crops around the tracked right hand hold the same points
        hand = x.body.bodies[0].positions[Joint.HAND_RIGHT]
        ca = crop_hand(x.depth.depth, x.info.fx, x.info.fy, x.info.cx, x.info.cy, hand)
        lens = lens_coefficients(y.info.distortion_model, y.info.distortion)
        cb = crop_hand(y.depth.depth, y.info.fx, y.info.fy, y.info.cx, y.info.cy, hand, lens=lens)
        if ca.ok:
            assert cb.ok and np.linalg.norm(ca.points.mean(0) - cb.points.mean(0)) < 0.004
    hands = n["hands"]
    assert hands == 120 and n["status"] == hands
    assert n["right"] == 60 and n["right_same"] >= 0.95 * 60 and float(np.mean(tv_right)) < 0.05, n
    assert n["held"] >= 55 and n["gate"] >= 0.95 * n["held"] and n["holding"] >= 0.95 * hands, n
    assert n["passed"] >= 60 and n["passed_same"] >= 0.95 * n["passed"], n
    assert labels  # the scene is classified at all (an open palm turning into a pinch from above)
