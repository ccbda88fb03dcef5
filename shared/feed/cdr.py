"""CDR encoding: our messages as the ROS 2 messages of the feed (and of the live bus's ROS 2 view,
services/ros_bridge: joint states, tf, trajectories, JSON strings).

Little-endian CDR, XCDR1 alignment as ROS 2 uses (relative to the end of the 4-byte
encapsulation header, 8 for float64), written by hand (struct + one buffer copy):
mcap-ros2-support's generic encoder writes ``uint8[]`` byte by byte, about half a second per
depth image.
"""

from __future__ import annotations

import json
import struct

import numpy as np

from handover.shared.feed.contract import (
    DEPTH_ENCODING,
    JOINT_ID_STRIDE,
    MARKER_ADD,
    MARKER_LIFETIME_NS,
    MARKER_SCALE_M,
    MARKER_SPHERE,
)
from handover.shared.messages import JOINT_COUNT, BodyFrame, CameraInfo, DepthFrame, Truth

_CDR_LE = b"\x00\x01\x00\x00"
"""The encapsulation header: CDR, little-endian."""

_PALETTE = ((0.9, 0.2, 0.2), (0.2, 0.7, 0.2), (0.2, 0.4, 0.9), (0.9, 0.7, 0.1), (0.6, 0.3, 0.8), (0.1, 0.8, 0.8))
"""Marker colours by ``body_id`` (for viewers; the reader does not read colour)."""


class _Cdr:
    """One CDR message being written: ``b`` holds the bytes so far, header included."""

    __slots__ = ("b",)

    def __init__(self) -> None:
        self.b = bytearray(_CDR_LE)

    def align(self, n: int) -> None:
        pad = (-(len(self.b) - 4)) % n
        if pad:
            self.b += b"\0" * pad

    def u8(self, v: int) -> None:
        self.b.append(v)

    def i32(self, v: int) -> None:
        self.align(4)
        self.b += struct.pack("<i", v)

    def u32(self, v: int) -> None:
        self.align(4)
        self.b += struct.pack("<I", v)

    def f32s(self, *v: float) -> None:
        self.align(4)
        self.b += struct.pack(f"<{len(v)}f", *v)

    def f64s(self, *v: float) -> None:
        self.align(8)
        self.b += struct.pack(f"<{len(v)}d", *v)

    def string(self, s: str) -> None:
        data = s.encode()
        self.u32(len(data) + 1)
        self.b += data
        self.b.append(0)

    def blob(self, data: bytes | memoryview) -> None:
        self.u32(len(data))
        self.b += data

    def f64seq(self, values) -> None:
        """A ``float64[]``: the count, then the values 8-aligned (none: the count alone)."""
        a = np.ascontiguousarray(values, dtype="<f8").ravel()
        self.u32(len(a))
        if len(a):
            self.align(8)
            self.b += a.tobytes()

    def strings(self, values) -> None:
        """A ``string[]``."""
        self.u32(len(values))
        for v in values:
            self.string(v)

    def time(self, stamp_ns: int) -> None:
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        if sec > 2**31 - 1:
            raise ValueError(f"stamp {stamp_ns} ns does not fit builtin_interfaces/Time")
        self.i32(sec)
        self.u32(nsec)

    def header(self, stamp_ns: int, frame_id: str) -> None:
        self.time(stamp_ns)
        self.string(frame_id)


def encode_image(frame: DepthFrame) -> bytes:
    """``sensor_msgs/msg/Image`` 16UC1, little-endian, dense rows."""
    depth = np.ascontiguousarray(frame.depth, dtype="<u2")
    h, w = depth.shape
    c = _Cdr()
    c.header(frame.stamp_ns, frame.frame_id)
    c.u32(h)
    c.u32(w)
    c.string(DEPTH_ENCODING)
    c.u8(0)
    c.u32(w * 2)
    c.blob(memoryview(depth).cast("B"))
    return bytes(c.b)


