"""Joint-space motion planning: RRT-Connect (OMPL) with simplification, and motion checks.

Motion validation. OMPL checks a motion by testing states along it every
``resolution * max_extent`` in joint space (Euclidean). Its default (1 % of the extent, about
0.1 rad here) lets the hand sweep 20 cm between two checks: a finger could pass through a
person's finger unseen. So the step is derived from what the robot can sweep instead:
for joint i, ``LEVER[i]`` bounds the distance from its axis of every collision shape beyond it
(the chain of link offsets plus each shape's bounding sphere, plus the fingers' full travel),
so a joint step dq moves no robot point more than ``sum_i LEVER[i] |dq_i| <=
||LEVER|| ||dq||`` (Cauchy-Schwarz). Checking every ``motion_resolution_m / ||LEVER||`` rad
therefore moves no point of the arm or gripper more than ``motion_resolution_m`` (1 cm by
default: less than a finger's 2 cm thickness, so neither a finger nor a padded human finger
can pass through the other between two checks). :func:`segment_free` applies the same bound
per segment with the tighter weighted sum, and tests recheck paths at a finer step.

Fast checks (issue 20). RRT-Connect and OMPL's simplifier search with the sphere model of
the Panda (services/planner/spheres.py) through a Python MotionValidator: a whole edge's states,
at exactly the step :func:`segment_free` takes, in one call. A state the spheres call free is
free under the meshes (they cover them); a state where the spheres touch is asked of the exact
model before the edge is refused, so the fast search refuses nothing the exact one would take
and the handover scenes plan no worse. Single states (OMPL's sampled states, start and goal) go
straight to the exact check. The exact mesh check stays the judge: the final path must pass
:func:`path_free`; if it ever refuses a path the fast search accepted, that is a bug of the
cover, counted in ``STATS.judge_refused``, and the exact search runs instead. The straight
segment first try stays exact.

The fast search is ON by default (``FAST_DEFAULT``) where numba imports: its compiled kernel
(sphere_kernel.py) checks an edge's states at under 1 us each, stopping at the first touched
one in coarse-first order, against about 7 us for coal's exact check of one state; measured on
MBM-style sets it plans 3.6-6.8x faster than the exact search where a search is needed
(docs/bench.md). In numpy the sphere model measured no faster than the exact one (8-15 us a
state plus a few hundred us a call), so without numba the default is off. ``plan(...,
fast=...)`` or ``use_fast(...)`` overrides it; ``handover planner bench --compare-naive``
measures both in one run.

OMPL objects live only inside :func:`plan` (nanobind warns about leaks when they outlive the
interpreter) and the validity checker does the minimum in Python: hand the 7 values to
CollisionScene.checker's unchecked test.
"""

from __future__ import annotations

import contextlib
import functools
import math
import time
import weakref
from dataclasses import dataclass

import numpy as np

from handover.shared.panda import GRIPPER_WIDTH_MAX, PANDA_LIMITS, CollisionScene, Limits, load_panda

DEFAULT_RESOLUTION_M = 0.01
"""Default bound on any robot point's travel between two collision checks (m)."""
FINGER_TRAVEL = GRIPPER_WIDTH_MAX / 2
"""How far each finger slides from the closed position (m)."""


def _levers() -> np.ndarray:
    """LEVER[i]: an upper bound on the distance from joint i's axis of any collision shape that
    joint i moves (see the module docstring). Constant: it depends on geometry only."""
    panda = load_panda()
    full, geom = panda.full_model, panda.collision_model
    # distance bound from joint i's origin to joint j's origin along the chain (j after i)
    def chain(i: int, j: int) -> float:
        total = 0.0
        while j != i:
            if j == 0:
                return math.inf  # j is not beyond i
            total += float(np.linalg.norm(full.jointPlacements[j].translation))
            j = full.parents[j]
        return total

    levers = np.zeros(7)
    for i in range(1, 8):
        best = 0.0
        for obj in geom.geometryObjects:
            j = obj.parentJoint
            reach = chain(i, j)
            if not math.isfinite(reach):
                continue
            shape = obj.geometry
            shape.computeLocalAABB()
            local = obj.placement.rotation @ np.array(shape.aabb_center) + obj.placement.translation
            extra = FINGER_TRAVEL if j > 7 else 0.0
            best = max(best, reach + float(np.linalg.norm(local)) + float(shape.aabb_radius) + extra)
        levers[i - 1] = best
    return levers


