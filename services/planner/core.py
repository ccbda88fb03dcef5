"""The planner's pure core: ``Planner.plan(PlanRequest) -> PlanResult``.

No bus, no threads, no clock but its own time budget (``time.perf_counter``). One Planner
owns pinocchio scratch data (IK, collision scenes), so it serves one thread at a time; the
service gives it a worker thread of its own.

A request, by kind:

- ``grasp``: the base grasp of the request's method (see candidates), its ten candidates,
  each evaluated (IK, collision, camera occlusion) until the budget runs out; the feasible
  ones sorted by joint distance of their standoff from ``q_start``; then for each in that order
  the straight approach (standoff -> grasp, inside the cone) and RRT-Connect to the standoff,
  the first that succeeds is chosen. When none of the ten can be planned (and
  ``settings.widen``), the widened set (candidates.widened_poses: steeper and sideways tilts,
  small turns, the short standoff), best first, each evaluated and planned in turn until the
  first succeeds: it costs nothing when the ten suffice, and stops as soon as one plans.
  With the request's ``keep_out`` (the executive's back-off rule, handover.shared.approach_region),
  a path to the standoff that takes the TCP within ``keep_out.radius_m`` of a hand outside the
  candidate's approach region refuses the candidate after ``settings.keep_out_tries`` searches
  (1 by default): the executive would back off from such a path part way along it.
  ``trajectory`` goes to the standoff, ``approach`` from there to the grasp. The others keep
  their outcome (``ok``: feasible, not needed). The block's size is ``object_size`` when the
  request has one (it also resizes the obstacle named block), else that obstacle's, else a
  4 cm cube: it sets the grasp's depth and, for ours, the opening each candidate needs (a
  candidate whose closing axis crosses more block than the fingers open around is refused).
  When nothing could be planned, ``advice`` says what the person could do, from what stopped
  the candidates (candidates.blame and candidates.advice).
- ``drop``: a joint-space plan to ``Q_DROP``.
- ``joint``: a joint-space plan to ``q_goal``.

A joint plan that starts within ``settings.leave_m`` of the hand's obstacles begins with a
straight TCP line away from the hand (services.planner.leave).

Semantic problems with a request (a start outside the joint limits, a grasp request of method
ours without a label or hand pose, an empty-hand class, a block obstacle far from
object_pose, a malformed obstacle) raise ValueError naming the problem: the service turns it
into an error reply. Failures of planning itself (start in collision, nothing feasible, no
path, the budget spent) are an ``ok=False`` result whose ``failure`` code says which (see
handover.shared.messages ``PlanFailure``) and whose ``error`` says why in words.
"""

from __future__ import annotations

import time
import uuid

import numpy as np

from handover.services.planner import timing
from handover.services.planner.approach import straight_approach
from handover.services.planner.candidates import (
    Candidate,
    advice,
    blame,
    evaluate,
    feasible_goals,
    handpose_grasp,
    obstacle_group,
    ours_grasp,
    simple_grasp,
    widened_candidates,
)
from handover.services.planner.ik import IKSolver
from handover.services.planner.leave import leave_line
from handover.services.planner.rrt import plan as plan_joint
from handover.services.planner.scene import (
    BLOCK,
    build_scene,
    camera_position,
    group_checks,
    obstacle_center,
    with_block_size,
)
from handover.shared.approach_region import breaks_keep_out_many
from handover.shared.geometry import pose_matrix
from handover.shared.messages import Box, KeepOut, PlanFailure, PlanRequest, PlanResult, TimingLimits
from handover.shared.panda import GRIPPER_WIDTH_MAX, planning_limits
from handover.shared.seeding import derive_seed
from handover.shared.settings import PlannerSettings
from handover.shared.taxonomy import GRASP_DEPTH_MIN, HOLDING_CLASSES, NOMINAL_BLOCK, extent_along

