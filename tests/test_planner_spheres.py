"""The sphere model of the Panda (issue 20): it covers the meshes, it never calls free what the
exact meshes call a collision, the fast search's edges and paths are free under the exact
meshes, the exact judge's fallback works, and the bench compares against the naive planner."""

import json
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from handover.services.planner import rrt, sphere_kernel, spheres
from handover.services.planner.handover_scenes import handover_request
from handover.services.planner.scene import to_primitives
from handover.shared.panda import GRIPPER_WIDTH_MAX, Q_HOME, Q_MAX, Q_MIN, CollisionScene, load_panda
from handover.shared.settings import PlannerSettings
from handover.shared.taxonomy import HOLDING_CLASSES

MBM = Path(__file__).parent / "data" / "mbm"


def _handover_scenes(k: int, seed: int = 0) -> list[CollisionScene]:
    """k generated handover scenes (table, block, hand spheres and capsule, camera, body), padded
    as the planner pads them, the holding classes in turn."""
    rng = np.random.default_rng(seed)
    pad = PlannerSettings().padding_m
    return [to_primitives(list(handover_request(rng, HOLDING_CLASSES[i % 5]).obstacles), pad).scene() for i in range(k)]


def _can_scene() -> CollisionScene:
    """Cylinders (cans) on a table and a shelf board over them: the kinds the handover scenes lack."""
    table, board = np.eye(4), np.eye(4)
    table[:3, 3] = [0.55, 0.0, 0.1]
    board[:3, 3] = [0.55, 0.0, 0.55]
    cans = []
    for k, (x, y) in enumerate([(0.45, -0.2), (0.55, 0.1), (0.65, 0.3), (0.4, 0.35)]):
        T = np.eye(4)
        if k % 2:  # one lying down, its axis along y
            T[:3, :3] = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
        T[:3, 3] = [x, y, 0.2]
        cans.append((T, 0.035, 0.16))
    return CollisionScene(boxes=[(table, (0.5, 1.0, 0.04)), (board, (0.4, 0.9, 0.02))], cylinders=cans,
                          spheres=[((0.3, -0.4, 0.4), 0.06)], capsules=[((0.7, -0.3, 0.3), (0.7, -0.3, 0.7), 0.04)])


