"""The grasp taxonomy: the seven classes, spelled exactly as docs/architecture.md spells them, and the
canonical robot grasp frame of each holding class.

This module is the one source of truth for the class names and their order (the order is the
classifier's output order). Five classes hold a block; two are an empty hand. The canonical
robot grasp frame of each holding class joins this module with the simulated world.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np

GraspClass = Literal[
    "on-open-palm",
    "pinch-bottom",
    "pinch-top",
    "pinch-side",
    "lifting",
    "waiting",
    "others",
]
"""A grasp class name, as a type (pydantic validates it)."""

GRASP_CLASSES: tuple[str, ...] = get_args(GraspClass)
"""All seven classes in the classifier's output order."""

HOLDING_CLASSES: tuple[str, ...] = GRASP_CLASSES[:5]
"""Classes where the hand holds a block: the robot may take it."""

EMPTY_CLASSES: tuple[str, ...] = GRASP_CLASSES[5:]
"""Classes with an empty hand: the robot never approaches."""


def holds_object(label: str) -> bool:
    """True when `label` is one of the holding classes; raises on an unknown name."""
    if label not in GRASP_CLASSES:
        raise ValueError(f"unknown grasp class {label!r}; expected one of {', '.join(GRASP_CLASSES)}")
    return label in HOLDING_CLASSES


# --------------------------------------------------------------------------------------------
# Canonical robot grasp frames
#
# Yang et al. (2020, Sec. III-D) fix each class's canonical robot grasp frame in the camera
# frame: the class, not the body tracker's wrist orientation, decides where the gripper comes
# from. The camera is fixed to the robot's base, so a frame fixed in the camera frame is one
# fixed in panda_link0; both are expressed here in the **grasp frame G**, which is
# gravity-aligned and anchored only on positions:
#
# - z_G is up (against gravity: panda_link0's z, the table normal);
# - x_G is "out": the horizontal direction from the tracked hand (the wrist joint's position)
#   to the block's centre, so it points from the hand to the side of the block the hand does
#   not cover. Joint *positions* are what the Azure Kinect tracks well (a few millimetres);
#   its hand orientations are far worse (see handover.world.tracker), which is why nothing
#   here reads the wrist's axes unless the positions say nothing (the block straight above or
#   below the wrist);
# - y_G = z_G x x_G, across the hand, horizontal.
#
# The robot's grasp follows the Franka TCP convention (``panda_hand_tcp``): z is the approach
# direction, from the gripper into the object; y is the fingers' closing axis; x = y x z.
#
# The contract with the hand model (``handover.world.hand``) and the body tracker is the **wrist
# frame**: origin at the wrist joint centre, x distal (towards the middle finger's knuckle), z
# palmar (out of the palm) and y = z x x; the left hand is the mirror image (y -> -y). Only the
# nominal block centre, used when no block pose is known, is written in it.
# Pure numpy, no import of the world: the planner and the classifier use it at run time.

GRIPPER_MAX_WIDTH = 0.08
"""The Franka hand's largest opening (m); a grasp opens to the block's width plus clearance."""
GRASP_CLEARANCE = 0.02
"""Extra opening (m) beyond the block's width, 1 cm each side, before the fingers close."""
GRASP_MIN_CLEARANCE = 0.01
"""The least extra opening (m) a grasp is still tried with, 5 mm each side: a block wider than
the gripper's 8 cm less this is refused. Why not GRASP_CLEARANCE: the executive opens the
gripper fully whatever the block, so the clearance is a preference, and a measured block is
often larger than the real one (closed-loop bench, seed 0, lifting: the fit overestimates the
largest side by 1.4 / 2.5 cm p50 / p90, hand points continuing its faces), so refusing at the
full clearance refused every candidate of blocks that fit."""
GRASP_DEPTH_MAX = 0.015
"""How far (m) the TCP (the pads' centre) goes past the block face the gripper meets."""
GRASP_DEPTH_FRACTION = 0.4
"""...but never past this fraction of the block along the approach, so the pads (+-1 cm
around the TCP) stay on the free part of the block and off the hand behind it."""
GRASP_DEPTH_MIN = 0.007
"""The shallowest grasp the planner's widened set tries (m past the face): the pads (about 2 cm
tall) still hold the block by half their height, and the fingertips end up to 8 mm further
from a palm or fingers behind the block than at GRASP_DEPTH_MAX."""
NOMINAL_BLOCK = 0.04
"""Edge (m) of the block assumed when the caller gives no size: the paper's blocks."""
MIN_OUT = 0.01
"""Below this horizontal hand-to-block distance (m) the positions do not say which way is
out, and the wrist's distal axis, projected on the horizontal, stands in for it."""
UP = (0.0, 0.0, 1.0)
"""Up in panda_link0 (and in the person frame of handover.world): the table normal."""


