"""The nine operators of Yang et al. 2020 (their Table II), in descending priority.

Each policy is a function of the executive (``handover.services.tasker.core.Executive``), which offers
the few actions a policy needs: ``halt`` (stop the arm smoothly), ``move`` (run a trajectory and
report its progress), ``grip`` (set the gripper), ``go_joint`` (plan to a joint goal and go),
``request_grasp_plan`` / ``take_reply`` (the planner) and the trial's counters. Policies are
called every tick their operator is chosen and must be idempotent: they look at what was
already sent and what the robot reports, never assume a command took effect.

Preconditions are the paper's, with two guards of ours, both ``not has_obj``:

- **Wait for human** ``not has_obj and not (stable and hand_over_table and hand_has_obj)``.
  Read literally, the paper's table puts Wait above Go to drop, so a robot holding the block
  would freeze as soon as the person's hand is empty (hand_has_obj false), which is the normal
  case right after a handover. The text means the robot to go on and drop the block.
- **Avoid human** ``too_close_to_hand and not in_approach_region and not has_obj``. Right after
  the grasp the gripper is within 20 cm of the hand by construction; once it retreats out of
  the cone, the literal table would send it home with the block instead of to the drop. With
  the block, Go to drop *is* the retreat, planned collision-free around the tracked arm.

Effects (L_E) are on the executive's memory predicates: has_obj, has_goal, has_feasible_goals.
Run conditions (L_R) matter for the one blocking operator, Grasp object: it needs a live robot
(``robot_ok``); everything else is re-chosen every tick anyway. Unlike the paper's, our Grasp
object watches its final approach (see :func:`grasp_object`).

Never on stale data. ``hand_has_obj`` needs a fresh, certain estimate (the entropy gate, in
handover.services.tasker.perception), so Wait for human stops Follow plan when perception goes
stale or unsure; ``Executive.move`` refuses and stops any motion toward the person (follow,
approach) while no estimate is fresh; Grasp object stops on its own watch; and ``go_joint``
(Go to drop, Avoid human, Wait's way home) plans no new path blind beside the person, where a
plan without a fresh body frame would ignore them. Retreats along an approach already checked
still run: they leave the person's space the way they came in.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from handover.services.tasker.rlds import Operator, P, Status
from handover.shared.panda import GRIPPER_WIDTH_MAX, Q_HOME

if TYPE_CHECKING:
    from handover.services.tasker.core import Executive

RUNNING, DONE, FAILED = Status.RUNNING, Status.DONE, Status.FAILED

PREDICATES = {
    "stable", "hand_over_table", "hand_has_obj", "too_close_to_hand", "in_approach_region", "has_goal",
    "is_goal_valid", "has_feasible_goals", "has_obj", "gripper_fully_closed", "at_drop_position", "robot_ok",
}
"""Every predicate of the logical state (robot_ok is ours: a robot state is arriving)."""
MEMORY = {"has_obj", "has_goal", "has_feasible_goals"}
"""Predicates set by operators' effects, not computed from observations."""


# -- policies ------------------------------------------------------------------------------------


def open_gripper(x: Executive) -> Status:
    """The gripper closed as far as it was sent (all the way, or to the guarded width of
    :meth:`Executive.close_width`) and holds nothing: there was nothing in it. Believe so at once (has_obj
    false) and open; the recovery (backing off, replanning) is the next operators' job."""
    x.note = "closed on nothing: opening, recovering"
    x.grip(GRIPPER_WIDTH_MAX)
    x.discard_goal("the gripper closed on nothing")
    return DONE


def wait_for_human(x: Executive) -> Status:
    """Stop and wait at home for a stable hand holding the block over the table. Away from home
    for ``home_after_s`` with perception alive (someone is there but not presenting), go home,
    and at once when the hand is hidden from the camera (the arm is likely what hides it, and
    standing still there keeps it hidden); with perception stale, stay stopped: never move on
    stale data."""
    x.note = "waiting for a stable hand holding the block over the table"
    if not x.halt(keep=("home",)):
        return RUNNING
    if not x.motion_active("home"):
        x.open_if_empty()
    if x.at_home():
        return RUNNING
    if x.motion_active("home") or (x.perception_fresh() and (x.hand_hidden() or x.now - x.last_presented >= x.s.home_after_s)):
        x.note = "waiting; going home"
        x.go_joint(Q_HOME, "home")
    return RUNNING