Q_DROP = np.array([-0.951, 0.003, 0.0, -2.28, 0.0, 2.283, 0.785])
"""The drop configuration: TCP at (0.30, -0.42, 0.25) m in panda_link0, gripper pointing down.
Beside the robot on its right (-y), 25 cm over the table: away from where the person stands
(+x) and from the side the person's right hand offers from (+y), low enough that the block
does not bounce off the table. Found by IK from Q_HOME with joint 1 turned to the spot."""
Q_DROP.setflags(write=False)
LIMIT_TOL = 1e-3
"""A start this close (rad) outside a joint limit is clipped in (encoder noise), farther is refused."""
MAX_OBSTACLES = 256
"""More obstacles than this is not a scene the body tracker makes: refused."""
BLOCK_TOL = 0.05
"""object_pose must lie within this distance (m) of the obstacle named block, when there is one."""
MIN_SEARCH_S = 0.02
"""Smallest slice of time worth giving RRT-Connect."""


class Planner:
    """Plans for one Panda; one thread at a time (it owns scratch data)."""

    def __init__(self, settings: PlannerSettings | None = None):
        self.settings = settings or PlannerSettings()
        self.limits = planning_limits(self.settings.robot_model, self.settings.dynamics_factor)
        """What every plan keeps to: the arm's joint range within the kinematic model's, and its
        velocity, acceleration and jerk at the dynamics factor (``robot_model``: the Panda, or an
        FR3 as franky-sim simulates; the Franka driver checks the same limits)."""
        self.ik = IKSolver(self.settings.ik_seeds, self.settings.seed, limits=self.limits)
        self._seed = self.settings.seed
        self._searches = 0

    # -- entry point ---------------------------------------------------------------------------

    def plan(self, request: PlanRequest) -> PlanResult:
        """Answer one request within its time budget (capped by settings.max_budget_s)."""
        t0 = time.perf_counter()
        budget = min(request.time_budget_s, self.settings.max_budget_s)
        deadline = t0 + budget
        # every random draw of this request follows from the request alone (shared/seeding.py)
        self._seed, self._searches = derive_seed(self.settings.seed, request.request_id, request.stamp_ns), 0
        self.ik.reseed(self._seed)
        q_start = self._joint_vector(request.q_start, "q_start")
        if len(request.obstacles) > MAX_OBSTACLES:
            raise ValueError(f"{len(request.obstacles)} obstacles: more than {MAX_OBSTACLES} is not a scene")
        if request.kind == "grasp":
            result = self._grasp(request, q_start, deadline)
        else:
            goal = Q_DROP if request.kind == "drop" else self._joint_vector(request.q_goal, "q_goal")
            result = self._to_joint(request, q_start, goal, deadline)
        if result.ok:  # what the trajectories were timed to, for whoever corrects them (the executive's re-aim)
            result.timing_limits = TimingLimits(v_max=tuple(float(v) for v in self.limits.v_max),
                                                a_max=tuple(float(v) for v in self.limits.a_max))
        result.planning_time_s = time.perf_counter() - t0
        return result

    # -- helpers -------------------------------------------------------------------------------

    def _joint_vector(self, q, what: str) -> np.ndarray:
        arr = np.asarray(q, dtype=float)
        lo, hi = self.limits.q_min, self.limits.q_max
        bad = np.flatnonzero((arr < lo - LIMIT_TOL) | (arr > hi + LIMIT_TOL))
        if bad.size:
            i = int(bad[0])
            model = f" ({self.limits.label})" if self.limits.label else ""
            raise ValueError(f"{what}: joint {i + 1} = {arr[i]:.4f} rad is outside its limits{model} "
                             f"[{lo[i]:.4f}, {hi[i]:.4f}]")
        return np.clip(arr, lo, hi)

    def _scene(self, request: PlanRequest, target: np.ndarray | None):
        s = self.settings
        return build_scene(list(request.obstacles), s.padding_m, camera_position(request), target,
                           s.sight_margin_m, s.sight_radius_m)

    def _timed(self, path: np.ndarray, tag: str):
        L = self.limits
        return timing.parameterize(path, dt=self.settings.sample_dt_s, max_velocity=L.v_max, max_acceleration=L.a_max,
                                   max_jerk=L.j_max, trajectory_id=f"{tag}-{uuid.uuid4().hex[:8]}")

    def _search(self, scene, qa, qb, deadline: float):
        left = deadline - time.perf_counter()
        self._searches += 1
        return plan_joint(scene, qa, qb, max(0.0, left), self.settings.motion_resolution_m,
                          min(self.settings.simplify_s, max(0.0, left)), GRIPPER_WIDTH_MAX,
                          seed=derive_seed(self._seed, self._searches) % 2**31, limits=self.limits)

    # -- joint goals ---------------------------------------------------------------------------

    def _to_joint(self, request: PlanRequest, q_start: np.ndarray, goal: np.ndarray, deadline: float) -> PlanResult:
        """RRT-Connect to ``goal``; from beside a hand, after a straight line away from it
        (services.planner.leave), or the plain plan when no line leaves or none goes on from it."""
        s = self.settings
        scene = self._scene(request, None).full
        lead = None
        if s.leave_m > 0:
            lead = leave_line(self.ik, list(request.obstacles), s.padding_m, q_start, s.leave_m, s.motion_resolution_m)
        res = self._search(scene, q_start if lead is None else lead[-1], goal, deadline)
        if not res.ok and lead is not None:
            lead, res = None, self._search(scene, q_start, goal, deadline)
        if not res.ok:
            return PlanResult(stamp_ns=request.stamp_ns, cell=request.cell, request_id=request.request_id, ok=False,
                              failure=_joint_failure(scene, q_start, goal), error=f"no {request.kind} plan: {res.reason}")
        path = res.path if lead is None else np.vstack([lead[:-1], res.path])
        return PlanResult(stamp_ns=request.stamp_ns, cell=request.cell, request_id=request.request_id, ok=True,
                          trajectory=self._timed(path, request.kind))

    # -- grasps --------------------------------------------------------------------------------

    def base_grasp(self, request: PlanRequest) -> np.ndarray:
        """The 4x4 grasp frame the ten candidates rotate, by method (see candidates)."""
        T_obj = pose_matrix(request.object_pose)
        blocks = [ob for ob in request.obstacles if ob.name == BLOCK]
        for ob in blocks:
            gap = float(np.linalg.norm(obstacle_center(ob) - T_obj[:3, 3]))
            if gap > BLOCK_TOL:
                raise ValueError(f"object_pose is {gap:.3f} m from the obstacle named {BLOCK!r}: "
                                 f"they must describe the same block")
        if request.method == "simple":
            return simple_grasp(T_obj[:3, 3])
        if request.hand_pose is None:
            raise ValueError(f"method {request.method!r} needs hand_pose (the wrist frame in panda_link0)")
        T_wrist = pose_matrix(request.hand_pose)
        if request.method == "handpose":
            return handpose_grasp(T_wrist, T_obj[:3, 3])
        if request.label is None:
            raise ValueError("method 'ours' needs label (the grasp class)")
        if request.label not in HOLDING_CLASSES:
            raise ValueError(f"label {request.label!r} is an empty-hand class: there is no block to take")
        size = request.object_size
        if size is None:
            size = next((ob.size for ob in blocks if isinstance(ob, Box)), None)
        side = getattr(request, "side", None) or "right"
        return ours_grasp(request.label, T_wrist, T_obj, size, side)

    def _lead_in(self, scene, cand: Candidate) -> tuple[np.ndarray, float] | None:
        """(joint waypoints, length) from a lead-in pose farther back along the approach axis
        than the standoff to the standoff, on the straight line and collision-free, or None
        when there is no such line. ``lead_in_m`` is tried first, then half of it.

        Why: the executive backs off whenever the TCP comes within ``too_close_m`` (20 cm) of a
        hand outside the approach region, and the standoff itself lies within 20 cm of the
        palm. A path searched straight to the standoff arrives from any side and crosses that
        zone outside the region (seen in the closed-loop bench: pinch-side approaches backed
        off, replanned and backed off again until the trial timed out). Searched to the lead-in
        instead, the path's last stretch runs inside the approach region, as the paper's
        "follow plan, then grasp inside the cone" intends. Why half as a second try: under a
        block held low in a lifting or pinch-top grasp the full line from below ends in the
        table, and 6 cm still takes the path's end out of the 20 cm zone (the standoff lies
        15-17 cm under the palm there)."""
        s = self.settings
        axis = cand.grasp[:3, 3] - cand.standoff[:3, 3]
        axis /= max(float(np.linalg.norm(axis)), 1e-9)
        for length in (s.lead_in_m, 0.5 * s.lead_in_m):
            T_lead = cand.standoff.copy()
            T_lead[:3, 3] = cand.standoff[:3, 3] - length * axis
            out = straight_approach(self.ik, scene, cand.q_standoff, cand.standoff, T_lead, s.approach_step_m,
                                    s.approach_cone_deg, s.motion_resolution_m)
            if out.ok:
                return out.path[::-1].copy(), length
        return None

    def block(self, request: PlanRequest) -> tuple[np.ndarray, np.ndarray] | None:
        """(axes 3x3, full extents) of the block: ``object_size`` when the request has one, else
        the size of the box named block, else None (the planner then assumes taxonomy's 4 cm)."""
        size = request.object_size
        if size is None:
            size = next((ob.size for ob in request.obstacles if ob.name == BLOCK and isinstance(ob, Box)), None)
        if size is None:
            return None
        return pose_matrix(request.object_pose)[:3, :3], np.asarray(size, dtype=float)

    def _grasp(self, request: PlanRequest, q_start: np.ndarray, deadline: float) -> PlanResult:
        s = self.settings
        base = self.base_grasp(request)
        obstacles = with_block_size(list(request.obstacles), request.object_size)
        eye = camera_position(request)
        scene = build_scene(obstacles, s.padding_m, eye, np.array(request.object_pose.position, dtype=float),
                            s.sight_margin_m, s.sight_radius_m)
        reply = {"stamp_ns": request.stamp_ns, "cell": request.cell, "request_id": request.request_id}
        if scene.full.collides(q_start, GRIPPER_WIDTH_MAX):
            return PlanResult(**reply, ok=False, failure="start_in_collision",
                              error="start configuration in collision with the scene or itself")
        # only ours models the block: the baselines ignore how it is held (the paper's point), so
        # they never refuse a grasp for the block's width
        block = self.block(request) if request.method == "ours" else None
        if request.method == "ours" and block is None:
            block = (pose_matrix(request.object_pose)[:3, :3], np.full(3, NOMINAL_BLOCK))

        def over() -> bool:
            return time.perf_counter() >= deadline

        cands = feasible_goals(base, q_start, self.ik, scene, s.standoff_m, deadline=over, block=block)
        plan = _Search(self, scene, q_start, deadline, request.keep_out)
        plan.offer(sorted((c for c in cands if c.feasible), key=lambda c: c.distance))
        plan.finish()
        if plan.chosen is None and s.widen and not over():
            # the ten are all blocked: the widened set, best first, one at a time, until one plans
            wide = widened_candidates(base, s.standoff_m, s.short_standoff_m, first_index=len(cands),
                                      shallow_m=_shallower(base, block, pose_matrix(request.object_pose)))
            for cand in wide:
                if plan.chosen is not None or over():
                    break
                evaluate(cand, q_start, self.ik, scene, block=block)
                if cand.feasible:
                    plan.offer([cand])
            plan.finish()
            tried = [c for c in wide if c.outcome != "not_tried" or c.feasible]
            cut = len(tried) < len(wide) and plan.chosen is None
            cands += tried
            if cut:  # the budget ran out inside the widened set: say so, with the rest untried
                cands.append(wide[len(tried)])
                wide[len(tried)].detail = "time budget spent before this widened candidate (and the rest)"
        for c in cands:
            if plan.chosen is not None and c is not plan.chosen and c.outcome == "ok":
                c.detail = f"feasible; candidate {plan.chosen.index} was chosen"
        outcomes = [c.message() for c in cands]
        if plan.chosen is None:
            counts = {}
            for c in cands:
                counts[c.outcome] = counts.get(c.outcome, 0) + 1
            summary = ", ".join(f"{n} {k}" for k, n in sorted(counts.items()))
            blame(cands, group_checks(obstacles, s.padding_m, obstacle_group))
            return PlanResult(**reply, ok=False, failure=_grasp_failure(cands),
                              error=f"no candidate could be planned ({summary})", candidates=outcomes,
                              advice=advice(cands, float(base[2, 2])))
        return PlanResult(**reply, ok=True, trajectory=self._timed(plan.to_standoff, "standoff"),
                          approach=self._timed(plan.approach, "approach"), chosen=plan.chosen.index,
                          candidates=outcomes)


