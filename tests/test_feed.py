"""The recorded feed (handover.shared.feed): the MCAP a FeedWriter writes is what the feed contract's table says (docs/architecture.md),
as another ROS 2 tool (mcap-ros2-support's reader) sees it; our messages survive the round
trip; recordings that break the contract are refused naming the file, the topic and the problem.

Test data are small synthetic feeds in the real format (a depth ramp, one or two bodies on a
line, a truth record per frame): the format is under test here, not the simulated world.
"""

from __future__ import annotations

import json
import math
import struct
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_ros2.reader import read_ros2_messages

from handover.shared import feed
from handover.shared.feed import (
    BODY_TOPIC,
    CAMERA_INFO_TOPIC,
    DEPTH_TOPIC,
    FEED_TOPICS,
    REQUIRED_TOPICS,
    TF_STATIC_TOPIC,
    TRUTH_TOPIC,
    FeedError,
    FeedWriter,
    feed_start_ns,
    open_feed,
    summarize_feed,
)
from handover.shared.feed.cdr import _Cdr
from handover.shared.feed.msgdefs import _MSG
from handover.shared.messages import Body, BodyFrame, CameraInfo, DepthFrame, Pose, Truth, TruthHand

T0 = 1_700_000_000_000_000_000
PERIOD_NS = 33_333_333
W, H = 640, 576
BASE_FROM_CAMERA = Pose(position=(1.2, -0.1, 0.9), orientation=(0.5, -0.5, 0.5, -0.5))


