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

Compiled (issue 20): with a compiled IK solver the dense line is one call
(kinematics.line_ik, the same steps as ``ik.solve`` one by one), and the reduction's TCP checks
always are (kinematics.segment_on_line, the same tests as ``_tcp_ok`` here): the reduction
tries many segments of many check points, and through pinocchio's bindings and numpy those
checks were a third of a grasp request's time. ``_tcp_ok`` and the step-by-step line stay the
readable statement (and the reference solver's path), and tests/test_planner_speed.py compares
both.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from handover.services.planner.geometry import rotation_angle
from handover.services.planner import ik as _ik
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


@functools.lru_cache(maxsize=1024)
def _check_points(n: int) -> np.ndarray:
    """The check points' indices of an n-step segment in the order they are tested."""
    return np.array((*_bisection_order(n), n), dtype=np.int64)


def _segment_on_line(qa, qb, T_grasp, start, axis, length, cone) -> bool:
    """Every check point of the joint segment qa -> qb keeps the TCP on the line, in the cone.
    The middle points first (bisection order), then qb: a segment that leaves the line bows out
    most near its middle, and the reduction below tries many segments that do, so they fail at
    the first or second point instead of after a scan from qa (the same answer, fewer forward
    kinematics)."""
    from handover.services.planner import kinematics  # here: importing the planner must not load numba

    n = max(1, math.ceil(sweep_bound(qa, qb) / CHECK_STEP))
    return kinematics.segment_on_line(np.ascontiguousarray(qa, dtype=float), np.ascontiguousarray(qb, dtype=float),
                                      _check_points(n), n, np.ascontiguousarray(T_grasp[:3, :3]), start, axis,
                                      np.ascontiguousarray(T_grasp[:3, 3]), length, math.tan(cone), LINE_TOL, ROT_TOL,
                                      APEX_TOL, *kinematics.chain())


def _dense_path(ik: IKSolver, q_standoff, T_grasp, start, goal, n: int, length: float) -> list | str:
    """IK solutions at the n steps along the line, each seeded from the one before, or why the
    line is lost. With a compiled solver the whole line is one call (kinematics.line_ik, the
    same steps as ``ik.solve`` one by one: each step's Python cost was most of its time)."""
    if getattr(ik, "compiled", False):
        from handover.services.planner import kinematics  # here: importing the planner must not load numba

        status, k, dense, a, b = kinematics.line_ik(
            np.ascontiguousarray(T_grasp[:3, :3]), start, goal, n, np.ascontiguousarray(q_standoff, dtype=float), 30,
            ik.lo, ik.hi, _ik.POS_TOL, _ik.ROT_TOL, _ik.DAMPING, _ik.MAX_STEP, _ik.STALL_ITERS, MAX_JOINT_JUMP,
            _ik.SHOULDER, _ik.REACH, *kinematics.chain())
        where = f"{k / n * length:.3f} m into the approach"
        if status == 1:
            return (f"IK lost the line {where}: out of reach: target {a:.3f} m from the shoulder, "
                    f"the arm reaches {_ik.REACH:.3f} m")
        if status == 2:
            return (f"IK lost the line {where}: did not converge from 1 seeds (joint limits or orientation): "
                    f"best residual {a * 1000:.1f} mm, {math.degrees(b):.1f} deg")
        if status == 3:
            return f"the arm would jump {a:.2f} rad {where} (branch switch)"
        return list(dense)
    dense = [np.asarray(q_standoff, dtype=float)]
    for k in range(1, n + 1):
        T = T_grasp.copy()
        T[:3, 3] = start + (k / n) * (goal - start)
        r = ik.solve(T, [dense[-1]], n_random=0, max_iters=30)
        if not r.ok:
            return f"IK lost the line {k / n * length:.3f} m into the approach: {r.reason}"
        if np.abs(r.q - dense[-1]).max() > MAX_JOINT_JUMP:
            return (f"the arm would jump {np.abs(r.q - dense[-1]).max():.2f} rad "
                    f"{k / n * length:.3f} m into the approach (branch switch)")
        dense.append(r.q)
    return dense


def straight_approach(ik: IKSolver, scene: CollisionScene, q_standoff: np.ndarray, T_standoff: np.ndarray,
                      T_grasp: np.ndarray, step_m: float = 0.01, cone_deg: float = 10.0,
                      resolution_m: float = 0.01, width: float = GRIPPER_WIDTH_MAX) -> Approach:
    """Plan the straight approach standoff -> grasp, or say why it cannot be done."""
    start, goal = T_standoff[:3, 3].copy(), T_grasp[:3, 3].copy()  # contiguous, for the compiled checks
    length = float(np.linalg.norm(goal - start))
    if length < 1e-6:
        return Approach(True, np.stack([q_standoff, q_standoff]))
    axis = (goal - start) / length
    cone = math.radians(cone_deg)
    n = max(1, math.ceil(length / step_m))
    dense = _dense_path(ik, q_standoff, T_grasp, start, goal, n, length)
    if isinstance(dense, str):
        return Approach(False, reason=dense)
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
    # each waypoint once, then the segments between them without their ends: the same states
    # as segment_free per segment, less the shared ends it checked twice
    collides = scene.checker(width)
    if any(collides(q) for q in path) or not all(
            segment_free(scene, a, b, resolution_m, width, check_ends=False) for a, b in zip(path[:-1], path[1:])):
        return Approach(False, path=path, reason="the approach collides (the block excluded)")
    return Approach(True, path)
