"""The ROS 2 bridge: the cell's messages as ROS 2 topics (rmw_zenoh) and on Foxglove, checked by
third-party code: zenoh-ros2-sdk finds and decodes the topics over real Zenoh sessions, rosbags
(its Jazzy typestore) decodes every payload independently of the project's CDR writer, and a
plain WebSocket client speaking foxglove.websocket.v1 receives every channel."""

from __future__ import annotations

import asyncio
import json
import struct
import threading
import time

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from handover.services.ros_bridge.core import JOINT_NAMES, RosView
from handover.services.ros_bridge.service import cli_args
from handover.shared import access, ros2, topics
from handover.shared.bus import Bus, wait_for
from handover.shared.feed import BUNDLED_FEED, open_feed
from handover.shared.feed.msgdefs import definition, dependencies
from handover.shared.messages import (
    CandidateOutcome,
    GraspEstimate,
    Pose,
    RobotCommand,
    RobotState,
    TaskerState,
    Trajectory,
)
from handover.shared.panda import Q_HOME, tcp_pose
from tests.conftest import free_port, loopback_settings, start_service

JAZZY = get_typestore(Stores.ROS2_JAZZY)


@pytest.fixture(scope="module")
def frame():
    with open_feed(BUNDLED_FEED) as reader:
        return next(iter(reader.frames()))


def grasp(stamp: int = 5, cell: str = "cell0") -> GraspEstimate:
    return GraspEstimate(
        stamp_ns=stamp, cell=cell, source_stamp_ns=stamp - 1, body_id=0, side="right", status="ok", label="pinch-side",
        probabilities=[0.01, 0.02, 0.03, 0.9, 0.02, 0.01, 0.01], entropy=0.45, hand_has_obj=True,
        hand_position=(0.5, -0.1, 0.3), grasp_pose=Pose(position=(0.5, -0.05, 0.32), orientation=(0.0, 0.7071068, 0.0, 0.7071068)),
        n_points=812, latency_ms=4.2, object_pose=Pose(position=(0.51, -0.06, 0.31)), object_size=(0.05, 0.05, 0.05),
        object_sigma_m=0.004, object_points=300, hand_points=[(0.5, -0.1, 0.3), (0.52, -0.09, 0.31)],
    )


def robot(stamp: int, cell: str = "cell0") -> RobotState:
    return RobotState(stamp_ns=stamp, cell=cell, q=tuple(Q_HOME), dq=(0.1,) * 7, gripper_width=0.06, mode="idle")


def command(stamp: int, cell: str = "cell0") -> RobotCommand:
    times = np.linspace(0.0, 1.0, 11)
    pos = np.tile(Q_HOME, (11, 1)) + np.linspace(0, 0.1, 11)[:, None]
    traj = Trajectory(trajectory_id="t1", times=times, positions=pos, velocities=np.full((11, 7), 0.1))
    return RobotCommand(stamp_ns=stamp, cell=cell, command_id="c1", kind="trajectory", trajectory=traj)


def tasker(stamp: int, cell: str = "cell0") -> TaskerState:
    return TaskerState(stamp_ns=stamp, cell=cell, tick=7, operator="approach", logical_state={"hand_visible": True},
                       goal=CandidateOutcome(index=2, theta_y=0.1, theta_z=-0.2, outcome="ok"), note="approaching")


# -- the core, decoded by rosbags ---------------------------------------------------------------


