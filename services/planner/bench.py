"""Planner benchmarks: MoveIt/MotionBenchMaker problem sets, handover scenes, check rates.

Commands, not tests (timing tests are flaky on shared machines): ``handover planner bench --mbm DIR --json`` calls
:func:`run_mbm`, ``handover planner bench --json`` calls :func:`run_handover` (which includes
the collision-checks-per-second figure). Both take ``progress(done, total)`` for the CLI's
progress bar and return one JSON-able dict. Times are wall-clock on one thread.

- ``run_mbm``: every sceneNNNN.yaml / requestNNNN.yaml pair of every sub-folder (one problem
  set each) solved with RRT-Connect within ``time_limit_s``; per set the success rate and the
  solve-time percentiles (parse and scene build excluded, simplification included), and the
  fraction solved by the straight segment alone. A pair whose scene or request is refused
  (malformed YAML, meshes, planes, cones, ...: see moveit.py) is skipped, never a traceback:
  one line per skipped pair (``skipped PATH: reason``) goes to ``report`` (stderr by default)
  as it is met, the result lists the same lines under ``refused`` and counts them per set and
  overall, and the success rate is over the pairs that imported (the count says how many did
  not).
- ``run_handover``: ``n`` generated handover scenes (handover.services.planner.handover_scenes), the
  five holding classes in turn, each a full grasp PlanRequest through ``Planner.plan``:
  feasible goals + approach + RRT-Connect to the standoff + time parameterization; p50/p95/
  max of the planning time and the success rate. The targets are issue 20's: p50 <= 10 ms, p95 <= 50 ms.
- ``collision_rate``: CollisionScene.collides per second on random in-limit configurations
  against one handover scene, overall and on the collision-free ones (no early exit), and the
  sphere model's states per second on the same states in batches of 64.

Both benches plan with the sphere model on (rrt.use_fast(True), ``"fast_model": true`` in the
result), whatever rrt.FAST_DEFAULT says, so that they measure it, with the sphere kernel
``kernel`` names (``--sphere-kernel``: numba, the default where it imports, or numpy, the
reference; ``"sphere_kernel"`` in the result says which ran). Collision checks per second
(issue 20), per set: the states the searches checked (sphere-model
states and exact ones, rrt.JointPlan.checks) over the time those searches took, straight-line
solutions left out (they search nothing). ``compare_naive`` runs every problem a second time,
in the same run (which of the two goes first alternates from problem to problem: the first plan
on a new scene pays its first-use costs), with the sphere model off (rrt.use_fast(False): OMPL's RRT-Connect over the
exact meshes, the straight segment tried first as in the fast run), and reports its figures under
``naive`` and ``ratio_p50``: the naive median over the fast median, both over the problems both
solved (a ratio above 1 means the fast planner is faster).
"""

from __future__ import annotations

import sys
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np

from handover.services.planner import moveit, spheres
from handover.services.planner.core import Planner
from handover.services.planner.handover_scenes import handover_request
from handover.services.planner import rrt
from handover.services.planner.rrt import DEFAULT_RESOLUTION_M, plan
from handover.services.planner.scene import to_primitives
from handover.shared.panda import Q_MAX, Q_MIN
from handover.shared.settings import PlannerSettings
from handover.shared.taxonomy import HOLDING_CLASSES

Progress = Callable[[int, int], None] | None
Report = Callable[[str], None] | None


def _stderr(line: str) -> None:
    """A skipped-pair line on stderr, above the CLI's progress bar rather than through it."""
    from tqdm import tqdm

    tqdm.write(line, file=sys.stderr)


def _load_pair(sp: Path, rp: Path):
    """(collision scene, joint problem) of a pair, or (None, the one-line reason it is refused,
    starting with the file it is about)."""
    try:
        prims = moveit.load_scene(sp)
        try:
            scene = to_primitives(moveit.to_obstacles(prims)).scene()
        except ValueError as exc:  # named the object, not the file: the file is the scene's
            raise ValueError(f"{sp}: {exc}") from None
        return (scene, moveit.load_request(rp)), None
    except ValueError as exc:
        return None, " ".join(str(exc).split())


