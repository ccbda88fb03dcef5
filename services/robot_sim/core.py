"""The robot stand-in's pure core: ``RobotSim.command(cmd)``, ``RobotSim.step(dt)``, ``state()``.

It plays the part of the Franka driver (franka_ros / libfranka) behind the same messages, so a
real driver replaces only the shell. No bus, no clock, no threads: simulated time advances only
in :meth:`RobotSim.step`.

The arm
  A trajectory command is checked (handover.shared.motion, the check every robot backend shares)
  against handover.shared.panda's limits before it is accepted: every
  position inside [Q_MIN, Q_MAX], every sampled velocity and the velocity implied by successive
  positions within V_MAX, the acceleration implied by successive velocities within A_MAX (all
  with ``limit_slack`` for sampling), at rest at both ends, starting within
  ``start_tolerance_rad`` of where the arm is, and only while the arm is still. A refused
  command leaves the robot as it was and the reason goes out in RobotState
  (``rejected_command_id``, ``rejected_reason``) and the service's status.
  Between samples the velocity is interpolated linearly (so the acceleration is each segment's
  mean, which the check bounds by A_MAX, and the velocity is continuous), and the position is
  its integral plus a linear share of what that integral misses of the next sample (so the arm
  lands on every sample exactly; the share peaked at 0.025 rad/s over 200 random planner
  trajectories at 10 ms, and is not reported in ``dq``). A Hermite cubic through the same samples overshoots ruckig's
  bang-bang acceleration by up to 1.5x at each switch, and a quadratic per segment makes the
  velocity jump at every sample.
Near the person
  the trajectory plays on a slowed clock (handover.shared.motion.SpeedWarp): the executive's
  speed limit (``TaskerState.speed_limit``, passed to :meth:`RobotSim.executive_alive`) caps
  the gripper's speed by its distance to the perceived hands, at every sample of the plan
  ahead; the arm stays on the planned path and ``RobotState.speed_scale`` says how much slower.
A stop
  decelerates all joints together along the current direction of motion, the slowest-to-stop
  joint at ``stop_decel_fraction`` of its A_MAX, so every joint is within its limit and they
  all come to rest at the same instant (like Franka's category-1 stop, the path leaves the
  trajectory only along its tangent). A stop is the arm's; the gripper is a device of its own
  and goes on. ``estop`` stops both and latches: every command but a stop with ``reset`` is
  refused until then.
The gripper
  moves at the commanded speed towards the commanded width, with the width as feedback. While
  it closes, the block from the world's truth (the holding hand's ``object_pose`` and
  ``object_size``, the block's own extents) is tested against the fingers at the TCP (FK of
  q): when the block lies between the pads, the fingers stop on it (width = the block's extent
  along the closing axis) and the block is attached to the TCP from then on, whatever the
  recording's hand does (a replayed person never lets go). A truth without the size (a
  recording made before the truth carried it) stands for a cube of ``block_size_m``.
  Opening past the block releases it; it falls straight down onto the table (z = 0). Without
  truth (a feed without it, a real camera) nothing is ever between the fingers: they close fully.
"""

from __future__ import annotations

import math

import numpy as np

from handover.shared.geometry import quat_matrix
from handover.shared.messages import RobotCommand, RobotState, SpeedLimit, Trajectory, Truth
from handover.shared.motion import AT_REST, LIMIT_EPS, Ack, SpeedWarp, check_trajectory, latch_refusal  # noqa: F401  (re-exported)
from handover.shared.panda import (
    A_MAX,
    GRIPPER_WIDTH_MAX,
    GRIPPER_WIDTH_MIN,
    Q_HOME,
    Q_MAX,
    Q_MIN,
    tcp_pose,
)
from handover.shared.settings import RobotSimSettings
from handover.shared.topics import EXECUTIVE

TABLE_TOP = 0.0
"""panda_link0's z of the table top: where a released block lands."""


