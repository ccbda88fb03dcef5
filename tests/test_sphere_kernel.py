"""The compiled sphere kernel (services/planner/sphere_kernel.py, issue 20) against the numpy
sphere path it stands in for: the same decision for every state and every edge state, in
handover scenes, MBM-style scenes and scenes of every primitive kind; the edge checks the
planner builds on it accept exactly the edges the exact meshes accept; numba stays out of a
cold import; numpy stays selectable; no writable cache folder still compiles."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from handover.services.planner import mbm, rrt, sphere_kernel, spheres
from handover.services.planner.moveit import to_obstacles
from handover.services.planner.scene import to_primitives
from handover.shared.panda import GRIPPER_WIDTH_MAX, Q_HOME, Q_MAX, Q_MIN, CollisionScene
from tests.test_planner_spheres import _can_scene, _handover_scenes, _near_states


def _mbm_scenes(per_set: int, seed: int = 0) -> list[CollisionScene]:
    """MBM-style scenes (table with cans, bookshelf, box, cage), as the bench builds them."""
    rng = np.random.default_rng(seed)
    return [to_primitives(to_obstacles(mbm.GENERATORS[name](rng)[0])).scene()
            for name in mbm.SETS for _ in range(per_set)]


def _at(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [x, y, z]
    return T


def _pair(scene: CollisionScene, width: float = GRIPPER_WIDTH_MAX):
    """The numpy reference and the compiled kernel for one exact scene."""
    ref = spheres.SphereScene.from_collision_scene(scene, width, kernel="numpy")
    fast = spheres.SphereScene.from_collision_scene(scene, width, kernel="numba")
    assert ref.kernel is None and fast.kernel is not None
    return ref, fast


SCENES = {
    "handover": lambda: _handover_scenes(4, seed=11),
    "mbm": lambda: _mbm_scenes(2, seed=3),
    "cans": lambda: [_can_scene()],
    "self only": lambda: [CollisionScene()],
    "no self": lambda: [CollisionScene(include_self=False, boxes=[(_at(0.5, 0.0, 0.4), (0.1, 0.2, 0.1))])],
}


@pytest.mark.parametrize("kind", sorted(SCENES))
def test_every_state_is_decided_as_numpy_decides_it(kind):
    """Thousands of configurations per scene (the whole range, and near the ready pose where
    tables, hands, shelves and cans are), at three gripper widths: the kernel's answer equals
    the numpy path's, state for state, and both answers occur."""
    rng = np.random.default_rng(sorted(SCENES).index(kind))
    total = touching = 0
    for scene in SCENES[kind]():
        for width in (0.0, 0.04, GRIPPER_WIDTH_MAX):
            ref, fast = _pair(scene, width)
            qs = _near_states(rng, 1500)
            want, got = ref.collides(qs), fast.collides(qs)
            bad = np.flatnonzero(want != got)
            assert bad.size == 0, f"{kind}: {bad.size} states differ, e.g. {qs[bad[0]].tolist()} (numpy {want[bad[0]]})"
            total += len(qs)
            touching += int(want.sum())
    assert total >= 4500 and 0.02 * total < touching < 0.98 * total


def _random_edges(rng, count: int) -> list[tuple[np.ndarray, np.ndarray, int]]:
    """Edges of up to RRT-Connect's lengths anywhere (ends free or not), with their step counts."""
    out = []
    for _ in range(count):
        qa = _near_states(rng, 2)[rng.integers(2)]
        qb = np.clip(qa + rng.normal(0, 0.6, 7), Q_MIN, Q_MAX)
        out.append((qa, qb, max(1, int(np.ceil(rrt.sweep_bound(qa, qb) / rrt.DEFAULT_RESOLUTION_M)))))
    return out