def test_every_message_maps_to_ros2_messages_rosbags_decodes(frame):
    view = RosView(robot_rate_hz=30, tcp_pose=tcp_pose)
    by_topic = {}
    for msg in (frame.depth, frame.info, frame.body, frame.truth, robot(10**9), command(2), grasp(), tasker(3)):
        for out in view.convert(msg):
            by_topic[out.topic.name] = JAZZY.deserialize_cdr(out.cdr, out.topic.type)
    assert set(by_topic) == {t.name for t in ros2.ROS_TOPICS}

    img = by_topic["/depth/image_raw"]
    depth = np.frombuffer(img.data, "<u2").reshape(img.height, img.width)
    assert img.encoding == "16UC1" and np.array_equal(depth, frame.depth.depth)
    assert (img.header.stamp.sec * 10**9 + img.header.stamp.nanosec) == frame.depth.stamp_ns
    info = by_topic["/depth/camera_info"]
    assert list(info.k) == [frame.info.fx, 0, frame.info.cx, 0, frame.info.fy, frame.info.cy, 0, 0, 1]
    tf = by_topic["/tf_static"].transforms[0]
    assert (tf.header.frame_id, tf.child_frame_id) == ("panda_link0", "depth_camera_link")
    assert np.allclose([tf.transform.translation.x, tf.transform.translation.y, tf.transform.translation.z],
                       frame.info.base_from_camera.position)
    markers = by_topic["/body_tracking_data"].markers
    body = frame.body.bodies[0]
    assert len(markers) == 32 * len(frame.body.bodies)
    assert np.allclose([markers[15].pose.position.x, markers[15].pose.position.y, markers[15].pose.position.z],
                       body.positions[15], atol=1e-6)
    js = by_topic["/joint_states"]
    assert list(js.name) == list(JOINT_NAMES) and np.allclose(js.position, [*Q_HOME, 0.03, 0.03])
    tcp = by_topic["/tf"].transforms[0]
    assert tcp.child_frame_id == "panda_hand_tcp"
    assert np.allclose([tcp.transform.translation.x, tcp.transform.translation.y, tcp.transform.translation.z],
                       tcp_pose(Q_HOME)[:3, 3])
    plan = by_topic["/handover/plan"]
    assert len(plan.points) == 11 and np.allclose(plan.points[-1].positions, np.asarray(Q_HOME) + 0.1)
    assert plan.points[5].time_from_start.nanosec == 500_000_000
    assert GraspEstimate.model_validate_json(by_topic["/handover/grasp"].data) == grasp()
    assert json.loads(by_topic["/handover/tasker_state"].data)["operator"] == "approach"
    assert json.loads(by_topic["/handover/truth"].data)["hands"][0]["label"] == frame.truth.hands[0].label


def test_robot_states_are_thinned_to_the_rate_by_their_stamps():
    view = RosView(robot_rate_hz=10)
    sent = [bool(view.convert(robot(i * 10_000_000))) for i in range(100)]  # 100 Hz for 1 s
    assert sum(sent) == 10 and view.skipped == 90


def test_type_hashes_are_ros2_jazzys():
    """Pinned to the hashes ROS 2 Jazzy prints (rmw_zenoh's design document names String's), and
    equal to zenoh-ros2-sdk's own computation from the same .msg files."""
    from zenoh_ros2_sdk.utils import get_type_hash

    assert ros2.type_hash("std_msgs/msg/String") == "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
    assert ros2.type_hash("sensor_msgs/msg/Image") == "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47"
    assert ros2.type_hash("tf2_msgs/msg/TFMessage") == "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087"
    assert ros2.type_hash("visualization_msgs/msg/MarkerArray") == \
        "RIHS01_86cb8800b6fb05b5eff1abd7a56f62a5641d3ae9a1c29e78e67e704f1d067dcf"
    for t in ros2.ROS_TOPICS:
        deps = {d.replace("/", "/msg/"): definition(d) for d in dependencies(t.type)}
        assert get_type_hash(t.type, definition(t.type), deps) == t.type_hash, t.type


def test_rmw_zenoh_names_and_attachment():
    assert ros2.DEPTH.key(3) == f"3/depth/image_raw/sensor_msgs::msg::dds_::Image_/{ros2.DEPTH.type_hash}"
    tok = ros2.publisher_token(0, "abc", "cell-1", ros2.TF_STATIC, 4)
    assert tok == (f"@ros2_lv/0/abc/0/4/MP/%/%cell_1/handover_bridge/%tf_static/tf2_msgs::msg::dds_::TFMessage_/"
                   f"{ros2.TF_STATIC.type_hash}/:1:,1:,:,:,,")
    gid = bytes(range(16))
    att = ros2.attachment(7, 123, gid)
    assert len(att) == 33 and struct.unpack("<qqB", att[:17]) == (7, 123, 16) and att[17:] == gid