def _rate(solved: int, problems: int) -> float | None:
    return round(solved / problems, 4) if problems else None


def _percentiles(values_s: list[float]) -> dict[str, float | None]:
    if not values_s:
        return {"p50_ms": None, "p95_ms": None, "max_ms": None}
    ms = np.array(values_s) * 1000.0
    return {"p50_ms": round(float(np.percentile(ms, 50)), 2), "p95_ms": round(float(np.percentile(ms, 95)), 2),
            "max_ms": round(float(ms.max()), 2)}


def _checks_per_s(checks: int, seconds: float) -> int | None:
    return round(checks / seconds) if seconds > 0 and checks else None


def _ratio(naive: list[float | None], fast: list[float | None]) -> float | None:
    """Median naive time over median fast time, over the problems both solved."""
    both = [(a, b) for a, b in zip(naive, fast, strict=True) if a is not None and b is not None]
    if not both:
        return None
    return round(float(np.median([a for a, _ in both]) / np.median([b for _, b in both])), 3)


class _Runs:
    """One planner variant's outcomes over a set: time per problem (None: not solved in time)."""

    def __init__(self):
        self.times: list[float | None] = []
        self.ok = self.direct = self.checks = 0
        self.search_s = 0.0
        self.failures: Counter = Counter()

    def add(self, res, dt: float, time_limit_s: float) -> None:
        solved = res.ok and dt <= time_limit_s
        self.times.append(dt if solved else None)
        if solved:
            self.ok += 1
            self.direct += res.direct
        else:
            self.failures[res.reason.split(" (")[0] if not res.ok else "over the time limit"] += 1
        if not res.direct:
            self.checks += res.checks
            self.search_s += dt

    def solved_times(self) -> list[float]:
        return [t for t in self.times if t is not None]

    def summary(self, n: int) -> dict:
        return {"solved": self.ok, "success_rate": _rate(self.ok, n), "straight_line": self.direct,
                **_percentiles(self.solved_times()), "checks_per_s": _checks_per_s(self.checks, self.search_s),
                "failures": dict(self.failures)}


def run_mbm(directory: str | Path, time_limit_s: float = 1.0, resolution_m: float = DEFAULT_RESOLUTION_M,
            progress: Progress = None, report: Report = None, compare_naive: bool = False,
            kernel: str | None = None) -> dict:
    """Solve every problem pair under ``directory`` (one sub-folder per set, or the folder
    itself when it holds pairs). Returns per-set and overall success and time percentiles,
    collision checks per second and, with ``compare_naive``, the naive planner's figures and
    the ratio of medians (see the module docstring). Refused pairs are skipped and reported;
    a directory without pairs is a ValueError."""
    with spheres.use_kernel(kernel):
        return {**_run_mbm(directory, time_limit_s, resolution_m, progress, report, compare_naive),
                "sphere_kernel": spheres.resolve_kernel()}