def test_every_edge_state_is_decided_as_numpy_decides_it():
    """>= 1,000 edges in handover, MBM-style and can scenes: the kernel touches exactly the
    steps numpy's two-pass edge check touches, with culling and without; scanning in
    edge_order with early exit finds the first of them in that order, and resuming from there
    finds the rest."""
    rng = np.random.default_rng(21)
    edges = with_touch = 0
    out = np.empty(4096, dtype=np.int64)
    for scene in _handover_scenes(2, seed=12) + _mbm_scenes(1, seed=5) + [_can_scene()]:
        ref, fast = _pair(scene)
        for qa, qb, n in _random_edges(rng, 150):
            want = ref.edge_collides(qa, qb, n)
            got = fast.edge_collides(qa, qb, n)
            assert np.array_equal(want, got), (qa.tolist(), qb.tolist(), n)
            assert np.array_equal(fast.kernel.edge_collides(qa, qb, n, chunk=0), got)
            order = sphere_kernel.edge_order(n)
            touched = set(want.tolist())
            expected = [p for p, k in enumerate(order.tolist()) if k in touched]
            first = fast.kernel.touches(qa, qb, n, order, 0, 1, out)
            assert first == min(1, len(expected)) and (not expected or out[0] == expected[0])
            found, start = [], 0
            while (count := fast.kernel.touches(qa, qb, n, order, start, 7, out)) > 0:
                found += out[:count].tolist()
                start = found[-1] + 1
            assert found == expected
            edges += 1
            with_touch += bool(len(want))
    assert edges >= 1000 and 100 < with_touch < edges - 100


def test_batches_of_any_size_and_short_edges():
    ref, fast = _pair(_handover_scenes(1, seed=13)[0])
    qs = _near_states(np.random.default_rng(22), 300)
    assert fast.collides(np.zeros((0, 7))).shape == (0,)
    for size in (1, 2, 7, 64, 300):
        np.testing.assert_array_equal(fast.collides(qs[:size]), ref.collides(qs[:size]))
    for n in (1, 2, 3, sphere_kernel.CHUNK, sphere_kernel.CHUNK + 1):
        np.testing.assert_array_equal(fast.edge_collides(qs[0], qs[1], n), ref.edge_collides(qs[0], qs[1], n))
    ro = qs[:5].copy()
    ro.setflags(write=False)  # converted, not compiled anew
    np.testing.assert_array_equal(fast.collides(ro), ref.collides(ro))


def test_edge_order_is_every_step_once_coarsest_first():
    for n in (1, 2, 5, 8, 9, 17, 64, 203, 1000):
        order = sphere_kernel.edge_order(n)
        assert sorted(order.tolist()) == list(range(1, n + 1))
        head = min(n, sphere_kernel.CHUNK)
        assert order[0] == n and list(order[1:head]) == list(rrt._bisection_order(n)[:head - 1])
        whole = (n - head) // sphere_kernel.CHUNK
        runs = order[head:head + whole * sphere_kernel.CHUNK].reshape(-1, sphere_kernel.CHUNK)
        assert np.all(runs[:, -1] - runs[:, 0] < 2 * sphere_kernel.CHUNK)  # each run is neighbouring steps


def _counting(check):
    """check, and a one-item list counting its calls."""
    calls = [0]

    def counted(q):
        calls[0] += 1
        return check(q)

    return counted, calls


def test_the_kernels_edge_checker_accepts_exactly_what_the_meshes_accept():
    """>= 1,000 free-ended edges in MBM-style scenes (shelves, cages, cans: tight spaces): the
    planner's edge check on the compiled kernel (sphere scan, exact confirmation of touched
    states) accepts a segment exactly when the exact segment check does, as the numpy one
    does; and the spheres alone never accept a segment the meshes refuse."""
    rng = np.random.default_rng(23)
    accepted = refused = confirmed_free = 0
    for scene in _mbm_scenes(1, seed=7):
        ref, fast = _pair(scene)
        exact, calls = _counting(scene.checker())
        by_kernel = rrt._edge_checker(fast, exact, rrt.DEFAULT_RESOLUTION_M)
        by_numpy = rrt._edge_checker(ref, scene.checker(), rrt.DEFAULT_RESOLUTION_M)
        edges = 0
        while edges < 260:
            qa = _near_states(rng, 2)[rng.integers(2)]
            qb = np.clip(qa + rng.normal(0, 1.0, 7), Q_MIN, Q_MAX)
            if scene.collides(qa) or scene.collides(qb):
                continue
            edges += 1
            n = max(1, int(np.ceil(rrt.sweep_bound(qa, qb) / rrt.DEFAULT_RESOLUTION_M)))
            truth = rrt.segment_free(scene, qa, qb, check_ends=False)
            before = calls[0]
            ok = by_kernel(qa, qb)
            assert ok == truth == by_numpy(qa, qb), (qa.tolist(), qb.tolist())
            assert truth or fast.edge_collides(qa, qb, n).size > 0
            accepted += ok
            refused += not ok
            confirmed_free += ok and calls[0] > before  # touched, and the meshes said free
    assert accepted + refused >= 1000 and accepted >= 200 and refused >= 50 and confirmed_free > 0