def test_the_bridge_may_put_only_its_ros_keys():
    g = access.grants("c1")["ros_bridge"]
    assert sorted(g) == ["liveliness_token", "put"]
    assert set(g["put"]) == {topics.STATUS.key("c1", "ros_bridge"), *(t.key("*") for t in ros2.ROS_TOPICS)}
    assert set(g["liveliness_token"]) == {topics.alive_key("c1", "ros_bridge"), ros2.token_keys("c1")}
    for user, kinds in access.grants("c1").items():  # no one else may put a ROS key or a ROS token
        if user != "ros_bridge":
            assert not any(k.startswith(("*/", "@ros2_lv")) for keys in kinds.values() for k in keys), user


def test_the_short_flag():
    assert cli_args(["--foxglove-port", "9000", "--cell", "x"]) == ["--ros_bridge.foxglove_port", "9000", "--cell", "x"]
    assert cli_args(["--foxglove-port=9000"]) == ["--ros_bridge.foxglove_port=9000"]


# -- over real sessions -------------------------------------------------------------------------


@pytest.fixture
def registry(tmp_path):
    """zenoh-ros2-sdk's message registry on a folder of .msg files (it would clone them from GitHub,
    and nothing may be downloaded at test time), reset afterwards."""
    from zenoh_ros2_sdk import message_registry

    for t in ros2.ROS_TOPICS:
        for name in (t.type.replace("/msg/", "/"), *dependencies(t.type)):
            pkg, typ = name.split("/")
            (tmp_path / pkg / "msg").mkdir(parents=True, exist_ok=True)
            (tmp_path / pkg / "msg" / f"{typ}.msg").write_text(definition(name))
    message_registry._registry = None
    message_registry.get_registry(str(tmp_path))
    yield
    message_registry._registry = None


@pytest.fixture
def sdk_session(registry, monkeypatch):
    """zenoh-ros2-sdk's shared session, a peer connected to the given loopback ports (gossip off)."""
    from zenoh_ros2_sdk import ZenohSession

    opened = []

    def open_on(*ports):
        eps = json.dumps([f"tcp/127.0.0.1:{p}" for p in ports])
        monkeypatch.setenv("ZENOH_CONFIG_OVERRIDE", f"connect/endpoints={eps};listen/endpoints=[];scouting/gossip/enabled=false;"
                                                    "scouting/multicast/enabled=false")
        s = ZenohSession.get_instance("127.0.0.1", ports[0])
        opened.append(s)
        return s

    yield open_on
    for s in opened:
        s.close()


class Feeder:
    """Publishes one of each input of the bridge every 100 ms until stopped (the bridge's subscribers,
    the SDK's and the Foxglove client join at their own pace)."""

    def __init__(self, bus: Bus, frame):
        self.bus, self.frame = bus, frame
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)

    def run(self):
        n = 0
        cell = self.bus.cell
        f = self.frame
        while not self.stop.is_set():
            n += 1
            stamp = 10**9 + n * 10**8
            self.bus.publish(topics.DEPTH, f.depth.model_copy(update={"cell": cell, "stamp_ns": stamp}))
            self.bus.publish(topics.CAMERA_INFO, f.info.model_copy(update={"cell": cell, "stamp_ns": stamp}))
            self.bus.publish(topics.BODY, f.body.model_copy(update={"cell": cell, "stamp_ns": stamp}))
            self.bus.publish(topics.TRUTH, f.truth.model_copy(update={"cell": cell, "stamp_ns": stamp}))
            self.bus.publish(topics.ROBOT_STATE, robot(stamp, cell))
            self.bus.publish(topics.ROBOT_COMMAND, command(stamp, cell))
            self.bus.publish(topics.GRASP, grasp(stamp, cell))
            self.bus.publish(topics.TASKER_STATE, tasker(stamp, cell))
            self.stop.wait(0.1)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join(5)