@dataclass(frozen=True)
class CanonicalFrame:
    """The canonical grasp of one holding class: approach and closing axis in the grasp frame
    G (x out from the hand to the block, y across, z up; see above)."""

    label: str
    approach: tuple[float, float, float]
    """Unit vector in G the gripper moves along into the block (TCP z)."""
    closing: tuple[float, float, float]
    """Unit vector in G the fingers close along (TCP y; the sign is irrelevant)."""
    nominal_center: tuple[float, float, float]
    """Typical block centre (m) in the right wrist frame of a 19 cm hand: where the block is
    taken to be when nothing measured it."""
    reasoning: str
    aim: float = 0.0
    """Where across the approach the pads centre, as a fraction of the block's height: the TCP
    moves this far times the block's vertical extent along up as seen across the approach
    (negative: down), but never out of the block (AIM_INSET): the pads' centre stays on it. 0
    puts the pads on the approach line through the block's centre."""


def _unit(v) -> tuple[float, float, float]:
    v = np.asarray(v, dtype=float)
    return tuple(float(x) for x in v / np.linalg.norm(v))


CANONICAL_FRAMES: dict[str, CanonicalFrame] = {
    "on-open-palm": CanonicalFrame(
        "on-open-palm",
        approach=_unit((0.0, 0.0, -1.0)),
        closing=_unit((1.0, 0.0, 0.0)),
        nominal_center=(0.07, 0.0, 0.034),
        reasoning=(
            "The block rests on the palm; the extended fingers and the spread thumb lie in the "
            "palm's plane, below it. The top and all sides are free, so the gripper comes "
            "straight down (approach -z_G), the shortest way to a face nothing touches, and "
            "stops with its pads in the upper part of the block. It closes out (x_G, along the "
            "hand's long axis from the wrist to the block): one finger over the wrist, one over "
            "the extended fingers, both away from the thumb, which spreads sideways (y_G)."
        ),
    ),
    "pinch-bottom": CanonicalFrame(
        "pinch-bottom",
        approach=_unit((0.0, 0.0, -1.0)),
        closing=_unit((0.0, 1.0, 0.0)),
        nominal_center=(0.116, -0.021, 0.083),
        reasoning=(
            "Thumb and one or two fingertips pinch the lower half of the block, which stands up "
            "out of the pinch; only the top is free. The pinch runs from the thumb, near the "
            "hand, to the fingertips, farther out: along x_G. So the gripper comes straight "
            "down onto the top (approach -z_G), where nothing is, and closes across (y_G), on "
            "the two faces the thumb and fingertips do not touch; its fingertips stop in the "
            "upper half, above the pinch."
        ),
    ),
    "pinch-top": CanonicalFrame(
        "pinch-top",
        approach=_unit((-1.0, 0.0, 1.0)),
        closing=_unit((0.0, 1.0, 0.0)),
        nominal_center=(0.116, -0.021, 0.083),
        reasoning=(
            "The palm is down over the block and the fingertips pinch its upper half (thumb "
            "near the hand, fingertips farther out, along x_G): the bottom and the lower sides "
            "are free, the hand is above. So the gripper comes from below on the side away from "
            "the hand, 45 deg between the bottom face and the outer face (approach (-1, 0, 1) "
            "in G: up and towards the hand), which keeps it under the pinch and, unlike a grasp "
            "straight from below, keeps its body out of the space between the block and the "
            "table; it closes across (y_G), on the faces the thumb and fingertips leave free. Its "
            "pads centre on the lower, free half of those faces (aim -1/4: the free half's middle), "
            "not on the block's centre, where their upper edge and the fingertips behind them meet "
            "the person's fingertips that pinch the upper half and overhang the side faces."
        ),
        aim=-0.25,
    ),
    "pinch-side": CanonicalFrame(
        "pinch-side",
        approach=_unit((-1.0, 0.0, 0.0)),
        closing=_unit((0.0, 0.0, 1.0)),
        nominal_center=(0.116, -0.021, 0.083),
        reasoning=(
            "The hand is beside the block, palm sideways; thumb and fingertips hold two opposite "
            "vertical faces. The face away from the hand is free (and the top), so the gripper "
            "comes horizontally at it, from the side opposite the hand (approach -x_G), and "
            "closes vertically (z_G) across the top and bottom faces, away from the thumb and "
            "fingertips on the vertical ones."
        ),
    ),
    "lifting": CanonicalFrame(
        "lifting",
        approach=_unit((0.0, 0.0, 1.0)),
        closing=_unit((0.0, 1.0, 0.0)),
        nominal_center=(0.08, 0.0, 0.045),
        reasoning=(
            "A power grasp with the back of the hand up: the palm lies on the block's top, the "
            "fingers curl down its outer face and the thumb its inner one (both along x_G). What "
            "sticks out is the bottom, below the hand, so the gripper comes straight up from "
            "below (approach +z_G) and closes across (y_G), on the side faces neither the fingers "
            "nor the thumb cover."
        ),
    ),
}
"""The canonical grasp frame of each holding class (see each one's ``reasoning``). All five
differ: two from above (closing out, or across), one from below, one from below and the outer
side, one horizontal."""


