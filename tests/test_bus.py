"""The bus over real Zenoh sessions on loopback: typed traffic, bad payloads, queries, liveliness."""

import logging
import struct
import time

import numpy as np
import pytest

from handover.shared import topics
from handover.shared.bus import BusError, Counters, wait_for
from handover.shared.codec import MAGIC, SCHEMA_VERSION, encode
from handover.shared.messages import MAX_BODIES, Body, BodyFrame, Control, DepthFrame, PlanRequest, PlanResult, RobotState


def _settle():
    time.sleep(0.3)  # let the subscription reach the other session


def test_publish_subscribe_typed(bus_pair):
    a, b = bus_pair
    got = []
    b.subscribe(topics.DEPTH, got.append)
    _settle()
    a.publish(topics.DEPTH, DepthFrame(stamp_ns=7, seq=3, depth=np.full((5, 6), 1234, np.uint16)))
    assert wait_for(lambda: got, 3)
    assert got[0].seq == 3 and got[0].depth.shape == (5, 6) and int(got[0].depth[0, 0]) == 1234
    assert a.counters.msgs_out == 1 and b.counters.msgs_in == 1


def test_publish_refuses_the_wrong_type(bus_pair):
    a, _ = bus_pair
    with pytest.raises(TypeError, match="camera/depth carries DepthFrame, not Control"):
        a.publish(topics.DEPTH, Control(stamp_ns=0, action="start"))


def test_malformed_payload_is_counted_logged_once_per_kind_of_failure_and_dropped(bus_pair, cell, caplog):
    a, b = bus_pair
    got = []
    b.subscribe(topics.CONTROL, got.append)
    _settle()
    key = topics.CONTROL.key(cell)
    with caplog.at_level(logging.WARNING, logger="handover.bus"):
        a.put_raw(key, b"\x00garbage that is long enough")
        a.put_raw(key, encode(RobotState(stamp_ns=0, q=(0.0,) * 7, gripper_width=0.08)))  # the wrong type
        a.publish(topics.CONTROL, Control(stamp_ns=1, action="pause"))
        assert wait_for(lambda: got, 3)
    assert [m.action for m in got] == ["pause"]  # the good one still arrives, the bad ones do not
    assert b.counters.decode_errors["Control"] == 2
    assert b.counters.errors[("Control", "magic")] == 1 and b.counters.errors[("Control", "wrong_type")] == 1
    assert "is a RobotState, not a Control" in b.counters.last_error
    warnings = [r.getMessage() for r in caplog.records if "dropped a bad Control" in r.getMessage()]
    assert len(warnings) == 2  # one line per kind of failure, each with its reason
    assert "(magic;" in warnings[0] and "bad magic" in warnings[0]
    assert "(wrong_type;" in warnings[1] and "is a RobotState" in warnings[1]


def test_a_failing_handler_does_not_stop_delivery(bus_pair):
    a, b = bus_pair
    seen = []

    def handler(msg):
        seen.append(msg.action)
        if msg.action == "pause":
            raise RuntimeError("boom")

    b.subscribe(topics.CONTROL, handler)
    _settle()
    a.publish(topics.CONTROL, Control(stamp_ns=1, action="pause"))
    a.publish(topics.CONTROL, Control(stamp_ns=2, action="resume"))
    assert wait_for(lambda: len(seen) == 2, 3)
    assert "RuntimeError: boom" in b.counters.last_error


def test_latest_keeps_only_the_newest(bus_pair):
    a, b = bus_pair
    slot = b.latest(topics.ROBOT_STATE)
    _settle()
    for i in range(20):
        a.publish(topics.ROBOT_STATE, RobotState(stamp_ns=i, q=(0.0,) * 7, gripper_width=0.01))
    assert wait_for(lambda: slot.get() is not None and slot.get().stamp_ns == 19, 3)
    assert slot.take().stamp_ns == 19
    assert slot.take(timeout=0.05) is None  # nothing new since
    assert slot.dropped >= 1  # overwritten before being read


def _joint_request(**kw):
    return PlanRequest(stamp_ns=0, request_id="r1", kind="joint", q_start=(0.0,) * 7, q_goal=(0.1,) * 7, **kw)