@pytest.fixture
def bridge(cell):
    """The bridge as its own process on a peer mesh: the test's bus listens on ``a``, the bridge on
    ``b`` and connects to ``a``; Foxglove on ``fox``."""
    a, b, fox = free_port(), free_port(), free_port()
    proc = start_service("ros_bridge", cell, listen=b, connect=[a], capture=True, HANDOVER_ROS_BRIDGE__FOXGLOVE_PORT=str(fox),
                         HANDOVER_ROS_BRIDGE__DOMAIN_ID="41")
    bus = Bus(loopback_settings(listen=a, cell=cell), "camera_replay")
    try:
        assert wait_for(lambda: "ros_bridge" in bus.alive(timeout=0.5), 30), "the bridge did not come up"
        yield bus, a, b, fox, proc
    finally:
        bus.close()
        proc.terminate()
        _out, err = proc.communicate(timeout=10)
        assert proc.returncode == 0, err[-3000:]


def test_zenoh_ros2_sdk_sees_and_decodes_every_topic(bridge, sdk_session, frame):
    from zenoh_ros2_sdk import ROS2Subscriber, get_topic_names_and_types

    bus, a, b, _fox, _proc = bridge
    sdk_session(b, a)
    want = {t.name: t.type for t in ros2.ROS_TOPICS}
    assert wait_for(lambda: {n: ts for n, ts in get_topic_names_and_types(domain_id=41) if n in want} == {n: [t] for n, t in want.items()},
                    15), get_topic_names_and_types(domain_id=41)
    assert get_topic_names_and_types(domain_id=40) == []  # the domain isolates

    got: dict[str, list] = {name: [] for name in want}
    subs = [ROS2Subscriber(t.name, t.type, got[t.name].append, domain_id=41) for t in ros2.ROS_TOPICS]
    try:
        assert {s.type_hash for s in subs} == {t.type_hash for t in ros2.ROS_TOPICS}  # the SDK's own hashes match the keys
        with Feeder(bus, frame):
            assert wait_for(lambda: all(got.values()), 20), sorted(n for n, v in got.items() if not v)
    finally:
        for s in subs:
            s.close()
    img = got["/depth/image_raw"][-1]
    assert np.array_equal(np.frombuffer(img.data, "<u2").reshape(img.height, img.width), frame.depth.depth)
    assert list(got["/joint_states"][-1].name) == list(JOINT_NAMES)
    assert GraspEstimate.model_validate_json(got["/handover/grasp"][-1].data).label == "pinch-side"
    assert got["/tf_static"][-1].transforms[0].child_frame_id == "depth_camera_link"
    assert len(got["/body_tracking_data"][-1].markers) == 32 * len(frame.body.bodies)


def test_samples_carry_rmw_zenohs_attachment_and_their_encodings(bridge, frame):
    """What rmw_zenoh reads besides the payload: the attachment (sequence, timestamp, 16-byte GID);
    and every sample, the project's and the bridge's, names its Zenoh encoding."""
    import zenoh

    bus, a, b, _fox, _proc = bridge
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{a}", f"tcp/127.0.0.1:{b}"]))
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    seen: dict[str, tuple] = {}
    with zenoh.open(conf) as s:
        def on(sample):
            att = sample.attachment.to_bytes() if sample.attachment is not None else b""
            seen.setdefault(str(sample.key_expr), (str(sample.encoding), att, sample.payload.to_bytes()))

        subs = [s.declare_subscriber(ros2.DEPTH.key(41), on), s.declare_subscriber(topics.DEPTH.key(bus.cell), on),
                s.declare_subscriber(topics.STATUS.key(bus.cell, "ros_bridge"), on)]
        with Feeder(bus, frame):
            assert wait_for(lambda: len(seen) == 3, 15), list(seen)
        for sub in subs:
            sub.undeclare()
    enc, att, payload = seen[ros2.DEPTH.key(41)]
    assert enc == "application/cdr;sensor_msgs/msg/Image" and payload[:4] == b"\x00\x01\x00\x00"
    seq, ts, n = struct.unpack("<qqB", att[:17])
    assert seq >= 1 and abs(ts - time.time_ns()) < 60e9 and n == 16 and len(att) == 33
    assert seen[topics.DEPTH.key(bus.cell)][0] == "application/octet-stream;handover/DepthFrame/v1"
    assert seen[topics.STATUS.key(bus.cell, "ros_bridge")][0] == "application/octet-stream;handover/ServiceStatus/v1"