def _mirror(v: np.ndarray, side: str) -> np.ndarray:
    if side not in ("left", "right"):
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    v = np.array(v, dtype=float)
    if side == "left":
        v[..., 1] *= -1.0
    return v


def _as_pose(pose, what: str) -> np.ndarray:
    """A 4x4 rigid transform from a 4x4 array or (x, y, z, qx, qy, qz, qw)."""
    a = np.asarray(pose, dtype=float)
    if a.shape == (7,):
        x, y, z, w = a[3:] / np.linalg.norm(a[3:])
        R = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, a[:3]
        a = T
    if a.shape != (4, 4) or not np.all(np.isfinite(a)):
        raise ValueError(f"{what} must be a finite 4x4 transform or (x, y, z, qx, qy, qz, qw), got shape {a.shape}")
    R = a[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0:
        raise ValueError(f"{what} rotation is not a proper rotation")
    return a


@dataclass(frozen=True)
class GraspPose:
    """A canonical grasp: the TCP pose in the base frame and the opening it needs."""

    pose: np.ndarray
    """4x4 TCP pose (z approach, y closing) in the frame the hand was given in."""
    width: float
    """Gripper opening (m) before closing: the block's width plus clearance, at most 0.08."""


def grasp_frame(T_base_wrist, block_center, up=UP) -> np.ndarray:
    """The grasp frame G (3x3, columns x out, y across, z up; see above) for a hand whose wrist
    is at ``T_base_wrist`` and a block centred at ``block_center``, both in one frame in which
    ``up`` points up. Out is the horizontal wrist-to-block direction; only when that is shorter
    than MIN_OUT does the wrist's distal axis (projected) stand in."""
    T_w = _as_pose(T_base_wrist, "T_base_wrist")
    z = np.asarray(up, dtype=float)
    if z.shape != (3,) or not np.all(np.isfinite(z)) or np.linalg.norm(z) < 1e-9:
        raise ValueError(f"up must be a finite non-zero 3-vector, got {up!r}")
    z = z / np.linalg.norm(z)
    out = np.asarray(block_center, dtype=float) - T_w[:3, 3]
    out = out - (out @ z) * z
    if np.linalg.norm(out) < MIN_OUT:
        out = T_w[:3, 0] - (T_w[:3, 0] @ z) * z
    if np.linalg.norm(out) < 1e-9:  # the hand points straight up or down: any horizontal will do
        out = np.cross(z, (1.0, 0.0, 0.0) if abs(z[0]) < 0.9 else (0.0, 1.0, 0.0))
    x = out / np.linalg.norm(out)
    return np.column_stack([x, np.cross(z, x), z])


def extent_along(R_block: np.ndarray, size: np.ndarray, u: np.ndarray) -> float:
    """Full extent (m) along unit vector ``u`` of a box with axes ``R_block`` (columns) and
    full edge lengths ``size``: how wide the fingers must open, or how deep the block is."""
    return float(np.abs(R_block.T @ u) @ size)


AIM_INSET = 0.002
"""How far (m) inside the block's faces an aimed TCP stays: the pads' centre stays on the block."""


def _inside(p: np.ndarray, d: np.ndarray, want: float, R_block: np.ndarray, size: np.ndarray) -> float:
    """The longest step (m, at most ``want``) from ``p`` (relative to the block's centre) along
    unit ``d`` that keeps it AIM_INSET inside the box of axes ``R_block`` and extents ``size``."""
    pl, dl, half = R_block.T @ p, R_block.T @ d, np.maximum(0.5 * np.asarray(size) - AIM_INSET, 0.0)
    step = want
    for k in range(3):
        if abs(dl[k]) > 1e-12:
            step = min(step, (half[k] - math.copysign(1.0, dl[k]) * pl[k]) / abs(dl[k]))
    return max(0.0, step)


def canonical_grasp(label: str, T_base_wrist, side: str = "right", object_pose=None, object_size=None,
                    up=UP) -> GraspPose:
    """The canonical grasp of a holding class for a hand at ``T_base_wrist`` (wrist frame, see
    above) holding a block at ``object_pose`` (4x4 or x, y, z, qx, qy, qz, qw: the block's centre
    and axes, same frame) of full extents ``object_size`` (3,) along its axes, ``up`` pointing
    up in that frame (panda_link0's z by default).

    The approach is the class's, in the grasp frame G, and nothing about the block changes it.
    The closing axis is the class's, turned about the approach onto the block axis nearest to it
    (seen along the approach) when a block pose is given: a parallel gripper must close across
    two parallel faces, and across a diagonal a 6 cm cube needs 8.5 cm, more than the Franka
    opens. The TCP is on the approach line through the block's centre, ``depth`` past the face
    the gripper meets (a class with an ``aim`` moves it across the approach, onto the free part
    of the block: pinch-top's lower half), and the opening is the block's extent along the
    closing axis plus GRASP_CLEARANCE. Without a block pose the block is taken at the class's
    nominal place, a 4 cm cube (or ``object_size``) aligned with the wrist frame. Raises
    ValueError for an empty-hand class or bad input."""
    if label not in GRASP_CLASSES:
        raise ValueError(f"unknown grasp class {label!r}; expected one of {', '.join(GRASP_CLASSES)}")
    if label not in HOLDING_CLASSES:
        raise ValueError(f"{label!r} is an empty-hand class: it has no canonical grasp")
    spec = CANONICAL_FRAMES[label]
    T_w = _as_pose(T_base_wrist, "T_base_wrist")
    Rw = T_w[:3, :3]
    measured = object_pose is not None
    if not measured:
        Tb = np.eye(4)
        Tb[:3, :3] = Rw
        Tb[:3, 3] = T_w[:3, 3] + Rw @ _mirror(spec.nominal_center, side)
    else:
        Tb = _as_pose(object_pose, "object_pose")
    size = np.full(3, NOMINAL_BLOCK) if object_size is None else np.asarray(object_size, dtype=float)
    if size.shape != (3,) or not np.all(np.isfinite(size)) or np.any(size <= 0):
        raise ValueError(f"object_size must be three positive extents, got {object_size!r}")
    Rb, c = Tb[:3, :3], Tb[:3, 3]
    G = grasp_frame(T_w, c, up)
    z = G @ np.asarray(spec.approach)
    hint = G @ np.asarray(spec.closing)
    y = hint - (hint @ z) * z
    y /= np.linalg.norm(y)
    if measured:
        proj = Rb - np.outer(z, z @ Rb)  # the block's axes seen along the approach
        norms = np.linalg.norm(proj, axis=0)
        k = max((k for k in range(3) if norms[k] > 0.3), key=lambda k: abs(float(proj[:, k] @ y)) / norms[k])
        a = proj[:, k] / norms[k]
        y = a * math.copysign(1.0, float(a @ y) or 1.0)
    x = np.cross(y, z)
    deep = extent_along(Rb, size, z)
    depth = min(GRASP_DEPTH_MAX, GRASP_DEPTH_FRACTION * deep)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = x, y, z
    T[:3, 3] = c - z * (0.5 * deep - depth)
    across_up = G[:, 2] - (G[:, 2] @ z) * z  # up, seen across the approach
    if spec.aim and np.linalg.norm(across_up) > 1e-6:
        d = math.copysign(1.0, spec.aim) * across_up / np.linalg.norm(across_up)
        T[:3, 3] += _inside(T[:3, 3] - c, d, abs(spec.aim) * extent_along(Rb, size, G[:, 2]), Rb, size) * d
    width = min(GRIPPER_MAX_WIDTH, extent_along(Rb, size, y) + GRASP_CLEARANCE)
    return GraspPose(T, width)


def canonical_grasp_pose(label: str, T_base_wrist, side: str = "right", object_pose=None, object_size=None,
                         up=UP) -> np.ndarray:
    """Just the 4x4 TCP pose of :func:`canonical_grasp`."""
    return canonical_grasp(label, T_base_wrist, side, object_pose, object_size, up).pose
