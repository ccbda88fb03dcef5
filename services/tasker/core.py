"""The tasker's pure core: ``Executive.tick(observation, now) -> commands``.

No Zenoh, no clock, no threads. The shell hands each tick an :class:`Observation` (the latest
message of each input, each with the time the shell received it, plus the plan replies and
control messages that came since the last tick) and the time now on its monotonic clock, and
sends what comes back: RobotCommand, PlanRequest (the shell queries the planner on a worker
thread and feeds the reply back as an observation), TaskerState (every tick) and TrialRecord
(when a trial ends). The same core runs in the tests with scripted observations.

One tick:

1. controls (start, pause, resume, stop, estop, reset, set_method) and plan replies;
2. perception (handover.services.tasker.perception): per hand, whether a fresh estimate sees
   it, how far it moved, the vote over its last estimates and the hidden-hand hold; then the
   hand the predicates are about and its block pose (the classifier's measured block when it
   is sure of it and the gripper is not yet at the hand, else the nominal place); the entropy
   gate (an unsure classification holds no block to take) and the advice for the person;
3. memory upkeep: feasible goals for a block that has since moved more than
   ``goal_tolerance_m`` are dropped; a goal whose block moved, whose trajectory was stopped or
   refused, or whose start the robot has left, is marked invalid;
4. the logical state, computed once: the paper's predicates (see :meth:`Executive.predicates`);
5. the trial's bookkeeping (start, contacts, timeout, the person leaving);
6. the RLDS rule (handover.services.tasker.rlds) picks the operator; its policy runs;
7. the trace (tick, time, operator, logical state) and a TaskerState record it.

The executive stops the robot and holds while paused, stopped, estopped or without a robot
state: those show as the operator names ``paused``, ``stopped``, ``estopped``, ``no robot``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from handover.services.tasker import scene
from handover.services.tasker.operators import MEMORY, OPERATORS, PREDICATES
from handover.services.tasker.perception import Perception, Seen
from handover.services.tasker.rlds import Executor, Status
from handover.services.tasker.trial import Trial
from handover.shared.approach_region import in_region, keep_out
from handover.shared.geometry import matrix_pose, pose_matrix
from handover.shared.messages import (
    BodyFrame,
    CameraInfo,
    CandidateOutcome,
    Control,
    GraspEstimate,
    Message,
    PlanRequest,
    PlanResult,
    RobotCommand,
    RobotState,
    SpeedLimit,
    TaskerState,
    Trajectory,
    Truth,
)
from handover.shared.panda import (
    A_MAX,
    GRIPPER_WIDTH_MAX,
    J_MAX,
    Q_HOME,
    V_MAX,
    gripper_min_distance,
    tcp_jacobian,
    tcp_pose,
    within_limits,
)
from handover.shared.settings import TaskerSettings
from handover.shared.taxonomy import extent_along

TOWARD_PERSON = ("follow", "approach")
"""Motion purposes that bring the gripper to the person's hand: never run on stale perception."""
GATE_ADVICE = "hold the block still, in one of the shown grasps"
"""What the person is asked while the entropy gate holds the robot back."""
FEASIBLE = ("ok", "plan_failed", "not_tried")
"""Candidate outcomes that are feasible goals (IK, collision-free, camera sees the block)."""
ACK_TIMEOUT_S = 1.0
"""A command the robot has not acknowledged after this long is considered lost."""
STOP_RESEND_S = 0.5
"""Least time between two stop commands while the robot keeps moving."""
CONTACT_RANGE_M = 0.3
"""Hands farther than this from the TCP are not checked for contact."""
TRUTH_TIMEOUT_S = 0.5
"""Truth older than this is not used for contacts."""


@dataclass
class PlanReply:
    """The planner's answer to one request: a result, or the error the query ended with."""

    request_id: str
    result: PlanResult | None = None
    error: str = ""


@dataclass
class Observation:
    estimates: dict[str, Seen] = field(default_factory=dict)
    """The latest GraspEstimate per side."""
    body: Seen | None = None
    camera: CameraInfo | None = None
    robot: Seen | None = None
    truth: Seen | None = None
    plan_replies: list[PlanReply] = field(default_factory=list)
    controls: list[Control] = field(default_factory=list)


@dataclass
class Goal:
    """The adopted grasp: a planned path to its standoff and the approach to the grasp."""

    candidate: CandidateOutcome
    trajectory: Trajectory
    approach: Trajectory
    object_position: np.ndarray
    T_standoff: np.ndarray
    T_grasp: np.ndarray
    method: str
    reached: bool = False
    grasped: bool = False
    retreated: bool = False
    spoiled: str = ""
    """Why the goal can no longer be followed ("" while it can)."""
    planned_approach: Trajectory | None = None
    """The approach as planned (``approach`` may be a re-targeted copy of it)."""
    planned_object: np.ndarray | None = None
    """Where the block was when the approach was planned."""
    planned_hand: np.ndarray | None = None
    """Where the holding hand's palm was when the goal was adopted (None: not observed)."""
    hand_ref: np.ndarray | None = None
    """The palm position the approach now aims for (``planned_hand`` until re-targeted)."""
    v_max: np.ndarray = field(default_factory=lambda: V_MAX)
    a_max: np.ndarray = field(default_factory=lambda: A_MAX)
    """The joint limits the plan was timed to (``PlanResult.timing_limits``; the Panda's when the
    reply says none): a re-aimed approach keeps to them, so the arm's driver still takes it."""

    def __post_init__(self) -> None:
        self.planned_approach = self.approach
        self.planned_object = self.object_position.copy()

    @property
    def retreat(self) -> Trajectory:
        """The approach backwards: grasp -> standoff along the checked straight line."""
        a = self.approach
        t = np.asarray(a.times)
        return Trajectory(trajectory_id=f"retreat-{a.trajectory_id}", times=(t[-1] - t)[::-1].copy(),
                          positions=np.asarray(a.positions)[::-1].copy(), velocities=-np.asarray(a.velocities)[::-1].copy())


@dataclass
class GoalSet:
    """A grasp plan reply: the feasible goals (and a path to one, when the planner found it)."""

    result: PlanResult
    object_position: np.ndarray
    method: str
    tries: int
    used: bool = False


@dataclass
class Motion:
    command_id: str
    trajectory_id: str
    purpose: str
    sent_at: float
    acked: bool = False