def avoid_human(x: Executive) -> Status:
    """A hand within 20 cm outside the approach cone: back off to home."""
    x.note = "too close to a hand: backing off home"
    r = x.retreat
    if r is not None:  # a grasp just failed with the fingers around the hand: out the way it came in first
        if x.motion_active("retreat") or x.at_start(r) or (x.motion is not None and x.motion.trajectory_id == r.trajectory_id):
            x.note = "too close to a hand: backing out along the approach"
            status = x.move(r, "retreat")
            if status is RUNNING:
                return RUNNING
        x.retreat = None
    if x.at_home() and not x.motion_active("home"):
        return DONE
    if not x.halt(keep=("home",)):
        return RUNNING
    status = x.go_joint(Q_HOME, "home")
    return DONE if status is DONE else RUNNING


def drop_object(x: Executive) -> Status:
    """At the drop configuration with the block: open, and the handover is done."""
    x.note = "dropping the block"
    if not x.halt():
        return RUNNING
    if x.grip(GRIPPER_WIDTH_MAX) is not DONE:
        return RUNNING
    x.finish("success")
    x.discard_goal("done")
    x.discard_goals("done")
    return DONE


def go_to_drop(x: Executive) -> Status:
    """Retreat along the approach (a path already checked), then plan to the drop and go."""
    goal = x.goal
    if goal is not None and goal.grasped and not goal.retreated:
        x.note = "retreating along the approach"
        status = x.move(goal.retreat, "retreat")
        if status is RUNNING:
            return RUNNING
        goal.retreated = True  # done, or refused / stopped: plan to the drop from where it is
    x.note = "going to the drop"
    status = x.go_joint(None, "drop")
    return DONE if status is DONE else RUNNING


def grasp_object(x: Executive) -> Status:
    """Blocking, and watched from the standoff in: open fully, finish the path to the standoff if
    the robot entered the region before reaching it, move in along the approach, close.

    The paper's Grasp object runs open loop once started. Ours watches every tick from the
    standoff on (``Executive.watch``): with perception stale, the classification uncertain, the
    block gone, or the block more than ``watch_tolerance_m`` from where the approach aims, the
    arm stops and the goal is given up (Avoid human then backs off). A palm that moved holds the
    arm still first, for up to ``watch_hold_s`` (``Executive.hold``): back within the tolerance,
    the approach goes on from where the arm stopped (``Executive.resume``). Within the tolerance the
    approach is re-aimed at the fresh block before it starts (``Executive.retarget``). The
    fingers close only when perception puts the block between them (``Executive.block_between``):
    closing on a hand that moved away closes on nothing, or on its fingers. And they close only
    as far as the block's expected width less ``close_margin_m`` (``Executive.close_width``):
    a block that is not where perception put it is missed, and the fingers stop short of the
    person's fingers behind it. The margin shortens the sweep; it does not make up for a block
    placed wrong (bench, seed 0, 100 attentive trials, with it and the finger obstacles: 6 of
    the 15 first touches still came as the fingers closed, on blocks misplaced by up to 3.6 cm).
    Where the fingers stop at that width on nothing and perception still puts the block between
    them, they close on to ``reclose_m``: the block was narrower than measured (the box fit
    overestimates it by up to 3.9 cm where it takes in the fingers beside it), and without this
    every attempt on such a hand missed the same way until the trial timed out."""
    goal = x.goal
    if goal is None:
        return FAILED
    if x.grasp_stage == "open":
        x.note = "grasp: opening"
        if x.robot.gripper_width >= x.s.open_m and not x.robot.gripper_moving:
            x.grasp_stage = "standoff"
        else:
            x.grip(GRIPPER_WIDTH_MAX)
            return RUNNING
    if x.grasp_stage == "standoff":
        x.note = "grasp: to the standoff"
        status = x.follow_goal()
        if status is FAILED:
            return FAILED
        if status is RUNNING:
            return RUNNING
        x.grasp_stage = "approach"
    if x.grasp_stage == "approach":
        verdict = x.watched(goal)
        if verdict is not None:
            return verdict
        if x.motion is None or x.motion.purpose != "approach":
            x.retarget(goal)  # not sent yet: aim at the block where it is now
            x.resume(goal)  # and after a hold, go on from where the arm stopped
        x.note = "grasp: moving in"
        status = x.move(goal.approach, "approach")
        if status is FAILED:
            goal.spoiled = "the approach was refused or stopped"
            return FAILED
        if status is RUNNING:
            return RUNNING
        x.grasp_stage = "close"
    target = x.close_width(goal) if x.close_target is None else x.close_target
    closing = x.grasp_stage == "close" and x.gripper is not None and x.gripper.width == target
    if not closing:  # once the fingers are on their way, they finish
        verdict = x.watched(goal)
        if verdict is not None:
            return verdict
        if not x.block_between():
            return x.stop_grasp("the block is not between the fingers")
    x.note = "grasp: closing"
    x.close_target = target
    if x.grip(target) is not DONE:
        return RUNNING
    if not x.robot.gripper_holding and target > x.s.reclose_m + 1e-3 and x.block_between():
        # Stopped at the guarded width on nothing, with the block still between the fingers as
        # perceived now: the block is narrower than measured (the box fit takes in the fingers
        # along its faces), so close on; nothing but the block is between the pads.
        x.note = "grasp: closing on: the block is narrower than measured"
        x.close_target = x.s.reclose_m
        x.grip(x.s.reclose_m)
        return RUNNING
    goal.grasped = True
    if x.robot.gripper_holding:
        x.trial_event("grasp_held")
    return DONE


