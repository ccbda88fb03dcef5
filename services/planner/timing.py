"""Time parameterization: a waypoint path -> a Trajectory within Franka's limits.

Why stop at every waypoint. The planner validates *straight* joint segments between waypoints
(see rrt.segment_free). A spline through the waypoints (toppra's usual input) cuts corners the
collision checker never saw. So each segment is timed on its own: ruckig plans the scalar
arc length s from 0 to |b - a| (rest to rest, time-optimal) under the tightest of the joints'
limits projected on the segment's direction d (``min_i V_MAX_i / |d_i|`` and likewise for
acceleration), and q = a + s d. Every joint therefore moves in proportion, exactly along the
checked segment, within ``V_MAX`` and ``A_MAX``. (Ruckig's own phase synchronisation of
seven DoF drifted off the line by 0.2 mrad with unbounded jerk, measured; the scalar
profile cannot.) Jerk is limited too, by default to the Panda's datasheet (``J_MAX``): a
Franka's controller runs at 1 kHz and refuses a command whose acceleration jumps ("joint
motion generator acceleration discontinuity"); without a jerk limit the profile switches from 0
to full acceleration between two of its cycles. At the Panda's 3,750-10,000 rad/s^3 the ramps
last 1-4 ms per start and stop, a few milliseconds per segment (``max_jerk=None``: unbounded, the
profile this module made before). Simplified paths have few waypoints, so the stops cost little;
the approach path is first reduced to the fewest segments that stay on the Cartesian line.

The result is sampled every ``dt`` plus each segment's end, with ruckig's exact velocities.
"""

from __future__ import annotations

import math

import numpy as np

from handover.shared.messages import Trajectory
from handover.shared.panda import A_MAX, J_MAX, Q_MAX, Q_MIN, V_MAX

DEFAULT_DT = 0.01
"""Sample period of the output (s)."""
MIN_SEGMENT = 1e-9
"""Segments shorter than this (rad, max over joints) are dropped."""


def parameterize(path: np.ndarray, dt: float = DEFAULT_DT, max_velocity: np.ndarray = V_MAX,
                 max_acceleration: np.ndarray = A_MAX, max_jerk: np.ndarray | None = J_MAX,
                 trajectory_id: str = "") -> Trajectory:
    """Time a waypoint path (N, 7) rest-to-rest through every waypoint, within the limits
    (velocity, acceleration, and jerk unless ``max_jerk`` is None).

    Raises ValueError for a path that is not finite, not (N, 7), or outside the joint limits."""
    import ruckig

    P = np.asarray(path, dtype=float)
    if P.ndim != 2 or P.shape[1] != 7 or len(P) < 1:
        raise ValueError(f"path must have shape (N, 7), got {P.shape}")
    if not np.all(np.isfinite(P)):
        raise ValueError("path holds non-finite values")
    if np.any(P < Q_MIN - 1e-9) or np.any(P > Q_MAX + 1e-9):
        raise ValueError("path leaves the joint limits")
    if not dt > 0:
        raise ValueError(f"dt must be positive, got {dt}")
    keep = [0] + [i for i in range(1, len(P)) if np.abs(P[i] - P[i - 1]).max() > MIN_SEGMENT]
    P = P[keep]
    times, pos, vel = [0.0], [P[0]], [np.zeros(7)]
    if len(P) == 1:  # nothing to move: a single sample at rest
        return Trajectory(trajectory_id=trajectory_id, times=np.array(times), positions=np.array(pos),
                          velocities=np.array(vel))
    otg = ruckig.Ruckig(1)
    inp = ruckig.InputParameter(1)
    vmax, amax = np.asarray(max_velocity, dtype=float), np.asarray(max_acceleration, dtype=float)
    jmax = None if max_jerk is None else np.asarray(max_jerk, dtype=float)
    t0 = 0.0
    for a, b in zip(P[:-1], P[1:]):
        length = float(np.linalg.norm(b - a))
        d = (b - a) / length
        moving = np.abs(d) > 1e-12
        inp.current_position, inp.target_position = [0.0], [length]
        inp.current_velocity = inp.current_acceleration = [0.0]
        inp.target_velocity = inp.target_acceleration = [0.0]
        inp.max_velocity = [float(np.min(vmax[moving] / np.abs(d[moving])))]
        inp.max_acceleration = [float(np.min(amax[moving] / np.abs(d[moving])))]
        inp.max_jerk = [math.inf if jmax is None else float(np.min(jmax[moving] / np.abs(d[moving])))]
        traj = ruckig.Trajectory(1)
        result = otg.calculate(inp, traj)
        if result not in (ruckig.Result.Working, ruckig.Result.Finished):
            raise ValueError(f"ruckig could not time the segment {a.tolist()} -> {b.tolist()}: {result}")
        T = traj.duration
        n = max(1, math.ceil(T / dt - 1e-9))
        for k in range(1, n + 1):
            t = min(k * dt, T)
            sp, sv, _ = traj.at_time(t)
            times.append(t0 + t)
            pos.append(a + min(max(sp[0], 0.0), length) * d)
            vel.append(sv[0] * d)
        pos[-1], vel[-1] = b.copy(), np.zeros(7)  # land exactly on the waypoint, at rest
        t0 += T
    return Trajectory(trajectory_id=trajectory_id, times=np.array(times), positions=np.array(pos),
                      velocities=np.array(vel))