def encode_camera_info(info: CameraInfo) -> bytes:
    """``sensor_msgs/msg/CameraInfo``: K from fx, fy, cx, cy; R identity; P = [K | 0]. The
    distortion model and coefficients as given, except that ``plumb_bob`` without coefficients
    (the default of a simulated camera) is written with its five, all zero, as ROS expects."""
    c = _Cdr()
    c.header(info.stamp_ns, info.frame_id)
    c.u32(info.height)
    c.u32(info.width)
    d = list(info.distortion)
    if not d and info.distortion_model == "plumb_bob":
        d = [0.0] * 5  # plumb_bob has five coefficients; an empty D says no model at all
    c.string(info.distortion_model)
    c.u32(len(d))
    if d:
        c.f64s(*d)
    c.f64s(info.fx, 0.0, info.cx, 0.0, info.fy, info.cy, 0.0, 0.0, 1.0)
    c.f64s(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
    c.f64s(info.fx, 0.0, info.cx, 0.0, 0.0, info.fy, info.cy, 0.0, 0.0, 0.0, 1.0, 0.0)
    c.u32(0)  # binning_x
    c.u32(0)  # binning_y
    c.u32(0)  # roi: x_offset, y_offset, height, width (all 0 = full image), do_rectify
    c.u32(0)
    c.u32(0)
    c.u32(0)
    c.u8(0)
    return bytes(c.b)


Transform = tuple[str, str, tuple[float, float, float], tuple[float, float, float, float]]
"""One tf edge: parent frame, child frame, translation (m), rotation (quaternion x, y, z, w)."""


def encode_transforms(stamp_ns: int, transforms: list[Transform]) -> bytes:
    """``tf2_msgs/msg/TFMessage``: one ``TransformStamped`` per edge, all at ``stamp_ns``."""
    c = _Cdr()
    c.u32(len(transforms))
    for parent, child, position, orientation in transforms:
        c.header(stamp_ns, parent)
        c.string(child)
        c.f64s(*position)
        c.f64s(*orientation)
    return bytes(c.b)


def encode_tf_static(info: CameraInfo) -> bytes:
    """``tf2_msgs/msg/TFMessage`` with one transform: ``parent_frame`` -> the camera frame."""
    p = info.base_from_camera
    return encode_transforms(info.stamp_ns, [(info.parent_frame, info.frame_id, p.position, p.orientation)])


def encode_joint_state(stamp_ns: int, names, position, velocity=(), effort=(), frame_id: str = "") -> bytes:
    """``sensor_msgs/msg/JointState``: names with positions (and velocities, efforts when given)."""
    c = _Cdr()
    c.header(stamp_ns, frame_id)
    c.strings(list(names))
    c.f64seq(position)
    c.f64seq(velocity)
    c.f64seq(effort)
    return bytes(c.b)


def encode_joint_trajectory(stamp_ns: int, frame_id: str, names, times, positions, velocities) -> bytes:
    """``trajectory_msgs/msg/JointTrajectory``: one point per sample, ``time_from_start`` from ``times`` (s)."""
    c = _Cdr()
    c.header(stamp_ns, frame_id)
    c.strings(list(names))
    t = np.asarray(times, dtype=float)
    c.u32(len(t))
    for i in range(len(t)):
        c.f64seq(positions[i])
        c.f64seq(velocities[i])
        c.f64seq(())  # accelerations
        c.f64seq(())  # effort
        sec, nsec = divmod(round(float(t[i]) * 1e9), 1_000_000_000)
        c.i32(sec)
        c.u32(nsec)
    return bytes(c.b)


def encode_string(text: str) -> bytes:
    """``std_msgs/msg/String``."""
    c = _Cdr()
    c.string(text)
    return bytes(c.b)


def encode_markers(body_frame: BodyFrame, confidence: bool = True) -> bytes:
    """``visualization_msgs/msg/MarkerArray``: 32 SPHERE markers per body, driver numbering.
    ``confidence=False`` leaves ``text`` empty, as the Azure Kinect ROS driver does."""
    c = _Cdr()
    c.u32(len(body_frame.bodies) * JOINT_COUNT)
    for body in body_frame.bodies:
        r, g, b = _PALETTE[body.body_id % len(_PALETTE)]
        pos = np.asarray(body.positions, dtype=np.float64)
        ori = np.asarray(body.orientations, dtype=np.float64)
        conf = body.confidence
        for j in range(JOINT_COUNT):
            c.header(body_frame.stamp_ns, body_frame.frame_id)
            c.string("")  # ns: empty, as the driver leaves it
            c.i32(body.body_id * JOINT_ID_STRIDE + j)
            c.i32(MARKER_SPHERE)
            c.i32(MARKER_ADD)
            c.f64s(*pos[j], *ori[j], MARKER_SCALE_M, MARKER_SCALE_M, MARKER_SCALE_M)
            c.f32s(r, g, b, 1.0)
            c.i32(0)  # lifetime.sec
            c.u32(MARKER_LIFETIME_NS)
            c.u8(0)  # frame_locked
            c.u32(0)  # points
            c.u32(0)  # colors
            c.string("")  # texture_resource
            c.header(0, "")  # texture.header
            c.string("")  # texture.format
            c.u32(0)  # texture.data
            c.u32(0)  # uv_coordinates
            c.string(f"confidence={int(conf[j])}" if confidence else "")
            c.string("")  # mesh_resource
            c.string("")  # mesh_file.filename
            c.u32(0)  # mesh_file.data
            c.u8(0)  # mesh_use_embedded_materials
    return bytes(c.b)


def truth_json(truth: Truth) -> str:
    """The ``/handover/truth`` JSON of the feed contract in docs/architecture.md (no ``cell``: that is the bus's business).
    Every hand's fields are written, ``object_size`` (the block's extents) included, null where unknown."""
    return json.dumps(
        {"stamp_ns": truth.stamp_ns, "subject": truth.subject, "hands": [h.model_dump(mode="json") for h in truth.hands]},
        separators=(",", ":"),
        allow_nan=False,
    )


def encode_truth(truth: Truth) -> bytes:
    return encode_string(truth_json(truth))