def test_query_and_queryable(bus_pair):
    a, b = bus_pair

    def plan(req: PlanRequest) -> PlanResult:
        if req.time_budget_s < 0.5:
            raise ValueError("time budget too small for this scene")
        return PlanResult(stamp_ns=1, request_id=req.request_id, ok=True, planning_time_s=0.01)

    b.queryable(topics.PLAN, plan)
    _settle()
    reply = a.query(topics.PLAN, _joint_request(), timeout=3)
    assert reply.ok and reply.request_id == "r1"
    with pytest.raises(BusError, match="bad request: time budget too small"):
        a.query(topics.PLAN, _joint_request(time_budget_s=0.1), timeout=3)


def test_malformed_request_gets_an_error_reply(bus_pair, cell):
    a, b = bus_pair
    b.queryable(topics.PLAN, lambda req: PlanResult(stamp_ns=0, request_id=req.request_id, ok=True))
    _settle()
    bad = _joint_request().model_copy(update={"q_goal": None})  # joint request without a goal
    replies = list(a._session.get(topics.PLAN.key(cell), payload=encode(bad), timeout=3))
    assert replies and replies[0].err is not None
    assert "a joint request needs q_goal" in replies[0].err.payload.to_string()
    assert b.counters.decode_errors["PlanRequest"] == 1


def test_every_sample_names_its_encoding_and_decoding_needs_none(bus_pair, cell):
    """Issue 15: samples, requests and replies say what they carry
    (``application/octet-stream;handover/<Type>/v<version>``, error replies ``text/plain``), and a
    payload without that encoding (an older sender) still decodes."""
    a, b = bus_pair
    enc = f"application/octet-stream;handover/{{}}/v{SCHEMA_VERSION}"
    seen = {}
    sub = a._session.declare_subscriber(topics.CONTROL.key(cell), lambda s: seen.setdefault("put", str(s.encoding)))

    def answer(query):  # a queryable that replies without naming an encoding
        seen["request"] = str(query.encoding)
        query.reply(query.key_expr, encode(PlanResult(stamp_ns=1, request_id="r1", ok=True)))

    raw = a._session.declare_queryable(topics.PLAN.key(cell), answer)
    got = []
    b.subscribe(topics.CONTROL, got.append)
    _settle()
    b.publish(topics.CONTROL, Control(stamp_ns=1, action="pause"))
    assert b.query(topics.PLAN, _joint_request(), timeout=3).ok
    assert wait_for(lambda: "put" in seen, 3)
    sub.undeclare()
    raw.undeclare()
    assert seen == {"put": enc.format("Control"), "request": enc.format("PlanRequest")}

    b.queryable(topics.PLAN, lambda req: PlanResult(stamp_ns=1, request_id=req.request_id, ok=True))
    _settle()
    replies = list(a._session.get(topics.PLAN.key(cell), payload=encode(_joint_request()), timeout=3))
    assert str(replies[0].ok.encoding) == enc.format("PlanResult")
    bad = list(a._session.get(topics.PLAN.key(cell), payload=b"junk", timeout=3))
    assert str(bad[0].err.encoding) == "text/plain"
    a.put_raw(topics.CONTROL.key(cell), encode(Control(stamp_ns=2, action="resume")), encoding="zenoh/bytes")
    assert wait_for(lambda: len(got) == 2, 3) and got[1].action == "resume"


def test_query_without_a_queryable_times_out_with_a_reason(bus_pair):
    a, _ = bus_pair
    with pytest.raises(BusError, match="no reply within"):
        a.query(topics.PLAN, _joint_request(), timeout=0.5)


def test_liveliness(bus_pair):
    a, b = bus_pair
    changes = []
    b.watch_alive(lambda name, alive: changes.append((name, alive)))
    a.declare_alive()
    assert wait_for(lambda: "camera_replay" in b.alive(timeout=0.5), 3)
    assert wait_for(lambda: ("camera_replay", True) in changes, 3)
    a.close()
    assert wait_for(lambda: ("camera_replay", False) in changes, 5)


# --------------------------------------------------------------------------------------------
# Bounded inputs (issue 13): hostile payloads are counted by reason and dropped, never raised
# into the subscriber, and a flood of them costs a bounded number of log lines.