LEVER = _levers()
"""Per-joint lever arm bounds (m/rad), about 1.2 m for joint 1 down to 0.3 m for joint 7."""
LEVER_NORM = float(np.linalg.norm(LEVER))


def joint_step(resolution_m: float = DEFAULT_RESOLUTION_M) -> float:
    """Joint-space (2-norm) step that moves no robot point more than ``resolution_m``."""
    return resolution_m / LEVER_NORM


def sweep_bound(qa: np.ndarray, qb: np.ndarray) -> float:
    """Upper bound (m) on how far any robot point moves on the straight segment qa -> qb."""
    return float(LEVER @ np.abs(np.asarray(qb) - np.asarray(qa)))


def segment_free(scene: CollisionScene, qa, qb, resolution_m: float = DEFAULT_RESOLUTION_M,
                 width: float = GRIPPER_WIDTH_MAX, check_ends: bool = True) -> bool:
    """True when the straight joint segment qa -> qb is collision-free, checked so that no
    robot point moves more than ``resolution_m`` between two checks. Checks in bisection
    order (coarse first), so a colliding segment is usually refused after a few checks."""
    qa, qb = np.asarray(qa, dtype=float), np.asarray(qb, dtype=float)
    if check_ends and (scene.collides(qa, width) or scene.collides(qb, width)):
        return False
    n = max(1, math.ceil(sweep_bound(qa, qb) / resolution_m))
    if n == 1:
        return True
    collides = scene.checker(width)
    # every state at once, qa + (k / n) (qb - qa) bit for bit, then checked one by one in
    # that order: the per-state numpy arithmetic was a fifth of the check's own cost (issue 20)
    for q in qa + _bisection_fractions(n)[:, None] * (qb - qa):
        if collides(q):
            return False
    return True


@functools.lru_cache(maxsize=4096)
def _bisection_fractions(n: int) -> np.ndarray:
    """k / n for the interior points of an n-step segment, in _bisection_order (read-only)."""
    out = np.array(_bisection_order(n), dtype=float) / n
    out.setflags(write=False)
    return out


@functools.lru_cache(maxsize=4096)
def _bisection_order(n: int) -> tuple[int, ...]:
    """Interior points 1..n-1 of an n-step segment, coarse first (bit-reversed order)."""
    bits = max(1, (n - 1).bit_length())
    return tuple(sorted(range(1, n), key=lambda k: int(format(k, f"0{bits}b")[::-1], 2)))


def path_free(scene: CollisionScene, path: np.ndarray, resolution_m: float = DEFAULT_RESOLUTION_M,
              width: float = GRIPPER_WIDTH_MAX) -> bool:
    """Every segment of a waypoint path (N, 7) is collision-free at ``resolution_m``."""
    return all(segment_free(scene, a, b, resolution_m, width) for a, b in zip(path[:-1], path[1:]))


@dataclass
class FastStats:
    """What the fast search did in this process (the bench and the tests read it)."""

    fast_searches: int = 0
    """Searches run with the sphere model."""
    judge_refused: int = 0
    """Paths the fast search returned that the exact judge refused (each one a bug of the
    cover; the exact search ran instead)."""
    unavailable: int = 0
    """Searches that could not use the sphere model (an obstacle it has no check for)."""


STATS = FastStats()


def _numba_available() -> bool:
    from handover.services.planner.spheres import resolve_kernel

    return resolve_kernel() == "numba"


FAST_DEFAULT = _numba_available()
"""Whether plan() searches with the sphere model unless told: where its compiled kernel is
available (see the module docstring)."""
_FAST = [FAST_DEFAULT]


