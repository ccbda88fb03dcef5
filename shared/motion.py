"""What every robot backend checks before it moves the arm, and how it reads a trajectory.

robot_sim (the stand-in) and franka (the driver of a real arm or franky-sim) take the same
``RobotCommand``; a trajectory one of them runs, the other must run too, and a trajectory one
refuses, the other must refuse for the same reason. So the check lives here, once, over a
:class:`~handover.shared.panda.Limits` (the Panda's by default, as robot_sim always used).

- :func:`check_trajectory`: why the arm may not run a trajectory (None: it may).
- :func:`sample`: where a trajectory is at time t, between its samples.
- :class:`Ack` and :func:`latch_refusal`: what became of a command, and the e-stop latch that
  both backends keep (estop latches; only a stop with ``reset`` clears it).
- :class:`SpeedWarp`: the clock a backend runs a trajectory on, slower than planned where the
  executive's speed limit near the person (``TaskerState.speed_limit``) says so.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from handover.shared.messages import RobotCommand, SpeedLimit, Trajectory, trajectory_problem
from handover.shared.panda import PANDA_LIMITS, Limits, tcp_jacobian, tcp_pose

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


# -- speed near the person ----------------------------------------------------------------------

SPEED_RATE = 1.0
"""How fast (1/s) a backend may change the scale a trajectory plays at. Changing the scale s
adds ``ds/dt * dq_plan`` to the arm's acceleration: at 1/s that is at most V_MAX in rad/s^2 (2.6
on the Panda's joints 1-4, whose A_MAX is 7.5-15), so a slowed plan stays near its limits; and
the warp looks ``1 / SPEED_RATE`` seconds of plan ahead, enough to slow from full speed to any
cap before the sample that needs it."""
GRIPPER_RADIUS_M = 0.10
"""The Franka hand and fingers lie within about this of the TCP (the hand's body reaches
~0.1 m back along the approach): a rotation at omega moves their points by at most
GRIPPER_RADIUS_M |omega| more than the TCP."""


def gripper_path(traj: Trajectory) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """At each sample of ``traj``, from the planned joint velocities: the TCP's position (N, 3),
    its velocity (N, 3) and GRIPPER_RADIUS_M |omega| (N,), what rotation adds to the speed of
    the gripper's other points (m/s)."""
    P, V = np.asarray(traj.positions, dtype=float), np.asarray(traj.velocities, dtype=float)
    where, vel, spin = np.empty((len(P), 3)), np.empty((len(P), 3)), np.empty(len(P))
    for k, (q, dq) in enumerate(zip(P, V)):
        where[k] = tcp_pose(q)[:3, 3]
        twist = tcp_jacobian(q, "local_world_aligned") @ dq
        vel[k], spin[k] = twist[:3], GRIPPER_RADIUS_M * float(np.linalg.norm(twist[3:]))
    return where, vel, spin


def closing_speeds(limit: SpeedLimit | None, tcp: np.ndarray, vel: np.ndarray, spin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Under ``limit``, at each sample: the gripper's speed cap (m/s; inf: none) and how fast it
    closes on the nearest of the limit's points (the TCP's velocity toward it, if any, plus
    ``spin``). Why toward: speed and separation monitoring (ISO/TS 15066) bounds the robot's
    speed in the person's direction; a gripper leaving the hand with the block is no hazard to
    it, and slowing it would only keep it near the hand longer."""
    n = len(tcp)
    caps, closing = np.full(n, np.inf), np.zeros(n)
    if limit is None or not limit.points:
        return caps, closing
    pts = np.asarray(limit.points, dtype=float)
    gap = pts[None, :, :] - tcp[:, None, :]
    dist = np.linalg.norm(gap, axis=2)
    j = dist.argmin(axis=1)
    d = dist[np.arange(n), j]
    toward = gap[np.arange(n), j] / np.maximum(d, 1e-9)[:, None]
    closing = np.maximum(0.0, np.einsum("ij,ij->i", vel, toward)) + spin
    u = np.clip((d - limit.near_m) / (limit.far_m - limit.near_m), 0.0, 1.0)
    ramp = limit.near_speed_m_s + u * (limit.far_speed_m_s - limit.near_speed_m_s)
    caps[d < limit.far_m] = ramp[d < limit.far_m]
    return caps, closing


@dataclass
class SpeedWarp:
    """Plays a trajectory on a slowed clock where a speed limit says so: plan time advances at
    ``scale`` <= 1 times the robot's, the arm stays exactly on the planned path, its velocity is
    the plan's times ``scale``. Both robot backends run their trajectories through one of these,
    so a limit means the same on robot_sim and on a Franka.

    Why a clock and not a re-timed plan: the limit moves with the person (the executive sends it
    with every TaskerState, 10 Hz) while the trajectory runs, and a backend may not swap a
    running trajectory (it takes one only at rest). Why along the plan ahead: the cap at each
    sample is known from where the TCP will be, so the scale falls before the arm comes near,
    at SPEED_RATE, and never has to fall faster."""

    times: np.ndarray
    tcp: np.ndarray
    """The TCP's position at each sample (N, 3)."""
    vel: np.ndarray
    """The TCP's planned velocity at each sample (N, 3)."""
    spin: np.ndarray
    """What the planned rotation adds to the gripper's speed at each sample (N,)."""
    ratio: np.ndarray = field(default=None)
    """cap / closing speed at each sample (inf: no cap, or not closing on the person): the
    scale that sample allows."""
    tau: float = 0.0
    """Plan seconds since the trajectory's first sample."""
    scale: float = 1.0

    @classmethod
    def of(cls, traj: Trajectory, limit: SpeedLimit | None = None) -> "SpeedWarp":
        warp = cls(np.asarray(traj.times, dtype=float) - float(traj.times[0]), *gripper_path(traj))
        warp.limit(limit)
        warp.scale = warp.wanted()  # at rest, a trajectory may start at any scale: nothing to brake
        return warp

    def limit(self, limit: SpeedLimit | None) -> None:
        """Hold to ``limit`` from now on (None: play as planned)."""
        caps, closing = closing_speeds(limit, self.tcp, self.vel, self.spin)
        with np.errstate(divide="ignore", invalid="ignore"):
            self.ratio = np.where(closing > 1e-9, caps / np.maximum(closing, 1e-12), np.inf)

    def wanted(self) -> float:
        """The largest scale that still lets every sample of the next 1 / SPEED_RATE plan
        seconds be reached within its cap, slowing at SPEED_RATE from now."""
        t = self.times
        k0 = max(0, int(np.searchsorted(t, self.tau, side="right")) - 1)
        k1 = int(np.searchsorted(t, self.tau + 1.0 / SPEED_RATE, side="right"))
        ahead = self.ratio[k0:k1] + SPEED_RATE * np.maximum(0.0, t[k0:k1] - self.tau)
        return float(min(1.0, ahead.min())) if len(ahead) else 1.0

    def advance(self, dt: float) -> float:
        """Move the clock on by ``dt`` robot seconds; the plan time (s since the first sample)."""
        s0 = self.scale
        self.scale = float(np.clip(s0 + np.clip(self.wanted() - s0, -SPEED_RATE * dt, SPEED_RATE * dt), 0.0, 1.0))
        self.tau += 0.5 * (s0 + self.scale) * dt
        return self.tau
