"""The Franka driver's pure core: RobotCommands in, franky actions out, RobotState from the robot.

No franky, no bus, no threads. Each tick the shell reads the robot into an :class:`Observation`
(:meth:`FrankaCore.observe`), hands over the commands that arrived (:meth:`command`), asks what
to do now (:meth:`step`) and carries out the returned actions on franky (``link.py``); what the
robot reports back (an aborted motion with Franka's reason, a gripper result, a lost
connection) comes in through :meth:`robot_failed`, :meth:`gripper_result` and :meth:`lost`.
Time is the robot's own clock (``Observation.t``): the plan is followed in the arm's time.

The arm
  A trajectory is checked by :func:`handover.shared.motion.check_trajectory` -- the check
  robot_sim makes, one source of truth -- against the chosen model's limits (Panda or FR3,
  :data:`handover.shared.panda.ROBOT_LIMITS`) within franky's own caps, at the dynamics factor:
  a plan faster than the arm may go is refused, never run late. An accepted one is streamed
  through franky's joint *velocity* interface: every tick the command is
  ``dq_plan(t + lead) + gain * (q_plan(t) - q)``, held ``hold_s`` (then franky brings the arm to
  rest by itself, so a driver that stalls stops the arm). franky's motion generator is
  jerk-limited, so what reaches the robot is smooth whatever the plan's acceleration does.
  Why not franky's waypoint motions: a waypoint per sample, each with the plan's velocity,
  made ruckig synchronise seven joints to states 10 ms apart; the arm wandered back and forth
  and took 13 s over a 0.4 s plan on franky-sim (measured), since free ruckig has no
  intermediate waypoints. After the plan's end the velocity command runs out, and a
  point-to-point joint motion lands the arm on the last sample; the trajectory is done when the
  arm stands there (``settle_tolerance_rad``, ``still_rad_s``).
The gripper
  Opening is a move (width, speed). Closing is a grasp (width, speed, force): a real hand
  stops on what it closes on, and only a grasp says whether it holds it. It holds when the
  fingers stop no more than ``grasp_epsilon_m`` inside the commanded width or anywhere wider up
  to where they started (the executive closes to the block's width less a margin, so the block
  stops them wider than commanded). ``gripper_holding`` is the gripper's own grasp result.
Near the person
  the plan runs on robot_sim's slowed clock (handover.shared.motion.SpeedWarp, the executive's
  ``TaskerState.speed_limit``): the reference and the feed-forward velocity are the plan's at
  the warped time, the velocity times the scale; ``RobotState.speed_scale`` reports it.
Stops
  ``stop`` decelerates the arm at the dynamics factor; ``estop`` at franky's maximum dynamics,
  stops a moving gripper too (as soon as libfranka lets the stop through: link.py), and latches: every command but a stop with ``reset`` is refused until
  then (robot_sim's semantics, :func:`handover.shared.motion.latch_refusal`). The latch
  survives a lost connection.
Errors
  A motion the robot aborts (a Franka reflex) ends the trajectory as refused, with Franka's
  reason; ``error`` keeps the reason, and franky's automatic error recovery runs before the
  next motion. A lost connection aborts a running trajectory the same way; there is no
  RobotState until the robot is back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from handover.shared.messages import RobotCommand, RobotState, SpeedLimit
from handover.shared.motion import Ack, SpeedWarp, check_trajectory, latch_refusal, sample
from handover.shared.panda import GRIPPER_FORCE_MAX, GRIPPER_SPEED_MAX, GRIPPER_WIDTH_MAX, GRIPPER_WIDTH_MIN, ROBOT_LIMITS, Limits
from handover.shared.settings import FrankaSettings
from handover.shared.topics import EXECUTIVE

VELOCITY_MARGIN = 0.99
"""Velocity commands stay below this fraction of franky's velocity limit."""
WIDTH_EPS = 1e-4
"""A gripper command this close to the current width is a move, not a grasp (m)."""


# -- what the shell reads and what it carries out ---------------------------------------------