def test_a_malformed_input_is_counted_and_dropped(bridge, frame):
    bus, *_ = bridge
    beats = bus.latest(topics.STATUS, "ros_bridge")
    time.sleep(0.5)
    bus.put_raw(topics.DEPTH.key(bus.cell), b"HOVR garbage")
    bus.put_raw(topics.GRASP.key(bus.cell), b"\x00" * 40)

    def counted():
        s = beats.take(1.0)
        return s is not None and s.decode_errors.get("DepthFrame", 0) >= 1 and s.decode_errors.get("GraspEstimate", 0) >= 1

    assert wait_for(counted, 10)

    def bridged():
        s = beats.take(1.0)
        return s is not None and (s.detail.get("out_depth_image_raw") or 0) > 0

    with Feeder(bus, frame):  # still bridging afterwards
        assert wait_for(bridged, 10)


SUBPROTOCOLS = ("foxglove.websocket.v1", "foxglove.sdk.v1")
"""The Foxglove WebSocket protocol's names: foxglove-sdk 0.30 answers to the second, the same
protocol (JSON ops, binary messageData frames) under the SDK's name."""


def _foxglove_receive(port: int, want: set[str], timeout: float = 20.0) -> dict[str, bytes]:
    """A foxglove.websocket.v1 client: read the advertised channels, subscribe to all, and return
    the first message of each channel in ``want``."""
    import websockets

    async def run():
        async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=list(SUBPROTOCOLS)) as ws:
            assert ws.subprotocol in SUBPROTOCOLS
            channels: dict[int, dict] = {}
            got: dict[str, bytes] = {}
            subscribed: dict[int, int] = {}
            deadline = time.monotonic() + timeout
            while set(got) < want and time.monotonic() < deadline:
                frame = await asyncio.wait_for(ws.recv(), timeout=max(0.1, deadline - time.monotonic()))
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    if msg["op"] == "advertise":
                        new = [c for c in msg["channels"] if c["id"] not in channels]
                        for c in new:
                            channels[c["id"]] = c
                        subs = [{"id": 100 + c["id"], "channelId": c["id"]} for c in new]
                        subscribed.update({s["id"]: s["channelId"] for s in subs})
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                elif frame[0] == 0x01:  # messageData: opcode, u32 subscription, u64 log time, payload
                    sub_id, _log_time = struct.unpack_from("<IQ", frame, 1)
                    ch = channels[subscribed[sub_id]]
                    got.setdefault(ch["topic"], frame[13:])
            return channels, got

    return asyncio.run(run())


def test_a_foxglove_client_receives_every_channel(bridge, frame):
    bus, _a, _b, fox, _proc = bridge
    want = {t.name for t in ros2.ROS_TOPICS}
    with Feeder(bus, frame):
        channels, got = _foxglove_receive(fox, want)
    assert set(got) == want
    by_topic = {c["topic"]: c for c in channels.values()}
    for t in ros2.ROS_TOPICS:
        c = by_topic[t.name]
        assert (c["encoding"], c["schemaName"], c["schemaEncoding"]) == ("cdr", t.type, "ros2msg")
        JAZZY.deserialize_cdr(got[t.name], t.type)  # every message decodes as its schema says
    img = JAZZY.deserialize_cdr(got["/depth/image_raw"], "sensor_msgs/msg/Image")
    assert np.array_equal(np.frombuffer(img.data, "<u2").reshape(img.height, img.width), frame.depth.depth)
    state = json.loads(JAZZY.deserialize_cdr(got["/handover/tasker_state"], "std_msgs/msg/String").data)
    assert TaskerState.model_validate(state) == tasker(state["stamp_ns"], bus.cell)