class _Search:
    """Plans to feasible candidates in the order offered, until one succeeds: for each, the
    straight approach (standoff -> grasp, inside the cone), the lead-in (see
    ``Planner._lead_in``) and RRT-Connect to its start. Candidates with an approach but no
    lead-in wait in reserve and are searched to only by ``finish``, when none with a lead-in
    could be: entering the cone from outside the hand's 20 cm zone is worth more than the
    nearer goal."""

    def __init__(self, planner: Planner, scene, q_start: np.ndarray, deadline: float, keep_out: KeepOut | None = None):
        self.p, self.scene, self.q_start, self.deadline = planner, scene, q_start, deadline
        self.keep_out = keep_out
        self.chosen: Candidate | None = None
        self.to_standoff = self.approach = None
        self.unled: list[tuple[Candidate, np.ndarray]] = []

    def _spent(self, cand: Candidate) -> bool:
        if self.deadline - time.perf_counter() < MIN_SEARCH_S:
            cand.outcome, cand.detail = "not_tried", "feasible, but the time budget was spent before planning it"
            return True
        return False

    def _search(self, cand: Candidate, ap: np.ndarray, led: tuple[np.ndarray, float] | None) -> bool:
        lead = None if led is None else led[0]
        tries = self.p.settings.keep_out_tries if self.keep_out is not None else 0
        for attempt in range(max(1, tries)):
            res = self.p._search(self.scene.full, self.q_start, cand.q_standoff if lead is None else lead[0], self.deadline)
            if not res.ok:
                cand.outcome, cand.detail = "plan_failed", res.reason
                return False
            path = res.path if lead is None else np.vstack([res.path, lead[1:]])
            if tries == 0 or keeps_out(path, self.keep_out, cand.standoff[:3, 3], cand.grasp[:3, 3]):
                break
            if attempt < tries - 1 and self._spent(cand):  # the budget is gone: not_tried, says _spent
                return False
            if attempt == tries - 1:
                cand.outcome = "plan_failed"
                found = "the path" if tries == 1 else f"every path ({tries})"
                cand.detail = (f"{found} to the standoff passes within {self.keep_out.radius_m:.2f} m of a hand outside "
                               "the approach region, where the executive backs off")
                return False
        self.chosen, self.approach = cand, ap
        self.to_standoff = path
        cand.detail = "chosen" + (" (straight line)" if res.direct else f" (RRT-Connect, {len(res.path)} waypoints)") \
            + ("" if led is None else f", then {led[1]:.2f} m straight in along the approach")
        return True

    def offer(self, order: list[Candidate]) -> None:
        s = self.p.settings
        for cand in order:
            if self.chosen is not None or self._spent(cand):
                continue
            ap = straight_approach(self.p.ik, self.scene.grasp, cand.q_standoff, cand.standoff, cand.grasp,
                                   s.approach_step_m, s.approach_cone_deg, s.motion_resolution_m)
            if not ap.ok:
                cand.outcome, cand.detail = "plan_failed", f"approach: {ap.reason}"
                continue
            lead = self.p._lead_in(self.scene.full, cand) if s.lead_in_m > 0 else None
            if lead is None and s.lead_in_m > 0:
                cand.detail = "feasible, no straight lead-in: kept in reserve"
                self.unled.append((cand, ap.path))
                continue
            self._search(cand, ap.path, lead)

    def finish(self) -> None:
        """Search to the reserve, in the order it was kept, unless a candidate was chosen."""
        for cand, ap in self.unled:
            if self.chosen is None and not self._spent(cand):
                self._search(cand, ap, None)
        self.unled = []


