"""The Azure Kinect body: the 32-joint order, and the hand frame the classifier reads from it.

``JOINTS`` / :class:`Joint` are the one definition of the joint order in the project (the
Azure Kinect Body Tracking SDK's order). The simulated tracker, the feed, the classifier and
the tasker all import them from here.

Hand joints' orientations follow the project's wrist-frame convention (``handover.shared.taxonomy``:
origin at the wrist, x towards the fingers, z out of the palm, y = z x x, for both hands). The
Azure Kinect Body Tracking SDK gives each joint axes of its own, which are not that frame, and
the Azure Kinect ROS driver passes them on unchanged in its markers. :func:`sdk_to_wrist_axes`
is the one place that converts them (the feed reader calls it for a driver's recording, see
docs/kinect.md); :func:`wrist_to_sdk_axes` is its inverse.

The SDK's hand axes. Microsoft documents them as a figure ("Azure Kinect body tracking joints",
joint coordinates: every joint's axes are absolute, right-handed, in the depth camera frame; the
two sides are flipped for mirrored motion). Microsoft's own Unity body-tracking sample writes the
same figure as numbers: the basis of each joint in a T-pose facing the camera, palms down
(``TrackerHandler.cs``, ``basisJointMap``). For the hand joints (WRIST, HAND, HANDTIP) that is
the camera's own axes on the right (x towards the person's left, i.e. back along the arm; y down,
out of the palm; z away from the camera) and x along the arm towards the fingers, y up (out of
the back of the hand), z towards the camera on the left. In words, hand joints in SDK axes:

- right hand: x proximal (from the fingers towards the elbow), y palmar, z = x x y;
- left hand: x distal (towards the fingers), y dorsal (out of the back of the hand), z = x x y;
- THUMB joints carry the arm's basis (x along the arm as above, y and z rolled a quarter turn).

So the wrist frame is the SDK's frame times a constant rotation per side and joint:
right x_w = -x_sdk, z_w = y_sdk; left x_w = x_sdk, z_w = -y_sdk; y_w = z_w x x_w = z_sdk on both.
Joints outside the hands have no convention in the project (nothing reads their orientation) and
are passed through.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np

from handover.shared.geometry import quat_matrix, quat_xyzw

JOINTS: tuple[str, ...] = (
    "PELVIS", "SPINE_NAVEL", "SPINE_CHEST", "NECK", "CLAVICLE_LEFT", "SHOULDER_LEFT", "ELBOW_LEFT",
    "WRIST_LEFT", "HAND_LEFT", "HANDTIP_LEFT", "THUMB_LEFT", "CLAVICLE_RIGHT", "SHOULDER_RIGHT",
    "ELBOW_RIGHT", "WRIST_RIGHT", "HAND_RIGHT", "HANDTIP_RIGHT", "THUMB_RIGHT", "HIP_LEFT", "KNEE_LEFT",
    "ANKLE_LEFT", "FOOT_LEFT", "HIP_RIGHT", "KNEE_RIGHT", "ANKLE_RIGHT", "FOOT_RIGHT", "HEAD", "NOSE",
    "EYE_LEFT", "EAR_LEFT", "EYE_RIGHT", "EAR_RIGHT",
)  # fmt: skip
"""The Azure Kinect Body Tracking joint order: the one definition in the project."""
Joint = IntEnum("Joint", {name: i for i, name in enumerate(JOINTS)})
"""The 32 joints as an enum, by index (``Joint.HAND_RIGHT == 15``)."""


CONFIDENCE_NONE, CONFIDENCE_LOW, CONFIDENCE_MEDIUM, CONFIDENCE_HIGH = 0, 1, 2, 3
"""The SDK's joint confidence levels: out of view, predicted (occluded), observed, and HIGH,
which the SDK defines but reserves for future versions."""

HAND_JOINTS: dict[str, tuple[int, int, int, int]] = {
    "left": (Joint.WRIST_LEFT, Joint.HAND_LEFT, Joint.HANDTIP_LEFT, Joint.THUMB_LEFT),
    "right": (Joint.WRIST_RIGHT, Joint.HAND_RIGHT, Joint.HANDTIP_RIGHT, Joint.THUMB_RIGHT),
}
"""Per side: WRIST, HAND (palm centre), HANDTIP, THUMB."""


def wrist_frame(positions: np.ndarray, orientations: np.ndarray, side: str) -> np.ndarray:
    """The tracked wrist frame (4x4) of one hand, in the frame the joints are given in."""
    if side not in HAND_JOINTS:
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    w = HAND_JOINTS[side][0]
    T = np.eye(4)
    T[:3, :3] = quat_matrix(orientations[w])
    T[:3, 3] = positions[w]
    return T


def _basis(forward, up) -> np.ndarray:
    """A joint's T-pose basis as the Unity sample states it (``Quaternion.LookRotation(forward,
    up)``: z = forward, y = up, x = y x z), in the depth camera's axes."""
    z, y = np.asarray(forward, float), np.asarray(up, float)
    return np.column_stack([np.cross(y, z), y, z])


