"""A decoder written from docs/ros2.md ("The wire format, byte by byte") alone, with struct, json
and numpy only, agrees with the project's codec on a real depth frame and a grasp estimate.

Issue 15: a decoder written from the README got the depth frame wrong (it read the buffers from
the payload's start). The decoder below follows the documented layout step by step; the page's
worked example (header length, buffer area start, the pixels' sum) is checked too, so the page
and the codec cannot drift apart unnoticed.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest

from handover.shared.codec import decode, encode
from handover.shared.feed import BUNDLED_FEED, open_feed
from handover.shared.messages import DepthFrame, GraspEstimate, Pose

DOC = Path(__file__).resolve().parents[1] / "docs" / "ros2.md"


def decode_from_docs(payload: bytes) -> tuple[str, dict]:
    """The documented decoder: (type, body with every ``{"$nd": i}`` replaced by its array)."""
    magic, version, flags, h = struct.unpack_from("<4sHHI", payload, 0)  # bytes 0-11, little-endian
    assert magic == b"HOVR" and version == 1 and flags == 0
    header = json.loads(payload[12:12 + h].decode("utf-8"))
    assert header["v"] == version
    area = (12 + h + 7) // 8 * 8  # A: the first multiple of 8 at or after 12 + H
    arrays = []
    for dtype, shape, offset, nbytes in header["arrays"]:
        dt = np.dtype(dtype)
        assert int(np.prod(shape)) * dt.itemsize == nbytes
        arrays.append(np.frombuffer(payload[area + offset:area + offset + nbytes], dtype=dt).reshape(shape))

    def put(node):
        if isinstance(node, dict):
            if set(node) == {"$nd"}:
                return arrays[node["$nd"]]
            return {k: put(v) for k, v in node.items()}
        if isinstance(node, list):
            return [put(v) for v in node]
        return node

    return header["type"], put(header["body"])


@pytest.fixture(scope="module")
def depth() -> DepthFrame:
    with open_feed(BUNDLED_FEED) as reader:
        return next(iter(reader.frames())).depth


def test_a_depth_frame_decodes_right_from_the_docs(depth):
    payload = encode(depth)
    kind, body = decode_from_docs(payload)
    ours = decode(payload, DepthFrame)
    assert kind == "DepthFrame"
    assert np.array_equal(body["depth"], ours.depth) and body["depth"].dtype == np.uint16
    assert {k: v for k, v in body.items() if k != "depth"} == ours.model_dump(mode="json", exclude={"depth"})
    assert int(body["depth"].sum(dtype=np.int64)) == 448_201_357  # the sum the page gives


def test_the_pages_worked_example_is_this_frame(depth):
    payload = encode(depth)
    h = struct.unpack_from("<I", payload, 8)[0]
    text = DOC.read_text()
    example = text.split("**A depth frame, worked through.**", 1)[1]
    assert f"`H` = {h}" in example and f"{len(payload):,} bytes" in example
    header = payload[12:12 + h].decode()
    assert header in example  # the header shown is the real one, byte for byte
    assert f"`A` = {(12 + h + 7) // 8 * 8}" in example


def test_a_grasp_estimate_decodes_right_from_the_docs():
    est = GraspEstimate(
        stamp_ns=1_700_000_000_123_456_789, cell="cell0", source_stamp_ns=1_700_000_000_100_000_000, body_id=1, side="left",
        status="ok", label="pinch-top", probabilities=[0.02, 0.03, 0.85, 0.04, 0.03, 0.02, 0.01], entropy=0.61,
        hand_has_obj=True, hand_position=(0.48, 0.12, 0.35),
        hand_pose=Pose(position=(0.48, 0.12, 0.35), orientation=(0.0, 0.0, 0.3826834, 0.9238795)),
        grasp_pose=Pose(position=(0.49, 0.1, 0.4), orientation=(1.0, 0.0, 0.0, 0.0)), n_points=640, latency_ms=3.5,
        object_pose=Pose(position=(0.5, 0.1, 0.33)), object_size=(0.04, 0.06, 0.05), object_sigma_m=0.003, object_points=220,
        hand_points=[(0.47, 0.11, 0.36), (0.48, 0.13, 0.37)],
    )
    payload = encode(est)
    kind, body = decode_from_docs(payload)
    assert kind == "GraspEstimate"
    assert body == json.loads(decode(payload, GraspEstimate).model_dump_json())
    assert GraspEstimate.model_validate(body) == est
