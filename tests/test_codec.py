"""The codec: every message survives a round trip; bad payloads are refused with a reason."""

import json
import struct
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from handover.shared import codec
from handover.shared.codec import DecodeError, decode, encode
from handover.shared.messages import (
    DEPTH_MAX_SIDE,
    MAX_BODIES,
    MESSAGE_TYPES,
    TRAJECTORY_MAX_SAMPLES,
    Body,
    BodyFrame,
    CandidateOutcome,
    DepthFrame,
    GraspEstimate,
    PlanRequest,
    PlanResult,
    Pose,
    RobotCommand,
    Trajectory,
)
from tests.strategies import models


def same(a, b) -> bool:
    return type(a) is type(b) and a.model_dump(mode="json") == b.model_dump(mode="json")


@pytest.mark.parametrize("name", sorted(MESSAGE_TYPES))
def test_every_message_round_trips(name):
    cls = MESSAGE_TYPES[name]

    @settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.too_slow])
    @given(models(cls))
    def check(msg):
        payload = encode(msg)
        back = decode(payload, cls)
        assert same(msg, back)
        assert encode(back) == payload  # canonical: re-encoding gives the same bytes
        # the JSON form (panel, OpenAPI) round-trips too
        assert same(cls.model_validate_json(msg.model_dump_json()), msg)

    check()


def test_large_arrays_round_trip_without_copy():
    depth = np.random.default_rng(1).integers(0, 65535, size=(576, 640), dtype=np.uint16)
    payload = encode(DepthFrame(stamp_ns=5, depth=depth))
    back = decode(payload, DepthFrame)
    assert np.array_equal(back.depth, depth)
    assert not back.depth.flags.owndata and not back.depth.flags.writeable  # a view of the payload
    assert np.shares_memory(back.depth, np.frombuffer(payload, np.uint8))
    assert back.depth.ctypes.data % 8 == 0  # aligned buffer


def test_empty_arrays_round_trip():
    empty = DepthFrame(stamp_ns=0, depth=np.zeros((0, 640), np.uint16))
    assert decode(encode(empty), DepthFrame).depth.shape == (0, 640)
    traj = Trajectory(times=np.zeros(0), positions=np.zeros((0, 7)), velocities=np.zeros((0, 7)))
    assert decode(encode(traj), Trajectory).positions.shape == (0, 7)


def test_big_endian_input_travels_little_endian():
    depth = np.arange(12, dtype=">u2").reshape(3, 4)
    back = decode(encode(DepthFrame(stamp_ns=0, depth=depth)), DepthFrame)
    assert back.depth.dtype.str == "<u2" and np.array_equal(back.depth, depth)


def _frame() -> bytes:
    return encode(DepthFrame(stamp_ns=1, depth=np.ones((4, 4), np.uint16)))


def _with_header(header: dict | bytes, tail: bytes = b"") -> bytes:
    raw = header if isinstance(header, bytes) else json.dumps(header).encode()
    return struct.pack("<4sHHI", codec.MAGIC, codec.SCHEMA_VERSION, 0, len(raw)) + raw + tail


