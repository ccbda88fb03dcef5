"""The approach: a straight Cartesian line from the standoff to the grasp, inside the cone.

The paper's "Grasp object" is the one open-loop action: inside the approach region (a cone
with its apex at the grasp pose, its axis the approach direction) the arm moves in and closes.
So the approach must stay on the line. It is built by IK steps of ``step_m`` along the line,
each seeded from the previous solution (so the arm never switches branch; a joint jump larger
than ``MAX_JOINT_JUMP`` is refused), with the orientation held at the grasp's. The dense IK
path is then reduced to the fewest straight joint segments whose TCP stays within
``LINE_TOL`` of the line (checked at ``CHECK_STEP`` along each segment), and each segment is
collision-checked against the scene without the block (the open fingers go around it) at the
planner's motion resolution. Every checked TCP position must lie inside the cone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from handover.services.planner.geometry import rotation_angle
from handover.services.planner.ik import IKSolver
from handover.services.planner.rrt import _bisection_order, segment_free, sweep_bound
from handover.shared.panda import GRIPPER_WIDTH_MAX, CollisionScene, tcp_pose

LINE_TOL = 0.002
"""Largest TCP distance (m) from the straight line on the reduced path."""
ROT_TOL = math.radians(3.0)
"""Largest orientation deviation (rad) from the grasp orientation on the reduced path."""
CHECK_STEP = 0.005
"""Sweep (m) between the TCP checks along a reduced segment."""
MAX_JOINT_JUMP = 0.25
"""Largest joint change (rad) between two IK steps 1 cm apart: more is a branch switch."""
APEX_TOL = 0.001
"""Radius (m) around the apex where the cone test is waived (the IK tolerance lives there)."""


@dataclass
class Approach:
    ok: bool
    path: np.ndarray | None = None
    """Joint waypoints (N, 7) from the standoff to the grasp, reduced."""
    reason: str = ""


def in_cone(p: np.ndarray, apex: np.ndarray, axis: np.ndarray, half_angle: float, length: float) -> bool:
    """True when point p lies in the cone of ``half_angle`` with its apex at ``apex``, opening
    back along -axis (the approach direction is ``axis``), no longer than ``length``."""
    w = apex - p
    along = float(w @ axis)
    radial = float(np.linalg.norm(w - along * axis))
    if math.hypot(along, radial) <= APEX_TOL:
        return True
    return -APEX_TOL <= along <= length + APEX_TOL and radial <= along * math.tan(half_angle) + APEX_TOL


def _tcp_ok(q, T_grasp, start, axis, length, cone) -> bool:
    T = tcp_pose(q)
    p = T[:3, 3]
    off = p - start
    along = float(off @ axis)
    if np.linalg.norm(off - along * axis) > LINE_TOL:
        return False
    if rotation_angle(T[:3, :3], T_grasp[:3, :3]) > ROT_TOL:
        return False
    return in_cone(p, T_grasp[:3, 3], axis, cone, length)


def _segment_on_line(qa, qb, T_grasp, start, axis, length, cone) -> bool:
    """Every check point of the joint segment qa -> qb keeps the TCP on the line, in the cone.
    The middle points first (bisection order), then qb: a segment that leaves the line bows out
    most near its middle, and the reduction below tries many segments that do, so they fail at
    the first or second point instead of after a scan from qa (the same answer, fewer forward
    kinematics)."""
    n = max(1, math.ceil(sweep_bound(qa, qb) / CHECK_STEP))
    return all(_tcp_ok(qa + (k / n) * (qb - qa), T_grasp, start, axis, length, cone) for k in (*_bisection_order(n), n))


def straight_approach(ik: IKSolver, scene: CollisionScene, q_standoff: np.ndarray, T_standoff: np.ndarray,
                      T_grasp: np.ndarray, step_m: float = 0.01, cone_deg: float = 10.0,
                      resolution_m: float = 0.01, width: float = GRIPPER_WIDTH_MAX) -> Approach:
    """Plan the straight approach standoff -> grasp, or say why it cannot be done."""
    start, goal = T_standoff[:3, 3], T_grasp[:3, 3]
    length = float(np.linalg.norm(goal - start))
    if length < 1e-6:
        return Approach(True, np.stack([q_standoff, q_standoff]))
    axis = (goal - start) / length
    cone = math.radians(cone_deg)
    n = max(1, math.ceil(length / step_m))
    dense = [np.asarray(q_standoff, dtype=float)]
    for k in range(1, n + 1):
        T = T_grasp.copy()
        T[:3, 3] = start + (k / n) * (goal - start)
        r = ik.solve(T, [dense[-1]], n_random=0, max_iters=30)
        if not r.ok:
            return Approach(False, reason=f"IK lost the line {k / n * length:.3f} m into the approach: {r.reason}")
        if np.abs(r.q - dense[-1]).max() > MAX_JOINT_JUMP:
            return Approach(False, reason=f"the arm would jump {np.abs(r.q - dense[-1]).max():.2f} rad "
                                          f"{k / n * length:.3f} m into the approach (branch switch)")
        dense.append(r.q)
    # reduce: from each kept waypoint, jump to the farthest one whose straight segment stays on the line
    kept, i = [dense[0]], 0
    while i < len(dense) - 1:
        j = len(dense) - 1
        while j > i + 1 and not _segment_on_line(dense[i], dense[j], T_grasp, start, axis, length, cone):
            j -= 1
        if j == i + 1 and not _segment_on_line(dense[i], dense[j], T_grasp, start, axis, length, cone):
            return Approach(False, reason="the approach leaves the cone between two IK steps")
        kept.append(dense[j])
        i = j
    path = np.array(kept)
    for a, b in zip(path[:-1], path[1:]):
        if not segment_free(scene, a, b, resolution_m, width):
            return Approach(False, path=path, reason="the approach collides (the block excluded)")
    return Approach(True, path)
