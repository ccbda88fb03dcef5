"""MotionBenchMaker-style Panda problem sets, generated and written as MoveIt YAML.

MotionBenchMaker (Chamzas et al., RA-L 2022) builds planning datasets by perturbing a nominal
scene (the whole structure's pose, then each object's placement) and asking IK for start and
goal configurations at poses defined relative to the scene's objects, keeping only
collision-free ones. Its data cannot be downloaded here, so this module generates sets in the
same spirit and writes them in exactly its layout, ``DIR/<set>/sceneNNNN.yaml`` +
``requestNNNN.yaml`` (MoveIt PlanningScene and MotionPlanRequest, see moveit.py). The files
are in MoveIt's spelling (mappings, integer primitive types); MBM's own files (lists, type
words) read the same, so its published Panda sets run through the same bench. Cans are
checked as true cylinders here, as in the bench. The sets:

- ``table_pick``: a table in front of the robot with 4-7 cans (cylinders); the goal is a
  pre-grasp beside a random can, the start a perturbed ready pose.
- ``shelf``: a bookshelf (sides, back, three boards) turned a little; start and goal are
  reaching into two different compartments.
- ``box``: an open box on the table; the goal reaches down into it from a ready start.
- ``cage``: four posts, a top frame and a back bar around a volume in front; the goal is
  inside, reached through the open front between the posts, from a start outside.

Every start and goal is an IK solution (shared IK solver, collision-refusing) checked against
the scene exactly as the benchmark will check it; a sample that yields none is redrawn.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from handover.services.planner.geometry import rot_y, rot_z, translation
from handover.services.planner.ik import IKSolver
from handover.services.planner.moveit import BOX, CYLINDER, Primitive, to_obstacles, write_problem
from handover.services.planner.scene import to_primitives
from handover.shared.panda import Q_HOME, Q_MAX, Q_MIN

SETS: tuple[str, ...] = ("table_pick", "shelf", "box", "cage")
"""The problem sets this module can generate."""
MAX_TRIES = 200
"""Scene draws per problem before giving up."""
DOWN = np.diag([1.0, -1.0, -1.0, 1.0])
"""TCP pointing down (Q_HOME's orientation)."""
FORWARD = rot_y(math.pi / 2)
"""TCP pointing along +x (approach forward)."""


def _box(oid: str, T: np.ndarray, size) -> Primitive:
    return Primitive(oid, BOX, tuple(float(s) for s in size), T)


def _cyl(oid: str, T: np.ndarray, height: float, radius: float) -> Primitive:
    return Primitive(oid, CYLINDER, (float(height), float(radius)), T)


def _structure_pose(rng, x: float, y: float = 0.0, z: float = 0.0, xy_noise: float = 0.05, yaw_noise: float = 0.2):
    return translation(x + rng.normal(0, xy_noise / 2), y + rng.normal(0, xy_noise / 2), z) @ rot_z(rng.uniform(-yaw_noise, yaw_noise))


def _ready(rng) -> np.ndarray:
    return np.clip(Q_HOME + rng.normal(0.0, 0.15, 7), Q_MIN, Q_MAX)


# -- the sets: each returns (primitives, start pose or config, goal pose) --------------------


def _table_pick(rng):
    top = rng.uniform(0.05, 0.2)
    Tt = _structure_pose(rng, 0.75, 0.0, top - 0.025, yaw_noise=0.1)
    prims = [_box("table", Tt, (0.7, 1.2, 0.05))]
    cans = []
    for k in range(int(rng.integers(4, 8))):
        for _ in range(50):
            xy = np.array([rng.uniform(0.5, 0.85), rng.uniform(-0.4, 0.4)])
            if all(np.linalg.norm(xy - c[:2]) > 0.13 for c in cans):
                break
        h, r = rng.uniform(0.1, 0.2), rng.uniform(0.025, 0.04)
        c = np.array([xy[0], xy[1], top + h / 2, r])
        cans.append(c)
        prims.append(_cyl(f"can{k}", translation(*c[:3]), h, r))
    target = cans[int(rng.integers(len(cans)))]
    yaw = math.atan2(target[1], target[0]) + rng.uniform(-0.3, 0.3)
    approach = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    goal = translation(*(target[:3] - approach * (target[3] + 0.07))) @ rot_z(yaw) @ FORWARD
    return prims, _ready(rng), goal


def _shelf(rng):
    T = _structure_pose(rng, 0.75, rng.uniform(-0.1, 0.1), 0.0, yaw_noise=0.25)
    depth, width, height = 0.35, 0.8, 1.1
    boards = [0.3 + rng.uniform(-0.03, 0.03), 0.62 + rng.uniform(-0.03, 0.03), 0.94]
    prims = [
        _box("side_left", T @ translation(0, width / 2, height / 2), (depth, 0.02, height)),
        _box("side_right", T @ translation(0, -width / 2, height / 2), (depth, 0.02, height)),
        _box("back", T @ translation(depth / 2, 0, height / 2), (0.02, width, height)),
        _box("top", T @ translation(0, 0, height), (depth, width, 0.02)),
    ]
    for k, z in enumerate(boards):
        prims.append(_box(f"board{k}", T @ translation(0, 0, z), (depth, width, 0.02)))
    levels = [boards[0] + 0.15, boards[1] + 0.15, 0.15]
    a, b = rng.choice(len(levels), size=2, replace=False)

    def inside(level: float) -> np.ndarray:
        return T @ translation(rng.uniform(-0.1, 0.02), rng.uniform(-0.25, 0.25), level) @ FORWARD

    return prims, inside(levels[a]), inside(levels[b])


def _box_set(rng):
    top = rng.uniform(0.0, 0.1)
    T = _structure_pose(rng, 0.55, rng.uniform(-0.15, 0.15), top, yaw_noise=0.4)
    inner, wall, h = rng.uniform(0.3, 0.4), 0.02, rng.uniform(0.15, 0.25)
    prims = [_box("table", translation(0.7, 0.0, top - 0.025), (0.8, 1.4, 0.05)),
             _box("box_bottom", T @ translation(0, 0, wall / 2), (inner + 2 * wall, inner + 2 * wall, wall))]
    for k, (dx, dy, sx, sy) in enumerate([(1, 0, wall, inner), (-1, 0, wall, inner), (0, 1, inner, wall), (0, -1, inner, wall)]):
        off = (inner + wall) / 2
        prims.append(_box(f"box_wall{k}", T @ translation(dx * off, dy * off, h / 2), (sx, sy, h)))
    goal = T @ translation(rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), wall + 0.1) @ rot_z(rng.uniform(-0.5, 0.5)) @ DOWN
    return prims, _ready(rng), goal