def _raw(header: bytes) -> bytes:
    return struct.pack("<4sHHI", MAGIC, SCHEMA_VERSION, 0, len(header)) + header


def _deep_body_frame(depth: int = 5000) -> bytes:
    return _raw(b'{"type":"BodyFrame","v":1,"body":{"bodies":' + b"[" * depth + b"]" * depth + b'},"arrays":[]}')


def _body(i: int) -> Body:
    return Body(body_id=i, positions=np.zeros((32, 3), np.float32), orientations=np.tile(np.float32([0, 0, 0, 1]), (32, 1)),
                confidence=np.zeros(32, np.uint8))


def test_hostile_payloads_are_counted_by_reason_never_raised(bus_pair, cell):
    a, b = bus_pair
    got = []
    b.subscribe(topics.BODY, got.append)
    _settle()
    key = topics.BODY.key(cell)
    crowd = BodyFrame.model_construct(stamp_ns=0, cell=cell, frame_id="depth_camera_link", bodies=[_body(i) for i in range(200)])
    hostile = {
        "header_depth": _deep_body_frame(),
        "header_shape": _raw(b'{"type":"BodyFrame","v":1,"body":{},"arrays":7}'),
        "array_spec": _raw(b'{"type":"BodyFrame","v":1,"body":{},"arrays":[["<f4",[1],"0",4]]}'),
        "header_json": _raw(b'{"type":"BodyFrame","v":1,"body":{"stamp_ns":' + b"7" * 5000 + b'},"arrays":[]}'),
        "too_long": encode(crowd),
    }
    for payload in hostile.values():
        a.put_raw(key, payload)
    a.publish(topics.BODY, BodyFrame(stamp_ns=9, bodies=[_body(i) for i in range(MAX_BODIES)]))
    assert wait_for(lambda: got and b.counters.decode_errors["BodyFrame"] == len(hostile), 5), dict(b.counters.errors)
    assert len(got) == 1 and len(got[0].bodies) == MAX_BODIES  # the honest frame still arrives
    assert {code: b.counters.errors[("BodyFrame", code)] for code in hostile} == dict.fromkeys(hostile, 1)
    assert not [k for k in b.counters.errors if k[1] == "internal"]  # every failure had a named reason


def test_a_flood_of_bad_payloads_logs_a_bounded_number_of_lines(bus_pair, cell, caplog):
    a, b = bus_pair
    b.counters = Counters(log_interval_s=3600)  # a slow machine must not reopen the gate mid-flood
    b.subscribe(topics.BODY, lambda msg: None)
    _settle()
    key = topics.BODY.key(cell)
    kinds = [_deep_body_frame(), b"\x00not a handover message", _raw(b'{"type":"BodyFrame","v":1,"body":[],"arrays":[]}')]
    n = 10_000
    with caplog.at_level(logging.INFO, logger="handover.bus"):
        for i in range(n):
            a.put_raw(key, kinds[i % len(kinds)])
        assert wait_for(lambda: b.counters.decode_errors["BodyFrame"] == n, 30), b.counters.decode_errors
    lines = [r for r in caplog.records if r.name == "handover.bus"]
    assert len(lines) == len(kinds), [r.getMessage() for r in lines]  # one per kind of failure within the interval
    assert not any(r.exc_info for r in lines)  # no traceback per message
    assert sum(b.counters.errors.values()) == n
    assert b.counters.errors[("BodyFrame", "header_depth")] == len(range(0, n, 3))


def test_a_failing_handler_logs_its_traceback_at_a_bounded_rate(bus_pair, caplog):
    a, b = bus_pair
    seen = []

    def handler(msg):
        seen.append(msg)
        raise KeyError("missing")

    b.subscribe(topics.CONTROL, handler)
    _settle()
    with caplog.at_level(logging.WARNING, logger="handover.bus"):
        for i in range(50):
            a.publish(topics.CONTROL, Control(stamp_ns=i, action="pause"))
        assert wait_for(lambda: len(seen) == 50, 5)
    lines = [r for r in caplog.records if r.name == "handover.bus"]
    assert len(lines) == 1 and lines[0].exc_info is not None  # the first one shows where the bug is
    assert b.counters.errors[("Control handler", "KeyError")] == 50
    assert b.counters.decode_errors["Control"] == 0


