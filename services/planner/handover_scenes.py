"""Generated handover scenes for tests and the bench: a table, a person holding out a block.

Built from primitives the way the tasker builds a request from the body tracker: the table,
the block (a 4 cm box, or ``block_size``), the hand as spheres on the side of the block the
class's canonical grasp does not come from (opposite handover.shared.taxonomy's approach: the
gripper meets the side the fingers leave free), the forearm and
upper arm as capsules up to the shoulder, the torso as a capsule and the head as a sphere
where a person across the table stands, the camera as a small box to the robot's left looking
at the hand, and the executive's keep-out around the palm (``keep_out``, the tasker's
defaults). The wrist frame follows handover.shared.taxonomy (x distal, z palmar); the person
reaches towards the robot (-x of panda_link0), and the block sits over the table within the
arm's comfortable reach (x 0.45-0.70 m, y -0.25-0.30 m, z 0.20-0.45 m).
"""

from __future__ import annotations

import math

import numpy as np

from handover.services.planner.geometry import rot_x, rot_z
from handover.shared.geometry import matrix_pose
from handover.shared import taxonomy
from handover.shared.approach_region import keep_out
from handover.shared.messages import Box, Capsule, PlanRequest, Pose, Sphere
from handover.shared.settings import TaskerSettings

TABLE_TOP = 0.0
"""The robot stands on the table: its top is panda_link0's z = 0."""
BLOCK_SIZE = 0.04
"""The taxonomy's nominal block: a 4 cm cube."""
CAMERA_POSITION = (0.9, 0.8, 0.8)
"""The depth camera, to the robot's left (+y) and beyond the handover region, looking back at
the hand across the table (the arm reaches in from the other side, so it rarely blocks it)."""
PALM_UP = np.array([[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]])
"""Wrist axes (columns x, y, z) of a right hand reaching towards the robot, palm up."""
CLASS_ROLL = {"on-open-palm": 0.0, "pinch-bottom": 0.0, "pinch-side": math.pi / 2, "pinch-top": math.pi,
              "lifting": math.pi}
"""Roll of the forearm (about the reach direction) per class: palm up, sideways or down."""


def table() -> Box:
    T = np.eye(4)
    T[:3, 3] = (0.55, 0.0, TABLE_TOP - 0.025)
    return Box(name="table", pose=matrix_pose(T), size=(1.5, 1.6, 0.05))


def handover_request(rng: np.random.Generator, label: str = "on-open-palm", method: str = "ours",
                     q_start=None, request_id: str = "bench", budget_s: float = 1.0,
                     block_size=None, height: float | None = None) -> PlanRequest:
    """One random handover scene of class ``label`` as a grasp PlanRequest; ``block_size``
    (full extents) sets the block and the request's ``object_size`` (default a 4 cm cube, no
    object_size), ``height`` the block centre's height over the table (default drawn)."""
    from handover.shared.panda import Q_HOME

    center = np.array([rng.uniform(0.45, 0.70), rng.uniform(-0.25, 0.30), rng.uniform(0.20, 0.45)])
    if height is not None:
        center[2] = TABLE_TOP + height
    Rw = (rot_z(rng.uniform(-0.3, 0.3)) @ rot_x(0.0))[:3, :3] @ PALM_UP
    roll = CLASS_ROLL[label] + rng.uniform(-0.2, 0.2)
    Rw = Rw @ rot_x(roll)[:3, :3]  # roll about the wrist's own x (the reach direction)
    spec = taxonomy.CANONICAL_FRAMES[label]
    wrist = center - Rw @ np.array(spec.nominal_center)
    T_block = np.eye(4)
    T_block[:3, :3], T_block[:3, 3] = Rw, center
    T_wrist = np.eye(4)
    T_wrist[:3, :3], T_wrist[:3, 3] = Rw, wrist
    size = (BLOCK_SIZE,) * 3 if block_size is None else tuple(float(v) for v in block_size)
    obstacles = [table(), Box(name="block", pose=matrix_pose(T_block), size=size)]
    # the hand: a palm capsule from the wrist to the knuckles, and a pad of spheres on the
    # block's far side from the gripper (along the canonical approach), touching it
    knuckles = wrist + Rw @ np.array([0.09, 0.0, 0.0])
    obstacles.append(Capsule(name="hand", a=tuple(wrist), b=tuple(knuckles), radius=0.012))
    g = taxonomy.canonical_grasp(label, T_wrist, "right", T_block, size).pose
    behind = center + g[:3, 2] * (0.5 * taxonomy.extent_along(Rw, np.asarray(size), g[:3, 2]) + 0.012)
    spread = g[:3, 0]  # across the far face, away from where the fingers close
    for k in (-1, 0, 1):
        obstacles.append(Sphere(name="hand", center=tuple(behind + k * 0.025 * spread), radius=0.012))
    elbow = wrist + Rw @ np.array([-0.26, 0.0, -0.05])
    elbow[2] = min(elbow[2], wrist[2])
    shoulder = np.array([elbow[0] + 0.15, elbow[1] + 0.05, elbow[2] + 0.30])
    hip = np.array([shoulder[0] + 0.05, shoulder[1] - 0.18, -0.3])
    obstacles += [
        Capsule(name="forearm", a=tuple(wrist - 0.03 * Rw[:, 0]), b=tuple(elbow), radius=0.03),
        Capsule(name="upper_arm", a=tuple(elbow), b=tuple(shoulder), radius=0.05),
        Capsule(name="body", a=tuple(hip), b=tuple(hip + np.array([0.0, 0.0, 0.75])), radius=0.17),
        Sphere(name="head", center=tuple(hip + np.array([0.0, 0.0, 1.0])), radius=0.11),
    ]
    T_cam = np.eye(4)
    T_cam[:3, 3] = CAMERA_POSITION
    obstacles.append(Box(name="camera", pose=matrix_pose(T_cam), size=(0.1, 0.1, 0.05)))
    q = Q_HOME if q_start is None else q_start
    # the executive's back-off rule around the palm, as the tasker sends it (shared.approach_region)
    rule = keep_out([wrist + Rw @ np.array([0.07, 0.0, 0.0])], TaskerSettings())
    return PlanRequest(stamp_ns=0, request_id=request_id, kind="grasp", q_start=tuple(float(v) for v in q),
                       method=method, label=label, object_pose=matrix_pose(T_block),
                       hand_pose=Pose(**matrix_pose(T_wrist).model_dump()), obstacles=obstacles,
                       time_budget_s=budget_s, object_size=None if block_size is None else size, keep_out=rule)