def _cage(rng):
    T = _structure_pose(rng, 0.6, rng.uniform(-0.1, 0.1), 0.0, yaw_noise=0.3)
    half, h, bar = 0.25, rng.uniform(0.55, 0.7), 0.03
    prims = [_box("floor", translation(0.6, 0.0, -0.025), (0.8, 1.2, 0.05))]
    corners = [(-1, -1), (-1, 1), (1, -1), (1, 1)]
    for k, (sx, sy) in enumerate(corners):
        prims.append(_box(f"post{k}", T @ translation(sx * half, sy * half, h / 2), (bar, bar, h)))
    for k, (dx, dy, lx, ly) in enumerate([(1, 0, bar, 2 * half), (-1, 0, bar, 2 * half), (0, 1, 2 * half, bar), (0, -1, 2 * half, bar)]):
        prims.append(_box(f"top{k}", T @ translation(dx * half, dy * half, h), (lx, ly, bar)))
    prims.append(_box("back_bar", T @ translation(half, 0, h * rng.uniform(0.45, 0.6)), (bar, 2 * half, bar)))
    goal = T @ translation(rng.uniform(-0.05, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.15, 0.3)) @ FORWARD
    return prims, _ready(rng), goal


GENERATORS: dict[str, Callable] = {"table_pick": _table_pick, "shelf": _shelf, "box": _box_set, "cage": _cage}


def generate_problem(name: str, rng: np.random.Generator, ik: IKSolver | None = None):
    """One problem of set ``name``: (primitives, start q, goal q), both collision-free."""
    if name not in GENERATORS:
        raise ValueError(f"unknown problem set {name!r}; expected one of {', '.join(SETS)}")
    ik = ik or IKSolver(n_seeds=8, seed=int(rng.integers(1 << 31)))
    for _ in range(MAX_TRIES):
        prims, start, goal = GENERATORS[name](rng)
        scene = to_primitives(to_obstacles(prims)).scene()

        def accept(q):
            return "in_collision" if scene.collides(q) else None

        if isinstance(start, np.ndarray) and start.shape == (7,):
            if scene.collides(start):
                continue
            q_start = start
        else:
            r = ik.solve(start, [Q_HOME], accept=accept)
            if not r.ok:
                continue
            q_start = r.q
        r = ik.solve(goal, [q_start, Q_HOME], accept=accept)
        if not r.ok:
            continue
        return prims, q_start, r.q
    raise RuntimeError(f"{name}: no collision-free start and goal in {MAX_TRIES} scene draws")


def generate(directory: str | Path, per_set: int = 20, sets: tuple[str, ...] = SETS, seed: int = 0,
             progress: Callable[[str, int, int], None] | None = None) -> dict[str, int]:
    """Write ``per_set`` problems of each set under ``directory``; returns counts per set."""
    rng = np.random.default_rng(seed)
    ik = IKSolver(n_seeds=8, seed=seed)
    counts = {}
    for name in sets:
        for i in range(1, per_set + 1):
            prims, qs, qg = generate_problem(name, rng, ik)
            write_problem(Path(directory) / name, i, prims, qs, qg, name=f"{name}{i:04d}")
            if progress:
                progress(name, i, per_set)
        counts[name] = per_set
    return counts


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description="Generate MotionBenchMaker-style Panda problem sets.")
    ap.add_argument("directory")
    ap.add_argument("--per-set", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sets", nargs="*", default=list(SETS))
    a = ap.parse_args()
    print(generate(a.directory, a.per_set, tuple(a.sets), a.seed))