@pytest.mark.parametrize(
    "payload, field, needle",
    [
        (b"", None, "shorter"),
        (b"not a handover message at all", None, "bad magic"),
        (struct.pack("<4sHHI", codec.MAGIC, 99, 0, 0), None, "schema version 99"),
        (_frame()[:40], None, "runs past"),
        (_with_header({"type": "DepthFrame"}), None, "lacks"),
        (_with_header({"type": "BodyFrame", "body": {}, "arrays": []}), None, "is a BodyFrame"),
        (_with_header({"type": "DepthFrame", "v": 1, "body": {"stamp_ns": -1, "depth": {"$nd": 0}}, "arrays": [["<u2", [1, 1], 0, 2]]}, b"\0" * 16), "stamp_ns", "greater than or equal"),
        (_with_header({"type": "DepthFrame", "v": 1, "body": {"stamp_ns": 0, "depth": {"$nd": 0}}, "arrays": [["<f4", [1, 1], 0, 4]]}, b"\0" * 16), "depth", "cannot be safely cast"),
        (_with_header({"type": "DepthFrame", "v": 1, "body": {"stamp_ns": 0, "depth": {"$nd": 0}}, "arrays": [["<u2", [100, 100], 0, 20000]]}, b"\0" * 16), None, "runs past"),
        (_with_header({"type": "DepthFrame", "v": 1, "body": {"stamp_ns": 0, "depth": {"$nd": 3}}, "arrays": []}), None, "out of range"),
        (_with_header({"type": "DepthFrame", "v": 1, "body": {"stamp_ns": 0, "depth": {"$nd": 0}}, "arrays": [["|O", [1], 0, 8]]}, b"\0" * 16), None, "non-numeric"),
    ],
)
def test_malformed_payloads_name_the_problem(payload, field, needle):
    with pytest.raises(DecodeError) as info:
        decode(payload, DepthFrame)
    assert info.value.kind == "DepthFrame"
    assert info.value.field == field
    assert needle in str(info.value)


def test_decode_error_names_nested_field():
    body = Body(body_id=0, positions=np.zeros((32, 3), np.float32), orientations=np.zeros((32, 4), np.float32), confidence=np.zeros(32, np.uint8))
    bad = body.model_copy(update={"body_id": -4})  # model_copy skips validation, as a buggy sender would
    with pytest.raises(DecodeError) as info:
        decode(encode(BodyFrame(stamp_ns=0, bodies=[bad])), BodyFrame)
    assert info.value.field == "bodies.0.body_id"


def test_wrong_array_shape_is_refused():
    with pytest.raises(ValueError, match=r"shape \[31, 3\] does not match 32x3"):
        Body(body_id=0, positions=np.zeros((31, 3), np.float32), orientations=np.zeros((32, 4), np.float32), confidence=np.zeros(32, np.uint8))


def test_non_finite_and_inconsistent_messages_are_refused():
    with pytest.raises(ValueError, match="finite"):
        PlanRequest(stamp_ns=0, request_id="r", kind="joint", q_start=(float("nan"),) + (0.0,) * 6, q_goal=(0.0,) * 7)
    with pytest.raises(ValueError, match="needs object_pose"):
        PlanRequest(stamp_ns=0, request_id="r", kind="grasp", q_start=(0.0,) * 7)
    with pytest.raises(ValueError, match="needs a label"):
        GraspEstimate(stamp_ns=0, source_stamp_ns=0, side="left", status="ok")
    with pytest.raises(ValueError, match="increase"):
        Trajectory(times=np.array([0.0, 0.0]), positions=np.zeros((2, 7)), velocities=np.zeros((2, 7)))


@given(st.binary(max_size=200))
@settings(max_examples=200, deadline=None)
def test_random_bytes_never_crash_the_decoder(blob):
    with pytest.raises(DecodeError):
        decode(blob, DepthFrame)


def test_peek_type():
    assert codec.peek_type(_frame()) == "DepthFrame"


# --------------------------------------------------------------------------------------------
# Bounded inputs (issue 13): a hostile payload is refused cheaply, with a reason code, and
# nothing but DecodeError ever leaves decode().


def _body(i: int = 0) -> Body:
    return Body(body_id=i, positions=np.zeros((32, 3), np.float32), orientations=np.tile(np.float32([0, 0, 0, 1]), (32, 1)),
                confidence=np.zeros(32, np.uint8))


def test_a_crowded_body_frame_is_refused_quickly_naming_the_cap():
    crowd = BodyFrame.model_construct(stamp_ns=0, cell="cell0", frame_id="depth_camera_link",
                                      bodies=[_body(i) for i in range(200)])  # unvalidated, as a hostile sender
    payload = encode(crowd)
    assert len(payload) > 200_000
    start = time.perf_counter()
    with pytest.raises(DecodeError) as info:
        decode(payload, BodyFrame)
    elapsed = time.perf_counter() - start
    assert info.value.code == "too_long" and info.value.field == "bodies"
    assert f"200 items, at most {MAX_BODIES}" in str(info.value)
    assert elapsed < 0.05, f"refusing took {elapsed * 1e3:.1f} ms"
    with pytest.raises(ValueError, match=f"at most {MAX_BODIES} items"):  # and no honest sender can build one
        BodyFrame(stamp_ns=0, bodies=[_body(i) for i in range(MAX_BODIES + 1)])