@contextlib.contextmanager
def use_fast(on: bool):
    """Within the block, searches use the sphere model (True) or the exact meshes only."""
    before = _FAST[0]
    _FAST[0] = bool(on)
    try:
        yield
    finally:
        _FAST[0] = before


_SPHERE_SCENES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def warm_fast() -> float | None:
    """Build the sphere model's caches and compile its kernel (or load it from numba's cache)
    now, so that the first fast plan does not pay for it; the seconds compiling took, None
    without the kernel."""
    spheres = sphere_scene(CollisionScene())
    if spheres is None or spheres.kernel is None:
        return None
    from handover.services.planner.sphere_kernel import warm

    return warm()


def sphere_scene(scene: CollisionScene, width: float = GRIPPER_WIDTH_MAX):
    """The sphere model of an exact scene (same obstacles, same self pairs), built once per
    scene, width and kernel (spheres.use_kernel); None when the scene has an obstacle the
    sphere model cannot check."""
    from handover.services.planner.spheres import SphereScene, resolve_kernel

    per = _SPHERE_SCENES.setdefault(scene, {})
    key = (round(float(width), 9), resolve_kernel())
    if key not in per:
        try:
            per[key] = SphereScene.from_collision_scene(scene, width)
        except ValueError:
            per[key] = None
    return per[key]


@dataclass
class JointPlan:
    """The outcome of one joint-space planning query."""

    ok: bool
    path: np.ndarray | None = None
    """Waypoints (N, 7), start and goal included, simplified."""
    reason: str = ""
    plan_s: float = 0.0
    simplify_s: float = 0.0
    direct: bool = False
    """True when the straight segment start -> goal was free (no search needed)."""
    checks: int = 0
    """Collision checks of states the search made (sphere-model states and exact ones)."""
    fast: bool = False
    """True when the search ran on the sphere model (and its path passed the exact judge)."""


def plan(scene: CollisionScene, q_start, q_goal, time_limit_s: float, resolution_m: float = DEFAULT_RESOLUTION_M,
         simplify_s: float = 0.05, width: float = GRIPPER_WIDTH_MAX, seed: int | None = None,
         fast: bool | None = None, limits: Limits = PANDA_LIMITS) -> JointPlan:
    """A collision-free joint path from q_start to q_goal, or the reason there is none.

    The straight segment is tried first (it is what most handover standoffs need, and costs a
    few hundred checks); otherwise RRT-Connect searches for up to ``time_limit_s`` and the
    solution is shortcut by OMPL's simplifier for up to ``simplify_s``. ``fast`` (default: as
    ``use_fast`` says, else ``FAST_DEFAULT``) searches with the sphere model; the exact meshes
    judge its path. ``limits``: the joint range the path stays in (the Panda's; a plan for an
    FR3, handover.shared.panda.planning_limits("fr3"))."""
    if not (isinstance(resolution_m, (int, float)) and math.isfinite(resolution_m) and resolution_m > 0):
        raise ValueError(f"resolution_m must be a positive length in metres, got {resolution_m!r}")
    qs, qg = np.asarray(q_start, dtype=float), np.asarray(q_goal, dtype=float)
    for name, q in (("start", qs), ("goal", qg)):
        if q.shape != (7,) or not np.all(np.isfinite(q)):
            raise ValueError(f"{name} configuration must be 7 finite numbers, got {q.tolist()}")
        if np.any(q < limits.q_min - 1e-9) or np.any(q > limits.q_max + 1e-9):
            return JointPlan(False, reason=f"{name} configuration outside the joint limits{f' ({limits.label})' if limits.label else ''}")
        if scene.collides(q, width):
            return JointPlan(False, reason=f"{name} configuration in collision")
    t0 = time.perf_counter()
    if segment_free(scene, qs, qg, resolution_m, width, check_ends=False):
        return JointPlan(True, np.stack([qs, qg]), plan_s=time.perf_counter() - t0, direct=True)
    if time_limit_s <= 0:
        return JointPlan(False, reason="no time left for the search")
    fast = _FAST[0] if fast is None else bool(fast)
    spheres = sphere_scene(scene, width) if fast else None
    if fast and spheres is None:
        STATS.unavailable += 1
    if spheres is None:
        return _rrt_connect(scene, qs, qg, time_limit_s, resolution_m, simplify_s, width, seed, t0, limits=limits)
    STATS.fast_searches += 1
    res = _rrt_connect(scene, qs, qg, time_limit_s, resolution_m, simplify_s, width, seed, t0, spheres, limits)
    if not res.ok or path_free(scene, res.path, resolution_m, width):
        res.fast = res.ok
        return res
    STATS.judge_refused += 1  # a bug of the cover: the exact search decides instead
    left = time_limit_s - (time.perf_counter() - t0)
    if left <= 0:
        return JointPlan(False, reason="the exact check refused the fast path and no time was left", plan_s=res.plan_s)
    return _rrt_connect(scene, qs, qg, left, resolution_m, simplify_s, width, seed, t0, limits=limits)