def follow_plan(x: Executive) -> Status:
    """Run the goal's trajectory to the standoff."""
    x.note = "following the plan to the standoff"
    return x.follow_goal()


def find_plan(x: Executive) -> Status:
    """Adopt the planned path to the best feasible goal, or plan again from here."""
    goals = x.goals
    res = goals.result
    if res.ok and not goals.used and res.approach is not None and res.chosen is not None \
            and any(c.index == res.chosen and c.grasp_pose and c.standoff_pose for c in res.candidates) \
            and x.at_start(res.trajectory):
        x.adopt(goals)
        return DONE
    if goals.tries >= x.s.find_plan_tries:
        x.discard_goals("no path to any feasible goal")
        return FAILED
    x.note = "planning a path to the feasible goals from here"
    if not x.halt():
        return RUNNING
    reply = x.take_reply("grasp")
    if reply is not None:
        x.receive_goals(reply, tries=goals.tries + 1)
        return RUNNING
    if not x.plan_pending("grasp"):
        x.request_grasp_plan()
    return RUNNING


def find_feasible_goals(x: Executive) -> Status:
    """Ask for the ten candidates of the method's base grasp at the estimated block pose."""
    x.note = "finding feasible grasps"
    if not x.halt():
        return RUNNING
    reply = x.take_reply("grasp")
    if reply is not None:
        return DONE if x.receive_goals(reply, tries=1) else FAILED
    if not x.plan_pending("grasp") and x.now - x.plan_failed_at >= x.s.plan_retry_s:
        x.request_grasp_plan()
    return RUNNING


def _enter_grasp(x: Executive) -> None:
    x.grasp_stage = "open"
    x.held_since = None
    x.trial_event("grasp_started")


def _enter_avoid(x: Executive) -> None:
    x.trial_event("backoff")


OPERATORS: list[Operator] = [
    Operator("open gripper", P("has_obj") & P("gripper_fully_closed"), open_gripper, effects={"has_obj": False}),
    Operator("wait for human", ~P("has_obj") & ~(P("stable") & P("hand_over_table") & P("hand_has_obj")), wait_for_human),
    Operator("avoid human", P("too_close_to_hand") & ~P("in_approach_region") & ~P("has_obj"), avoid_human,
             on_enter=_enter_avoid),
    Operator("drop object", P("at_drop_position") & P("has_obj"), drop_object, effects={"has_obj": False}),
    Operator("go to drop", P("has_obj"), go_to_drop),
    Operator("grasp object", P("in_approach_region") & P("has_goal") & P("is_goal_valid"), grasp_object,
             run_conditions=P("robot_ok"), effects={"has_obj": True}, blocking=True, on_enter=_enter_grasp),
    Operator("follow plan", P("has_goal") & P("is_goal_valid"), follow_plan),
    Operator("find plan", P("has_feasible_goals"), find_plan, effects={"has_goal": True}),
    Operator("find feasible goals", P("stable") & P("hand_over_table") & P("hand_has_obj"), find_feasible_goals,
             effects={"has_feasible_goals": True}),
]
"""The operators in the paper's priority order (first = highest)."""