def _deep(depth: int) -> bytes:
    return b'{"type":"BodyFrame","v":1,"body":{"bodies":' + b"[" * depth + b"]" * depth + b'},"arrays":[]}'


_SPEC = {"type": "DepthFrame", "v": 1, "body": {"stamp_ns": 0, "depth": {"$nd": 0}}}


@pytest.mark.parametrize(
    "payload, code, needle",
    [
        (_with_header(_deep(100_000)), "header_size", "over the 65536-byte cap"),
        (_with_header(_deep(900)), "header_depth", "nests 902 deep"),
        (_with_header(_deep(codec.MAX_DEPTH)), "header_depth", "over the cap of 16"),
        (_with_header(b'{"type":"DepthFrame","v":1,"body":{"frame_id":"' + b"[" * 5000 + b'"},"arrays":[]}'), "invalid", "Field required"),
        (_with_header({"type": "DepthFrame", "v": 1, "body": {}, "arrays": 5}), "header_shape", "arrays 5 is not a list"),
        (_with_header({"type": ["DepthFrame"], "v": 1, "body": {}, "arrays": []}), "header_shape", "is not a string"),
        (_with_header(b'{"type":"DepthFrame","v":1,"body":{"stamp_ns":' + b"9" * 5000 + b'},"arrays":[]}'), "header_json", "4300 digits"),
        (_with_header(b'{"type":"DepthFrame","body":{"a":"\\'), "header_json", "not JSON"),
        (_with_header({**_SPEC, "arrays": [["<u2", [1], "0", 2]]}, b"\0" * 16), "array_spec", "integer offset"),
        (_with_header({**_SPEC, "arrays": [["<u2", [1], 0.5, 2]]}, b"\0" * 16), "array_spec", "integer offset"),
        (_with_header({**_SPEC, "arrays": [["<u2", [2**32, 2**32], 0, 0]]}, b"\0" * 16), "array_spec", "dimensions"),
        (_with_header({**_SPEC, "arrays": [["<u2", [True, 2], 0, 4]]}, b"\0" * 16), "array_spec", "dimensions"),
        (_with_header({**_SPEC, "arrays": [["<u2", [1] * 9, 0, 2]]}, b"\0" * 16), "array_spec", "at most 8"),
        (_with_header({**_SPEC, "arrays": [["<u2"]]}), "array_spec", "is not [dtype"),
        (_with_header({**_SPEC, "arrays": [[{"a": 1}, [1], 0, 2]]}, b"\0" * 16), "array_spec", "dtype string"),
        (_with_header({**_SPEC, "arrays": [["(2,)u1", [1], 0, 2]]}, b"\0" * 16), "array_spec", "non-numeric"),
        (_with_header({**_SPEC, "arrays": [[">u2", [1, 1], 0, 2]]}, b"\0" * 16), "array_spec", "big-endian"),
        (_with_header({**_SPEC, "arrays": [["<u2", [1, 1], 0, 2]] * 65}, b"\0" * 16), "too_many_arrays", "65 arrays"),
        (_with_header({**_SPEC, "body": {"stamp_ns": 0, "depth": {"$nd": True}}, "arrays": [["<u2", [1, 1], 0, 2]] * 2}, b"\0" * 16),
         "array_ref", "True is out of range"),
        (_with_header({**_SPEC, "body": [1, 2], "arrays": []}), "invalid", "valid dictionary"),
    ],
)
def test_hostile_headers_are_refused_with_a_reason_code(payload, code, needle):
    kind = "BodyFrame" if b'"BodyFrame"' in payload[:60] else "DepthFrame"
    with pytest.raises(DecodeError) as info:
        decode(payload, MESSAGE_TYPES[kind])
    assert info.value.code == code and info.value.code in codec.REASONS
    assert needle in str(info.value)
    assert len(str(info.value)) < 400  # a hostile value does not become a huge log line


