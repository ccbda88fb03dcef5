"""Recordings of the Azure Kinect ROS driver: how the reader tells them from the project's own
feeds, and what it supplies that the driver does not record (docs/kinect.md).

Why a module of its own. A bag recorded through the real driver speaks the feed contract's
topics and types, but three of its conventions differ from what the project writes, and each one
would make the system misread real data without an error:

- its ``/depth/camera_info`` is ``rational_polynomial`` with the factory lens coefficients
  (handled in the crop, :mod:`handover.shared.handcrop`; the reader only checks the model);
- its joint orientations are the Body Tracking SDK's per-joint axes, not the wrist frame
  (converted by :func:`handover.shared.body.sdk_to_wrist_axes`, applied by the reader);
- its markers carry no joint confidence, so nothing would ever read as LOW (predicted, i.e.
  hidden) and the tasker's hidden-hand rule could never fire. :func:`infer_confidence` puts
  the SDK's levels back from what the recording does hold: the joint against the depth image.

How the reader knows. The project's writer stores a metadata record ``handover`` with
``format=handover-feed`` and writes ``confidence=<level>`` in every marker's ``text``; the
driver does neither. A file with either is the project's convention and reads exactly as
before (no conversion runs); one with neither is a driver recording (:func:`detect_source`).

The confidence rule (the SDK's levels: NONE out of view, LOW predicted, MEDIUM observed). A
joint behind the camera, outside the image or outside the depth mode's range is NONE, as the
simulated tracker reports it. Otherwise, for the hand joints (:data:`DEPTH_CHECKED_JOINTS`),
the depth image is read around the joint's pixel (through the lens): a joint whose surface is
hidden behind something more than :data:`OCCLUSION_MARGIN_M` nearer to the camera, or that has
no depth reading around it at all, is LOW (the tracker cannot have seen it; it predicted it),
and every other joint MEDIUM. Why 0.10 m: the palm centre sits 1-3 cm behind the skin the
camera sees and a held block can stand up to ~8 cm in front of it; the arm or gripper that
hides a hand stands farther out. A hider nearer than that to the hand is missed (the hand stays
MEDIUM), which costs the rule nothing it had before. Why only the hands: the torso's and hips'
joints lie 10-15 cm inside the body, behind the person's own surface, so depth cannot tell them
hidden from seen; they get NONE or MEDIUM from the projection, and nothing in the project reads
LOW of them (only NONE: the tasker's scene leaves unseen joints out).
"""

from __future__ import annotations

import numpy as np

from handover.shared.body import CONFIDENCE_LOW, CONFIDENCE_MEDIUM, CONFIDENCE_NONE, HAND_JOINTS
from handover.shared.feed.contract import CONFIDENCE_RE, DEPTH_MODE_RANGES, FORMAT_NAME
from handover.shared.handcrop import DEPTH_RANGE, Lens, project

SOURCE_HANDOVER = "handover"
"""The project's own convention: wrist-frame hand orientations, confidence in the markers."""
SOURCE_DRIVER = "azure_kinect_driver"
"""The Azure Kinect ROS driver's: SDK joint axes, no confidence."""
SOURCES = (SOURCE_HANDOVER, SOURCE_DRIVER)

OCCLUSION_MARGIN_M = 0.10
"""A surface this much nearer than the joint along its ray hides it (see the module docstring)."""
DEPTH_CHECKED_JOINTS: tuple[int, ...] = tuple(int(j) for chain in HAND_JOINTS.values() for j in chain)
"""The joints judged against the depth image (both hands' WRIST, HAND, HANDTIP, THUMB)."""
WINDOW_PX = 2
"""Half size of the pixel window read around a joint (5 x 5): one flying or missing pixel does
not decide."""


def detect_source(metadata: dict[str, str], first_marker_text: str | None) -> str:
    """:data:`SOURCE_HANDOVER` for a file the project wrote (its metadata record, or a marker
    carrying ``confidence=``), else :data:`SOURCE_DRIVER`."""
    if metadata.get("format") == FORMAT_NAME:
        return SOURCE_HANDOVER
    if first_marker_text is not None and CONFIDENCE_RE.search(first_marker_text):
        return SOURCE_HANDOVER
    return SOURCE_DRIVER


def depth_range(depth_mode: str) -> tuple[float, float]:
    """The operating range (m) of an Azure Kinect depth mode; the union of all for an unknown one."""
    return DEPTH_MODE_RANGES.get(depth_mode, DEPTH_RANGE)


def infer_confidence(
    positions: np.ndarray,
    depth: np.ndarray | None,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    lens: Lens | None,
    depth_range_m: tuple[float, float] = DEPTH_RANGE,
    checked=None,
) -> np.ndarray:
    """The SDK's confidence levels (uint8, one per joint) of joints at ``positions`` (N x 3,
    metres, depth camera frame) seen against ``depth`` (H x W uint16 mm, 0 invalid) by a camera
    with these intrinsics and lens. See the module docstring. ``checked``: the rows judged
    against the depth image (None: all; the reader passes :data:`DEPTH_CHECKED_JOINTS`); the
    others get NONE or MEDIUM from the projection. ``depth`` None (no frame of the same stamp in
    the recording): NONE or MEDIUM from the projection alone."""
    p = np.asarray(positions, dtype=np.float64)
    n = len(p)
    conf = np.full(n, CONFIDENCE_MEDIUM, np.uint8)
    if depth is None:
        h, w = None, None
    else:
        h, w = depth.shape
    u, v = project(p, fx, fy, cx, cy, lens)
    z = p[:, 2]
    with np.errstate(invalid="ignore"):
        out = ~((z > 0) & np.isfinite(u) & np.isfinite(v)) | (z < depth_range_m[0]) | (z > depth_range_m[1])
        if depth is not None:
            out |= ~((u >= 0) & (u < w) & (v >= 0) & (v < h))
    conf[out] = CONFIDENCE_NONE
    if depth is None:
        return conf
    judged = ~out
    if checked is not None:
        mask = np.zeros(n, bool)
        mask[list(checked)] = True
        judged &= mask
    for j in np.flatnonzero(judged):
        c, r = int(u[j]), int(v[j])
        win = depth[max(0, r - WINDOW_PX):r + WINDOW_PX + 1, max(0, c - WINDOW_PX):c + WINDOW_PX + 1]
        seen = win[win > 0]
        if seen.size == 0:
            conf[j] = CONFIDENCE_LOW
            continue
        surface = float(np.median(seen)) * 1e-3
        if surface < z[j] - OCCLUSION_MARGIN_M:
            conf[j] = CONFIDENCE_LOW
    return conf