_SEEDED: list[int] = []


def _seed_once(ou, seed: int | None) -> None:
    """OMPL's generator takes one seed per process, before its first draw; later calls only
    warn. So the first planning call seeds it (reproducible runs) and later ones leave it."""
    if seed is not None and not _SEEDED:
        ou.RNG.setSeed(int(seed) + 1)  # OMPL refuses seed 0
        _SEEDED.append(int(seed))


PROBES = 6
"""Exact checks of the coarsest states of an edge before its numpy sphere batch (see _edge_checker)."""
FOLLOW = 16
"""Touched states the compiled kernel hands back per call after the first (see _edge_checker)."""


def _edge_checker(spheres, exact, resolution_m: float):
    """(qa, qb) -> True when the straight segment's states are free: the states
    :func:`segment_free` would check (qb included, qa assumed checked). A state is free when
    the spheres do not touch, or when they touch and the exact model finds no contact; so the
    answer is the exact check's answer, at the cost of the spheres where they are clear.

    With the compiled kernel (``spheres.kernel``): the kernel scans the edge's states in
    sphere_kernel.edge_order (the coarsest first, then runs of neighbours) and stops at the
    first touched one; the exact model decides it; if free, the kernel goes on from there,
    handing back up to ``FOLLOW`` touched states at a time.

    In numpy, three steps. Most edges RRT-Connect tries are blocked, and a blocked edge is
    usually refused by one of its coarsest states: a few exact checks (about 7 us each) refuse
    it for less than one numpy batch costs (a few hundred us, nearly all of it per-call
    overhead). So the goal end and the bisection-order coarsest states go to the exact model
    first; then the sphere model takes all the states in one batch, and the exact model
    confirms only the states where the spheres touch."""
    lever = LEVER
    if spheres.kernel is not None:
        return _kernel_edge_checker(spheres, exact, resolution_m)

    def free(qa: np.ndarray, qb: np.ndarray) -> bool:
        n = max(1, math.ceil(float(lever @ np.abs(qb - qa)) / resolution_m))
        d = qb - qa
        probes = (n, *_bisection_order(n)[:PROBES - 1]) if n > 1 else (n,)
        for k in probes:
            if exact(qa + (k / n) * d):
                return False
        if n <= PROBES:
            return True
        touched = spheres.edge_collides(qa, qb, n)
        if touched.size == 0:
            return True
        done = set(probes)
        for k in _coarse_first(touched, n):
            if k not in done and exact(qa + (k / n) * d):
                return False
        return True

    return free


def _kernel_edge_checker(spheres, exact, resolution_m: float):
    """_edge_checker's compiled form (qa, qb: float64 arrays of 7, as the validator makes them)."""
    from handover.services.planner.sphere_kernel import edge_order

    lever = LEVER
    touches = spheres.kernel.touches
    out = np.empty(FOLLOW, dtype=np.int64)

    def free(qa: np.ndarray, qb: np.ndarray) -> bool:
        n = max(1, math.ceil(float(lever @ np.abs(qb - qa)) / resolution_m))
        order = edge_order(n)
        d = qb - qa
        start, limit = 0, 1
        while True:
            count = touches(qa, qb, n, order, start, limit, out)
            if count < limit:  # scanned to the end
                spheres.checked += n - start
            else:
                spheres.checked += int(out[count - 1]) + 1 - start
            for i in range(count):
                if exact(qa + (order[out[i]] / n) * d):
                    return False
            if count < limit:
                return True
            start, limit = int(out[count - 1]) + 1, FOLLOW

    return free


