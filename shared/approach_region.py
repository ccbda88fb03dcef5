"""The approach region and the keep-out around the person's hands: one rule, two users.

The executive backs off home (Avoid human) whenever the TCP comes within ``too_close_m`` of a
hand outside the approach region of its goal: the cone with its apex at the grasp and its axis
back through the standoff (handover.services.tasker.core, ``Executive.in_approach_region``). A
path to the standoff that the planner returns must not do what the executive backs off from, or
the robot follows it, backs off, plans again and follows again until the trial times out (seen
in the closed-loop bench: grasps from below, whose paths swing under the block to reach a
standoff beneath it). So the executive sends its rule on every grasp request
(``PlanRequest.keep_out``) and the planner refuses paths that break it: the executive asks
:func:`in_region` for its one TCP, the planner :func:`breaks_keep_out_many` for the points of a
path, the same rule on arrays.

Pure numpy: positions in panda_link0, metres.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

from handover.shared.messages import KEEP_OUT_HANDS, KeepOut
from handover.shared.settings import TaskerSettings


def keep_out(hands: Iterable, s: TaskerSettings) -> KeepOut:
    """The rule as grasp requests carry it: these hands (panda_link0; the first KEEP_OUT_HANDS), the
    executive's ``too_close_m`` and its approach region's settings."""
    return KeepOut(hands=[tuple(float(v) for v in h) for h in hands][:KEEP_OUT_HANDS], radius_m=s.too_close_m,
                   cone_deg=s.approach_cone_deg, reach_m=s.approach_reach_m, slack_m=s.approach_slack_m,
                   angle_deg=s.approach_angle_deg)


def _region_many(p: np.ndarray, z: np.ndarray, standoff: np.ndarray, grasp: np.ndarray, cone_deg: float,
                 reach_m: float, slack_m: float, angle_deg: float) -> np.ndarray:
    """:func:`in_region` for rows of positions ``p`` and axes ``z``."""
    axis = grasp - standoff
    length = float(np.linalg.norm(axis))
    if length < 1e-6:
        return np.zeros(len(p), dtype=bool)
    u = axis / length
    d = p - grasp  # from the apex
    back = -(d @ u)  # distance back from the grasp along the axis
    radial = np.linalg.norm(d + back[:, None] * u, axis=1)
    along = (back >= -slack_m) & (back <= max(reach_m, length) + slack_m)
    inside = radial <= np.maximum(back, 0.0) * math.tan(math.radians(cone_deg)) + slack_m
    return along & inside & (z @ u >= math.cos(math.radians(angle_deg)))


def in_region(p: np.ndarray, z: np.ndarray, standoff: np.ndarray, grasp: np.ndarray, cone_deg: float,
              reach_m: float, slack_m: float, angle_deg: float) -> bool:
    """TCP position ``p`` with approach axis ``z`` inside the approach region of the grasp at
    ``grasp`` from ``standoff`` (positions): within ``max(reach_m, standoff distance)`` back from
    the grasp along the axis and ``cone_deg`` of it (plus ``slack_m`` radially and axially), the
    gripper pointing within ``angle_deg`` of the approach."""
    return bool(_region_many(np.asarray(p, float)[None], np.asarray(z, float)[None], standoff, grasp, cone_deg,
                             reach_m, slack_m, angle_deg)[0])


def breaks_keep_out_many(p: np.ndarray, z: np.ndarray, hands: np.ndarray, radius_m: float, standoff: np.ndarray,
                         grasp: np.ndarray, cone_deg: float, reach_m: float, slack_m: float, angle_deg: float) -> np.ndarray:
    """Per row of ``p`` (with axes ``z``): the executive would back off there, within
    ``radius_m`` of a hand (rows of ``hands``) and outside the approach region."""
    if len(hands) == 0:
        return np.zeros(len(p), dtype=bool)
    near = np.min(np.linalg.norm(p[:, None, :] - hands[None, :, :], axis=2), axis=1) < radius_m
    return near & ~_region_many(p, z, standoff, grasp, cone_deg, reach_m, slack_m, angle_deg)


def breaks_keep_out(p: np.ndarray, z: np.ndarray, hands: np.ndarray, radius_m: float, standoff: np.ndarray,
                    grasp: np.ndarray, cone_deg: float, reach_m: float, slack_m: float, angle_deg: float) -> bool:
    """:func:`breaks_keep_out_many` for one TCP position."""
    return bool(breaks_keep_out_many(np.asarray(p, float)[None], np.asarray(z, float)[None],
                                     np.asarray(hands, float).reshape(-1, 3), radius_m, standoff, grasp, cone_deg,
                                     reach_m, slack_m, angle_deg)[0])