def test_oversized_arrays_are_refused_on_the_wire():
    big = DepthFrame.model_construct(stamp_ns=0, cell="cell0", frame_id="d", seq=0, depth=np.zeros((2, DEPTH_MAX_SIDE + 1), np.uint16))
    with pytest.raises(DecodeError) as info:
        decode(encode(big), DepthFrame)
    assert info.value.field == "depth" and f"free dimensions are at most {DEPTH_MAX_SIDE}" in str(info.value)
    n = TRAJECTORY_MAX_SAMPLES + 1
    with pytest.raises(ValueError, match=f"at most {TRAJECTORY_MAX_SAMPLES}"):
        Trajectory(times=np.arange(n, dtype=float), positions=np.zeros((n, 7)), velocities=np.zeros((n, 7)))


def test_the_caps_leave_room_for_the_largest_real_messages():
    full = [
        BodyFrame(stamp_ns=0, bodies=[_body(i) for i in range(MAX_BODIES)]),
        DepthFrame(stamp_ns=0, depth=np.zeros((DEPTH_MAX_SIDE, DEPTH_MAX_SIDE), np.uint16)),
        RobotCommand(stamp_ns=0, command_id="c", kind="trajectory", trajectory=Trajectory(
            times=np.arange(TRAJECTORY_MAX_SAMPLES) * 1e-3, positions=np.zeros((TRAJECTORY_MAX_SAMPLES, 7)),
            velocities=np.zeros((TRAJECTORY_MAX_SAMPLES, 7)))),
        PlanResult(stamp_ns=0, request_id="r" * 40, ok=True, error="e" * 200, advice="a" * 200, candidates=[
            CandidateOutcome(index=i, theta_y=0.1, theta_z=0.2, outcome="in_collision", detail="d" * 100,
                             grasp_pose=Pose(), standoff_pose=Pose()) for i in range(10)]),
        GraspEstimate(stamp_ns=0, source_stamp_ns=0, side="left", status="no_hand",
                      hand_points=[(0.123456789, -0.123456789, 1.23456789)] * 64),
    ]
    for msg in full:
        payload = encode(msg)
        hlen = struct.unpack_from("<I", payload, 8)[0]
        assert hlen < codec.MAX_HEADER_BYTES / 4, type(msg).__name__
        assert codec._nesting(payload[12:12 + hlen]) <= codec.MAX_DEPTH // 2, type(msg).__name__
        assert same(decode(payload, type(msg)), msg)


def test_the_nesting_scan_skips_strings_and_stays_linear():
    assert codec._nesting(b'{"a":"[[{{\\"]]","b":[{"c":"}}"}]}') == 3
    assert codec._nesting(b"") == 0 and codec._nesting(b"5") == 0
    for hostile in (b'"\\"' * 20_000, b'["' * 30_000, b"\\" * 60_000, b'"' + b"[" * 60_000):
        start = time.perf_counter()
        codec._nesting(hostile)
        assert time.perf_counter() - start < 0.05


_JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.sampled_from(["$nd", "type", "body", "arrays", "stamp_ns", "depth", "x"]), inner, max_size=4),
    max_leaves=30,
)


@given(body=_JSON, arrays=_JSON, typ=st.sampled_from(["DepthFrame", "BodyFrame", 5, None]), tail=st.binary(max_size=64))
@settings(max_examples=300, deadline=None)
def test_wrong_typed_headers_only_ever_raise_decode_error(body, arrays, typ, tail):
    payload = _with_header({"type": typ, "v": 1, "body": body, "arrays": arrays}, tail)
    for cls in (DepthFrame, BodyFrame):
        try:
            decode(payload, cls)
        except DecodeError as exc:
            assert exc.code in codec.REASONS