@dataclass(frozen=True)
class Observation:
    """The robot this tick, as the shell read it."""

    t: float
    """The robot's clock (s): the plan is followed in the arm's own time."""
    wall: float
    """The shell's monotonic clock (s): the executive's watchdog counts in it."""
    q: np.ndarray
    dq: np.ndarray
    moving: bool
    """A franky motion is running (the robot is in control)."""
    gripper_width: float | None = None
    """None: no gripper connected."""
    gripper_grasped: bool = False
    """The gripper's own grasp result (libfranka's ``is_grasped``)."""
    gripper_busy: bool = False
    """A gripper command is under way."""


@dataclass(frozen=True)
class Velocity:
    """Stream joint velocities ``dq`` (rad/s), held ``hold_s``, then franky brings the arm to rest."""

    dq: np.ndarray
    hold_s: float


@dataclass(frozen=True)
class MoveTo:
    """A point-to-point joint motion to ``q`` (jerk-limited, at the dynamics factor)."""

    q: np.ndarray


@dataclass(frozen=True)
class StopArm:
    """Decelerate the arm to rest; ``estop``: at franky's maximum dynamics."""

    estop: bool


@dataclass(frozen=True)
class Recover:
    """franky's automatic error recovery (after a reflex), before the next motion."""


@dataclass(frozen=True)
class GripperMove:
    width: float
    speed: float


@dataclass(frozen=True)
class GripperGrasp:
    width: float
    speed: float
    force: float
    epsilon_inner: float
    epsilon_outer: float


@dataclass(frozen=True)
class GripperStop:
    """Stop the fingers where they are."""


Action = Velocity | MoveTo | StopArm | Recover | GripperMove | GripperGrasp | GripperStop


@dataclass
class _Run:
    """The trajectory being executed."""

    command_id: str
    trajectory_id: str
    times: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    warp: SpeedWarp
    """The plan's clock: slower than the robot's under the speed limit near the person."""
    phase: str = "track"
    """track: streaming velocities; settle: the last one running out; final: landing on the end."""
    ended_at: float = 0.0
    err_max: float = 0.0
    err_sq: float = 0.0
    err_n: int = 0
    final_sent: int = 0
    clock: float = 0.0
    """Robot time the plan's clock was last advanced to (the first velocity's, at the start)."""

    @property
    def duration(self) -> float:
        return float(self.times[-1] - self.times[0])


@dataclass
class Tracking:
    """How closely the last trajectory followed its plan (the track phase, every tick)."""

    trajectory_id: str = ""
    max_rad: float | None = None
    rms_rad: float | None = None
    samples: int = 0
    settle_s: float | None = None
    """Robot seconds from the plan's end to the arm standing on its last sample."""


def _empty_counts() -> dict[str, int]:
    return {"accepted": 0, "refused": 0, "trajectories": 0, "completed": 0, "stops": 0, "estops": 0, "grasps": 0,
            "grasps_held": 0, "moves": 0, "robot_errors": 0, "gripper_errors": 0, "watchdog_stops": 0, "executive_gone_stops": 0,
            "connections_lost": 0}