KEEP_OUT_STEP_RAD = 0.02
"""Joint step (rad, largest joint) between the TCP positions a path's keep-out check tests: about
2 cm of TCP travel at the Panda's reach, against a 20 cm zone."""


def keeps_out(path: np.ndarray, keep_out: KeepOut, standoff: np.ndarray, grasp: np.ndarray) -> bool:
    """The joint path never takes the TCP where the executive would back off
    (handover.shared.approach_region) from a candidate with these standoff and grasp positions. Where the path
    starts in such a place (the robot is there already), only its later return to one counts."""
    from handover.services.planner.kinematics import tcp_pose  # here: importing the planner must not load numba

    hands = np.asarray(keep_out.hands, dtype=float).reshape(-1, 3)
    if len(hands) == 0:
        return True
    qs = []
    for qa, qb in zip(path[:-1], path[1:]):
        n = max(1, int(np.ceil(float(np.max(np.abs(qb - qa))) / KEEP_OUT_STEP_RAD)))
        qs.append(qa + (np.arange(n) / n)[:, None] * (qb - qa))
    T = np.stack([tcp_pose(q) for q in np.vstack(qs)])
    bad = breaks_keep_out_many(T[:, :3, 3], T[:, :3, 2], hands, keep_out.radius_m, standoff,
                               grasp, keep_out.cone_deg, keep_out.reach_m, keep_out.slack_m, keep_out.angle_deg)
    left = np.flatnonzero(~bad)
    return len(left) == 0 or not bad[left[0]:].any()