def _coarse_first(ks: np.ndarray, n: int) -> list[int]:
    """The touched indices in bisection order (coarse first); the goal end n comes first."""
    return [int(k) for k in ks[np.argsort(_bisection_rank(n)[ks], kind="stable")]]


@functools.lru_cache(maxsize=4096)
def _bisection_rank(n: int) -> np.ndarray:
    """rank[k]: where state k of an n-step segment comes in bisection order (n: first)."""
    rank = np.full(n + 1, -1, dtype=int)
    rank[list(_bisection_order(n))] = np.arange(1, n) if n > 1 else []
    return rank


def _rrt_connect(scene, qs, qg, time_limit_s, resolution_m, simplify_s, width, seed, t0, spheres=None,
                 limits: Limits = PANDA_LIMITS) -> JointPlan:
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    ou.setLogLevel(ou.LOG_ERROR)
    _seed_once(ou, seed)
    space = ob.RealVectorStateSpace(7)
    bounds = ob.RealVectorBounds(7)
    for i in range(7):
        bounds.setLow(i, float(limits.q_min[i]))
        bounds.setHigh(i, float(limits.q_max[i]))
    space.setBounds(bounds)
    ss = og.SimpleSetup(space)
    checker = scene.checker(width)
    exact_calls = [0]  # exact checks, for checks-per-second figures (one increment: ~1 % of a check)

    def collides(q) -> bool:
        exact_calls[0] += 1
        return checker(q)

    def valid(state) -> bool:
        exact_calls[0] += 1
        return not checker(state[0:7])

    ss.setStateValidityChecker(valid)
    si = ss.getSpaceInformation()
    si.setStateValidityCheckingResolution(joint_step(resolution_m) / space.getMaximumExtent())
    validator = None
    if spheres is not None:
        edge_free = _edge_checker(spheres, collides, resolution_m)
        checked_before = spheres.checked

        class EdgeValidator(ob.MotionValidator):
            """A whole edge in one sphere-model batch (see the module docstring). OMPL's Python
            binding exposes only ``checkMotion(s1, s2)`` (its signature says so), the form
            RRT-Connect and the path simplifier call; the ``lastValid`` form is not reachable
            from Python, so there is nothing else to answer."""

            def checkMotion(self, s1, s2):
                return edge_free(np.array(s1[0:7]), np.array(s2[0:7]))

        validator = EdgeValidator(si)
        si.setMotionValidator(validator)
    start, goal = space.allocState(), space.allocState()
    for i in range(7):
        start[i], goal[i] = float(qs[i]), float(qg[i])
    ss.setStartAndGoalStates(start, goal)
    ss.setPlanner(og.RRTConnect(si))
    status = ss.solve(time_limit_s)
    plan_s = time.perf_counter() - t0

    def checks() -> int:
        return exact_calls[0] + (spheres.checked - checked_before if spheres is not None else 0)

    if not ss.haveExactSolutionPath():
        return JointPlan(False, reason=f"RRT-Connect found no path in {time_limit_s:.2f} s ({status})", plan_s=plan_s,
                         checks=checks())
    path = ss.getSolutionPath()
    t1 = time.perf_counter()
    if simplify_s > 0:
        og.PathSimplifier(si).simplify(path, simplify_s)
    states = path.getStates()
    out = np.array([[s[i] for i in range(7)] for s in states])
    out[0], out[-1] = qs, qg
    del validator
    return JointPlan(True, out, plan_s=plan_s, simplify_s=time.perf_counter() - t1, checks=checks())
