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
  max of the planning time and the success rate. The targets are p50 <= 50 ms, p95 <= 200 ms.
- ``collision_rate``: CollisionScene.collides per second on random in-limit configurations
  against one handover scene, overall and on the collision-free ones (no early exit).
"""

from __future__ import annotations

import sys
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np

from handover.services.planner import moveit
from handover.services.planner.core import Planner
from handover.services.planner.handover_scenes import handover_request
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


def run_mbm(directory: str | Path, time_limit_s: float = 1.0, resolution_m: float = DEFAULT_RESOLUTION_M,
            progress: Progress = None, report: Report = None) -> dict:
    """Solve every problem pair under ``directory`` (one sub-folder per set, or the folder
    itself when it holds pairs). Returns per-set and overall success and time percentiles.
    Refused pairs are skipped and reported (see the module docstring); a directory without
    pairs is a ValueError."""
    report = report or _stderr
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
    done, out, all_times, all_ok, refused = 0, {}, [], 0, []
    for name, pairs in sets.items():
        times, ok, direct, failures, skipped = [], 0, 0, Counter(), 0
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
            t0 = time.perf_counter()
            res = plan(scene, problem.start, problem.goal, time_limit_s, resolution_m, simplify_s=0.05)
            dt = time.perf_counter() - t0
            if res.ok and dt <= time_limit_s:
                ok += 1
                times.append(dt)
                direct += res.direct
            else:
                failures[res.reason.split(" (")[0] if not res.ok else "over the time limit"] += 1
            if progress:
                progress(done, total)
        all_times += times
        all_ok += ok
        n = len(pairs) - skipped
        out[name] = {"problems": n, "refused": skipped, "solved": ok, "success_rate": _rate(ok, n),
                     "straight_line": direct, **_percentiles(times), "failures": dict(failures)}
    n = total - len(refused)
    if refused:
        report(f"skipped {len(refused)} of {total} problem pairs (refused files, one line each above)")
    return {"time_limit_s": time_limit_s, "resolution_m": resolution_m, "sets": out,
            "overall": {"problems": n, "refused": len(refused), "solved": all_ok, "success_rate": _rate(all_ok, n),
                        **_percentiles(all_times)},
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
    return {"checks_per_s": round(rate), "free_checks_per_s": round(free_rate) if free_rate else None,
            "collision_fraction": round(float(np.mean(hits)), 3), "obstacles": len(req.obstacles)}


def run_handover(n: int = 100, seed: int = 0, budget_s: float = 1.0, progress: Progress = None,
                 settings: PlannerSettings | None = None) -> dict:
    """Plan ``n`` generated handover grasps (find goals + approach + RRT-Connect + timing)."""
    if n < 1:
        raise ValueError(f"n must be at least 1, got {n}")
    planner = Planner(settings or PlannerSettings(seed=seed))
    rng = np.random.default_rng(seed)
    times, ok, outcomes, per_class = [], 0, Counter(), {}
    planner.plan(handover_request(np.random.default_rng(seed + 10**6), "pinch-side"))  # warm-up (imports, caches)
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
            progress(i + 1, n)
    return {"n": n, "seed": seed, "budget_s": budget_s, "success_rate": round(ok / n, 4), **_percentiles(times),
            "targets": {"p50_ms": 50, "p95_ms": 200}, "per_class": per_class, "candidate_outcomes": dict(outcomes),
            "collision": collision_rate(seed=seed)}


if __name__ == "__main__":
    import argparse
    import json

    ap = argparse.ArgumentParser(description="Planner benchmarks")
    ap.add_argument("--mbm", help="directory of MotionBenchMaker-style problem sets")
    ap.add_argument("-n", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--time-limit", type=float, default=1.0)
    a = ap.parse_args()
    try:
        result = run_mbm(a.mbm, a.time_limit) if a.mbm else run_handover(a.n, a.seed)
    except ValueError as exc:  # bad input: one line, no traceback
        sys.exit(f"planner bench: {' '.join(str(exc).split())}")
    print(json.dumps(result, indent=2))