def _shallower(base: np.ndarray, block: tuple[np.ndarray, np.ndarray] | None, T_obj: np.ndarray) -> float:
    """How far the base grasp may back out along its approach and still be GRASP_DEPTH_MIN past
    the face it meets (0 without a block: the baselines, whose depth means nothing)."""
    if block is None:
        return 0.0
    z = base[:3, 2]
    deep = extent_along(block[0], block[1], z)
    depth = 0.5 * deep - float((T_obj[:3, 3] - base[:3, 3]) @ z)
    return max(0.0, depth - GRASP_DEPTH_MIN)


def _joint_failure(scene, q_start: np.ndarray, goal: np.ndarray) -> PlanFailure:
    """Why a joint-space search found nothing: an end in collision (the search's own first
    checks, at the same width), else no path within the budget."""
    if scene.collides(q_start, GRIPPER_WIDTH_MAX):
        return "start_in_collision"
    if scene.collides(goal, GRIPPER_WIDTH_MAX):
        return "goal_in_collision"
    return "no_path"


def _grasp_failure(cands: list[Candidate]) -> PlanFailure:
    """Why no candidate was chosen: some were never evaluated or tried (the budget ran out),
    else some were feasible but none could be reached, else none was feasible."""
    if any(c.outcome == "not_tried" for c in cands):
        return "timeout"
    if any(c.feasible for c in cands):
        return "no_path"
    return "no_feasible_goal"