@dataclass
class Pending:
    request_id: str
    purpose: str
    sent_at: float
    budget: float
    object_position: np.ndarray | None = None
    """Where the block was when the request was made (grasp requests)."""


@dataclass
class GripCommand:
    command_id: str
    width: float
    sent_at: float
    acked: bool = False


@dataclass(frozen=True)
class TraceEntry:
    tick: int
    time: float
    operator: str
    state: dict[str, bool]


HAND_MOVED = "the hand moved"
"""The watch's reason for a palm beyond ``watch_tolerance_m`` (the one that holds first)."""
LIMIT_MARGIN = 0.9
"""A re-aimed or resumed approach keeps to 90 % of the limits its plan was timed to."""


def rest_to_rest(path: np.ndarray, v_max: np.ndarray, a_max: np.ndarray, trajectory_id: str, dt: float = 0.01,
                 j_max: np.ndarray = J_MAX) -> Trajectory:
    """A waypoint path (N, 7) timed through straight joint segments, each rest to rest with a
    quintic (zero velocity and acceleration at both ends: a Franka refuses a jump in
    acceleration) as short as 90 % of ``v_max``, ``a_max`` and ``j_max`` allow on the joint that
    limits it, sampled every ``dt`` plus each segment's end: the planner's timing of straight
    segments (services/planner/timing.py) without its solver. The quintic's peaks, per unit of
    the move: velocity 1.875 / T, acceleration 5.774 / T^2, jerk 60 / T^3."""
    P = np.asarray(path, dtype=float)
    m = LIMIT_MARGIN
    v, a, j = (np.asarray(x, dtype=float) for x in (v_max, a_max, j_max))
    times, pos, vel = [np.zeros(1)], [P[:1]], [np.zeros((1, 7))]
    t0 = 0.0
    for q0, q1 in zip(P[:-1], P[1:]):
        d = q1 - q0
        L = np.abs(d)
        if L.max() < 1e-9:
            continue
        T = float(max(dt, np.max(1.875 * L / (m * v)), np.max(np.sqrt(5.774 * L / (m * a))), np.max(np.cbrt(60.0 * L / (m * j)))))
        t = np.append(np.arange(dt, T, dt), T)
        if len(t) > 1 and t[-1] - t[-2] < 1e-6:
            t = np.delete(t, -2)
        u = t / T
        s = u ** 3 * (10 - 15 * u + 6 * u ** 2)
        ds = 30 * u ** 2 * (1 - u) ** 2 / T
        times.append(t0 + t)
        pos.append(q0 + s[:, None] * d)
        vel.append(ds[:, None] * d)
        t0 += T
    if len(times) == 1:  # nothing to move: at rest where it is, two samples
        times.append(np.array([dt]))
        pos.append(P[:1])
        vel.append(np.zeros((1, 7)))
    return Trajectory(trajectory_id=trajectory_id, times=np.concatenate(times), positions=np.concatenate(pos),
                      velocities=np.concatenate(vel))