def _extent(R: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Extent (3,) along the axes of the frame R is in of a box with full extents ``size`` (3,)
    along its own axes R: each frame axis sees every box edge projected onto it."""
    return np.abs(R) @ size


SLOWED = 0.999
"""A trajectory playing below this fraction of its planned speed counts as slowed (``slowed_s``)."""
START_NOTICE = ("started fresh: at rest where it starts, gripper open, holding nothing; no trajectory, grasp or e-stop "
                "of an earlier robot process survives")
"""What a new robot says in ``RobotState.error`` until it accepts its first command. The launcher
restarts a robot_sim that died, and the process that comes back knows nothing of what its
predecessor was doing (a trajectory half done, a block in the gripper): without a word, the arm's
jump back to its start and the block gone read as a healthy idle arm (issue 13, tests/test_faults.py)."""


class RobotSim:
    """A simulated Panda with its gripper (see the module docstring)."""

    def __init__(self, settings: RobotSimSettings | None = None, q0=Q_HOME):
        self.settings = settings or RobotSimSettings()
        self.t = 0.0
        """Simulated seconds since construction."""
        self.q = np.array(q0, dtype=float)
        self.dq = np.zeros(7)
        self.mode = "idle"
        self.width = float(self.settings.gripper_width_m)
        self._grip_target = self.width
        self._grip_speed = 0.1
        self._close_from = self.width
        self._held_width = 0.0
        self.holding = False
        self._traj: Trajectory | None = None
        self._warp: SpeedWarp | None = None
        """The running trajectory's clock (slower than planned under the speed limit)."""
        self._limit: SpeedLimit | None = None
        """The executive's latest speed limit near the person (None: none)."""
        self._traj_id = ""
        self._progress = 0.0
        self._decel: np.ndarray | None = None
        self._stop_left = 0.0
        self._latched = False
        self.last_command_id = ""
        self.rejected_command_id = ""
        self.rejected_reason = ""
        self.notice = START_NOTICE
        """Said in RobotState.error until the first accepted command (see START_NOTICE)."""
        self._truth: Truth | None = None
        self._truth_t = -math.inf
        self._executive_t: float | None = None
        """When (``t``) the executive last showed it is alive; None: never (no watchdog yet)."""
        self._attached: np.ndarray | None = None
        """The block's pose in the TCP frame while attached."""
        self._attached_size: np.ndarray | None = None
        """Its full extents along its own axes while attached."""
        self.object_position: np.ndarray | None = None
        self.slowed_s = 0.0
        """Seconds the arm ran slower than planned under the speed limit near the person."""
        self.counts = {"accepted": 0, "refused": 0, "trajectories": 0, "stops": 0, "grasps_held": 0, "closed_empty": 0,
                       "watchdog_stops": 0, "executive_gone_stops": 0}

    # -- inputs ---------------------------------------------------------------------------------

    def observe_truth(self, truth: Truth) -> None:
        """The world's latest truth (the holding hand's block pose), stamped with sim time."""
        self._truth, self._truth_t = truth, self.t

    def command(self, cmd: RobotCommand) -> Ack:
        """Apply one command now; refused ones change nothing but the rejection fields."""
        reason = self._refusal(cmd)
        if reason is not None:
            self.rejected_command_id, self.rejected_reason = cmd.command_id, reason
            self.counts["refused"] += 1
            return Ack(False, reason)
        self.counts["accepted"] += 1
        self.last_command_id = cmd.command_id
        self.notice = ""
        if cmd.kind == "stop":
            self.counts["stops"] += 1
            if cmd.reset:
                self._latched = False
                if self.mode == "estopped":
                    self.mode = "idle"
            else:
                self._begin_stop(latch=cmd.estop)
        elif cmd.kind == "trajectory":
            self.counts["trajectories"] += 1
            self._traj, self._traj_id, self._progress = cmd.trajectory, cmd.trajectory.trajectory_id, 0.0
            self._warp = SpeedWarp.of(cmd.trajectory, self._limit)
            self.mode = "executing"
        else:
            self._grip_target = float(np.clip(cmd.gripper_width, GRIPPER_WIDTH_MIN, GRIPPER_WIDTH_MAX))
            self._grip_speed = float(cmd.gripper_speed)
            self._close_from = self.width
        return Ack(True)

    def _refusal(self, cmd: RobotCommand) -> str | None:
        latch = latch_refusal(cmd, self._latched)
        if latch is not None or cmd.kind == "stop":
            return latch
        if cmd.kind == "trajectory":
            if self.mode in ("executing", "stopping"):
                return f"busy ({self.mode} {self._traj_id or 'a stop'}): stop first"
            s = self.settings
            return check_trajectory(cmd.trajectory, self.q, self.dq, s.start_tolerance_rad, s.limit_slack)
        return None

    def _begin_stop(self, latch: bool) -> None:
        self._traj = self._warp = None
        if latch:
            self._latched = True
            self._grip_target = self.width  # an estop freezes the fingers too; a stop is the arm's
        speed = np.abs(self.dq)
        if speed.max() <= AT_REST:
            self.dq[:] = 0.0
            self.mode = "estopped" if self._latched else "idle"
            return
        a = self.settings.stop_decel_fraction * A_MAX
        self._stop_left = float(np.max(speed / a))
        self._decel = -self.dq / self._stop_left
        self.mode = "stopping"

    # -- time -----------------------------------------------------------------------------------

    def executive_alive(self, speed_limit: SpeedLimit | None = None) -> None:
        """The executive spoke (its TaskerState arrived): the watchdog starts over, and its speed
        limit near the person (``TaskerState.speed_limit``) holds from now on, the running
        trajectory's included (see handover.shared.motion.SpeedWarp)."""
        self._executive_t = self.t
        self._limit = speed_limit
        if self._warp is not None:
            self._warp.limit(speed_limit)

    def executive_gone(self) -> bool:
        """The executive's session ended (its liveliness token ``alive/tasker`` was deleted: the
        process died or stopped): a running trajectory stops now, smoothly, as the watchdog's
        does, and says why. True when it stopped one.

        Why both: the watchdog waits ``watchdog_s`` (1.0 s: shorter stopped healthy trials on a
        loaded two-core machine) because silence may only be a late tick; a deleted token is no
        guess, Zenoh says the session is gone, so there is nothing to wait for. The watchdog stays
        the net for an executive that hangs with its session alive. Only once the executive has
        spoken (as the watchdog): a robot driven without one (the CLI, a test) is left alone."""
        if self._executive_t is None or self.mode != "executing":
            return False
        self._unsupervised("executive_gone_stops",
                           f"executive gone: its session ended (alive/{EXECUTIVE} token deleted), trajectory stopped")
        return True

    def _unsupervised(self, count: str, reason: str) -> None:
        """Nobody watches the person any more (the watchdog, a vanished executive): the running
        trajectory stops where it is, smoothly, counted under ``count`` and refused with ``reason``."""
        self.counts[count] += 1
        self.rejected_command_id, self.rejected_reason = self.last_command_id, reason
        self._begin_stop(latch=False)

    def step(self, dt: float) -> None:
        """Advance the simulation by ``dt`` seconds."""
        if not dt > 0:
            return
        self.t += dt
        w = self.settings.watchdog_s
        if self.mode == "executing" and w > 0 and self._executive_t is not None and self.t - self._executive_t > w:
            # the executive went silent mid-motion (killed, hung, cut off)
            self._unsupervised("watchdog_stops",
                               f"watchdog: no executive state for {self.t - self._executive_t:.2f} s, trajectory stopped")
        if self.mode == "executing":
            if self._warp.scale < SLOWED:
                self.slowed_s += dt
            self._follow(dt)
        elif self.mode == "stopping":
            self._decelerate(dt)
        self._gripper(dt)
        if self._attached is not None:
            self.object_position = (tcp_pose(self.q) @ self._attached)[:3, 3]

    def _follow(self, dt: float) -> None:
        traj = self._traj
        t = np.asarray(traj.times)
        tt = self._warp.advance(dt) + float(t[0])
        if tt >= t[-1] or len(t) == 1:
            self.q = np.array(traj.positions[-1], dtype=float)
            self.dq[:] = 0.0
            self._progress = 1.0
            self._traj = self._warp = None
            self.mode = "idle"
            return
        k = int(np.searchsorted(t, tt, side="right") - 1)
        h = float(t[k + 1] - t[k])
        tau = tt - float(t[k])
        p0, p1 = traj.positions[k], traj.positions[k + 1]
        v0, v1 = traj.velocities[k], traj.velocities[k + 1]
        u = tau / h
        miss = p1 - p0 - 0.5 * h * (v0 + v1)  # what integrating the linear velocity misses of p1
        self.q = np.clip(p0 + v0 * tau + 0.5 * (v1 - v0) * tau * u + miss * u, Q_MIN, Q_MAX)
        self.dq = (v0 + (v1 - v0) * u) * self._warp.scale
        self._progress = min(1.0, (tt - float(t[0])) / max(float(t[-1] - t[0]), 1e-9))

    def _decelerate(self, dt: float) -> None:
        d = min(dt, self._stop_left)
        self.q = self.q + self.dq * d + 0.5 * self._decel * d * d
        self.dq = self.dq + self._decel * d
        self._stop_left -= d
        clipped = (self.q <= Q_MIN) | (self.q >= Q_MAX)
        self.q = np.clip(self.q, Q_MIN, Q_MAX)
        self.dq[clipped] = 0.0
        if self._stop_left <= 1e-12:
            self.dq[:] = 0.0
            self._decel = None
            self.mode = "estopped" if self._latched else "idle"

    # -- the gripper ----------------------------------------------------------------------------

    def _gripper(self, dt: float) -> None:
        target = self._grip_target
        if abs(target - self.width) < 1e-9:
            return
        step = self._grip_speed * dt
        if target > self.width:  # opening
            self.width = min(target, self.width + step)
            if self._attached is not None and self.width > self._held_width + 1e-3:
                self._release()
            self.holding = False
            return
        if self.holding:  # already on the block: it blocks the fingers
            self._grip_target = self.width
            return
        new = max(target, self.width - step)
        grip = self._block_between_fingers()
        if grip is not None and new <= grip[0]:
            self.width, self._grip_target = grip[0], grip[0]
            self._held_width = grip[0]
            self.holding = True
            self._attached, self._attached_size = grip[1], grip[2]
            self.counts["grasps_held"] += 1
            return
        self.width = new
        if self.width <= GRIPPER_WIDTH_MIN + 1e-9:
            self.counts["closed_empty"] += 1

    def _block_between_fingers(self) -> tuple[float, np.ndarray, np.ndarray] | None:
        """(width the fingers stop at, block pose in the TCP frame, block size) when the truth's
        block lies between the pads now (across the closing axis: within the opening the fingers
        started closing from; along the other two: the pads overlap its faces), else None."""
        truth = self._truth
        if truth is None or self.t - self._truth_t > self.settings.truth_timeout_s:
            return None
        T_tcp = tcp_pose(self.q)
        inv = np.linalg.inv(T_tcp)
        best = None
        nominal, margin = np.full(3, self.settings.block_size_m), self.settings.hold_margin_m
        for hand in truth.hands:
            if not hand.holding or hand.object_pose is None:
                continue
            size = nominal if hand.object_size is None else np.asarray(hand.object_size, dtype=float)
            T_obj = np.eye(4)
            T_obj[:3, :3] = quat_matrix(hand.object_pose[3:])
            T_obj[:3, 3] = hand.object_pose[:3]
            local = inv @ T_obj
            p, ext = local[:3, 3], _extent(local[:3, :3], size)
            inside = (abs(p[0]) <= 0.5 * ext[0] + margin and abs(p[2]) <= 0.5 * ext[2] + margin
                      and abs(p[1]) <= 0.5 * (self._close_from - ext[1]) + margin and ext[1] < self._close_from)
            if inside and (best is None or np.linalg.norm(p) < np.linalg.norm(best[1][:3, 3])):
                best = (float(min(ext[1], GRIPPER_WIDTH_MAX)), local, size)
        return best

    def _release(self) -> None:
        T = tcp_pose(self.q) @ self._attached
        half = 0.5 * _extent(T[:3, :3], self._attached_size)[2]
        self.object_position = np.array([T[0, 3], T[1, 3], TABLE_TOP + half])
        self._attached = self._attached_size = None

    # -- output ---------------------------------------------------------------------------------

    @property
    def attached(self) -> bool:
        """The block is in the gripper (``object_position`` follows the TCP)."""
        return self._attached is not None

    @property
    def gripper_moving(self) -> bool:
        return abs(self._grip_target - self.width) > 1e-9

    def state(self, stamp_ns: int, cell: str = "cell0") -> RobotState:
        return RobotState(
            stamp_ns=stamp_ns, cell=cell, q=tuple(float(v) for v in self.q), dq=tuple(float(v) for v in self.dq),
            gripper_width=float(np.clip(self.width, GRIPPER_WIDTH_MIN, GRIPPER_WIDTH_MAX)),
            gripper_moving=self.gripper_moving, gripper_holding=self.holding, mode=self.mode,
            trajectory_id=self._traj_id, trajectory_progress=float(np.clip(self._progress, 0.0, 1.0)),
            speed_scale=float(np.clip(self._warp.scale, 0.0, 1.0)) if self._warp is not None else 1.0,
            last_command_id=self.last_command_id, rejected_command_id=self.rejected_command_id,
            rejected_reason=self.rejected_reason, error=self.notice,
            object_position=None if self.object_position is None else tuple(float(v) for v in self.object_position),
            object_attached=self._attached is not None,
        )