def _run_mbm(directory, time_limit_s, resolution_m, progress, report, compare_naive) -> dict:
    report = report or _stderr
    if not (isinstance(time_limit_s, (int, float)) and time_limit_s > 0):
        raise ValueError(f"time limit must be a positive number of seconds, got {time_limit_s!r}")
    root = Path(directory)
    if not root.is_dir():
        raise ValueError(f"{root} is not a directory")
    sets = {d.name: moveit.problem_pairs(d) for d in sorted(root.iterdir()) if d.is_dir()}
    sets = {k: v for k, v in sets.items() if v}
    if not sets and moveit.problem_pairs(root):
        sets = {root.name: moveit.problem_pairs(root)}
    if not sets:
        raise ValueError(f"no sceneNNNN.yaml / requestNNNN.yaml pairs under {root}")
    total = sum(len(v) for v in sets.values())
    done, out, refused = 0, {}, []
    every, every_naive = _Runs(), _Runs()
    rrt.warm_fast()  # the sphere model's caches and compiled kernel, outside the timed plans
    refused_before = rrt.STATS.judge_refused
    for name, pairs in sets.items():
        fast, naive, skipped = _Runs(), _Runs(), 0
        for sp, rp in pairs:
            loaded, reason = _load_pair(sp, rp)
            done += 1
            if loaded is None:
                skipped += 1
                refused.append(f"skipped {reason}")
                report(refused[-1])
                if progress:
                    progress(done, total)
                continue
            scene, problem = loaded
            variants = ((fast, every, True), (naive, every_naive, False))
            # which goes first alternates: the first plan on a new scene pays its first-use costs
            for runs, whole, on in variants if done % 2 else variants[::-1]:
                if not on and not compare_naive:
                    continue
                t0 = time.perf_counter()
                res = plan(scene, problem.start, problem.goal, time_limit_s, resolution_m, simplify_s=0.05, fast=on)
                dt = time.perf_counter() - t0
                runs.add(res, dt, time_limit_s)
                whole.add(res, dt, time_limit_s)
            if progress:
                progress(done, total)
        n = len(pairs) - skipped
        out[name] = {"problems": n, "refused": skipped, **fast.summary(n)}
        if compare_naive:
            out[name]["naive"] = naive.summary(n)
            out[name]["ratio_p50"] = _ratio(naive.times, fast.times)
    n = total - len(refused)
    if refused:
        report(f"skipped {len(refused)} of {total} problem pairs (refused files, one line each above)")
    overall = {"problems": n, "refused": len(refused), **every.summary(n),
               "judge_refused": rrt.STATS.judge_refused - refused_before}
    overall.pop("failures")
    if compare_naive:
        overall["naive"] = every_naive.summary(n)
        overall["naive"].pop("failures")
        overall["ratio_p50"] = _ratio(every_naive.times, every.times)
    return {"fast_model": True, "time_limit_s": time_limit_s, "resolution_m": resolution_m, "sets": out, "overall": overall,
            "refused": refused}


def collision_rate(n: int = 20000, seed: int = 0) -> dict:
    """CollisionScene.collides per second against one generated handover scene."""
    rng = np.random.default_rng(seed)
    req = handover_request(rng, "pinch-side")
    scene = to_primitives(list(req.obstacles), PlannerSettings().padding_m).scene()
    qs = rng.uniform(Q_MIN, Q_MAX, size=(n, 7))
    t0 = time.perf_counter()
    hits = [scene.collides(q) for q in qs]
    rate = n / (time.perf_counter() - t0)
    free = qs[~np.array(hits)]
    t0 = time.perf_counter()
    for q in free:
        scene.collides(q)
    free_rate = len(free) / (time.perf_counter() - t0) if len(free) else None
    spheres = rrt.sphere_scene(scene)
    t0 = time.perf_counter()
    sphere_hits = np.concatenate([spheres.collides(qs[i:i + 64]) for i in range(0, n, 64)])
    sphere_rate = n / (time.perf_counter() - t0)
    return {"checks_per_s": round(rate), "free_checks_per_s": round(free_rate) if free_rate else None,
            "collision_fraction": round(float(np.mean(hits)), 3), "obstacles": len(req.obstacles),
            "sphere_states_per_s": round(sphere_rate), "sphere_collision_fraction": round(float(sphere_hits.mean()), 3),
            "sphere_free_but_exact_collision": int((~sphere_hits & np.array(hits)).sum())}