class Executive:
    """The reactive handover executive (see the module docstring)."""

    def __init__(self, settings: TaskerSettings | None = None, cell: str = "cell0", method: str = "ours",
                 scenario: str = "", run_id: str = ""):
        self.s = settings or TaskerSettings()
        self.cell = cell
        self.run_id = run_id
        """Part of every trial id (``trial-<run_id>-<n>``; ``trial-<n>`` when empty): the shell
        gives each process its own, so a restarted tasker's trial 1 is not the last one's and
        the panel, which keeps records by id, loses neither."""
        self.method = method
        self.scenario = scenario
        self.executor = Executor(OPERATORS, PREDICATES, MEMORY)
        self.memory: dict[str, bool] = {k: False for k in MEMORY}
        self.running = self.s.autostart
        self.paused = False
        self.estopped = False
        self.tick_count = 0
        self.trace: deque[TraceEntry] = deque(maxlen=self.s.trace_length)
        self.records: list = []
        self.counts = {"plan_requests": 0, "plan_errors": 0, "late_replies": 0, "lost_replies": 0, "commands": 0,
                       "trials": 0, "bad_estimates": 0}
        self._ids = 0
        self.now = 0.0
        self.note = ""
        self._out: list[Message] = []
        self.perception = Perception(self.s)
        self.last_presented = -math.inf
        """Last time a holding hand was stable over the table (for Wait's way home)."""
        self.last_holding_hand = -math.inf
        # memory objects behind the memory predicates
        self.goal: Goal | None = None
        self.retreat: Trajectory | None = None
        """The approach backwards of the last goal given up at or past its standoff (a failed
        grasp): Avoid human backs out along it before it plans home."""
        self.goals: GoalSet | None = None
        self.motion: Motion | None = None
        self.gripper: GripCommand | None = None
        self.pending: Pending | None = None
        self.replies: dict[str, PlanReply] = {}
        self.reply_object: dict[str, np.ndarray | None] = {}
        self.joint_plans: dict[str, Trajectory] = {}
        self.joint_people: dict[str, bool] = {}
        self.drop_q: np.ndarray | None = None
        self.plan_failed_at = -math.inf
        self._joint_failed_at: dict[str, float] = {}
        self._stop_sent_at = -math.inf
        self.grasp_stage = "open"
        self.trial: Trial | None = None
        self._trials = 0
        # the tick's view
        self.obs = Observation()
        self.robot: RobotState | None = None
        self.q: np.ndarray | None = None
        self.T_tcp: np.ndarray | None = None
        self.estimate: GraspEstimate | None = None
        self.T_object: np.ndarray | None = None
        self.object_size: tuple | None = None
        """The block's measured extents along T_object's axes (None: the nominal block)."""
        self.hand_points: tuple | None = None
        """The fingers seen around the measured block (panda_link0; None: not measured): grasp
        plans get them as obstacles (handover.services.tasker.scene)."""
        self.uncertain = False
        """The target hand holds a block but its classification fails the entropy gate."""
        self.close_target: float | None = None
        """The width (m) the fingers were last sent to close to (None: not closing)."""
        self.held_since: float | None = None
        """When the watched approach began to hold still for a palm that moved (None: not holding)."""
        self.advice = ""
        """What the person could do (TaskerState.advice): from the gate, or the planner's advice."""
        self.plan_advice = ""
        self.state: dict[str, bool] = {}

    # == the tick ================================================================================

    def tick(self, obs: Observation, now: float) -> list[Message]:
        """One executive step at time ``now`` (seconds, the shell's monotonic clock)."""
        self.obs, self.now, self._out, self.note = obs, now, [], ""
        self.tick_count += 1
        for c in obs.controls:
            self._control(c)
        self._replies(obs.plan_replies)
        self._perceive()
        self._upkeep()
        self.state = self.predicates()
        self._trial_upkeep()
        name = self._select_and_run()
        self.trace.append(TraceEntry(self.tick_count, now, name, dict(self.state)))
        self._out.append(TaskerState(
            stamp_ns=self._stamp(), cell=self.cell, tick=self.tick_count, operator=name, logical_state=dict(self.state),
            method=self.method, paused=self.paused, trial_id=self.trial.trial_id if self.trial else "",
            goal=self.goal.candidate if self.goal is not None else None, estopped=self.estopped, running=self.running,
            note=self.note[:200], advice=(self.advice or "")[:200], speed_limit=self.speed_limit()))
        return self._out

    def _select_and_run(self) -> str:
        if self.estopped:
            return "estopped"
        if not self.running:
            return "stopped"
        if not self.state["robot_ok"]:
            self.note = "no robot state"
            return "no robot"
        if self.paused:
            self.halt()
            return "paused"
        choice = self.executor.choose(self.state)
        if choice.interrupted:
            self.note = f"{choice.interrupted} interrupted"
        self.executor.run(choice, self, self.memory)
        return choice.operator.name if choice.operator else "none"

    # == inputs ==================================================================================

    def _control(self, c: Control) -> None:
        a = c.action
        if a == "start":
            self.running = True
        elif a == "pause":
            self.paused = True
            self.halt(force=True)
        elif a == "resume":
            self.paused = False
        elif a == "stop":
            self.halt(force=True)
            self._abort_all("stopped by the operator")
            self.running = False
        elif a == "estop":
            self._send(RobotCommand(stamp_ns=self._stamp(), cell=self.cell, command_id=self._id("estop"), kind="stop",
                                    estop=True))
            self._abort_all("emergency stop")
            self.estopped = True
        elif a == "reset":
            if self.estopped:
                self._send(RobotCommand(stamp_ns=self._stamp(), cell=self.cell, command_id=self._id("reset"),
                                        kind="stop", reset=True))
            self.estopped = False
            self.paused = False
            self._abort_all("reset")
            robot = self.obs.robot.msg if self.obs.robot is not None else None
            self.memory["has_obj"] = bool(robot is not None and robot.gripper_holding)
        elif a == "set_method" and c.method is not None and c.method != self.method:
            self.method = c.method
            if not self.memory["has_obj"]:
                self.discard_goal(f"method changed to {c.method}")
                self.discard_goals(f"method changed to {c.method}")

    def _abort_all(self, why: str) -> None:
        if self.trial is not None:
            self.finish("aborted")
        self.discard_goal(why)
        self.retreat = None
        self.discard_goals(why)
        self.pending = None
        self.replies.clear()
        self.joint_plans.clear()
        self.motion = None
        self.gripper = None
        self.executor.reset()

    def _replies(self, replies: list[PlanReply]) -> None:
        for r in replies:
            if self.pending is not None and r.request_id == self.pending.request_id:
                self.replies[self.pending.purpose] = r
                self.reply_object[self.pending.purpose] = self.pending.object_position
                self.pending = None
                if r.result is None:
                    self.counts["plan_errors"] += 1
            else:
                self.counts["late_replies"] += 1
        p = self.pending
        if p is not None and self.now - p.sent_at > p.budget + self.s.plan_reply_slack_s:
            self.replies[p.purpose] = PlanReply(p.request_id, None, "the planner did not answer")
            self.counts["lost_replies"] += 1
            self.pending = None

    def _perceive(self) -> None:
        obs, s = self.obs, self.s
        r = obs.robot
        if r is not None and self.now - r.at <= s.robot_timeout_s:
            self.robot = r.msg
            self.q = np.asarray(r.msg.q, dtype=float)
            self.T_tcp = tcp_pose(self.q)
        else:
            self.robot, self.q, self.T_tcp = (r.msg if r is not None else None), None, None
        p = self.perception
        p.update(obs.estimates, obs.body, self.now)
        self.estimate = p.estimate()
        has = self.estimate is not None and p.holding()
        # the entropy gate: only ``ours`` acts on the class (the baselines do not classify). With
        # the gripper at the hand on an adopted goal, the robot's own fingers are in the crop and
        # unsettle the reading: the readings from before they came close decided, and the watched
        # approach stops on the hand's motion and on stale perception instead
        at_hand = self._gripper_at_hand()
        self.uncertain = has and self.method == "ours" and p.uncertain() and not (self.goal is not None and at_hand)
        block = p.object_block(self.method, measured=not at_hand) if has and not self.uncertain else None
        self.T_object, self.object_size, self.hand_points = (block if block is not None else (None, None, None))
        if has:
            self.last_holding_hand = self.now
        if self.uncertain:
            self.advice = GATE_ADVICE
        elif self.T_object is not None:
            self.advice = self.plan_advice
        else:
            self.advice = ""

    def _gripper_at_hand(self) -> bool:
        """The TCP within ``too_close_m`` of the target palm: the gripper is in the hand's crop,
        and a block fitted to that crop may be fitted to the gripper's fingers; the block is
        then placed as the goal placed it (see :meth:`block_between`) or at its nominal place."""
        pos = self.perception.position()
        return self.T_tcp is not None and pos is not None and float(np.linalg.norm(self.T_tcp[:3, 3] - pos)) < self.s.too_close_m

    @property
    def target(self) -> str | None:
        """The hand the predicates are about (see handover.services.tasker.perception)."""
        return self.perception.target

    def hand_hidden(self) -> bool:
        """The hand the predicates are about is hidden from the camera."""
        return self.perception.hidden()

    # == memory upkeep and predicates ============================================================

    def _moved(self, reference: np.ndarray) -> float:
        if self.T_object is None:
            return math.inf
        return float(np.linalg.norm(self.T_object[:3, 3] - reference))

    def _upkeep(self) -> None:
        tol = self.s.goal_tolerance_m
        if self.goals is not None and self.T_object is not None and self._moved(self.goals.object_position) > tol:
            self.discard_goals("the block moved")
        g = self.goal
        if g is not None and not g.spoiled and not g.grasped:
            if self.T_object is not None and self._moved(g.object_position) > tol:
                g.spoiled = "the block moved"
            elif self.robot is not None and self.motion is not None and self.motion.purpose == "follow" and \
                    self.motion.trajectory_id == g.trajectory.trajectory_id and self._motion_stopped_short():
                g.spoiled = "its trajectory was stopped"
            elif self.q is not None and not g.reached and (self.motion is None or self.motion.trajectory_id != g.trajectory.trajectory_id) \
                    and not self.at_start(g.trajectory):
                g.spoiled = "the robot left its start"
            elif g.reached and self.T_tcp is not None and not self.in_approach_region(g):
                g.spoiled = "reached the standoff but not inside the approach region"
        if self.memory["has_obj"] and self.robot is not None and not self.robot.gripper_holding \
                and not self.closed_empty() and not self.robot.gripper_moving \
                and self.executor.current is not None and self.executor.current.name not in ("drop object", "open gripper"):
            self.memory["has_obj"] = False  # the block left the gripper before the drop
            if self.trial is not None:
                self.finish("object_drop")
            # and the grasp it was taken with is over: kept, it stays "reached" (Follow plan is done
            # at once, every tick) and the next block is never planned for (tests/test_faults.py:
            # a robot_sim killed while carrying the block came back to an executive that sent it nothing)
            self.discard_goal("the block left the gripper")
            self.discard_goals("the block left the gripper")

    def _motion_stopped_short(self) -> bool:
        r, m = self.robot, self.motion
        return m.acked and r.trajectory_id == m.trajectory_id and r.mode != "executing" and r.trajectory_progress < 1.0 - 1e-6

    def predicates(self) -> dict[str, bool]:
        """The logical state of this tick (the paper's predicates, plus robot_ok)."""
        s, hands = self.s, self.perception
        stable = hands.stable()
        over = hands.over_table(hands.position())
        close = False
        if self.T_tcp is not None:
            p = self.T_tcp[:3, 3]
            close = any(np.linalg.norm(h - p) < s.too_close_m for h in hands.hands(self.obs.camera))
        g = self.goal
        valid = (g is not None and not g.spoiled and g.trajectory is not None and self._moved(g.object_position) <= s.goal_tolerance_m)
        region = g is not None and self.T_tcp is not None and self.in_approach_region(g)
        return {
            "stable": bool(stable),
            "hand_over_table": bool(over),
            "hand_has_obj": bool(self.T_object is not None),
            "too_close_to_hand": bool(close),
            "in_approach_region": bool(region),
            "has_goal": bool(self.memory["has_goal"] and g is not None),
            "is_goal_valid": bool(valid),
            "has_feasible_goals": bool(self.memory["has_feasible_goals"] and self.goals is not None),
            "has_obj": bool(self.memory["has_obj"]),
            "gripper_fully_closed": self.closed_empty(),
            "at_drop_position": bool(self.q is not None and self.drop_q is not None
                                     and np.abs(self.q - self.drop_q).max() <= s.joint_tolerance_rad),
            "robot_ok": self.robot is not None and self.q is not None,
        }

    def in_approach_region(self, g: Goal) -> bool:
        """The TCP inside the approach cone: apex at the grasp, axis back through the standoff,
        ``approach_cone_deg`` half angle (plus ``approach_slack_m``), gripper pointing within
        ``approach_angle_deg`` of the approach.

        Why it reaches past the standoff (``approach_reach_m``, 30 cm against the planner's 10 cm
        standoff): the standoff itself lies within 20 cm of the hand, so a cone that ended there
        would have the last centimetres of every path to it count as "too close to the hand
        outside the approach region" and Avoid human would fire on every approach. Lined up on
        the approach (inside this longer cone) the robot is approaching, not colliding; a hand
        that moves at the robot moves the block, which invalidates the goal, and then the
        robot is no longer in any approach region. The rule lives in
        handover.shared.approach_region; every grasp request carries it (``keep_out``), and the
        planner returns no path to the standoff that breaks it."""
        s = self.s
        return in_region(self.T_tcp[:3, 3], self.T_tcp[:3, 2], g.T_standoff[:3, 3], g.T_grasp[:3, 3],
                         s.approach_cone_deg, s.approach_reach_m, s.approach_slack_m, s.approach_angle_deg)

    # == trials ==================================================================================

    def _trial_upkeep(self) -> None:
        s = self.s
        if self.trial is None:
            if self.running and not self.estopped and (self.state["hand_has_obj"] or self.uncertain):
                self._trials += 1
                self.counts["trials"] += 1
                self.trial = Trial(f"trial-{self.run_id}-{self._trials}" if self.run_id else f"trial-{self._trials}",
                                   self.method, self.now)
                self.trial.note(self.now, f"{self.target} hand holding, {self.estimate.label}")
            return
        t = self.trial
        t.ticks += 1
        if self.state["stable"] and self.state["hand_over_table"] and self.state["hand_has_obj"]:
            self.last_presented = self.now
        self._contacts(t)
        if self.now - t.started > s.trial_timeout_s:
            self.finish("timeout")
        elif not self.memory["has_obj"] and self.now - self.last_holding_hand > s.hand_gone_s:
            self.finish("aborted")

    def _contacts(self, t: Trial) -> None:
        """Gripper-hand contact from the truth: the gripper's collision model (hand and fingers at
        the measured width) touching a ``contact_radius_m`` sphere at the true palm centre. The
        truth has no hand shape, so this is a lower bound: only touches near the palm count."""
        tr = self.obs.truth
        if tr is None or self.now - tr.at > TRUTH_TIMEOUT_S or self.T_tcp is None or self.robot is None:
            return
        truth: Truth = tr.msg
        touching = False
        p = self.T_tcp[:3, 3]
        for hand in truth.hands:
            c = np.asarray(hand.hand_position, dtype=float)
            if np.linalg.norm(c - p) > CONTACT_RANGE_M:
                continue
            width = float(min(max(self.robot.gripper_width, 0.0), GRIPPER_WIDTH_MAX))
            if gripper_min_distance(self.T_tcp, width, [], [(c, self.s.contact_radius_m)]) <= 0.0:
                touching = True
        t.contact(self.now, touching)

    def trial_event(self, what: str) -> None:
        t = self.trial
        if t is None:
            return
        if what == "follow_started":
            t.follow_started(self.now)
        elif what == "follow_reached":
            t.follow_reached(self.now)
        elif what == "grasp_started":
            t.grasp_started(self.now)
        elif what == "grasp_held":
            t.grasp_held(self.now)
        elif what == "backoff":
            t.backoffs += 1
            t.note(self.now, "back-off")
        elif what == "plan_requested":
            t.plan_requests += 1

    def finish(self, outcome: str) -> None:
        """End the trial with ``outcome`` and emit its TrialRecord."""
        t = self.trial
        if t is None:
            return
        method = self.goal.method if self.goal is not None else self.method
        obj = self.robot.object_position if self.robot is not None and t.grasp_successes else None
        rec = t.record(self.now, outcome, self._stamp(), self.cell, method, self.scenario, obj)
        self.records.append(rec)
        self._out.append(rec)
        self.trial = None

    # == actions for the policies ================================================================

    def _stamp(self) -> int:
        return max(0, int(self.now * 1e9))

    def _id(self, prefix: str) -> str:
        self._ids += 1
        return f"{prefix}-{self._ids}"

    def _send(self, cmd: RobotCommand) -> None:
        self.counts["commands"] += 1
        g = self.goal
        if g is not None and not g.reached and not g.spoiled and self.motion is not None \
                and self.motion.trajectory_id == g.trajectory.trajectory_id and cmd.kind != "gripper":
            g.spoiled = "interrupted"
        self._out.append(cmd)

    def still(self) -> bool:
        r = self.robot
        return r is not None and r.mode == "idle" and max(abs(v) for v in r.dq) < self.s.still_rad_s

    def halt(self, keep: tuple[str, ...] = (), force: bool = False) -> bool:
        """Stop the arm unless the motion under way is one of ``keep``; True once it is still."""
        r = self.robot
        if r is None:
            return False
        if self.motion is not None and self.motion.purpose in keep and self.motion_active(self.motion.purpose):
            return True
        moving = r.mode in ("executing",) or (r.mode != "stopping" and max(abs(v) for v in r.dq) >= self.s.still_rad_s)
        if (moving or force) and (force or self.now - self._stop_sent_at >= STOP_RESEND_S):
            self._send(RobotCommand(stamp_ns=self._stamp(), cell=self.cell, command_id=self._id("stop"), kind="stop"))
            self._stop_sent_at = self.now
            self.motion = None
            return False
        return self.still()

    def motion_active(self, purpose: str) -> bool:
        """A trajectory for ``purpose`` was sent and the robot has not finished or refused it."""
        m, r = self.motion, self.robot
        if m is None or m.purpose != purpose or r is None:
            return False
        if r.rejected_command_id == m.command_id:
            return False
        if not m.acked:
            return self.now - m.sent_at <= ACK_TIMEOUT_S
        return r.trajectory_id == m.trajectory_id and r.mode == "executing"

    def at_start(self, traj: Trajectory | None) -> bool:
        if traj is None or self.q is None or not len(traj.times):
            return False
        return float(np.abs(np.asarray(traj.positions[0]) - self.q).max()) <= self.s.start_tolerance_rad

    def at_home(self) -> bool:
        return self.q is not None and float(np.abs(self.q - Q_HOME).max()) <= self.s.joint_tolerance_rad

    def near_last_hand(self) -> bool:
        """The TCP within ``too_close_m`` of where a hand was last seen."""
        if self.T_tcp is None:
            return False
        p = self.T_tcp[:3, 3]
        return any(tr.position is not None and np.linalg.norm(tr.position - p) < self.s.too_close_m
                   for tr in self.perception.tracks.values())

    def speed_limit(self) -> SpeedLimit | None:
        """How fast the gripper may move near the person now (TaskerState.speed_limit; None: no
        limit, or no hand seen): the hands perception vouches for, the nearest to the TCP first
        (a SpeedLimit holds eight), and the ramp of ``speed_*``. The robot backends read the cap
        along the plan ahead (handover.shared.motion.SpeedWarp), so they slow before the gripper
        comes near. Why hands: they are what the gripper comes for, and the nearest part of the
        person to it; a blind executive stops every motion toward the person anyway."""
        s = self.s
        if not s.speed_limit:
            return None
        hands = [p for p in self.perception.hands(self.obs.camera) if np.isfinite(p).all()]
        if not hands:
            return None
        if self.T_tcp is not None:
            hands.sort(key=lambda p: float(np.linalg.norm(p - self.T_tcp[:3, 3])))
        # settings are each valid alone; a ramp they leave backwards becomes a step at speed_near_m
        far_m, far_v = max(s.speed_far_m, s.speed_near_m + 1e-3), max(s.speed_far_m_s, s.speed_near_m_s)
        return SpeedLimit(points=[tuple(float(v) for v in p) for p in hands[:8]], near_m=s.speed_near_m, far_m=far_m,
                          near_speed_m_s=s.speed_near_m_s, far_speed_m_s=far_v)

    def perception_fresh(self) -> bool:
        """Some estimate arrived recently (the classifier is alive, even if it sees no hand)."""
        return any(self.now - seen.at <= self.s.perception_timeout_s for seen in self.obs.estimates.values())

    def blind(self) -> bool:
        """No estimate arrived within ``perception_timeout_s``: the robot does not know where the
        person's hands are, and nothing moves toward them."""
        return not self.perception_fresh()

    def watch(self, g: Goal) -> str:
        """Why the watched final approach must stop now; "" while it may go on: perception
        fresh, the classification certain, the hand still holding a block, and the block within
        ``watch_tolerance_m`` of where the approach was (re-)targeted."""
        if self.blind() or self.estimate is None:
            return "perception is stale"
        if self.uncertain:
            return "the grasp classification is uncertain"
        if self.T_object is None:
            return "the hand no longer holds a block"
        d = self._hand_offset(g)
        if d is None:
            return "the hand is not placed"
        if float(np.linalg.norm(d)) > self.s.watch_tolerance_m:
            return f"{HAND_MOVED} {100 * float(np.linalg.norm(d)):.1f} cm"
        return ""

    def watched(self, g: Goal) -> Status | None:
        """The watch's verdict for this tick of the final approach: None while it may go on (and
        no longer holding), RUNNING while it holds still for a moved palm (:meth:`hold`), else
        FAILED with the goal given up (:meth:`stop_grasp`)."""
        why = self.watch(g)
        if not why:
            self.held_since = None
            return None
        return Status.RUNNING if self.hold(why) else self.stop_grasp(why)

    def hold(self, why: str) -> bool:
        """Hold the watched approach still, instead of stopping it, while ``why`` is a palm that
        moved and it has not held for ``watch_hold_s`` yet: True while it holds. The arm halts
        where it is and the goal is kept; once the palm is back within ``watch_tolerance_m``
        the approach goes on from there (:meth:`resume`).

        Why: the body tracker misplaces a hand by 2-5 cm for a few frames now and then, and
        the palm the watch reads moves with it, while the block and the hand stay where they
        were. In session 31's bench, 8 of the 15 approaches stopped for a moved hand came with
        such an episode (docs/bench.md), and a stop costs the back-off home and a new
        approach. A hand that really moved stays away and the approach stops as before, this
        much later, with the arm still meanwhile. Only a moved palm holds: stale perception, an
        uncertain class or a block gone stop at once."""
        if not why.startswith(HAND_MOVED) or self.s.watch_hold_s <= 0:
            return False
        if self.held_since is None:
            self.held_since = self.now
            if self.trial is not None:
                self.trial.note(self.now, f"approach held: {why}")
        if self.now - self.held_since > self.s.watch_hold_s:
            return False
        self.note = f"grasp: holding still, {why}"[:200]
        self.halt()
        return True

    def resume(self, g: Goal) -> None:
        """After a hold that stopped the arm part way in: the rest of the (re-aimed) approach,
        from where the arm is to its end, timed rest to rest (:func:`rest_to_rest`) within the
        limits the plan was timed to. Nothing to do while the arm is still at the approach's
        start.

        The path: from the arm, through the approach's remaining waypoints (its samples at rest:
        the planner times each straight segment of its reduced path rest to rest, and a re-aim
        keeps the samples), to its end. The arm stopped on one of those segments, so every
        segment of it is part of one the planner checked to keep the TCP within 2 mm of the line
        (tests/test_tasker_core.py measures it). Why no new plan: a round trip to the planner,
        with the arm waiting near the hand, for what is left of a line it already checked."""
        if self.q is None or self.at_start(g.approach) or len(g.approach.times) < 2:
            return
        P = np.asarray(g.approach.positions, dtype=float)
        near = int(np.argmin(np.abs(P - self.q).max(axis=1)))
        V0 = np.asarray(g.planned_approach.velocities, dtype=float)
        same = len(V0) == len(P)  # the planned approach or a re-aim of it (an earlier resume is not)
        corners = [k for k in range(near + 1, len(P) - 1) if same and np.abs(V0[k]).max() < 1e-9]
        path = np.vstack([self.q[None, :], P[corners], P[-1:]])
        g.approach = rest_to_rest(path, g.v_max, g.a_max, f"{g.planned_approach.trajectory_id}-h{self.tick_count}")

    def _hand_offset(self, g: Goal, since_plan: bool = False) -> np.ndarray | None:
        """How far the holding hand's palm is from where the approach aims (``since_plan``: from
        where it was planned). The palm, not the block pose: the body tracker places it from the
        whole body, while the block fitted to the crop is what the arriving gripper disturbs
        first (its flat fingers fit a box as well as the block does)."""
        now = self.perception.position()
        ref = g.planned_hand if since_plan else g.hand_ref
        if now is None or ref is None:
            return None
        return np.asarray(now, dtype=float) - ref

    def retarget(self, g: Goal) -> None:
        """Re-aim the approach at the fresh block: shift the planned approach's end by the block's
        offset from where it was planned (within ``watch_tolerance_m``; the caller stops beyond
        it), through the TCP Jacobian at the grasp, blended in along the approach with a
        smoothstep so it still starts where the robot is and ends at rest.

        Why no new plan: a new plan is a round trip to the planner per correction and the arm
        waits at the standoff for it; a correction of a centimetre or two is what the tracker's
        jitter and a person's sway give (docs/bench.md), and the planned straight line, shifted
        with the hand that holds the block, keeps its clearance to that hand."""
        d = self._hand_offset(g, since_plan=True)
        if d is None or g.planned_approach is None:
            return
        a = g.planned_approach
        if float(np.linalg.norm(d)) < 1e-3 or float(np.linalg.norm(d)) > self.s.watch_tolerance_m or len(a.times) < 2:
            g.approach = a
            return
        P, V, t = np.asarray(a.positions, dtype=float), np.asarray(a.velocities, dtype=float), np.asarray(a.times)
        J = tcp_jacobian(P[-1], "local_world_aligned")
        dq = np.linalg.pinv(J) @ np.concatenate([d, np.zeros(3)])
        if not within_limits(P[-1] + dq):
            g.approach = a
            return
        T = float(t[-1] - t[0])
        u = (t - t[0]) / T
        ramp, dramp = 3 * u ** 2 - 2 * u ** 3, 6 * u * (1 - u) / T
        P2, V2 = P + ramp[:, None] * dq, V + dramp[:, None] * dq
        # the planned approach may run near the arm's limits (those it was timed to): slow the
        # corrected one down (time scaled by k divides speeds by k and accelerations by k^2) to
        # stay within 90 % of them
        dt = np.diff(t)[:, None]
        v_max, a_max = g.v_max, g.a_max
        v_ratio = max(float(np.max(np.abs(V2) / v_max)), float(np.max(np.abs(np.diff(P2, axis=0)) / dt / v_max)))
        a_ratio = float(np.max(np.abs(np.diff(V2, axis=0)) / dt / a_max))
        k = max(1.0, v_ratio / LIMIT_MARGIN, math.sqrt(a_ratio / LIMIT_MARGIN))
        g.approach = Trajectory(trajectory_id=f"{a.trajectory_id}-r{self.tick_count}", times=t[0] + (t - t[0]) * k,
                                positions=P2, velocities=V2 / k)
        g.object_position = g.planned_object + d
        g.hand_ref = g.planned_hand + d
        g.T_grasp = g.T_grasp.copy()
        g.T_grasp[:3, 3] += d

    def close_width(self, g: Goal) -> float:
        """How far the fingers close on the goal's block: its extent along the grasp's closing
        axis (the measured box, else a ``block_size_m`` cube along the block pose's axes) less
        ``close_margin_m``, at least 0. Why not 0, as the paper's gripper does: a block that is
        not between the fingers is missed either way, and closing on to 0 sweeps the fingers
        through the space behind it, where the person's fingers are."""
        if self.T_object is None:
            return 0.0
        size = np.asarray(self.object_size if self.object_size is not None else (self.s.block_size_m,) * 3, dtype=float)
        width = extent_along(self.T_object[:3, :3], size, g.T_grasp[:3, 1])
        return float(min(GRIPPER_WIDTH_MAX, max(0.0, width - self.s.close_margin_m)))

    def closed_empty(self) -> bool:
        """The gripper stopped, holding nothing, as narrow as it was sent to close (or narrower
        than ``fully_closed_m``): the block was not between the fingers."""
        r = self.robot
        if r is None or r.gripper_moving or r.gripper_holding:
            return False
        floor = self.s.fully_closed_m if self.close_target is None else max(self.s.fully_closed_m, self.close_target + 1e-3)
        return r.gripper_width <= floor

    def block_between(self) -> bool:
        """The block's centre, as perceived now (where the goal put it, moved with the palm since),
        lies in the gripper's closing region: between the fingers across the closing axis (TCP
        y, within the opening), and within ``close_region_m`` of where the planned grasp holds it
        across the pads (x) and along the approach (z). Relative to the planned grasp, not to the
        TCP: the canonical grasp may hold the block off the pads' centre on purpose (the pads on
        the free part of the block, the TCP at most 1.5 cm past the face it meets)."""
        g = self.goal
        if self.T_object is None or self.T_tcp is None or self.robot is None or g is None:
            return False
        d = self._hand_offset(g)
        if d is None:
            return False
        block = g.object_position + d
        p = self.T_tcp[:3, :3].T @ (block - self.T_tcp[:3, 3])
        planned = g.T_grasp[:3, :3].T @ (g.object_position - g.T_grasp[:3, 3])
        e, r = p - planned, self.s.close_region_m
        return bool(abs(p[1]) <= max(self.robot.gripper_width, 0.0) / 2.0 and abs(e[0]) <= r and abs(e[2]) <= r)

    def stop_grasp(self, why: str) -> Status:
        """Stop the final approach (the arm halts where it is) and give the goal up: Avoid human
        then backs off, the way it came in when the robot is still at the grasp's end of it."""
        g = self.goal
        self.note = f"grasp stopped: {why}"[:200]
        self.halt()
        if g is not None:
            g.spoiled = why
            self.discard_goal(why)
        return Status.FAILED

    def move(self, traj: Trajectory, purpose: str) -> Status:
        """Run ``traj``: send it once (after stopping the arm if needed), then report progress.
        A motion toward the person (``follow``, ``approach``) never runs blind: with perception
        stale it is stopped, or not sent (FAILED)."""
        m, r = self.motion, self.robot
        if purpose in TOWARD_PERSON and self.blind():
            self.note = f"perception stale: {purpose} stopped"
            self.halt()
            return Status.FAILED
        if m is not None and m.trajectory_id == traj.trajectory_id and m.purpose == purpose:
            if r.rejected_command_id == m.command_id:
                self.note = f"robot refused {purpose}: {r.rejected_reason}"
                return Status.FAILED
            if not m.acked and (r.last_command_id == m.command_id or r.trajectory_id == m.trajectory_id):
                m.acked = True
            if not m.acked:
                return Status.FAILED if self.now - m.sent_at > ACK_TIMEOUT_S else Status.RUNNING
            if r.mode == "executing":
                return Status.RUNNING
            if r.trajectory_id == m.trajectory_id and r.mode == "idle" and r.trajectory_progress >= 1.0 - 1e-6:
                return Status.DONE
            return Status.FAILED
        if not self.halt():
            return Status.RUNNING
        cid = self._id(purpose)
        self._send(RobotCommand(stamp_ns=self._stamp(), cell=self.cell, command_id=cid, kind="trajectory", trajectory=traj))
        self.motion = Motion(cid, traj.trajectory_id, purpose, self.now)
        if purpose == "follow":
            self.trial_event("follow_started")
        return Status.RUNNING

    def follow_goal(self) -> Status:
        """Run the goal's path to its standoff (Follow plan, and Grasp object when the robot
        entered the approach region before the end of the path)."""
        g = self.goal
        if g.reached:
            return Status.DONE
        status = self.move(g.trajectory, "follow")
        if status is Status.DONE:
            g.reached = True
            self.trial_event("follow_reached")
        elif status is Status.FAILED:
            g.spoiled = "its trajectory was refused or stopped"
        return status

    def grip(self, width: float) -> Status:
        """Set the gripper to ``width``; DONE once it stopped there (or on an object)."""
        if self.close_target is not None and width != self.close_target:
            self.close_target = None  # opening again: no longer a guarded close
        r, g = self.robot, self.gripper
        if g is None or abs(g.width - width) > 1e-6 or (not g.acked and self.now - g.sent_at > ACK_TIMEOUT_S):
            cid = self._id("gripper")
            self._send(RobotCommand(stamp_ns=self._stamp(), cell=self.cell, command_id=cid, kind="gripper",
                                    gripper_width=width, gripper_speed=self.s.gripper_speed_m_s))
            self.gripper = GripCommand(cid, width, self.now)
            return Status.RUNNING
        if not g.acked:
            if r.last_command_id != g.command_id:
                return Status.RUNNING
            g.acked = True
        if r.gripper_moving:
            return Status.RUNNING
        if abs(r.gripper_width - width) <= 1e-3 or (width < r.gripper_width and r.gripper_holding):
            return Status.DONE
        self.gripper = None  # stopped short of its target without an object: ask again
        return Status.RUNNING

    def open_if_empty(self) -> None:
        r = self.robot
        if r is not None and not r.gripper_holding and r.gripper_width < self.s.open_m and not self.memory["has_obj"]:
            self.grip(GRIPPER_WIDTH_MAX)

    # -- planning -------------------------------------------------------------------------------

    def plan_pending(self, purpose: str) -> bool:
        return self.pending is not None and self.pending.purpose == purpose

    def take_reply(self, purpose: str) -> PlanReply | None:
        return self.replies.pop(purpose, None)

    def _request(self, purpose: str, budget: float, object_position: np.ndarray | None = None, **fields) -> None:
        rid = self._id(f"plan-{purpose}")
        req = PlanRequest(stamp_ns=self._stamp(), cell=self.cell, request_id=rid, q_start=tuple(float(v) for v in self.q),
                          time_budget_s=budget, camera_position=scene.camera_position(self.obs.camera), **fields)
        self.pending = Pending(rid, purpose, self.now, budget, object_position)
        self.replies.pop(purpose, None)
        self.counts["plan_requests"] += 1
        self._out.append(req)

    def _body(self) -> BodyFrame | None:
        b = self.obs.body
        return b.msg if b is not None and self.now - b.at <= self.s.perception_timeout_s else None

    def request_grasp_plan(self) -> None:
        """A grasp request for the target hand's block, by the current method."""
        est, T_obj = self.estimate, self.T_object
        if est is None or T_obj is None or self.q is None:
            return
        obstacles = scene.obstacles(self.s, self._body(), self.obs.camera, T_obj, object_size=self.object_size,
                                    hand_points=self.hand_points)
        self._request("grasp", self.s.plan_budget_s, T_obj[:3, 3].copy(), kind="grasp", method=self.method,
                      label=est.label, side=est.side, object_pose=matrix_pose(T_obj), hand_pose=est.hand_pose,
                      object_size=self.object_size, obstacles=obstacles,
                      keep_out=keep_out(self.perception.hands(self.obs.camera), self.s))
        self.trial_event("plan_requested")

    def receive_goals(self, reply: PlanReply, tries: int) -> bool:
        """Keep a grasp reply's feasible goals; False (and a retry later) when there are none."""
        res = reply.result
        feasible = res is not None and any(c.outcome in FEASIBLE for c in res.candidates)
        self.plan_advice = "" if feasible or res is None else (res.advice or "")
        if not feasible:
            self.plan_failed_at = self.now
            self.discard_goals(reply.error or (res.error if res is not None else "no reply"))
            self.note = f"no feasible goal: {reply.error or (res.error if res is not None else '')}"[:200]
            return False
        where = self.reply_object.get("grasp")
        if where is None:
            return False
        self.goals = GoalSet(res, where, self.method, tries)
        self.memory["has_feasible_goals"] = True
        return True

    def adopt(self, goals: GoalSet) -> None:
        res = goals.result
        cand = next(c for c in res.candidates if c.index == res.chosen)
        self.goal = Goal(cand, res.trajectory, res.approach, goals.object_position.copy(),
                         pose_matrix(cand.standoff_pose), pose_matrix(cand.grasp_pose), goals.method)
        if res.timing_limits is not None:
            self.goal.v_max, self.goal.a_max = np.asarray(res.timing_limits.v_max), np.asarray(res.timing_limits.a_max)
        hand = self.perception.position()
        if hand is not None:
            self.goal.planned_hand = np.asarray(hand, dtype=float).copy()
            self.goal.hand_ref = self.goal.planned_hand.copy()
        goals.used = True
        self.retreat = None
        self.memory["has_goal"] = True

    def discard_goal(self, why: str) -> None:
        g = self.goal
        if g is not None and (g.grasped or g.reached) and not g.retreated and not self.memory["has_obj"]:
            self.retreat = g.retreat  # the way out of the hand's space, should Avoid human need it
        self.goal = None
        self.memory["has_goal"] = False

    def discard_goals(self, why: str) -> None:
        self.goals = None
        self.memory["has_feasible_goals"] = False

    def go_joint(self, q_goal, purpose: str) -> Status:
        """Plan to a joint goal (``None``: the planner's drop configuration, kind drop) and go."""
        plan = self.joint_plans.get(purpose)
        if plan is not None:
            if self.motion_active(purpose) or (self.motion is not None and self.motion.trajectory_id == plan.trajectory_id) \
                    or self.at_start(plan):
                status = self.move(plan, purpose)
                if status is not Status.RUNNING:
                    self.joint_plans.pop(purpose, None)
                    if status is Status.FAILED:
                        self._joint_failed_at[purpose] = self.now
                return status
            self.joint_plans.pop(purpose, None)  # the robot moved since: plan again
        reply = self.take_reply(purpose)
        if reply is not None:
            res = reply.result
            if res is not None and res.ok and res.trajectory is not None:
                self.joint_plans[purpose] = res.trajectory
                if purpose == "drop":
                    self.drop_q = np.asarray(res.trajectory.positions[-1], dtype=float).copy()
                self.joint_people[purpose] = True
                return self.go_joint(q_goal, purpose)
            error = reply.error or (res.error if res is not None else "") or ""
            self.note = f"no {purpose} plan: {error}"[:200]
            self._joint_failed_at[purpose] = self.now
            if res is not None and res.failure == "start_in_collision":
                self.joint_people[purpose] = False  # touching a hand already: retreat without it, once
            return Status.RUNNING
        if self.plan_pending(purpose):
            return Status.RUNNING
        if self.now - self._joint_failed_at.get(purpose, -math.inf) < self.s.plan_retry_s or self.q is None:
            return Status.RUNNING
        if self.blind() and self.near_last_hand():
            # a path planned now would ignore the person (no fresh body frame) right beside them
            self.note = f"perception stale near the person: not planning {purpose}"
            self.halt(keep=(purpose,))
            return Status.RUNNING
        if not self.halt(keep=(purpose,)):
            return Status.RUNNING
        people = self.joint_people.get(purpose, True)
        # the block still in the person's hand and the fingers seen round it are obstacles of a
        # way home as much as of a grasp: without them a back-off from beside the hand was
        # planned through the fingers (bench, seed 0, 100 attentive trials: 4 of 14 first
        # touches, all while backing off). Not once the robot has the block: it is the robot's.
        T_obj = self.T_object if people and not self.memory["has_obj"] else None
        obstacles = scene.obstacles(self.s, self._body(), self.obs.camera, T_obj, people=people,
                                    object_size=self.object_size if T_obj is not None else None,
                                    hand_points=self.hand_points if T_obj is not None else None)
        if q_goal is None:
            self._request(purpose, self.s.drop_budget_s, kind="drop", obstacles=obstacles)
        else:
            self._request(purpose, self.s.drop_budget_s, kind="joint", q_goal=tuple(float(v) for v in q_goal),
                          obstacles=obstacles)
        self.joint_people[purpose] = True
        return Status.RUNNING