def test_through_the_access_controlled_router_ros2_tools_join_as_cli(tmp_path, cell, registry, monkeypatch, frame):
    """As ``handover up`` and compose run it: the router admits users with passwords only and
    enforces the generated ACL; the bridge joins as ``ros_bridge``, and a ROS 2 tool (zenoh-ros2-sdk,
    configured as rmw_zenoh would be: client mode, usrpwd) joins as ``cli`` and sees the topics."""
    from zenoh_ros2_sdk import ROS2Subscriber, ZenohSession, get_topic_names_and_types

    from handover.shared.settings import BusSettings, Settings

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    path = access.credentials_path(Settings(cache_dir=tmp_path))
    creds = access.ensure_credentials(path)
    router = access.Router.acquire(cell, [endpoint], path)
    client = {"HANDOVER_BUS__MODE": "client", "HANDOVER_BUS__LISTEN": "[]", "HANDOVER_BUS__CONNECT": json.dumps([endpoint])}
    proc = start_service("ros_bridge", cell, listen=0, capture=True, HANDOVER_BUS__USER="ros_bridge",
                         HANDOVER_BUS__PASSWORD=creds["ros_bridge"], HANDOVER_ROS_BRIDGE__DOMAIN_ID="42", **client)
    camera = Bus(Settings(cell=cell, bus=BusSettings(mode="client", connect=[endpoint], user="camera_replay",
                                                     password=creds["camera_replay"])), "camera_replay")
    monkeypatch.setenv("ZENOH_CONFIG_OVERRIDE", f'mode="client";connect/endpoints=["{endpoint}"];listen/endpoints=[];'
                                                f'scouting/gossip/enabled=false;transport/auth/usrpwd/user="cli";'
                                                f'transport/auth/usrpwd/password="{creds["cli"]}"')
    sdk = ZenohSession.get_instance("127.0.0.1", port)
    try:
        assert wait_for(lambda: "ros_bridge" in camera.alive(timeout=0.5), 30), "the bridge did not come up"
        want = {t.name: [t.type] for t in ros2.ROS_TOPICS}
        assert wait_for(lambda: dict(get_topic_names_and_types(domain_id=42)) == want, 15), get_topic_names_and_types(domain_id=42)
        got: list = []
        sub = ROS2Subscriber(ros2.DEPTH.name, ros2.DEPTH.type, got.append, domain_id=42)
        with Feeder(camera, frame):
            assert wait_for(lambda: got, 15)
        sub.close()
        img = got[-1]
        assert np.array_equal(np.frombuffer(img.data, "<u2").reshape(img.height, img.width), frame.depth.depth)

        # the bridge's user may not steer: its RobotCommand never reaches the robot's side, while the
        # CLI's does; and a ROS 2 key put by anyone else (here the CLI) reaches no ROS 2 subscriber
        def join(user):
            return Bus(Settings(cell=cell, bus=BusSettings(mode="client", connect=[endpoint], user=user, password=creds[user])), user)

        with join("ros_bridge") as rb, join("cli") as cli, join("robot_sim") as arm:
            heard = []
            arm.subscribe(topics.ROBOT_COMMAND, heard.append)
            forged: list = []
            sub = ROS2Subscriber(ros2.GRASP.name, ros2.GRASP.type, forged.append, domain_id=42)
            time.sleep(0.5)
            rb.publish(topics.ROBOT_COMMAND, RobotCommand(stamp_ns=1, cell=cell, command_id="rb", kind="stop"))
            cli.publish(topics.ROBOT_COMMAND, RobotCommand(stamp_ns=2, cell=cell, command_id="cli", kind="stop"))
            cli.put_raw(ros2.GRASP.key(42), b"\x00\x01\x00\x00\x03\x00\x00\x00hi\x00", encoding="application/cdr")
            assert wait_for(lambda: heard, 5)
            time.sleep(0.5)
            sub.close()
            assert [c.command_id for c in heard] == ["cli"] and forged == []
    finally:
        sdk.close()
        camera.close()
        proc.terminate()
        _out, err = proc.communicate(timeout=10)
        router.release()
    assert proc.returncode == 0, err[-3000:]