def _handover_pass(planner: Planner, n: int, seed: int, budget_s: float, progress: Progress, offset: int, total: int):
    rng = np.random.default_rng(seed)
    times, ok, outcomes, per_class, searches = [], 0, Counter(), {}, []
    original = rrt.plan

    def counted(*args, **kwargs):  # the searches' own checks and times, for checks per second
        t0 = time.perf_counter()
        res = original(*args, **kwargs)
        if not res.direct:
            searches.append((res.checks, time.perf_counter() - t0))
        return res

    from handover.services.planner import core

    core.plan_joint = counted
    try:
        for i in range(n):
            label = HOLDING_CLASSES[i % len(HOLDING_CLASSES)]
            req = handover_request(rng, label, request_id=f"bench{i}", budget_s=budget_s)
            t0 = time.perf_counter()
            res = planner.plan(req)
            dt = time.perf_counter() - t0
            times.append(dt)
            ok += res.ok
            outcomes.update(c.outcome for c in res.candidates)
            c = per_class.setdefault(label, {"n": 0, "ok": 0})
            c["n"] += 1
            c["ok"] += int(res.ok)
            if progress:
                progress(offset + i + 1, total)
    finally:
        core.plan_joint = original
    checks = sum(c for c, _ in searches)
    seconds = sum(s for _, s in searches)
    return times, {"success_rate": round(ok / n, 4), "planned": ok, **_percentiles(times), "per_class": per_class,
                   "candidate_outcomes": dict(outcomes), "searches": len(searches),
                   "search_checks_per_s": _checks_per_s(checks, seconds)}


def run_handover(n: int = 100, seed: int = 0, budget_s: float = 1.0, progress: Progress = None,
                 settings: PlannerSettings | None = None, compare_naive: bool = False,
                 kernel: str | None = None) -> dict:
    """Plan ``n`` generated handover grasps (find goals + approach + RRT-Connect + timing).
    Times are over every request, planned or not (as before issue 20). With ``compare_naive`` the same requests run
    again with the sphere model off, in the same run (see the module docstring)."""
    if n < 1:
        raise ValueError(f"n must be at least 1, got {n}")
    with spheres.use_kernel(kernel):
        return {**_run_handover(n, seed, budget_s, progress, settings, compare_naive),
                "sphere_kernel": spheres.resolve_kernel()}


def _run_handover(n, seed, budget_s, progress, settings, compare_naive) -> dict:
    total = 2 * n if compare_naive else n
    planner = Planner(settings or PlannerSettings(seed=seed))
    with rrt.use_fast(True):
        planner.plan(handover_request(np.random.default_rng(seed + 10**6), "pinch-side"))  # warm-up (imports, caches)
        rrt.warm_fast()  # the sphere model's own caches (fitted spheres, kinematics) and compiled kernel
        times, result = _handover_pass(planner, n, seed, budget_s, progress, 0, total)
    out = {"fast_model": True, "n": n, "seed": seed, "budget_s": budget_s, **result, "targets": {"p50_ms": 10, "p95_ms": 50}}
    if compare_naive:
        naive_planner = Planner(settings or PlannerSettings(seed=seed))
        with rrt.use_fast(False):
            naive_planner.plan(handover_request(np.random.default_rng(seed + 10**6), "pinch-side"))
            naive_times, naive = _handover_pass(naive_planner, n, seed, budget_s, progress, n, total)
        naive.pop("per_class")
        naive.pop("candidate_outcomes")
        out["naive"] = naive
        out["ratio_p50"] = _ratio(naive_times, times)
    out["collision"] = collision_rate(seed=seed)
    return out


if __name__ == "__main__":
    import argparse
    import json

    ap = argparse.ArgumentParser(description="Planner benchmarks")
    ap.add_argument("--mbm", help="directory of MotionBenchMaker-style problem sets")
    ap.add_argument("-n", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--time-limit", type=float, default=1.0)
    ap.add_argument("--compare-naive", action="store_true")
    ap.add_argument("--sphere-kernel", choices=spheres.KERNELS)
    a = ap.parse_args()
    try:
        result = (run_mbm(a.mbm, a.time_limit, compare_naive=a.compare_naive, kernel=a.sphere_kernel) if a.mbm
                  else run_handover(a.n, a.seed, compare_naive=a.compare_naive, kernel=a.sphere_kernel))
    except ValueError as exc:  # bad input: one line, no traceback
        sys.exit(f"planner bench: {' '.join(str(exc).split())}")
    print(json.dumps(result, indent=2))
