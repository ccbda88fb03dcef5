"""Small rigid-transform helpers shared by the planner modules (4x4 homogeneous matrices).

Poses travel as :class:`shared.messages.Pose` (position + quaternion x, y, z, w); inside the
planner everything is a 4x4 matrix in ``panda_link0``. Conversions refuse non-finite input
with a ValueError that names what was wrong.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from shared.messages import Pose


def rot_x(angle: float) -> np.ndarray:
    """4x4 rotation about x."""
    c, s = math.cos(angle), math.sin(angle)
    T = np.eye(4)
    T[1:3, 1:3] = [[c, -s], [s, c]]
    return T


def rot_y(angle: float) -> np.ndarray:
    """4x4 rotation about y."""
    c, s = math.cos(angle), math.sin(angle)
    T = np.eye(4)
    T[0, 0], T[0, 2], T[2, 0], T[2, 2] = c, s, -s, c
    return T


def rot_z(angle: float) -> np.ndarray:
    """4x4 rotation about z."""
    c, s = math.cos(angle), math.sin(angle)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def translation(x: float, y: float, z: float) -> np.ndarray:
    """4x4 pure translation."""
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def quat_to_matrix(q) -> np.ndarray:
    """3x3 rotation of a quaternion (x, y, z, w); it is normalised first."""
    x, y, z, w = (float(c) for c in q)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not math.isfinite(n) or n < 1e-9:
        raise ValueError(f"quaternion {tuple(q)} is not a rotation")
    return pin.Quaternion(w / n, x / n, y / n, z / n).toRotationMatrix()


def matrix_to_quat(R: np.ndarray) -> tuple[float, float, float, float]:
    """Quaternion (x, y, z, w) of a 3x3 rotation, w >= 0."""
    q = pin.Quaternion(np.asarray(R, dtype=float))
    q.normalize()
    xyzw = (q.x, q.y, q.z, q.w)
    return tuple(-c for c in xyzw) if q.w < 0 else xyzw


def pose_to_matrix(pose: Pose) -> np.ndarray:
    """4x4 matrix of a message Pose."""
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(pose.orientation)
    T[:3, 3] = pose.position
    if not np.all(np.isfinite(T)):
        raise ValueError(f"pose {pose} is not finite")
    return T


def matrix_to_pose(T: np.ndarray) -> Pose:
    """Message Pose of a 4x4 matrix."""
    return Pose(position=tuple(float(c) for c in T[:3, 3]), orientation=matrix_to_quat(T[:3, :3]))


def angle_between(a: np.ndarray, b: np.ndarray) -> float:
    """Angle (rad) between two non-zero vectors."""
    c = float(a @ b) / (float(np.linalg.norm(a)) * float(np.linalg.norm(b)))
    return math.acos(max(-1.0, min(1.0, c)))


def rotation_angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Angle (rad) of the relative rotation between two 3x3 rotations."""
    c = (float(np.trace(Ra.T @ Rb)) - 1.0) / 2.0
    return math.acos(max(-1.0, min(1.0, c)))