def test_counters_log_each_kind_of_failure_once_per_interval(caplog):
    now = [100.0]
    counters = Counters(log_interval_s=10.0, clock=lambda: now[0])
    with caplog.at_level(logging.WARNING, logger="handover.bus"):
        for _ in range(500):
            counters.error("BodyFrame", "BodyFrame: header nests 900 deep", code="header_depth")
        counters.error("BodyFrame", "BodyFrame: bad magic", code="magic")
        now[0] += 9.9
        counters.error("BodyFrame", "BodyFrame: header nests 900 deep", code="header_depth")
        assert len(caplog.records) == 2
        now[0] += 0.2  # the interval has passed since the first line
        counters.error("BodyFrame", "BodyFrame: header nests 901 deep", code="header_depth")
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 3
    assert "(header_depth; first of its kind" in lines[0] and "(magic; first of its kind" in lines[1]
    assert "(header_depth; 500 more since the last line" in lines[2] and "901 deep" in lines[2]
    assert counters.decode_errors["BodyFrame"] == 503 and counters.errors[("BodyFrame", "header_depth")] == 502


def test_a_slow_reader_of_a_stream_drops_its_frames_and_stalls_no_one(cell):
    """Issue 13: one subscriber of ``camera/depth`` that takes 5 s per frame, behind a router.
    With blocking puts (this test, run with the streams' QoS set to BLOCK, measured gaps of 2.1 s
    in the body frames and a publish call blocked for 5 s) the router's queue to the slow reader
    fills, the router stops reading the camera's link and the body frames behind the depth
    frames stand still. Streams drop instead: the body frames keep coming, the camera's puts
    never wait, and a command put during the congestion still arrives."""
    import json
    import threading

    import zenoh

    from handover.shared.bus import Bus
    from handover.shared.messages import RobotCommand
    from tests.conftest import free_port, loopback_settings

    port = free_port()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    router = zenoh.open(conf)

    def client(name):
        s = loopback_settings(connect=[port], cell=cell)
        s.bus.mode = "client"
        return Bus(s, name)

    done = threading.Event()
    camera, slow, tasker, robot = client("camera_replay"), client("classifier"), client("tasker"), client("robot_sim")
    try:
        slow.subscribe(topics.DEPTH, lambda m: done.wait(5.0))  # 5 s a frame, until the test ends
        bodies, commands = [], []
        tasker.subscribe(topics.BODY, lambda m: bodies.append(time.monotonic()))
        robot.subscribe(topics.ROBOT_COMMAND, commands.append)
        time.sleep(1.0)
        stop = time.monotonic() + 6.0
        depth = DepthFrame(stamp_ns=0, seq=0, depth=np.full((576, 640), 1000, np.uint16))  # the Kinect's NFOV unbinned frame

        def depth_loop():
            while time.monotonic() < stop:
                camera.publish(topics.DEPTH, depth)
                time.sleep(0.005)

        feeder = threading.Thread(target=depth_loop, daemon=True)
        feeder.start()
        longest_put = 0.0
        while time.monotonic() < stop:
            t0 = time.monotonic()
            camera.publish(topics.BODY, BodyFrame(stamp_ns=0))
            longest_put = max(longest_put, time.monotonic() - t0)
            if len(bodies) == 30:
                tasker.publish(topics.ROBOT_COMMAND, RobotCommand(stamp_ns=0, command_id="during-congestion", kind="stop"))
            time.sleep(1 / 30)
        feeder.join(10)
        assert bodies, "no body frame arrived"
        gap = float(np.max(np.diff(bodies + [time.monotonic()])))
        assert gap < 1.0, f"the body frames stood still for {gap:.2f} s behind a slow depth reader"
        assert len(bodies) > 60, f"only {len(bodies)} body frames in 6 s"
        assert longest_put < 1.0, f"a body put waited {longest_put:.2f} s"
        assert wait_for(lambda: commands, 3) and commands[0].command_id == "during-congestion"
    finally:
        done.set()  # the slow reader's callback returns, so its session closes at once
        for b in (camera, slow, tasker, robot):
            b.close()
        router.close()