_X, _Y, _Z = np.eye(3)
SDK_TPOSE_BASIS: dict[str, np.ndarray] = {
    "right_hand": np.eye(3),
    "left_hand": _basis(-_Z, -_Y),
    "right_arm": _basis(-_Y, _Z),
    "left_arm": _basis(_Y, -_Z),
}
"""The SDK's joint axes (columns) in a T-pose facing the camera, palms down, depth camera frame
(x right, y down, z forward): Microsoft's Unity sample's ``basisJointMap`` (hand joints use the
hand basis, the thumbs the arm basis)."""

WRIST_TPOSE: dict[str, np.ndarray] = {
    "right": np.column_stack([-_X, _Z, _Y]),
    "left": np.column_stack([_X, -_Z, _Y]),
}
"""The project's wrist frame in the same T-pose: x along the arm to the fingers (the person's
right is the camera's -x), z out of the palm (down, the camera's +y), y = z x x."""

_SDK_JOINT_BASIS: dict[int, str] = {
    Joint.WRIST_LEFT: "left_hand", Joint.HAND_LEFT: "left_hand", Joint.HANDTIP_LEFT: "left_hand", Joint.THUMB_LEFT: "left_arm",
    Joint.WRIST_RIGHT: "right_hand", Joint.HAND_RIGHT: "right_hand", Joint.HANDTIP_RIGHT: "right_hand", Joint.THUMB_RIGHT: "right_arm",
}  # fmt: skip

SDK_TO_WRIST: dict[int, np.ndarray] = {
    j: SDK_TPOSE_BASIS[b].T @ WRIST_TPOSE["left" if "left" in b else "right"] for j, b in _SDK_JOINT_BASIS.items()
}
"""Per hand joint, the constant rotation C with R_wrist = R_sdk @ C (both absolute, camera frame):
the SDK's T-pose basis undone, the wrist frame's T-pose applied."""


def sdk_to_wrist_axes(orientations: np.ndarray) -> np.ndarray:
    """(32, 4) joint quaternions (x, y, z, w) in the Body Tracking SDK's per-joint axes -> the
    same with the hand joints in the project's wrist-frame convention (float32; other joints
    unchanged). See the module docstring."""
    return _convert_axes(orientations, inverse=False)


def wrist_to_sdk_axes(orientations: np.ndarray) -> np.ndarray:
    """The inverse of :func:`sdk_to_wrist_axes` (what a real tracker would report for the
    project's frames: used to build driver-style recordings of simulated scenes)."""
    return _convert_axes(orientations, inverse=True)


def _convert_axes(orientations: np.ndarray, inverse: bool) -> np.ndarray:
    q = np.asarray(orientations)
    if q.shape != (len(JOINTS), 4):
        raise ValueError(f"orientations must be ({len(JOINTS)}, 4) quaternions, got {q.shape}")
    out = np.array(q, dtype=np.float32, copy=True)
    for j, C in SDK_TO_WRIST.items():
        R = quat_matrix(np.asarray(q[j], dtype=np.float64))
        out[j] = quat_xyzw(R @ (C.T if inverse else C))
    return out
