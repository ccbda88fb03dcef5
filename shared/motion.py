"""What every robot backend checks before it moves the arm, and how it reads a trajectory.

robot_sim (the stand-in) and franka (the driver of a real arm or franky-sim) take the same
``RobotCommand``; a trajectory one of them runs, the other must run too, and a trajectory one
refuses, the other must refuse for the same reason. So the check lives here, once, over a
:class:`~handover.shared.panda.Limits` (the Panda's by default, as robot_sim always used).

- :func:`check_trajectory`: why the arm may not run a trajectory (None: it may).
- :func:`sample`: where a trajectory is at time t, between its samples.
- :class:`Ack` and :func:`latch_refusal`: what became of a command, and the e-stop latch that
  both backends keep (estop latches; only a stop with ``reset`` clears it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from handover.shared.messages import RobotCommand, Trajectory, trajectory_problem
from handover.shared.panda import PANDA_LIMITS, Limits

AT_REST = 1e-3
"""Joint speed (rad/s) below which a trajectory end or the arm counts as at rest."""
LIMIT_EPS = 1e-6
"""Rounding allowance (rad) on the position limits."""


@dataclass(frozen=True)
class Ack:
    """What became of a command: accepted, or refused with the reason."""

    accepted: bool
    reason: str = ""


def latch_refusal(cmd: RobotCommand, latched: bool) -> str | None:
    """Why ``cmd`` is refused by the e-stop latch alone (None: the latch lets it through). A stop
    always passes (a stop must never be refused), unless it asks to latch and clear at once."""
    if cmd.kind == "stop":
        if cmd.reset and cmd.estop:
            return "a stop cannot both latch (estop) and reset"
        return None
    if latched:
        return "estopped: send a stop with reset first"
    return None


def check_trajectory(traj: Trajectory, q: np.ndarray, dq: np.ndarray, start_tol: float, slack: float,
                     limits: Limits = PANDA_LIMITS, still: float = AT_REST) -> str | None:
    """Why the arm at (q, dq) may not run ``traj`` (None: it may).

    Complete on its own (a trajectory built without validation may reach it): shapes, finite
    values, strictly increasing times from >= 0; every position within the limits; every
    sampled velocity, and the velocity implied by successive positions, within ``v_max``; the
    acceleration implied by successive velocities within ``a_max`` (both with ``slack`` for
    sampling); at rest at both ends; starting within ``start_tol`` of ``q``; and the arm itself
    still (every ``|dq|`` at most ``still``, rad/s)."""
    n = len(traj.times)
    if n < 1:
        return "empty trajectory"
    problem = trajectory_problem(traj.times, traj.positions, traj.velocities)  # again: it may come unvalidated
    if problem is not None:
        return problem
    t, P, V = np.asarray(traj.times, dtype=float), np.asarray(traj.positions, dtype=float), np.asarray(traj.velocities, dtype=float)
    q_min, q_max, v_max, a_max = limits.q_min, limits.q_max, limits.v_max, limits.a_max
    which = f" ({limits.label})" if limits.label else ""
    if t[0] < 0:
        return f"first time {t[0]:.3f} s is negative"
    low, high = np.argwhere(P < q_min - LIMIT_EPS), np.argwhere(P > q_max + LIMIT_EPS)
    for bad, bound in ((low, q_min), (high, q_max)):
        if len(bad):
            k, j = (int(v) for v in bad[0])
            return f"sample {k}: joint {j + 1} at {P[k, j]:.4f} rad is outside [{q_min[j]:.4f}, {q_max[j]:.4f}]{which}"
    vlim = v_max * (1 + slack)
    over = np.argwhere(np.abs(V) > vlim)
    if len(over):
        k, j = (int(v) for v in over[0])
        return f"sample {k}: joint {j + 1} velocity {V[k, j]:.3f} rad/s exceeds V_MAX {v_max[j]:.3f}{which}"
    if n > 1:
        dt = np.diff(t)[:, None]
        implied = np.abs(np.diff(P, axis=0)) / dt
        over = np.argwhere(implied > vlim + 1e-9)
        if len(over):
            k, j = (int(v) for v in over[0])
            return f"samples {k}-{k + 1}: joint {j + 1} moves at {implied[k, j]:.3f} rad/s, over V_MAX {v_max[j]:.3f}{which}"
        acc = np.abs(np.diff(V, axis=0)) / dt
        over = np.argwhere(acc > a_max * (1 + slack) + 1e-9)
        if len(over):
            k, j = (int(v) for v in over[0])
            return f"samples {k}-{k + 1}: joint {j + 1} accelerates at {acc[k, j]:.2f} rad/s^2, over A_MAX {a_max[j]:.2f}{which}"
    if np.abs(V[0]).max() > AT_REST or np.abs(V[-1]).max() > AT_REST:
        return "a trajectory must start and end at rest"
    gap = np.abs(P[0] - np.asarray(q, dtype=float))
    if gap.max() > start_tol:
        j = int(gap.argmax())
        return f"starts {gap[j]:.4f} rad from the arm at joint {j + 1} (tolerance {start_tol:.4f})"
    if np.abs(np.asarray(dq, dtype=float)).max() > still:
        return "the arm is moving: stop it first"
    return None


def sample(times: np.ndarray, positions: np.ndarray, velocities: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    """(q, dq) of a trajectory at ``t`` seconds on its own clock, held at its ends.

    Between samples the velocity is linear and the position is its integral plus a linear
    share of what that integral misses of the next sample, so it passes through every sample
    exactly (robot_sim moves the simulated arm this way; see its core for why not a spline)."""
    if t <= times[0] or len(times) == 1:
        return positions[0].copy(), velocities[0].copy()
    if t >= times[-1]:
        return positions[-1].copy(), velocities[-1].copy()
    k = int(np.searchsorted(times, t, side="right") - 1)
    h = float(times[k + 1] - times[k])
    tau = t - float(times[k])
    p0, p1, v0, v1 = positions[k], positions[k + 1], velocities[k], velocities[k + 1]
    u = tau / h
    miss = p1 - p0 - 0.5 * h * (v0 + v1)
    return p0 + v0 * tau + 0.5 * (v1 - v0) * tau * u + miss * u, v0 + (v1 - v0) * u