def _near_states(rng, n: int) -> np.ndarray:
    """Configurations over the whole range and, as many, small moves around the ready pose
    reaching forward and down: where the arm meets tables, hands and cans."""
    wide = rng.uniform(Q_MIN, Q_MAX, size=(n // 2, 7))
    reach = Q_HOME + rng.normal(0.0, 0.6, size=(n - n // 2, 7)) * np.array([1.0, 0.8, 1.0, 0.8, 1.0, 0.8, 1.0])
    return np.clip(np.vstack([wide, reach]), Q_MIN, Q_MAX)


# -- the cover ---------------------------------------------------------------------------------


def test_shipped_spheres_cover_every_mesh_vertex_and_hull_point():
    assert spheres.uncovered(samples=3000) == []


@pytest.mark.parametrize("width", [0.0, 0.013, 0.04, GRIPPER_WIDTH_MAX])
def test_spheres_cover_the_meshes_where_the_arm_puts_them(width):
    """Every vertex of every collision geometry, placed by pinocchio at random configurations
    with the fingers at ``width``, lies in a sphere of its own geometry placed by the batched
    kinematics: the fingers' spheres move with the gripper."""
    panda = load_panda()
    full, geom = panda.full_model, panda.collision_model
    data, gdata = full.createData(), geom.createData()
    arm = spheres.arm_spheres(width)
    local = {name: v for name, _, v in spheres.geometry_vertices()}
    qs = np.random.default_rng(1).uniform(Q_MIN, Q_MAX, size=(40, 7))
    centres = spheres.sphere_centres(qs, width)
    for n, q in enumerate(qs):
        pin.forwardKinematics(full, data, np.r_[q, 0.5 * width, 0.5 * width])
        pin.updateGeometryPlacements(full, data, geom, gdata)
        for g, obj in enumerate(geom.geometryObjects):
            M = data.oMi[obj.parentJoint]  # vertices are in the parent joint's frame
            world = local[obj.name] @ M.rotation.T + M.translation
            own = arm.geometry == g
            d = np.linalg.norm(world[:, None, :] - centres[n, own][None], axis=2) - arm.radius[own][None]
            assert d.min(1).max() <= 1e-9, (obj.name, width, d.min(1).max())


def test_fitting_covers_what_it_fits():
    v = np.random.default_rng(0).normal(size=(60, 3)) * np.array([0.1, 0.04, 0.03])
    s = spheres.fit_geometry(v, cell_m=0.03)
    assert 1 < len(s) <= spheres.MAX_PER_GEOMETRY
    w = np.random.default_rng(1).dirichlet(np.full(len(v), 0.2), size=2000) @ v  # points of the hull
    for pts in (v, w):
        assert (np.linalg.norm(pts[:, None] - s[None, :, :3], axis=2) - s[None, :, 3]).min(1).max() <= 0


def test_kinematics_match_pinocchio():
    full = load_panda().full_model
    data = full.createData()
    qs = np.random.default_rng(2).uniform(Q_MIN, Q_MAX, size=(30, 7))
    R, t = spheres.kinematics().frames(qs)
    for n, q in enumerate(qs):
        pin.forwardKinematics(full, data, np.r_[q, 0.0, 0.0])
        for j in range(1, 8):
            np.testing.assert_allclose(R[n, j], data.oMi[j].rotation, atol=1e-12)
            np.testing.assert_allclose(t[n, j], data.oMi[j].translation, atol=1e-12)


# -- the fast model against the exact one ------------------------------------------------------


def test_spheres_never_call_free_what_the_meshes_call_a_collision():
    """>= 1,000 configurations in handover scenes (and a scene of cans, cylinders and capsules):
    wherever the exact model finds a contact, scene or self, the sphere model does too."""
    rng = np.random.default_rng(3)
    scenes = _handover_scenes(5) + [_can_scene()]
    total = exact_hits = sphere_hits = 0
    for scene in scenes:
        fast = rrt.sphere_scene(scene)
        qs = _near_states(rng, 600)
        exact = np.array([scene.collides(q) for q in qs])
        touch = fast.collides(qs)
        missed = np.flatnonzero(exact & ~touch)
        assert missed.size == 0, f"spheres call {missed.size} colliding states free, e.g. {qs[missed[0]].tolist()}"
        total += len(qs)
        exact_hits += int(exact.sum())
        sphere_hits += int(touch.sum())
    assert total >= 3000
    assert exact_hits >= 300  # the test saw contacts, not only free space
    assert sphere_hits < 2.5 * exact_hits  # and the spheres are not one big blob


def test_self_pairs_are_the_exact_models_and_only_self_without_obstacles():
    rng = np.random.default_rng(4)
    bare = CollisionScene()
    fast = rrt.sphere_scene(bare)
    assert fast.obstacles.count == 0 and len(fast._pairs) == len(load_panda().collision_model.collisionPairs)
    qs = rng.uniform(Q_MIN, Q_MAX, size=(1500, 7))
    exact = np.array([bare.collides(q) for q in qs])
    assert exact.sum() > 20
    assert not np.any(exact & ~fast.collides(qs))
    no_self = rrt.sphere_scene(CollisionScene(include_self=False))
    assert not no_self.collides(qs).any()


def _edges(rng, scene, count: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Random free-ended edges of RRT-Connect's lengths (up to its default range), half of them
    starting at the ready pose's neighbourhood, where the scenes are."""
    out = []
    while len(out) < count:
        qa = _near_states(rng, 2)[rng.integers(2)]
        qb = np.clip(qa + rng.normal(0, 1.2, 7), Q_MIN, Q_MAX)
        if not scene.collides(qa) and not scene.collides(qb):
            out.append((qa, qb))
    return out


def test_every_edge_the_fast_check_accepts_is_free_under_the_meshes():
    """>= 1,000 path segments: the fast edge check (sphere batch, exact confirmation of touched
    states) accepts only segments the exact segment check accepts at the same resolution; the
    spheres alone (no confirmation) accept only such segments too."""
    rng = np.random.default_rng(5)
    accepted = refused = pure_accepted = touched_but_free = 0
    for scene in _handover_scenes(3, seed=7) + [_can_scene()]:
        fast = rrt.sphere_scene(scene)
        free = rrt._edge_checker(fast, scene.checker(), rrt.DEFAULT_RESOLUTION_M)
        for qa, qb in _edges(rng, scene, 300):
            exact = rrt.segment_free(scene, qa, qb, check_ends=False)
            n = max(1, int(np.ceil(rrt.sweep_bound(qa, qb) / rrt.DEFAULT_RESOLUTION_M)))
            pure = fast.edge_collides(qa, qb, n).size == 0
            ok = free(qa, qb)
            assert ok == exact, (qa.tolist(), qb.tolist())  # confirmation makes it exact
            assert exact or not pure
            accepted += ok
            refused += not ok
            pure_accepted += pure
            touched_but_free += ok and not pure
    assert accepted + refused >= 1200 and accepted >= 1000 and refused >= 50
    assert touched_but_free > 0  # the exact confirmation was exercised


def test_fast_plans_pass_the_exact_judge():
    """Whole plans of the fast search (RRT-Connect, then OMPL's simplifier) pass the exact
    judge at the planner's step, with no fallback. (Not at a finer step: a state between two of
    the planner's 1 cm checks may touch, for the exact search as for this one.)"""
    before = rrt.STATS.judge_refused
    wall = np.eye(4)
    wall[:3, 3] = [0.45, 0.0, 0.45]
    scenes = [CollisionScene(boxes=[(wall, (0.3, 0.04, 0.5))]), _can_scene()]
    rng = np.random.default_rng(6)
    segments = plans = 0
    for scene in scenes:
        for _ in range(6):
            qa, qb = Q_HOME.copy(), Q_HOME.copy()
            qa[0], qb[0] = rng.uniform(-1.4, -0.8), rng.uniform(0.8, 1.4)
            if scene.collides(qa) or scene.collides(qb) or rrt.segment_free(scene, qa, qb):
                continue
            res = rrt.plan(scene, qa, qb, 2.0, fast=True)
            assert res.ok and res.fast, res.reason
            assert rrt.path_free(scene, res.path)
            plans += 1
            segments += len(res.path) - 1
    assert plans >= 6 and segments >= plans
    assert rrt.STATS.judge_refused == before


def test_a_path_the_judge_refuses_falls_back_to_the_exact_search(monkeypatch):
    """Break the cover on purpose (the sphere batch, numpy's or the compiled kernel's, calls
    every edge free, no exact probes): the fast search returns a path through the wall, the
    judge refuses it, the refusal is counted and the exact search's path is what comes back."""
    wall = np.eye(4)
    wall[:3, 3] = [0.45, 0.0, 0.45]
    scene = CollisionScene(boxes=[(wall, (0.3, 0.04, 0.5))])
    qa, qb = Q_HOME.copy(), Q_HOME.copy()
    qa[0], qb[0] = -1.0, 1.0
    assert not rrt.segment_free(scene, qa, qb)
    monkeypatch.setattr(rrt, "PROBES", 1)
    monkeypatch.setattr(spheres.SphereScene, "edge_collides", lambda self, a, b, n: np.zeros(0, dtype=int))
    monkeypatch.setattr(sphere_kernel.Kernel, "touches", lambda self, *args, **kwargs: 0)
    before = rrt.STATS.judge_refused
    res = rrt.plan(scene, qa, qb, 3.0, fast=True)
    assert rrt.STATS.judge_refused == before + 1
    monkeypatch.undo()
    assert res.ok and not res.fast
    assert rrt.path_free(scene, res.path)


# -- bad input -----------------------------------------------------------------------------------


def test_bad_input_is_named():
    import coal

    with pytest.raises(ValueError, match="gripper width"):
        spheres.arm_spheres(0.2)
    with pytest.raises(ValueError, match=r"obstacle 0: Convex"):
        spheres.obstacles_from_shapes([(load_panda().collision_model.geometryObjects[1].geometry, np.eye(4))])
    with pytest.raises(ValueError, match="vertices must be"):
        spheres.fit_geometry(np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"box\[0\] size"):
        spheres.SphereScene.from_primitives(boxes=[(np.eye(4), (0.1, -0.1, 0.1))])
    with pytest.raises(ValueError, match="resolution_m"):
        rrt.plan(CollisionScene(), Q_HOME, Q_HOME, 1.0, resolution_m=0.0)
    assert spheres.obstacles_from_shapes([(coal.Sphere(0.1), np.eye(4))]).count == 1
    with pytest.raises(SystemExit):
        spheres.main(["--check", "--cell", "-1"])


def test_an_obstacle_the_spheres_cannot_check_leaves_the_search_exact(monkeypatch):
    """A scene the sphere model refuses (here: made to refuse) is searched over the exact meshes
    alone, and counted."""
    wall = np.eye(4)
    wall[:3, 3] = [0.45, 0.0, 0.45]
    scene = CollisionScene(boxes=[(wall, (0.3, 0.04, 0.5))])

    def refuse(cls, s, width=None):
        raise ValueError("obstacle 0: Plane has no sphere-model check")

    monkeypatch.setattr(spheres.SphereScene, "from_collision_scene", classmethod(refuse))
    qa, qb = Q_HOME.copy(), Q_HOME.copy()
    qa[0], qb[0] = -1.0, 1.0
    before = rrt.STATS.unavailable
    res = rrt.plan(scene, qa, qb, 3.0, fast=True)
    assert rrt.STATS.unavailable == before + 1
    assert res.ok and not res.fast and rrt.path_free(scene, res.path)


# -- the bench -----------------------------------------------------------------------------------


def test_bench_compare_naive_prints_the_ratio():
    from typer.testing import CliRunner

    from handover.cli import app

    r = CliRunner().invoke(app, ["planner", "bench", "--mbm", str(MBM), "--compare-naive", "--json", "--time-limit", "1"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout.strip().splitlines()[-1])
    box = out["sets"]["box"]
    assert "naive" in box and "ratio_p50" in box and "checks_per_s" in box
    assert "naive / fast median planning time:" in r.stderr
    if out["overall"]["ratio_p50"] is not None:
        assert f"naive / fast median planning time: {out['overall']['ratio_p50']}" in r.stderr
    bad = CliRunner().invoke(app, ["planner", "bench", "--mbm", str(MBM), "--time-limit", "0"])
    assert bad.exit_code != 0 and "--time-limit" in bad.output