@dataclass
class FrankaCore:
    """The driver's state and decisions (see the module docstring)."""

    settings: FrankaSettings = field(default_factory=FrankaSettings)
    caps: Limits | None = None
    """franky's own caps (what it will command at most); None until connected (the model's)."""

    def __post_init__(self) -> None:
        self.model: Limits = ROBOT_LIMITS[self.settings.model]
        self.obs: Observation | None = None
        self.connected = False
        self.connection = "not connected yet"
        self.retry_error = ""
        self.mode = "idle"
        self._latched = False
        self._run: _Run | None = None
        self._trajectory_id = ""
        self._progress = 0.0
        self.last_command_id = ""
        self.rejected_command_id = ""
        self.rejected_reason = ""
        self.error = ""
        self.need_recover = False
        self.tracking = Tracking()
        self._executive_t: float | None = None
        self._limit: SpeedLimit | None = None
        """The executive's latest speed limit near the person (None: none)."""
        self.counts = _empty_counts()

    # -- limits ---------------------------------------------------------------------------------

    @property
    def limits(self) -> Limits:
        """What a trajectory is checked against: the model's limits within franky's caps, at the
        dynamics factor."""
        f = self.settings.dynamics_factor
        return self.model.scaled(f, self.caps, label=f"{self.settings.model}, dynamics factor {f:g}")

    # -- inputs ---------------------------------------------------------------------------------

    def observe(self, obs: Observation) -> None:
        self.obs = obs

    def executive_alive(self, wall: float, speed_limit: SpeedLimit | None = None) -> None:
        """The executive spoke (its TaskerState arrived): the watchdog starts over, and its speed
        limit near the person holds from now on, the running trajectory's included (robot_sim's
        rule: handover.shared.motion.SpeedWarp)."""
        self._executive_t = wall
        self._limit = speed_limit
        if self._run is not None:
            self._run.warp.limit(speed_limit)

    def executive_gone(self) -> list[Action]:
        """The executive's session ended (its ``alive/tasker`` token was deleted): a running
        trajectory stops now, as the watchdog's does, with its own reason; what the robot must do.
        The same rule as ``RobotSim.executive_gone`` (only once the executive has spoken; the
        watchdog stays for one that hangs with its session up)."""
        if self._executive_t is None or self.mode != "executing" or self._run is None or not self.connected:
            return []
        return self._unsupervised("executive_gone_stops",
                                  f"executive gone: its session ended (alive/{EXECUTIVE} token deleted), trajectory stopped")

    def _unsupervised(self, count: str, reason: str) -> list[Action]:
        """Nobody watches the person any more (the watchdog, a vanished executive): a smooth stop,
        counted under ``count`` and refused with ``reason``; what the robot must do."""
        self.counts[count] += 1
        self.rejected_command_id, self.rejected_reason = self.last_command_id, reason
        return self._begin_stop(estop=False)

    def reconnected(self, caps: Limits | None) -> None:
        """The robot is reachable again (or for the first time); ``caps``: franky's limits."""
        self.connected, self.connection, self.caps, self.retry_error = True, "connected", caps, ""
        self.obs = None
        self.need_recover = True

    def lost(self, reason: str) -> None:
        """The connection to the robot is gone (or could not be made): a running trajectory is
        aborted, with the reason. ``connection`` keeps why it was lost while reconnection
        attempts fail (``retry_error`` says why they do)."""
        if self.connected:
            self.connection, self.retry_error = f"lost: {reason}", ""
            self.counts["connections_lost"] += 1
            self.error = f"connection lost: {reason}"
        elif self.connection.startswith("lost: "):
            self.retry_error = reason
        else:
            self.connection = f"unreachable: {reason}"
        self.connected = False
        self._abort(f"connection to the robot lost: {reason}")
        self.mode = "estopped" if self._latched else "idle"
        self.obs = None

    def robot_failed(self, reason: str) -> None:
        """The robot aborted a motion or refused an action; ``reason`` is Franka's (libfranka's text)."""
        self.counts["robot_errors"] += 1
        self.error = reason
        self.need_recover = True
        self._abort(f"the robot aborted it: {reason}")
        self.mode = "stopping"  # it stops by itself; step() says when it stands

    def gripper_result(self, action: GripperMove | GripperGrasp, ok: bool, reason: str = "") -> None:
        """How a gripper command ended: a grasp that holds nothing is no error, a failed move or an
        exception is (``reason``: libfranka's)."""
        if isinstance(action, GripperGrasp):
            if ok:
                self.counts["grasps_held"] += 1
            if not reason:
                return
        elif ok:
            return
        self.counts["gripper_errors"] += 1
        self.error = f"gripper: {reason or f'move to {action.width:.4f} m did not complete'}"

    def command(self, cmd: RobotCommand) -> tuple[Ack, list[Action]]:
        """Apply one command now: the acknowledgement and what the robot must do at once.
        A refused command changes nothing but the rejection fields."""
        reason = self._refusal(cmd)
        if reason is not None:
            self.rejected_command_id, self.rejected_reason = cmd.command_id, reason
            self.counts["refused"] += 1
            return Ack(False, reason), []
        self.counts["accepted"] += 1
        self.last_command_id = cmd.command_id
        if cmd.kind == "stop":
            if cmd.reset:
                self._latched = False
                if self.mode == "estopped":
                    self.mode = "idle"
                return Ack(True), []
            return Ack(True), self._begin_stop(cmd.estop)
        if cmd.kind == "trajectory":
            traj = cmd.trajectory
            self.counts["trajectories"] += 1
            self._run = _Run(cmd.command_id, traj.trajectory_id, np.asarray(traj.times, dtype=float),
                             np.asarray(traj.positions, dtype=float), np.asarray(traj.velocities, dtype=float),
                             warp=SpeedWarp.of(traj, self._limit), clock=self.obs.t)
            self._trajectory_id, self._progress = traj.trajectory_id, 0.0
            self.mode = "executing"
            actions: list[Action] = [Recover()] if self.need_recover else []
            self.need_recover = False
            return Ack(True), actions
        return Ack(True), [self._gripper_action(cmd)]

    def _refusal(self, cmd: RobotCommand) -> str | None:
        latch = latch_refusal(cmd, self._latched)
        if latch is not None or cmd.kind == "stop":
            return latch
        if not self.connected:
            return f"not connected to the robot at {self.settings.host} ({self.connection})"
        if self.obs is None:
            return "no state from the robot yet"
        if cmd.kind == "trajectory":
            if self.mode in ("executing", "stopping"):
                return f"busy ({self.mode} {self._trajectory_id or 'a stop'}): stop first"
            s = self.settings
            return check_trajectory(cmd.trajectory, self.obs.q, self.obs.dq, s.start_tolerance_rad, s.limit_slack,
                                    self.limits, still=s.still_rad_s)
        if self.obs.gripper_width is None:
            return "no gripper connected"
        return None

    def _gripper_action(self, cmd: RobotCommand) -> GripperMove | GripperGrasp:
        s, now = self.settings, float(self.obs.gripper_width)
        width = float(np.clip(cmd.gripper_width, GRIPPER_WIDTH_MIN, GRIPPER_WIDTH_MAX))
        speed = float(min(cmd.gripper_speed, GRIPPER_SPEED_MAX))
        if width < now - WIDTH_EPS:
            self.counts["grasps"] += 1
            force = float(min(cmd.gripper_force or s.grasp_force_n, GRIPPER_FORCE_MAX))
            return GripperGrasp(width, speed, force, s.grasp_epsilon_m, max(now - width, 0.0) + WIDTH_EPS)
        self.counts["moves"] += 1
        return GripperMove(width, speed)

    def _begin_stop(self, estop: bool) -> list[Action]:
        self.counts["estops" if estop else "stops"] += 1
        self._run = None
        actions: list[Action] = []
        if estop:
            self._latched = True
            if self.obs is not None and self.obs.gripper_busy:
                actions.append(GripperStop())  # an estop freezes the fingers too; a stop is the arm's
        obs = self.obs
        if obs is not None and (obs.moving or np.abs(obs.dq).max() > self.settings.still_rad_s):
            actions.append(StopArm(estop))
            self.mode = "stopping"
        else:
            self.mode = "estopped" if self._latched else "idle"
        return actions

    def _abort(self, reason: str) -> None:
        if self._run is not None:
            self.rejected_command_id, self.rejected_reason = self._run.command_id, f"{self._run.trajectory_id or 'trajectory'}: {reason}"
            self._run = None

    # -- time -----------------------------------------------------------------------------------

    def step(self) -> list[Action]:
        """What the robot must do this tick (after the observation and the commands)."""
        obs = self.obs
        if obs is None or not self.connected:
            return []
        if self.mode == "stopping":
            if not obs.moving and np.abs(obs.dq).max() <= self.settings.still_rad_s:
                self.mode = "estopped" if self._latched else "idle"
            return []
        if self.mode != "executing" or self._run is None:
            return []
        w = self.settings.watchdog_s
        if w > 0 and self._executive_t is not None and obs.wall - self._executive_t > w:
            # the executive went silent mid-motion
            return self._unsupervised("watchdog_stops",
                                      f"watchdog: no executive state for {obs.wall - self._executive_t:.2f} s, trajectory stopped")
        return self._follow(obs, self._run)

    def _follow(self, obs: Observation, run: _Run) -> list[Action]:
        s = self.settings
        if run.phase == "track":
            tau = run.warp.advance(max(0.0, obs.t - run.clock))
            run.clock = obs.t
            if tau < run.duration:
                t = float(run.times[0]) + tau
                k = run.warp.scale
                p_ref, _ = sample(run.times, run.positions, run.velocities, t)
                _, v_ff = sample(run.times, run.positions, run.velocities, t + s.track_lead_s * k)
                v_ff = v_ff * k
                lag = p_ref - obs.q
                err = float(np.abs(lag).max())
                run.err_max, run.err_sq, run.err_n = max(run.err_max, err), run.err_sq + float(np.mean(lag ** 2)), run.err_n + 1
                self._progress = tau / run.duration
                vlim = VELOCITY_MARGIN * self.limits.v_max
                return [Velocity(np.clip(v_ff + s.track_gain * lag, -vlim, vlim), s.hold_s)]
            run.phase, run.ended_at = "settle", obs.t
            self.tracking = Tracking(run.trajectory_id, run.err_max if run.err_n else None,
                                     math.sqrt(run.err_sq / run.err_n) if run.err_n else None, run.err_n)
        if obs.t - run.ended_at > s.settle_timeout_s:
            gap = float(np.abs(obs.q - run.positions[-1]).max())
            self._abort(f"did not settle: {gap:.4f} rad from its last sample {s.settle_timeout_s:g} s after the plan's end")
            self.counts["robot_errors"] += 1
            return self._begin_stop(estop=False) if obs.moving else self._idle()
        if obs.moving:  # the last velocity command running out, or the landing motion under way
            return []
        gap = float(np.abs(obs.q - run.positions[-1]).max())
        still = float(np.abs(obs.dq).max()) <= s.still_rad_s
        if run.phase == "final" and gap <= s.settle_tolerance_rad and still:
            self.tracking.settle_s = obs.t - run.ended_at
            self.counts["completed"] += 1
            self._progress = 1.0
            self._run = None
            return self._idle()
        if gap > s.settle_tolerance_rad or run.phase == "settle":
            run.phase = "final"
            run.final_sent += 1
            return [MoveTo(run.positions[-1].copy())]
        return []  # there, not yet still

    def _idle(self) -> list[Action]:
        self.mode = "estopped" if self._latched else "idle"
        return []

    # -- output ---------------------------------------------------------------------------------

    @property
    def latched(self) -> bool:
        return self._latched

    def state(self, stamp_ns: int, cell: str = "cell0") -> RobotState | None:
        """The RobotState of this tick; None while there is no robot to describe."""
        obs = self.obs
        if obs is None or not self.connected:
            return None
        width = GRIPPER_WIDTH_MIN if obs.gripper_width is None else float(np.clip(obs.gripper_width, GRIPPER_WIDTH_MIN, GRIPPER_WIDTH_MAX))
        return RobotState(
            stamp_ns=stamp_ns, cell=cell, q=tuple(float(v) for v in obs.q), dq=tuple(float(v) for v in obs.dq),
            gripper_width=width, gripper_moving=bool(obs.gripper_busy), gripper_holding=bool(obs.gripper_grasped),
            mode=self.mode, trajectory_id=self._trajectory_id, trajectory_progress=float(np.clip(self._progress, 0.0, 1.0)),
            last_command_id=self.last_command_id, rejected_command_id=self.rejected_command_id,
            rejected_reason=self.rejected_reason, error=self.error,
            speed_scale=float(np.clip(self._run.warp.scale, 0.0, 1.0)) if self._run is not None else 1.0,
        )
