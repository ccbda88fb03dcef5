"""The executive in lockstep with the real planner and robot cores: scripted hands, operator traces.

Each test scripts what perception reports (a GraspEstimate per hand, the truth of where the
block is) and runs ``Executive.tick`` at 10 Hz against ``RobotSim`` stepped at 100 Hz and
``Planner.plan`` answering each request by the next tick. Assertions are on the operator trace
(consecutive repeats collapsed), the logical state, what reached the robot, and TrialRecords.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from handover.services.planner.core import Planner
from handover.services.robot_sim.core import RobotSim
from handover.services.tasker.core import Executive, Observation, PlanReply, Seen
from handover.shared.body import CONFIDENCE_HIGH, CONFIDENCE_LOW, HAND_JOINTS
from handover.shared.geometry import matrix_pose, pose_matrix
from handover.shared.messages import (
    JOINT_COUNT,
    Body,
    BodyFrame,
    CameraInfo,
    Control,
    GraspEstimate,
    PlanRequest,
    PlanResult,
    RobotCommand,
    TaskerState,
    TrialRecord,
    Truth,
    TruthHand,
)
from handover.shared.panda import GRIPPER_WIDTH_MAX, Q_HOME
from handover.shared.settings import TaskerSettings
from handover.shared.taxonomy import (
    CANONICAL_FRAMES,
    GRASP_CLASSES,
    HOLDING_CLASSES,
    canonical_grasp_pose,
)
from handover.world.scene import look_at

DT = 0.1
SIM_STEPS = 10
PALM_UP = np.array([[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]])
"""Wrist axes of a right hand reaching towards the robot, palm up (handover.shared.taxonomy's frame)."""
WRIST = np.array([0.62, 0.05, 0.22])
CAMERA = CameraInfo(stamp_ns=0, width=640, height=576, fx=504.0, fy=504.0, cx=320.0, cy=288.0,
                    base_from_camera=matrix_pose(look_at((0.9, 0.8, 0.8), (0.55, 0.0, 0.25))))


@pytest.fixture(scope="module")
def planner():
    return Planner()


class Hand:
    """One scripted hand: where its wrist is, what it does, whether perception sees it."""

    def __init__(self, side="right", label="on-open-palm", wrist=WRIST, visible=True, block_there=True, measured=True,
                 measured_size=0.04):
        self.side, self.label, self.wrist = side, label, np.array(wrist, dtype=float)
        self.visible, self.block_there, self.measured = visible, block_there, measured
        self.measured_size = measured_size
        """Edge (m) of the cube the classifier measures; the true block is a 4 cm cube."""

    def frames(self):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = PALM_UP, self.wrist
        palm = self.wrist + PALM_UP @ np.array([0.07, 0.0, 0.0])
        holding = self.label in HOLDING_CLASSES
        probs = [0.0] * len(GRASP_CLASSES)
        probs[GRASP_CLASSES.index(self.label)] = 1.0
        est = GraspEstimate(stamp_ns=1, source_stamp_ns=1, side=self.side, status="ok", label=self.label, probabilities=probs,
                            entropy=0.0, hand_has_obj=holding, hand_position=tuple(palm), hand_pose=matrix_pose(T),
                            grasp_pose=matrix_pose(canonical_grasp_pose(self.label, T, self.side)) if holding else None)
        obj = None
        if holding:
            B = T.copy()
            B[:3, 3] = self.wrist + PALM_UP @ np.array(CANONICAL_FRAMES[self.label].nominal_center)
            if self.measured:  # the classifier measured the block where the class puts it, no finger in view
                est = est.model_copy(update={"object_pose": matrix_pose(B), "object_size": (self.measured_size,) * 3,
                                             "object_sigma_m": 0.003, "object_points": 400, "hand_points": []})
            if self.block_there:
                obj = tuple(B[:3, 3]) + tuple(matrix_pose(B).orientation)
        truth = TruthHand(side=self.side, label=self.label, holding=holding and self.block_there,
                          hand_position=tuple(palm), object_pose=obj)
        return est, truth


class World:
    """Lockstep executive + robot_sim core + planner core."""

    def __init__(self, planner, hands, settings: TaskerSettings | None = None):
        self.ex = Executive(settings or TaskerSettings())
        self.sim = RobotSim()
        self.planner = planner
        self.hands = hands
        self.now = 0.0
        self.seen: dict[str, Seen] = {}
        self.replies: list[PlanReply] = []
        self.controls: list[Control] = []
        self.commands: list[tuple[float, RobotCommand]] = []
        self.requests: list[PlanRequest] = []
        self.records: list[TrialRecord] = []
        self.states: list[TaskerState] = []
        self.tracked: dict[str, int] | None = None
        """Per side, the body tracker's confidence in the palm joint (None: no body frames)."""

    def body(self) -> BodyFrame:
        """The tracker's frame: only the palm joints, at ``tracked``'s confidence."""
        T = pose_matrix(CAMERA.base_from_camera)
        P, C = np.zeros((JOINT_COUNT, 3), np.float32), np.zeros(JOINT_COUNT, np.uint8)
        for h in self.hands:
            j = HAND_JOINTS[h.side][1]
            P[j] = T[:3, :3].T @ (np.asarray(h.frames()[0].hand_position) - T[:3, 3])
            C[j] = self.tracked.get(h.side, 0)
        orient = np.tile(np.array([0, 0, 0, 1], np.float32), (JOINT_COUNT, 1))
        return BodyFrame(stamp_ns=1, bodies=[Body(body_id=0, positions=P, orientations=orient, confidence=C)])

    def tick(self):
        truth = Truth(stamp_ns=1, hands=[])
        for h in self.hands:
            est, th = h.frames()
            if h.visible:
                self.seen[h.side] = Seen(est, self.now)
            truth.hands.append(th)
        self.sim.observe_truth(truth)
        obs = Observation(estimates=dict(self.seen), camera=CAMERA, robot=Seen(self.sim.state(1), self.now),
                          body=None if self.tracked is None else Seen(self.body(), self.now),
                          truth=Seen(truth, self.now), plan_replies=self.replies, controls=self.controls)
        self.replies, self.controls = [], []
        for m in self.ex.tick(obs, self.now):
            if isinstance(m, RobotCommand):
                self.commands.append((self.now, m))
                self.sim.command(m)
            elif isinstance(m, PlanRequest):
                self.requests.append(m)
                try:
                    self.replies.append(PlanReply(m.request_id, self.planner.plan(m)))
                except ValueError as exc:
                    self.replies.append(PlanReply(m.request_id, None, str(exc)))
            elif isinstance(m, TrialRecord):
                self.records.append(m)
            elif isinstance(m, TaskerState):
                self.states.append(m)
        for _ in range(SIM_STEPS):
            self.sim.step(DT / SIM_STEPS)
        self.now += DT

    def run(self, seconds: float, until=None):
        for _ in range(round(seconds / DT)):
            self.tick()
            if until is not None and until(self):
                return True
        return False

    def ops(self, since: float = -1.0) -> list[str]:
        out = []
        for e in self.ex.trace:
            if e.time >= since and (not out or out[-1] != e.operator):
                out.append(e.operator)
        return out

    @property
    def operator(self) -> str:
        return self.ex.trace[-1].operator


def test_the_operators_are_the_papers_in_priority_order():
    names = [op.name for op in Executive().executor.operators]
    assert names == ["open gripper", "wait for human", "avoid human", "drop object", "go to drop", "grasp object",
                     "follow plan", "find plan", "find feasible goals"]
    ops = {op.name: op for op in Executive().executor.operators}
    assert str(ops["find feasible goals"].preconditions) == "stable and hand_over_table and hand_has_obj"
    assert str(ops["open gripper"].preconditions) == "has_obj and gripper_fully_closed"
    assert ops["grasp object"].blocking and sum(op.blocking for op in ops.values()) == 1


def test_a_hand_not_yet_stable_means_wait(planner):
    hand = Hand(visible=False)
    w = World(planner, [hand])
    w.run(0.5)
    hand.visible = True
    w.run(0.4)  # observed for 4 ticks: not yet the 5 that make it stable
    assert set(w.ops()) == {"wait for human"} and not w.requests
    w.run(0.3)
    assert "find feasible goals" in w.ops()
    # a hand that keeps moving faster than lambda per tick is never stable
    moving = Hand()
    w2 = World(planner, [moving])
    for k in range(30):
        moving.wrist = WRIST + np.array([0.0, 0.03 * (k % 2), 0.0])
        w2.tick()
    assert set(w2.ops()) == {"wait for human"} and not w2.requests and not w2.commands


def test_a_stable_holding_hand_is_taken_and_the_block_dropped(planner):
    w = World(planner, [Hand()])
    assert w.run(15.0, until=lambda w: w.records)
    assert w.ops()[:7] == ["wait for human", "find feasible goals", "find plan", "follow plan", "grasp object",
                           "go to drop", "drop object"]
    rec = w.records[0]
    assert rec.outcome == "success" and rec.grasp_success_rate == 1.0 and rec.planning_success_rate == 1.0
    assert rec.plans_followed == rec.plans_reached == 1 and rec.backoffs == 0 and rec.replans == 0
    assert 0 < rec.action_execution_s <= rec.total_execution_s <= rec.trial_duration_s
    assert rec.contacts_measured and rec.hand_contacts == 0
    # the block was carried to the drop and let go there: on the table, below the drop TCP
    x, y, z = rec.object_position
    assert abs(x - 0.30) < 0.03 and abs(y + 0.42) < 0.03 and 0.0 < z < 0.05
    assert not w.sim.holding and w.sim.width > 0.07
    # every command reached the robot and was accepted; each plan request went out once
    assert w.sim.counts["refused"] == 0
    kinds = [r.kind for r in w.requests]
    assert kinds == ["grasp", "drop"] and w.requests[0].method == "ours" and w.requests[0].label == "on-open-palm"
    assert {o.name for o in w.requests[0].obstacles} >= {"table", "block", "camera"}
    # the logical state was recorded every tick, and published
    assert len(w.ex.trace) == len(w.states) and all(set(e.state) >= {"stable", "has_obj"} for e in w.ex.trace)


def test_the_hand_moving_during_follow_plan_invalidates_the_goal(planner):
    hand = Hand()
    w = World(planner, [hand])
    assert w.run(8.0, until=lambda w: w.operator == "follow plan")
    started = w.now - DT - 1e-9
    # the hand drifts 1.5 cm per tick (slower than lambda, so it stays stable) for 6 cm
    for _ in range(4):
        hand.wrist = hand.wrist + np.array([0.0, 0.015, 0.0])
        w.tick()
    assert w.run(15.0, until=lambda w: w.records)
    after = [e for e in w.ex.trace if e.time >= started]
    invalid = next(e for e in after if e.state["has_goal"] and not e.state["is_goal_valid"])
    assert invalid.state["stable"]
    ops = w.ops(since=started)
    assert ops[:2] == ["follow plan", "find feasible goals"]
    assert ops.count("find feasible goals") >= 1 and "drop object" in ops
    assert len([r for r in w.requests if r.kind == "grasp"]) >= 2
    rec = w.records[0]
    assert rec.outcome == "success" and rec.replans >= 1
    # the second plan went to where the block is now
    second = [r for r in w.requests if r.kind == "grasp"][-1]
    assert second.object_pose.position[1] == pytest.approx(w.requests[0].object_pose.position[1] + 0.06, abs=1e-6)
    # a jump (faster than lambda) stops the robot first: wait, then new goals
    hand2 = Hand()
    w2 = World(planner, [hand2])
    assert w2.run(8.0, until=lambda w: w.operator == "follow plan")
    t = w2.now
    hand2.wrist = hand2.wrist + np.array([0.0, 0.08, 0.0])
    w2.run(3.0)
    assert w2.ops(since=t - DT - 1e-9)[:3] == ["follow plan", "wait for human", "find feasible goals"]


def test_a_hand_within_20_cm_outside_the_cone_makes_the_robot_back_off(planner):
    other = Hand(side="left", label="others", visible=False)
    w = World(planner, [Hand(), other])
    assert w.run(8.0, until=lambda w: w.operator == "follow plan")
    w.run(0.2)
    tcp = w.ex.T_tcp[:3, 3]
    other.wrist = tcp + np.array([0.0, 0.12, 0.0]) - PALM_UP @ np.array([0.07, 0.0, 0.0])  # palm 12 cm from the TCP
    other.visible = True
    t = w.now
    w.run(0.3)
    first = next(e for e in w.ex.trace if e.time >= t and e.operator != "follow plan")
    assert first.operator == "avoid human" and first.state["too_close_to_hand"] and not first.state["in_approach_region"]
    w.run(2.0)
    home = [r for r in w.requests if r.kind == "joint"]
    assert home  # a plan home, around the block still in the person's hand
    assert "block" in {o.name for o in home[0].obstacles}
    other.visible = False  # the other hand goes away: the handover resumes
    assert w.run(15.0, until=lambda w: w.records)
    assert w.records[0].outcome == "success" and w.records[0].backoffs >= 1
    drop = [r for r in w.requests if r.kind == "drop"]
    assert drop and "block" not in {o.name for o in drop[-1].obstacles}  # the robot's own block is no obstacle


AWAY = Q_HOME + np.array([-0.6, 0, 0, 0, 0, 0, 0])
"""An arm configuration away from home, turned from the person."""


class NoGrasps:
    """The real planner for joint goals; every grasp request fails (the robot stays put)."""

    def __init__(self, planner):
        self.planner = planner

    def plan(self, request):
        if request.kind == "grasp":
            raise ValueError("no grasp in this test")
        return self.planner.plan(request)


def test_a_hand_hidden_from_the_camera_keeps_its_class_then_the_arm_clears_the_view(planner):
    """The body tracker reports a palm it cannot see as LOW (the arm in the way), and the crop
    of such a hand is misread. The executive holds the last class for occlusion_hold_s rather
    than stop on the misreading (following the tracker's place of the hand); still hidden
    after that, it takes the arm home out of the view at once, not after home_after_s (made
    30 s here, so only the hidden hand explains it)."""
    hand = Hand()
    w = World(NoGrasps(planner), [hand], TaskerSettings(home_after_s=30.0))
    w.tracked = {"right": CONFIDENCE_HIGH}
    assert w.run(3.0, until=lambda w: w.operator == "find feasible goals")
    w.sim = RobotSim(q0=AWAY)  # the arm stands where an earlier path left it
    w.run(1.0)
    assert not w.ex.at_home() and set(w.ops(since=w.now - 1.0)) == {"find feasible goals"}
    t = w.now
    hand.label = "others"  # what the classifier makes of the half-hidden crop
    w.tracked["right"] = CONFIDENCE_LOW
    w.run(0.6)
    assert w.ops(since=t) == ["find feasible goals"]
    assert w.ex.estimate.label == "on-open-palm" and w.ex.hand_hidden()
    assert not [r for r in w.requests if r.kind == "joint"]
    hand.wrist = hand.wrist + np.array([0.0, 0.01, 0.0])  # the tracker still places it: its place is followed
    w.tick()
    assert np.allclose(w.ex.perception.tracks["right"].position, hand.frames()[0].hand_position)
    assert w.ex.estimate.label == "on-open-palm"
    w.run(1.0)  # the hold (1 s) runs out with the hand still hidden
    assert "wait for human" in w.ops(since=t)
    home = [r for r in w.requests if r.kind == "joint" and np.allclose(r.q_goal, Q_HOME)]
    assert home and home[0].stamp_ns / 1e9 - t < 1.6
    w.run(5.0)
    assert w.ex.at_home()
    # the same misreading in plain view is believed: no hold, no trip home
    w2 = World(NoGrasps(planner), [Hand()], TaskerSettings(home_after_s=30.0))
    w2.tracked = {"right": CONFIDENCE_HIGH}
    assert w2.run(3.0, until=lambda w: w.operator == "find feasible goals")
    w2.sim = RobotSim(q0=AWAY)
    w2.run(1.0)
    w2.hands[0].label = "others"
    w2.run(0.6)
    assert w2.operator == "wait for human" and not w2.ex.hand_hidden()
    w2.run(2.0)
    assert not [r for r in w2.requests if r.kind == "joint"]


class FirstJointFails:
    """Grasp requests refused; the first joint request answered with a scripted failure, the
    later ones by the real planner."""

    def __init__(self, planner, failure, error):
        self.planner, self.failure, self.error, self.failed = planner, failure, error, False

    def plan(self, request):
        if request.kind == "grasp":
            raise ValueError("no grasp in this test")
        if self.failed:
            return self.planner.plan(request)
        self.failed = True
        return PlanResult(stamp_ns=request.stamp_ns, cell=request.cell, request_id=request.request_id, ok=False,
                          failure=self.failure, error=self.error)


class WholeHands(World):
    """The body tracker places each hand whole (wrist, palm, tip, thumb), so plan requests
    carry the hands' capsules."""

    def body(self) -> BodyFrame:
        b = super().body().bodies[0]
        P, C = np.array(b.positions), np.array(b.confidence)
        for h in self.hands:
            wrist, palm, tip, thumb = HAND_JOINTS[h.side]
            for j, dx in ((wrist, -0.07), (tip, 0.10), (thumb, 0.05)):
                P[j], C[j] = P[palm] + np.array([dx, 0.0, 0.0], np.float32), C[palm]
        return BodyFrame(stamp_ns=1, bodies=[Body(body_id=0, positions=P, orientations=b.orientations, confidence=C)])


def _plans_home(planner, failure, error) -> list[PlanRequest]:
    """The first two plan requests home of an arm left away from home by an empty hand, the
    first answered with ``failure`` and ``error``."""
    w = WholeHands(FirstJointFails(planner, failure, error), [Hand(label="waiting")])
    w.tracked = {"right": CONFIDENCE_HIGH}
    w.sim = RobotSim(q0=AWAY)
    assert w.run(3.0, until=lambda w: len([r for r in w.requests if r.kind == "joint"]) >= 2)
    return [r for r in w.requests if r.kind == "joint"][:2]


def test_a_plan_home_that_starts_in_collision_is_asked_again_without_the_hands(planner):
    """The planner's failure code decides, not its words: a start in collision (the gripper
    already touches a hand) is planned again without the hands, so the way out is allowed;
    any other failure is asked again as it was, whatever its text says."""
    first, second = _plans_home(planner, "start_in_collision", "the arm touches something")
    assert "hand_right" in {o.name for o in first.obstacles}
    assert "hand_right" not in {o.name for o in second.obstacles}
    first, second = _plans_home(planner, "no_path", "start configuration in collision with the scene or itself")
    assert "hand_right" in {o.name for o in first.obstacles} and "hand_right" in {o.name for o in second.obstacles}


def test_an_empty_hand_is_never_approached(planner):
    w = World(planner, [Hand(label="waiting")])
    w.run(5.0)
    assert set(w.ops()) == {"wait for human"}
    assert not w.requests and w.sim.counts["trajectories"] == 0 and not w.records and w.ex.trial is None
    assert all(not e.state["hand_has_obj"] and e.state["stable"] for e in list(w.ex.trace)[10:])


def test_a_gripper_closing_on_nothing_opens_and_recovers(planner):
    hand = Hand(block_there=False)  # perception says a block; there is none between the fingers
    w = World(planner, [hand])
    assert w.run(10.0, until=lambda w: "open gripper" in w.ops())
    # the close was guarded: the fingers stopped at the block's width less the margin, then (the
    # block still between them as perceived) closed on to reclose_m, and held nothing
    closes = [c.gripper_width for _, c in w.commands if _closes(c)]
    s = TaskerSettings()
    assert closes[:2] == [pytest.approx(0.04 - s.close_margin_m, abs=0.004), s.reclose_m]
    ops = w.ops()
    i = ops.index("open gripper")
    assert ops[i - 1] == "grasp object"
    opened = next(e for e in w.ex.trace if e.operator == "open gripper")
    assert opened.state["has_obj"] and opened.state["gripper_fully_closed"]
    assert w.run(1.5, until=lambda w: w.sim.width > 0.07)  # open again (the next attempt may follow at once)
    assert not w.ex.memory["has_obj"] and "go to drop" not in w.ops()
    assert w.ex.trial.grasp_attempts == 1 and w.ex.trial.grasp_successes == 0
    hand.block_there = True  # the person holds it properly now: the next attempt takes it
    assert w.run(20.0, until=lambda w: w.records)
    rec = w.records[0]
    assert rec.outcome == "success" and rec.grasp_attempts >= 2 and rec.grasp_success_rate < 1.0


def test_stale_perception_stops_the_robot_and_nothing_moves_until_it_is_back(planner):
    hand = Hand()
    w = World(planner, [hand])
    assert w.run(8.0, until=lambda w: w.operator == "follow plan")
    w.run(0.2)
    assert w.sim.mode == "executing"
    hand.visible = False  # the classifier dies: its last estimate ages
    t = w.now
    w.run(0.5)
    assert w.sim.mode in ("idle", "stopping") and w.operator == "wait for human"
    stop_at = next(at for at, c in w.commands if at >= t and c.kind == "stop")
    assert stop_at - t <= TaskerSettings().perception_timeout_s + 2 * DT
    n = w.sim.counts["trajectories"]
    w.run(3.0)
    assert w.sim.counts["trajectories"] == n and w.sim.mode == "idle"
    assert all(c.kind != "trajectory" for at, c in w.commands if at >= t)
    hand.visible = True
    assert w.run(15.0, until=lambda w: w.records)
    assert w.records[0].outcome == "success"


def test_controls_pause_estop_reset_and_method(planner):
    w = World(planner, [Hand()])
    assert w.run(8.0, until=lambda w: w.operator == "follow plan")
    w.controls.append(Control(stamp_ns=0, action="pause"))
    w.run(0.5)
    assert w.operator == "paused" and w.sim.mode == "idle" and w.states[-1].paused
    w.controls.append(Control(stamp_ns=0, action="set_method", method="simple"))
    w.controls.append(Control(stamp_ns=0, action="resume"))
    w.run(2.0, until=lambda w: w.requests[-1].method == "simple")
    assert w.requests[-1].method == "simple" and w.states[-1].method == "simple"
    w.controls.append(Control(stamp_ns=0, action="estop"))
    w.tick()
    assert any(c.estop for _, c in w.commands) and w.operator == "estopped"
    assert w.records and w.records[-1].outcome == "aborted"
    w.run(0.5)
    assert w.sim.mode == "estopped"
    w.controls.append(Control(stamp_ns=0, action="reset"))
    w.run(0.3)
    assert w.sim.mode != "estopped" and w.operator != "estopped"
    w.controls.append(Control(stamp_ns=0, action="stop"))
    w.run(0.3)
    assert w.operator == "stopped" and not w.states[-1].running


def test_a_trial_ends_when_the_person_leaves():
    s = TaskerSettings(hand_gone_s=1.0)
    hand = Hand()
    w = World(Planner(), [hand], s)
    w.run(0.3)
    assert w.ex.trial is not None
    hand.visible = False
    w.run(1.5)
    assert w.records and w.records[0].outcome == "aborted" and w.records[0].trial_duration_s == pytest.approx(1.3, abs=0.25)
    assert math.isclose(w.records[0].trial_duration_s, w.records[0].ticks * DT, abs_tol=0.25)


def test_odd_input_is_counted_and_survived(planner):
    w = World(planner, [Hand()])
    w.run(0.3)
    # a reply nobody asked for, a malformed ok reply to the real request, and an estimate with no wrist pose
    w.replies.append(PlanReply("nobody-asked", None, "?"))
    w.run(1.0, until=lambda w: w.requests)
    rid = w.requests[-1].request_id
    w.replies = [PlanReply(rid, w.planner.plan(w.requests[-1]).model_copy(update={"approach": None}))]
    w.tick()
    assert w.ex.counts["late_replies"] >= 1
    odd = Hand()
    est, _ = odd.frames()
    w.seen["left"] = Seen(est.model_copy(update={"side": "left", "hand_pose": None}), w.now)
    assert w.run(15.0, until=lambda w: w.records)
    assert w.records[0].outcome == "success" and w.sim.counts["refused"] == 0


# -- the entropy gate, the watched final approach, stale perception for every arm motion ----------


class UnsureHand(Hand):
    """A hand whose classification is spread over two classes (``top`` to the likeliest)."""

    def __init__(self, *args, top=1.0, **kw):
        super().__init__(*args, **kw)
        self.top = top

    def frames(self):
        est, truth = super().frames()
        probs = [0.0] * len(GRASP_CLASSES)
        i = GRASP_CLASSES.index(self.label)
        probs[i], probs[(i + 1) % len(probs)] = self.top, 1.0 - self.top
        h = -sum(p * math.log(p) for p in probs if p > 0)
        return est.model_copy(update={"probabilities": probs, "entropy": h}), truth


def test_an_uncertain_hand_is_not_a_hand_to_take_from(planner):
    hand = UnsureHand(top=0.6)  # 0.67 nats: above the 0.5 gate
    w = World(planner, [hand])
    w.run(3.0)
    assert set(w.ops()) == {"wait for human"} and not w.requests
    assert not w.ex.state["hand_has_obj"] and w.ex.uncertain
    assert w.states[-1].advice == "hold the block still, in one of the shown grasps"
    assert w.ex.trial is not None  # the person is presenting: the trial runs, the robot waits
    # the same hand with the gate off: the likeliest class is taken
    w2 = World(planner, [UnsureHand(top=0.6)], TaskerSettings(gate_enabled=False))
    w2.run(3.0)
    assert "find feasible goals" in w2.ops() and w2.requests and w2.states[-1].advice == ""


def test_trial_ids_carry_the_run_id_so_a_restart_does_not_reuse_them(planner):
    ids = []
    for run_id in ("", "k3x9", "k3xa"):  # no run id (the bench), then two runs of the service
        w = World(planner, [Hand()])
        w.ex.run_id = run_id
        assert w.run(3.0, until=lambda w: w.ex.trial is not None)
        ids.append(w.ex.trial.trial_id)
    assert ids == ["trial-1", "trial-k3x9-1", "trial-k3xa-1"]


def test_the_measured_block_goes_to_the_planner_and_the_nominal_one_without_a_size(planner):
    w = World(planner, [Hand()])  # the classifier measured a 4 cm block
    w.run(3.0)
    grasps = [r for r in w.requests if r.kind == "grasp"]
    assert grasps and all(r.object_size == (0.04, 0.04, 0.04) for r in grasps)
    w2 = World(planner, [Hand(measured=False)])  # the box fit failed on every frame: only the class places it
    w2.run(3.0)
    grasps = [r for r in w2.requests if r.kind == "grasp"]
    assert grasps and all(r.object_size is None and not any(o.name == "fingers" for o in r.obstacles) for r in grasps)


def test_an_uncertain_reading_stops_a_running_approach(planner):
    hand = UnsureHand(top=1.0)
    w = World(planner, [hand])
    assert w.run(8.0, until=lambda w: w.operator == "follow plan")
    w.run(0.2)
    assert w.sim.mode == "executing"
    hand.top = 0.55
    t = w.now
    w.run(0.6)
    assert w.sim.mode in ("idle", "stopping") and w.operator == "wait for human"
    assert any(c.kind == "stop" for at, c in w.commands if at >= t)
    n = len(w.requests)
    w.run(2.0)
    assert len(w.requests) == n and w.ex.goal is None or not w.ex.state["is_goal_valid"]


def _to_final_approach(w):
    return w.run(10.0, until=lambda w: w.ex.grasp_stage == "approach" and w.ex.motion is not None
                 and w.ex.motion.purpose == "approach" and w.sim.mode == "executing")


@pytest.mark.parametrize("hold_s", [0.0, 0.6])
def test_a_hand_that_moves_beyond_the_tolerance_stops_the_final_approach(planner, hold_s):
    """The arm stops at once; with ``watch_hold_s`` it holds still that long with the goal kept
    (the palm might come back), then gives the goal up; without, it gives it up at once."""
    hand = Hand()
    w = World(planner, [hand], TaskerSettings(watch_hold_s=hold_s))
    assert _to_final_approach(w)
    t = w.now
    hand.wrist = hand.wrist + np.array([0.0, 0.03, 0.0])  # 3 cm: past the 2 cm watch, inside the 4 cm goal tolerance
    w.run(0.3)
    assert any(c.kind == "stop" for at, c in w.commands if at >= t)
    if hold_s:
        assert w.ex.goal is not None and w.operator == "grasp object" and "holding still" in w.states[-1].note
        assert not any(c.kind == "trajectory" for at, c in w.commands if at >= t)  # still, not going on
    w.run(hold_s + 0.5)
    after = [c for at, c in w.commands if at >= t]
    assert not any(_closes(c) for c in after)  # never closed
    assert w.ex.goal is None and "grasp object" not in w.ops(since=t + hold_s + 0.3)


def test_a_palm_misplaced_for_a_few_frames_holds_the_approach_and_it_goes_on_from_where_it_stopped(planner):
    """The body tracker's misplacement episode (world/tracker.py: 2-5 cm for 12 frames on
    average): the palm jumps 3 cm for 0.3 s and comes back. The arm stops and holds, the goal is
    kept, the rest of the approach starts where the arm stopped, and the block is taken with no
    back-off and no new plan."""
    hand = Hand()
    w = World(planner, [hand])
    assert _to_final_approach(w)
    asked, t = len(w.requests), w.now
    real = hand.wrist.copy()
    hand.wrist = real + np.array([0.0, 0.03, 0.0])
    w.run(0.3)
    assert w.sim.mode in ("idle", "stopping") and w.ex.held_since is not None
    hand.wrist = real
    assert w.run(15.0, until=lambda w: w.records)
    assert w.records[0].outcome == "success" and w.records[0].backoffs == 0
    assert "grasp" not in [r.kind for r in w.requests[asked:]]  # no new grasp plan: the goal was kept
    resumed = [(at, c) for at, c in w.commands if at > t and c.command_id.startswith("approach") and "-h" in c.trajectory.trajectory_id]
    assert len(resumed) == 1 and w.sim.counts["refused"] == 0
    at, cmd = resumed[0]
    g_end = np.asarray(cmd.trajectory.positions[-1])
    assert float(np.abs(np.asarray(cmd.trajectory.positions[0]) - g_end).max()) > 1e-3  # it had some way to go


def test_a_resumed_approach_stays_on_the_checked_line_and_within_the_limits(planner):
    """The rest of an approach from where the arm stopped on it (30 %, 60 %, 90 % in): its TCP
    stays within the planner's 2 mm of the approach's straight line, it ends where the approach
    ends, and it is rest to rest within the limits the plan was timed to (the Panda's, and an
    FR3's at dynamics factor 0.45), as the robot's driver checks them."""
    from handover.shared.motion import check_trajectory
    from handover.shared.panda import PANDA_LIMITS, planning_limits, tcp_pose

    w = World(planner, [Hand()])
    assert _to_final_approach(w)
    g, ex = w.ex.goal, w.ex
    a = g.planned_approach
    P = np.asarray(a.positions)
    p0, p1 = tcp_pose(P[0])[:3, 3], tcp_pose(P[-1])[:3, 3]
    axis = (p1 - p0) / np.linalg.norm(p1 - p0)
    for limits in (PANDA_LIMITS, planning_limits("fr3", 0.45)):
        g.v_max, g.a_max = limits.v_max, limits.a_max
        for frac in (0.3, 0.6, 0.9):
            g.approach = a
            ex.q = P[int(frac * (len(P) - 1))].copy()
            ex.resume(g)
            traj = g.approach
            assert traj is not a and "-h" in traj.trajectory_id
            assert check_trajectory(traj, ex.q, np.zeros(7), 1e-9, 0.0, limits) is None
            np.testing.assert_allclose(np.asarray(traj.positions[-1]), P[-1], atol=1e-12)
            tcp = np.array([tcp_pose(q)[:3, 3] for q in np.asarray(traj.positions)])
            off = tcp - p0 - np.outer((tcp - p0) @ axis, axis)
            assert float(np.linalg.norm(off, axis=1).max()) < 0.0021, (frac, float(np.linalg.norm(off, axis=1).max()))

def test_stale_perception_stops_the_final_approach(planner):
    hand = Hand()
    w = World(planner, [hand])
    assert _to_final_approach(w)
    hand.visible = False
    t = w.now
    w.run(1.0)
    after = [(at, c) for at, c in w.commands if at >= t]
    stop_at = next(at for at, c in after if c.kind == "stop")
    assert stop_at - t <= TaskerSettings().perception_timeout_s + 2 * DT
    assert not any(_closes(c) for _, c in after)
    assert not any(c.kind == "trajectory" for at, c in after if at > stop_at)
    assert w.sim.mode in ("idle", "stopping")


def test_the_fingers_close_only_around_the_block(planner):
    hand = Hand()
    w = World(planner, [hand])
    assert _to_final_approach(w)
    # the hand slides 1.8 cm across the pads (the TCP's x): inside the watch tolerance, so the
    # approach goes on, but the block is no longer between the fingers when it ends
    x_axis = w.ex.goal.T_grasp[:3, 0]
    t = w.now
    for _ in range(2):
        hand.wrist = hand.wrist + 0.009 * x_axis
        w.tick()
    w.run(3.0, until=lambda w: w.ex.grasp_stage == "close" or w.ex.goal is None)
    w.run(0.3)
    after = [c for at, c in w.commands if at >= t]
    assert not any(_closes(c) for c in after)
    assert w.ex.goal is None


def _closes(c: RobotCommand) -> bool:
    """A gripper command that narrows the fingers (a close, guarded or full)."""
    return c.kind == "gripper" and c.gripper_width < GRIPPER_WIDTH_MAX


def test_the_fingers_close_when_the_block_is_between_them(planner):
    w = World(planner, [Hand()])
    assert _to_final_approach(w)
    assert w.run(5.0, until=lambda w: any(_closes(c) for _, c in w.commands))
    assert w.ex.block_between()
    # guarded: to the block's width less the margin, not to 0 (the nominal 4 cm block here)
    close = next(c for _, c in w.commands if _closes(c))
    s = TaskerSettings()
    assert close.gripper_width == pytest.approx(s.block_size_m - s.close_margin_m, abs=0.004)


def test_a_block_narrower_than_measured_is_closed_on_and_held(planner):
    # measured 7 cm, truly 4 cm: the guarded close (to 5.5 cm) stops on nothing with the block
    # still between the fingers, and the fingers close on until they hold it
    w = World(planner, [Hand(measured_size=0.07)])
    assert w.run(15.0, until=lambda w: w.sim.holding)
    closes = [c.gripper_width for _, c in w.commands if _closes(c)]
    s = TaskerSettings()
    assert closes[:2] == [pytest.approx(0.07 - s.close_margin_m, abs=0.004), s.reclose_m]
    assert w.sim.width == pytest.approx(0.04, abs=1e-3) and "open gripper" not in w.ops()


def test_without_the_second_close_a_block_narrower_than_measured_is_missed(planner):
    w = World(planner, [Hand(measured_size=0.07)], TaskerSettings(reclose_m=0.08))
    assert w.run(15.0, until=lambda w: "open gripper" in w.ops())
    assert not w.sim.holding
    assert all(c.gripper_width == pytest.approx(0.055, abs=0.004) for _, c in w.commands if _closes(c))


def test_stale_perception_near_the_person_plans_no_way_out(planner):
    hand = Hand()
    w = World(planner, [hand])
    assert w.run(15.0, until=lambda w: w.ex.memory["has_obj"])
    hand.visible = False  # the classifier dies with the gripper still at the hand
    t = w.now
    w.run(2.0)
    # the retreat along the checked approach may run (away from the hand); no new path is
    # planned while the robot is blind beside the person
    assert not [r for r in w.requests if r.stamp_ns >= int(t * 1e9)]
    assert w.states[-1].operator == "go to drop" and "perception stale near the person" in w.states[-1].note
    assert w.sim.mode == "idle"
    hand.visible = True
    assert w.run(15.0, until=lambda w: w.records)
    assert w.records[0].outcome == "success"


def test_the_final_approach_is_re_aimed_at_a_hand_that_moved_a_little(planner):
    from handover.shared.panda import tcp_pose

    hand = Hand()
    w = World(planner, [hand])
    assert w.run(8.0, until=lambda w: w.operator == "follow plan")
    hand.wrist = hand.wrist + np.array([0.0, 0.012, 0.0])  # 1.2 cm: inside the 2 cm watch
    assert w.run(8.0, until=lambda w: w.ex.motion is not None and w.ex.motion.purpose == "approach")
    g = w.ex.goal
    assert g.approach is not g.planned_approach and "-r" in g.approach.trajectory_id
    shift = tcp_pose(np.asarray(g.approach.positions[-1]))[:3, 3] - tcp_pose(np.asarray(g.planned_approach.positions[-1]))[:3, 3]
    np.testing.assert_allclose(shift, [0.0, 0.012, 0.0], atol=0.002)
    np.testing.assert_allclose(np.asarray(g.approach.positions[0]), np.asarray(g.planned_approach.positions[0]), atol=1e-9)
    assert w.run(15.0, until=lambda w: w.records)
    assert w.sim.counts["refused"] == 0 and w.records[0].outcome == "success"


def test_a_re_aimed_approach_keeps_to_the_limits_the_plan_was_timed_to():
    """Planned for an FR3 at dynamics factor 0.45 (4.5 rad/s^2 on every joint, PlanResult.timing_limits;
    the factor keeps its speeds within this world's robot_sim, a Panda), the re-aimed approach
    stays within those limits: the Franka driver's check at that factor takes it."""
    from handover.shared.motion import check_trajectory
    from handover.shared.panda import planning_limits
    from handover.shared.settings import PlannerSettings

    hand = Hand()
    limits = planning_limits("fr3", 0.45)
    w = World(Planner(PlannerSettings(robot_model="fr3", dynamics_factor=0.45)), [hand])
    assert w.run(8.0, until=lambda w: w.operator == "follow plan")
    hand.wrist = hand.wrist + np.array([0.0, 0.015, 0.0])
    assert w.run(8.0, until=lambda w: w.ex.motion is not None and w.ex.motion.purpose == "approach")
    g = w.ex.goal
    assert "-r" in g.approach.trajectory_id and np.allclose(g.a_max, limits.a_max)
    P = np.asarray(g.approach.positions)
    assert check_trajectory(g.approach, P[0], np.zeros(7), 1e-6, 0.02, limits) is None


def test_a_block_lost_with_the_robot_ends_the_trial_as_a_drop_and_the_next_block_is_planned_for(planner):
    """robot_sim killed while carrying the block (tests/test_faults.py): the restarted robot holds
    nothing. The trial ends as object_drop, and the grasp it was taken with ends with it: kept,
    it stayed "reached" and Follow plan was done at once every tick, with nothing sent."""
    w = World(planner, [Hand()])
    assert w.run(15.0, until=lambda w: w.operator == "go to drop" and w.sim.holding)
    w.sim = RobotSim()  # the restarted robot: at home, gripper open, holding nothing
    asked = len(w.requests)
    assert w.run(3.0, until=lambda w: w.records)
    assert w.records[0].outcome == "object_drop" and w.ex.goal is None
    assert w.run(20.0, until=lambda w: len(w.records) > 1), w.ops()[-8:]
    assert [r.kind for r in w.requests[asked:]][:1] == ["grasp"]  # a new plan for the block still held out
    assert w.records[1].outcome == "success"