def test_fast_plans_in_mbm_style_scenes_pass_the_exact_judge():
    before = rrt.STATS.judge_refused
    rng = np.random.default_rng(24)
    searched = 0
    for name in mbm.SETS:
        for _ in range(2):
            prims, qs, qg = mbm.generate_problem(name, rng)
            scene = to_primitives(to_obstacles(prims)).scene()
            res = rrt.plan(scene, qs, qg, 2.0, fast=True, seed=0)
            assert res.ok, (name, res.reason)
            assert res.direct or res.fast
            assert rrt.path_free(scene, res.path)
            searched += not res.direct
    assert searched >= 3
    assert rrt.STATS.judge_refused == before


def test_numpy_stays_selectable_and_numba_is_the_default():
    assert spheres.resolve_kernel() == "numba" and spheres.resolve_kernel("numpy") == "numpy"
    assert rrt.FAST_DEFAULT
    assert rrt.sphere_scene(CollisionScene()).kernel is not None
    assert spheres.SphereScene.from_primitives(kernel="numpy").kernel is None
    with pytest.raises(ValueError, match="sphere kernel must be one of numba, numpy"):
        spheres.SphereScene.from_primitives(kernel="cuda")
    assert rrt.warm_fast() >= 0


def test_importing_the_planner_leaves_numba_unloaded():
    """The planner service's modules import without numba; it loads with the first sphere
    scene (or the service's warm-up)."""
    code = ("import sys\n"
            "import handover.services.planner.service, handover.services.planner.bench\n"
            "from handover.services.planner import rrt, spheres\n"
            "assert 'numba' not in sys.modules, 'numba imported'\n"
            "print(rrt.FAST_DEFAULT)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "True"


def test_without_a_writable_cache_folder_the_kernel_still_compiles(tmp_path):
    """Where numba finds no folder to cache in (a read-only install without NUMBA_CACHE_DIR),
    it refuses cache=True; the kernel's functions then compile in memory instead."""
    pkg = tmp_path / "ro"
    pkg.mkdir()
    shutil.copy(Path(sphere_kernel.__file__), pkg / "kernel_copy.py")
    (pkg / "__pycache__").write_text("a file where numba wants its folder\n")
    blocked = tmp_path / "not-a-folder"
    blocked.write_text("")
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_")}
    env.update(HOME=str(blocked / "home"), XDG_CACHE_HOME=str(blocked / "cache"), PYTHONPATH=str(pkg))
    code = ("import kernel_copy as k\n"
            "from numba.core.caching import NullCache\n"
            "assert isinstance(k.run._cache, NullCache), type(k.run._cache)\n"
            "print(k._capsule_d2(1.0, 0.0, 0.0, 0.0, 0.0, 2.0))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "1.0"


def test_the_kernel_checks_what_the_request_put_in_the_scene():
    """A plan-level check: a wall across the way refuses the straight edge in both kernels and
    the kernel-driven search goes around it."""
    wall = np.eye(4)
    wall[:3, 3] = [0.45, 0.0, 0.45]
    scene = CollisionScene(boxes=[(wall, (0.3, 0.04, 0.5))])
    qa, qb = Q_HOME.copy(), Q_HOME.copy()
    qa[0], qb[0] = -1.0, 1.0
    n = max(1, int(np.ceil(rrt.sweep_bound(qa, qb) / rrt.DEFAULT_RESOLUTION_M)))
    ref, fast = _pair(scene)
    assert fast.edge_collides(qa, qb, n).size > 0
    np.testing.assert_array_equal(fast.edge_collides(qa, qb, n), ref.edge_collides(qa, qb, n))
    res = rrt.plan(scene, qa, qb, 2.0, fast=True)
    assert res.ok and res.fast and rrt.path_free(scene, res.path)
