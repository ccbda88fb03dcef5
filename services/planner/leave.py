"""Leaving the person first: a joint plan that starts beside a hand begins with a straight line
away from it.

Why. A joint plan (home, the drop, any joint goal) is RRT-Connect over the request's obstacles,
and a hand in them is what the body tracker and the crop make of it: a capsule from the wrist
to the hand tip, a thinner one to the thumb, spheres on the fingers the camera saw. A real palm
is 8-9 cm wide, so a path that starts a few centimetres from the hand and is free of that model
can still sweep through the palm or the fingers behind it. On the closed-loop bench (seed 0,
100 attentive trials, ours) half of the first robot-hand touches were the gripper backing off
home from beside the hand (Avoid human), on paths that passed within millimetres of the skin.
The paper's Avoid human means *away from the human*; this makes the first part of the way do so
literally: the TCP moves straight away from the hand, its orientation held, until it is
``leave_m`` from the hand's obstacles, and RRT-Connect plans the rest from there.

How. The direction is from the hand's obstacles' nearest point to the TCP (the gradient of the
distance; away from the whole hand when the TCP is near its middle), and when that line is
blocked (the table under the hand, the person's body behind it), the gripper's own approach
axis backwards (the way a gripper came in) and the direction towards the robot's base, each
tried in turn. The line is an IK path (handover.services.planner.approach.straight_approach)
checked against every obstacle but the hand's (the start may lie inside the hand's padding:
that is why it leaves) with the hand's unpadded, so the line never enters the hand itself.
No line is found: the plan is the plain joint plan, as before.
"""

from __future__ import annotations

import numpy as np

from handover.services.planner.approach import straight_approach
from handover.services.planner.candidates import HAND_GROUP, obstacle_group
from handover.services.planner.ik import IKSolver
from handover.services.planner.scene import BLOCK, Primitives, to_primitives
from handover.shared.messages import Box, Capsule, Cylinder, Obstacle, Sphere
from handover.shared.geometry import pose_matrix
from handover.shared.panda import tcp_pose


def _near(ob: Obstacle, p: np.ndarray) -> tuple[np.ndarray, float]:
    """The point of ``ob``'s surface nearest ``p`` and the distance to it (<= 0 inside)."""
    if isinstance(ob, Sphere):
        c = np.asarray(ob.center, dtype=float)
        return c, float(np.linalg.norm(p - c)) - ob.radius
    if isinstance(ob, Capsule):
        a, b = np.asarray(ob.a, dtype=float), np.asarray(ob.b, dtype=float)
        ab = b - a
        t = float(np.clip((p - a) @ ab / max(float(ab @ ab), 1e-12), 0.0, 1.0))
        c = a + t * ab
        return c, float(np.linalg.norm(p - c)) - ob.radius
    if isinstance(ob, (Box, Cylinder)):
        T = pose_matrix(ob.pose)
        half = (np.asarray(ob.size, dtype=float) / 2.0 if isinstance(ob, Box)
                else np.array([ob.radius, ob.radius, ob.length / 2.0]))
        local = T[:3, :3].T @ (p - T[:3, 3])
        q = np.clip(local, -half, half)
        c = T[:3, :3] @ q + T[:3, 3]
        return c, float(np.linalg.norm(p - c))
    raise ValueError(f"unknown obstacle kind {type(ob).__name__}")


def is_person_hand(ob: Obstacle) -> bool:
    """The hand's obstacles, and the block the hand holds (the planner's ``block``)."""
    return ob.name == BLOCK or obstacle_group(ob.name) == HAND_GROUP


def nearest_hand(obstacles: list[Obstacle], p: np.ndarray) -> tuple[np.ndarray, float] | None:
    """The nearest point of the hand's obstacles to ``p`` and its distance, or None: no hand."""
    best = None
    for ob in obstacles:
        if is_person_hand(ob):
            c, d = _near(ob, p)
            if best is None or d < best[1]:
                best = (c, d)
    return best


def leave_scene(obstacles: list[Obstacle], padding: float) -> Primitives:
    """Every obstacle padded as usual but the hand's and the block, which go in unpadded."""
    return to_primitives(obstacles, padding, unpadded=is_person_hand)


def leave_line(ik: IKSolver, obstacles: list[Obstacle], padding: float, q_start: np.ndarray,
               leave_m: float, resolution_m: float) -> np.ndarray | None:
    """Joint waypoints (N, 7) from ``q_start`` along a straight TCP line away from the hand until
    the TCP is ``leave_m`` from it, or None: no hand within ``leave_m``, or no direction whose
    line is free (see the module docstring)."""
    T0 = tcp_pose(q_start)
    p0 = T0[:3, 3]
    near = nearest_hand(obstacles, p0)
    if near is None or near[1] >= leave_m:
        return None
    point, dist = near
    length = leave_m - max(dist, 0.0)
    away = p0 - point
    toward_base = -p0 * np.array([1.0, 1.0, 0.0])
    scene = None
    for d in (away, -T0[:3, 2], toward_base):
        n = float(np.linalg.norm(d))
        if n < 1e-6:
            continue
        T1 = T0.copy()
        T1[:3, 3] = p0 + (d / n) * length
        if T1[2, 3] < 0.05:  # not into the table
            continue
        if scene is None:
            scene = leave_scene(obstacles, padding).scene()
        res = straight_approach(ik, scene, q_start, T0, T1, resolution_m=resolution_m)
        if res.ok and res.path is not None:
            return res.path
    return None