def depth_image(i: int, width: int = W, height: int = H) -> np.ndarray:
    """A ramp that changes every frame, with an invalid (0) band on the left."""
    yy, xx = np.mgrid[0:height, 0:width]
    d = (600 + (3 * xx + 2 * yy + 7 * i) % 2400).astype(np.uint16)
    d[:, : max(1, width // 64)] = 0
    return d


def body(body_id: int, i: int) -> Body:
    j = np.arange(32, dtype=np.float32)
    pos = np.stack([0.02 * j - 0.3, 0.01 * j + 0.001 * i, np.full(32, 1.1 + 0.001 * body_id)], axis=1).astype(np.float32)
    ang = 0.05 * j
    ori = np.stack([np.zeros(32), np.sin(ang / 2), np.zeros(32), np.cos(ang / 2)], axis=1).astype(np.float32)
    conf = (np.arange(32) % 4).astype(np.uint8)
    return Body(body_id=body_id, positions=pos, orientations=ori, confidence=conf)


def frame_messages(i: int, width: int = W, height: int = H, bodies: int = 1, truth: bool = True) -> list:
    t = T0 + i * PERIOD_NS
    out = [
        CameraInfo(
            stamp_ns=t, width=width, height=height, fx=504.2, fy=504.9, cx=width / 2 - 0.5, cy=height / 2 + 0.25,
            distortion=[0.11, -0.02, 0.0, 0.001, 0.0], depth_mode="NFOV_UNBINNED" if (width, height) == (W, H) else "",
            base_from_camera=BASE_FROM_CAMERA,
        ),
        DepthFrame(stamp_ns=t, seq=i, depth=depth_image(i, width, height)),
        BodyFrame(stamp_ns=t, bodies=[body(b + 1, i) for b in range(bodies)]),
    ]
    if truth:
        out.append(
            Truth(
                stamp_ns=t,
                subject="s03",
                hands=[
                    TruthHand(side="right", label="pinch-top", holding=True, hand_position=(0.6, -0.1, 1.0 + 0.001 * i),
                              object_pose=(0.6, -0.1, 0.95, 0.0, 0.0, 0.0, 1.0), object_size=(0.025, 0.06, 0.04 + 0.0001 * i)),
                    TruthHand(side="left", label="others", holding=False, hand_position=(0.5, 0.3, 0.8)),
                ],
            )
        )
    return out


def write_feed(path: Path, frames: int = 30, **kw) -> list:
    """Write a synthetic feed; returns the messages written, in order."""
    written = []
    with FeedWriter(path) as w:
        for i in range(frames):
            for msg in frame_messages(i, **kw):
                w.write(msg)
                written.append(msg)
    return written


def rewrite(src: Path, dst: Path, drop: tuple[str, ...] = (), patch=None, schemas: dict | None = None) -> None:
    """Copy an MCAP record by record, dropping topics, patching message bytes or replacing a
    topic's schema text; how the tests make recordings that break the contract."""
    reader = make_reader(open(src, "rb"))
    with open(dst, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="test rewrite")
        chans: dict[int, int] = {}
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            if channel.topic in drop:
                continue
            if channel.id not in chans:
                text = (schemas or {}).get(channel.topic, schema.data.decode())
                sid = w.register_schema(schema.name, schema.encoding, text.encode())
                chans[channel.id] = w.register_channel(channel.topic, channel.message_encoding, sid)
            data = patch(channel.topic, msg) if patch else msg.data
            w.add_message(chans[channel.id], log_time=msg.log_time, data=data, publish_time=msg.publish_time, sequence=msg.sequence)
        w.finish()


def cdr_string(s: str) -> bytes:
    raw = s.encode() + b"\0"
    return b"\x00\x01\x00\x00" + struct.pack("<I", len(raw)) + raw


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    path = tmp_path_factory.mktemp("feed") / "synthetic.mcap"
    return path, write_feed(path, frames=30, bodies=2)


# --------------------------------------------------------------------------------------------
# The file as ROS 2 tools see it


def test_feed_matches_design_as_read_by_mcap_ros2(recorded):
    path, written = recorded
    header = make_reader(open(path, "rb")).get_header()
    assert header.profile == "ros2"
    by_topic: dict[str, list] = {}
    for m in read_ros2_messages(str(path)):
        assert m.channel.message_encoding == "cdr"
        assert m.schema.encoding == "ros2msg"
        assert m.schema.name == FEED_TOPICS[m.channel.topic]
        by_topic.setdefault(m.channel.topic, []).append(m)
    assert set(by_topic) == set(FEED_TOPICS)
    depths = [x for x in written if isinstance(x, DepthFrame)]
    bodies = [x for x in written if isinstance(x, BodyFrame)]
    truths = [x for x in written if isinstance(x, Truth)]
    assert len(by_topic[DEPTH_TOPIC]) == len(depths) == 30
    assert len(by_topic[TF_STATIC_TOPIC]) == 1

    for m, src in zip(by_topic[DEPTH_TOPIC], depths):
        img = m.ros_msg
        assert img.encoding == "16UC1" and img.is_bigendian == 0
        assert (img.height, img.width, img.step) == (H, W, 2 * W)
        assert img.header.frame_id == "depth_camera_link"
        assert img.header.stamp.sec * 10**9 + img.header.stamp.nanosec == src.stamp_ns == m.log_time_ns
        mm = np.frombuffer(bytes(img.data), dtype="<u2").reshape(H, W)
        np.testing.assert_array_equal(mm, src.depth)  # millimetres, 0 = invalid
        assert mm.min() == 0 and 600 <= mm[mm > 0].min()

    info = by_topic[CAMERA_INFO_TOPIC][0].ros_msg
    assert info.header.frame_id == "depth_camera_link" and (info.width, info.height) == (W, H)
    assert info.distortion_model == "plumb_bob" and list(info.d) == [0.11, -0.02, 0.0, 0.001, 0.0]
    assert list(info.k) == [504.2, 0, W / 2 - 0.5, 0, 504.9, H / 2 + 0.25, 0, 0, 1]
    assert list(info.p) == [504.2, 0, W / 2 - 0.5, 0, 0, 504.9, H / 2 + 0.25, 0, 0, 0, 1, 0]
    assert list(info.r) == [1, 0, 0, 0, 1, 0, 0, 0, 1]

    (tf,) = by_topic[TF_STATIC_TOPIC][0].ros_msg.transforms
    assert tf.header.frame_id == "panda_link0" and tf.child_frame_id == "depth_camera_link"
    t, q = tf.transform.translation, tf.transform.rotation
    assert (t.x, t.y, t.z) == pytest.approx(BASE_FROM_CAMERA.position)
    assert (q.x, q.y, q.z, q.w) == pytest.approx(BASE_FROM_CAMERA.orientation)

    for m, src in zip(by_topic[BODY_TOPIC], bodies):
        markers = m.ros_msg.markers
        assert [mk.id for mk in markers] == [b.body_id * 100 + j for b in src.bodies for j in range(32)]
        for mk in markers:
            b = next(b for b in src.bodies if b.body_id == mk.id // 100)
            j = mk.id % 100
            assert mk.type == 2 and mk.action == 0  # SPHERE, ADD, as the Azure Kinect driver
            assert mk.header.frame_id == "depth_camera_link"
            assert mk.header.stamp.sec * 10**9 + mk.header.stamp.nanosec == src.stamp_ns
            assert (mk.pose.position.x, mk.pose.position.y, mk.pose.position.z) == pytest.approx(tuple(b.positions[j]), abs=1e-6)
            o = mk.pose.orientation
            assert (o.x, o.y, o.z, o.w) == pytest.approx(tuple(b.orientations[j]), abs=1e-6)
            assert mk.text == f"confidence={b.confidence[j]}"
            assert mk.lifetime.nanosec == 250_000_000 and mk.scale.x == 0.05
    # the hand joints of the feed contract's table are where the Azure Kinect order puts them
    assert {7, 8, 9, 10, 14, 15, 16, 17} <= {mk.id % 100 for mk in by_topic[BODY_TOPIC][0].ros_msg.markers}

    for m, src in zip(by_topic[TRUTH_TOPIC], truths):
        obj = json.loads(m.ros_msg.data)
        assert set(obj) == {"stamp_ns", "subject", "hands"}
        assert obj["stamp_ns"] == src.stamp_ns and obj["subject"] == "s03"
        for h in obj["hands"]:
            assert set(h) == {"side", "label", "holding", "hand_position", "object_pose", "object_size"}
        assert obj["hands"][0]["object_pose"] == [0.6, -0.1, 0.95, 0.0, 0.0, 0.0, 1.0]
        assert obj["hands"][0]["object_size"] == list(src.hands[0].object_size)
        assert obj["hands"][1]["object_pose"] is None and obj["hands"][1]["object_size"] is None


def test_msgdefs_are_rosbag2_style():
    text = feed.msgdef("visualization_msgs/msg/MarkerArray")
    assert text.startswith("Marker[] markers\n")
    names = [line[5:] for line in text.splitlines() if line.startswith("MSG: ")]
    assert names[0] == "visualization_msgs/Marker"
    for dep in ("std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/Pose", "geometry_msgs/Point",
                "geometry_msgs/Quaternion", "geometry_msgs/Vector3", "std_msgs/ColorRGBA", "builtin_interfaces/Duration",
                "sensor_msgs/CompressedImage", "visualization_msgs/UVCoordinate", "visualization_msgs/MeshFile"):
        assert names.count(dep) == 1, dep
    assert "=" * 80 + "\nMSG: std_msgs/Header\n" in text


# --------------------------------------------------------------------------------------------
# Round trip and summary


def test_round_trip_of_our_messages(recorded):
    path, written = recorded
    with open_feed(path, cell="cellB") as reader:
        items = list(reader)
        assert reader.has_truth and reader.frame_count == 30
    got = [it.message for it in items]
    assert [type(m) for m in got] == [type(m) for m in written]
    assert [it.log_time_ns for it in items] == sorted(it.log_time_ns for it in items)
    for it, src in zip(items, written):
        m = it.message
        assert m.cell == "cellB" and m.stamp_ns == src.stamp_ns == it.log_time_ns
        if isinstance(src, DepthFrame):
            assert it.topic == DEPTH_TOPIC and m.depth.dtype == np.uint16 and m.depth.shape == (H, W)
            np.testing.assert_array_equal(m.depth, src.depth)
            assert (m.seq, m.frame_id) == (src.seq, "depth_camera_link")
        elif isinstance(src, CameraInfo):
            assert m.model_dump(exclude={"cell", "base_from_camera"}) == src.model_dump(exclude={"cell", "base_from_camera"})
            assert m.base_from_camera.position == pytest.approx(src.base_from_camera.position)
            assert m.base_from_camera.orientation == pytest.approx(src.base_from_camera.orientation)
        elif isinstance(src, BodyFrame):
            assert [b.body_id for b in m.bodies] == [b.body_id for b in src.bodies] == [1, 2]
            for b, s in zip(m.bodies, src.bodies):
                np.testing.assert_array_equal(b.positions, s.positions)
                np.testing.assert_array_equal(b.orientations, s.orientations)
                np.testing.assert_array_equal(b.confidence, s.confidence)
        else:
            assert m.model_dump(exclude={"cell"}) == src.model_dump(exclude={"cell"})


def test_summary(recorded):
    path, _ = recorded
    s = summarize_feed(path)
    assert s.frames == 30 and s.fps == pytest.approx(30.0, rel=1e-3)
    assert s.duration_s == pytest.approx(29 * PERIOD_NS / 1e9)
    assert {t: st.count for t, st in s.topics.items()} == {
        DEPTH_TOPIC: 30, CAMERA_INFO_TOPIC: 30, BODY_TOPIC: 30, TF_STATIC_TOPIC: 1, TRUTH_TOPIC: 30,
    }
    assert (s.width, s.height, s.depth_mode, s.compression) == (W, H, "NFOV_UNBINNED", "zstd")
    assert "30 depth frames at 30.00 fps" in s.format()
    assert json.loads(json.dumps(s.as_dict()))["topics"][DEPTH_TOPIC]["count"] == 30
    # the replay's clock starts from the summary's statistics, before it verifies: the same time
    assert feed_start_ns(path) == s.start_ns


def test_depth_decode_is_fast(recorded):
    path, _ = recorded
    datas = [m.data for _s, ch, m in make_reader(open(path, "rb")).iter_messages(topics=[DEPTH_TOPIC])]
    times = []
    for data in datas * 3:
        t = time.perf_counter()
        _stamp, _frame, depth = feed.decode_image(data)
        times.append(time.perf_counter() - t)
        assert depth.shape == (H, W)
    assert float(np.median(times)) < 0.005  # DESIGN: well under 5 ms per 640x576 frame


def test_a_driver_style_bag_reads(recorded, tmp_path):
    """A bag as the Azure Kinect ROS driver + rosbag2 write it: an older Marker layout (no
    texture or mesh_file fields), no confidence, MCAP sequences all 0, a chained tf tree."""
    path, written = recorded
    foxy_marker = (
        "std_msgs/Header header\nstring ns\nint32 id\nint32 type\nint32 action\ngeometry_msgs/Pose pose\n"
        "geometry_msgs/Vector3 scale\nstd_msgs/ColorRGBA color\nbuiltin_interfaces/Duration lifetime\n"
        "bool frame_locked\ngeometry_msgs/Point[] points\nstd_msgs/ColorRGBA[] colors\nstring text\n"
        "string mesh_resource\nbool mesh_use_embedded_materials\n"
    )
    sep = "=" * 80
    deps = ["std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/Pose", "geometry_msgs/Point",
            "geometry_msgs/Quaternion", "geometry_msgs/Vector3", "std_msgs/ColorRGBA", "builtin_interfaces/Duration"]
    marker_array = "Marker[] markers\n" + f"{sep}\nMSG: visualization_msgs/Marker\n{foxy_marker}" + "".join(
        f"{sep}\nMSG: {d}\n{_MSG[d]}" for d in deps
    )
    from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic

    array_type = "visualization_msgs/msg/MarkerArray"
    encode_array = serialize_dynamic(array_type, marker_array)[array_type]
    decode_ours = generate_dynamic(array_type, feed.msgdef(array_type))[array_type]
    # tf: panda_link0 -> camera_base (0.5 m up, yawed 90 deg) -> depth_camera_link (0.1 m along
    # camera_base x, which is base y; yawed 90 deg more)
    c = _Cdr()
    c.u32(2)
    for parent, child, t in (("panda_link0", "camera_base", (0.0, 0.0, 0.5)), ("camera_base", "depth_camera_link", (0.1, 0.0, 0.0))):
        c.header(T0, parent)
        c.string(child)
        c.f64s(*t)
        c.f64s(0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4))  # each link yawed 90 deg
    tf_data = bytes(c.b)

    def patch(topic, msg):
        if topic == BODY_TOPIC:
            decoded = decode_ours(msg.data)
            markers = [
                {"header": mk.header, "ns": "", "id": mk.id, "type": mk.type, "action": mk.action, "pose": mk.pose,
                 "scale": mk.scale, "color": mk.color, "lifetime": mk.lifetime, "frame_locked": False,
                 "points": [], "colors": [], "text": "", "mesh_resource": "", "mesh_use_embedded_materials": False}
                for mk in decoded.markers
            ]
            return encode_array({"markers": markers})
        if topic == TF_STATIC_TOPIC:
            return tf_data
        return msg.data

    bag = tmp_path / "driver.mcap"
    rewrite(path, bag, drop=(TRUTH_TOPIC,), patch=patch, schemas={BODY_TOPIC: marker_array})
    # rosbag2 leaves sequence 0: rewrite once more with every sequence zeroed
    zeroed = tmp_path / "driver0.mcap"
    reader = make_reader(open(bag, "rb"))
    with open(zeroed, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="test")
        chans = {}
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            if channel.id not in chans:
                sid = w.register_schema(schema.name, schema.encoding, schema.data)
                chans[channel.id] = w.register_channel(channel.topic, channel.message_encoding, sid)
            w.add_message(chans[channel.id], log_time=msg.log_time, data=msg.data, publish_time=msg.publish_time, sequence=0)
        w.finish()

    from handover.shared.body import sdk_to_wrist_axes
    from handover.shared.feed.kinect import DEPTH_CHECKED_JOINTS, SOURCE_DRIVER, depth_range, infer_confidence
    from handover.shared.handcrop import lens_coefficients

    with open_feed(zeroed) as r:
        assert not r.has_truth and r.source == SOURCE_DRIVER
        assert r.base_from_camera.position == pytest.approx((0.0, 0.1, 0.5))
        assert r.base_from_camera.orientation == pytest.approx((0.0, 0.0, 1.0, 0.0), abs=1e-9)  # two 90 deg yaws
        depth_seqs, n_bodies, depth_of, info = [], 0, {}, None
        for it in r:
            if isinstance(it.message, CameraInfo):
                info = it.message
            if isinstance(it.message, DepthFrame):
                depth_seqs.append(it.message.seq)
                depth_of[it.message.stamp_ns] = it.message.depth
            elif isinstance(it.message, BodyFrame):
                n_bodies += 1
                assert [b.body_id for b in it.message.bodies] == [1, 2]
                assert it.message.stamp_ns in depth_of  # released after the depth frame it is judged on
                src = next(x for x in written if isinstance(x, BodyFrame) and x.stamp_ns == it.message.stamp_ns)
                for got, want in zip(it.message.bodies, src.bodies):
                    np.testing.assert_array_equal(got.positions, want.positions)
                    # no confidence in the markers: inferred from the depth image (docs/kinect.md)
                    lens = lens_coefficients(info.distortion_model, info.distortion)
                    expect = infer_confidence(want.positions, depth_of[it.message.stamp_ns], info.fx, info.fy, info.cx, info.cy,
                                              lens, depth_range(info.depth_mode), DEPTH_CHECKED_JOINTS)
                    np.testing.assert_array_equal(got.confidence, expect)
                    # the driver's orientations are SDK joint axes: hand joints converted
                    np.testing.assert_array_equal(got.orientations, sdk_to_wrist_axes(want.orientations))
    assert depth_seqs == list(range(30)) and n_bodies == 30


# --------------------------------------------------------------------------------------------
# Refusals


@pytest.mark.parametrize("topic", list(REQUIRED_TOPICS))
def test_missing_topic_is_refused_naming_it(recorded, tmp_path, topic):
    path, _ = recorded
    bad = tmp_path / "missing.mcap"
    rewrite(path, bad, drop=(topic,))
    with pytest.raises(FeedError) as err:
        open_feed(bad)
    assert err.value.topic == topic
    assert str(bad) in str(err.value) and topic in str(err.value) and "missing" in str(err.value)


def test_corrupt_chunk_is_refused_naming_it(recorded, tmp_path):
    path, _ = recorded
    raw = bytearray(path.read_bytes())
    summary = make_reader(open(path, "rb")).get_summary()
    middle = len(raw) // 2
    # the chunk holding the middle of the file, else the chunk nearest to it
    chunk = min(summary.chunk_indexes, key=lambda ci: 0 if ci.chunk_start_offset <= middle < ci.chunk_start_offset + ci.chunk_length
                else abs(ci.chunk_start_offset - middle))
    at = chunk.chunk_start_offset + chunk.chunk_length // 2
    for k in range(16):
        raw[at + k] ^= 0xFF
    bad = tmp_path / "corrupt.mcap"
    bad.write_bytes(bytes(raw))
    with pytest.raises(FeedError) as err:
        open_feed(bad)
    msg = str(err.value)
    assert str(bad) in msg and "corrupt chunk" in msg and f"byte {chunk.chunk_start_offset}" in msg
    topics = {summary.channels[cid].topic for cid in chunk.message_index_offsets}
    assert topics and all(t in msg for t in topics)


def test_wrong_encoding_is_refused(recorded, tmp_path):
    path, _ = recorded
    bad = tmp_path / "encoding.mcap"
    rewrite(path, bad, patch=lambda topic, m: m.data.replace(b"16UC1", b"32FC1", 1) if topic == DEPTH_TOPIC else m.data)
    with pytest.raises(FeedError) as err:
        open_feed(bad)
    assert err.value.topic == DEPTH_TOPIC and "encoding '32FC1', expected 16UC1" in str(err.value)


@pytest.mark.parametrize(
    "text, problem",
    [("{not json", "truth is not JSON"), ('{"stamp_ns": 5, "hands": []}', "lacks subject"),
     ('{"stamp_ns": 5, "subject": "", "hands": [{"side": "up"}]}', "hands.0")],
)
def test_bad_truth_is_refused(recorded, tmp_path, text, problem):
    path, _ = recorded
    bad = tmp_path / "truth.mcap"
    rewrite(path, bad, patch=lambda topic, m: cdr_string(text) if topic == TRUTH_TOPIC else m.data)
    with pytest.raises(FeedError) as err:
        open_feed(bad)
    assert err.value.topic == TRUTH_TOPIC and problem in str(err.value)


def test_truncated_message_and_wrong_type_are_refused(recorded, tmp_path):
    path, _ = recorded
    bad = tmp_path / "short.mcap"
    rewrite(path, bad, patch=lambda topic, m: m.data[:-10] if topic == DEPTH_TOPIC else m.data)
    with pytest.raises(FeedError, match="does not decode") as err:
        open_feed(bad)
    assert err.value.topic == DEPTH_TOPIC
    # a channel of the wrong type
    reader = make_reader(open(path, "rb"))
    wrong = tmp_path / "type.mcap"
    with open(wrong, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="test")
        chans = {}
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            if channel.id not in chans:
                name = "sensor_msgs/msg/CompressedImage" if channel.topic == DEPTH_TOPIC else schema.name
                sid = w.register_schema(name, schema.encoding, schema.data)
                chans[channel.id] = w.register_channel(channel.topic, channel.message_encoding, sid)
            w.add_message(chans[channel.id], log_time=msg.log_time, data=msg.data, publish_time=msg.publish_time)
        w.finish()
    with pytest.raises(FeedError, match="type sensor_msgs/msg/CompressedImage, expected sensor_msgs/msg/Image"):
        open_feed(wrong)


def test_not_a_feed_is_refused(recorded, tmp_path):
    with pytest.raises(FeedError, match="cannot open"):
        open_feed(tmp_path / "absent.mcap")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all" * 10)
    with pytest.raises(FeedError, match="not an MCAP file") as err:
        open_feed(junk)
    assert str(junk) in str(err.value)
    with pytest.raises(FeedError, match="not an MCAP file"):
        feed_start_ns(junk)
    truncated = tmp_path / "truncated.mcap"
    truncated.write_bytes(recorded[0].read_bytes()[:50_000])
    with pytest.raises(FeedError, match="truncated"):
        open_feed(truncated)
    with pytest.raises(FeedError, match="truncated"):
        feed_start_ns(truncated)
    # a garbled summary at the end of an otherwise whole file
    raw = bytearray(recorded[0].read_bytes())
    raw[-60:-20] = bytes(40)
    garbled = tmp_path / "garbled.mcap"
    garbled.write_bytes(bytes(raw))
    with pytest.raises(FeedError, match=str(garbled)):
        open_feed(garbled)


def test_writer_refuses_an_incomplete_recording_and_leaves_nothing(tmp_path):
    path = tmp_path / "incomplete.mcap"
    with pytest.raises(FeedError) as err:
        with FeedWriter(path) as w:
            for msg in frame_messages(0, width=64, height=48):
                if not isinstance(msg, BodyFrame):
                    w.write(msg)
    assert err.value.topic == BODY_TOPIC
    assert list(tmp_path.iterdir()) == []
    # an exception while writing drops the partial file too
    with pytest.raises(RuntimeError):
        with FeedWriter(path) as w:
            w.write(frame_messages(0, width=64, height=48)[1])
            raise RuntimeError("recorder crashed")
    assert list(tmp_path.iterdir()) == []


def test_the_blocks_size_round_trips_and_a_recording_without_it_still_reads(recorded, tmp_path):
    """The truth's block size travels through a feed to the bit; a recording made before the
    truth carried it (no ``object_size`` key) reads with the size unknown."""
    path, written = recorded
    sent = [m for m in written if isinstance(m, Truth)]
    with open_feed(path) as reader:
        got = [it.message for it in reader if isinstance(it.message, Truth)]
    assert [m.hands[0].object_size for m in got] == [m.hands[0].object_size for m in sent]
    assert got[7].hands[0].object_size == (0.025, 0.06, 0.04 + 0.0007) and got[7].hands[1].object_size is None

    def old_style(topic, m):
        if topic != TRUTH_TOPIC:
            return m.data
        (n,) = struct.unpack("<I", m.data[4:8])
        obj = json.loads(m.data[8:8 + n - 1].decode())
        for h in obj["hands"]:
            del h["object_size"]
        return cdr_string(json.dumps(obj))

    old = tmp_path / "old_truth.mcap"
    rewrite(path, old, patch=old_style)
    with open_feed(old) as reader:
        got = [it.message for it in reader if isinstance(it.message, Truth)]
    assert len(got) == 30 and all(h.object_size is None for m in got for h in m.hands)
    assert got[0].hands[0].object_pose == sent[0].hands[0].object_pose
