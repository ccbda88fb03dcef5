"""A sphere model of the Franka Panda for fast, batched collision checks (issue 20).

Why spheres. The exact model (``handover.shared.panda.CollisionScene``: pinocchio + coal on the
convex hulls of example-robot-data's collision meshes) costs a few microseconds per state and is
called once per state from Python. RRT-Connect spends nearly all its time validating edges of a
few hundred states each. Spheres, as VAMP and cuRobo use, turn a whole edge into a handful of
numpy array operations: forward kinematics of every state at once, then sphere-primitive and
sphere-sphere distances. The exact model stays the judge of the final path (see rrt.py).

Why the spheres COVER the meshes, exactly, not merely the vertices. Each link's collision
geometry (a convex hull, or one of the fingers' boxes) is cut into convex pieces: the hull
intersected with the Voronoi cells of k-means centres of points drawn inside it. A ball that
holds every vertex of a convex piece holds the whole piece (a ball is convex), so the union of
the pieces' enclosing balls holds the whole hull, not just the mesh's vertices. Pieces with no
interior are skipped: they lie on the shared faces of the others. Radii get ``MARGIN_M`` more,
for GJK's tolerance and rounding. So a state the spheres call free is free under the meshes;
the reverse does not hold (the balls bulge a little), which is why rrt.py confirms a sphere
contact with the exact model before calling a state invalid.

Where the spheres live. Each geometry's spheres are stored in the frame of its parent joint
(the fingers' in their own prismatic joints' frames) in ``panda_spheres.py``, a module constant
written by ``python -m handover.services.planner.spheres --write`` from the meshes the
installed example-robot-data ships (nothing is downloaded); ``--check`` says whether the shipped
spheres still cover the installed meshes. At a given gripper width the finger spheres are moved
once into joint 7's frame, so forward kinematics needs the seven arm joints only.

Self-collision keeps exactly the pairs the exact model checks (the SRDF's 44), per geometry pair:
the spheres of the two geometries are tested against each other. Sphere self-collision is
conservative like the scene checks (covering balls), never wrong in the unsafe direction, so it
is kept; a sphere contact between two links is confirmed by the exact model like any other.

Two implementations of the same checks. ``SphereScene(..., kernel=...)`` picks one:
- ``"numpy"``, this module's own batched array code: the reference. 8-15 us a state in
  batches of 30-300 states (``--bench``), a few hundred us of per-call overhead on top (about
  150 numpy operations), so no faster than coal's exact check (about 7 us a state from
  Python): overhead-bound at RRT-Connect's edge lengths.
- ``"numba"``, the compiled kernel in ``sphere_kernel.py``: the same model and the same tests,
  state by state, stopping at the first contact, an edge stopping at its first touched state;
  0.8-2 us a state in batches, under 1 us along edges (``--bench``). The default wherever numba
  imports (``kernel=None``); numpy otherwise.
Both decide alike (tests/test_sphere_kernel.py compares them on thousands of states and edges).
"""

from __future__ import annotations

import contextlib
import functools
import importlib.util
import json
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

MARGIN_M = 1e-4
"""Added to every fitted radius (m): GJK's tolerance and rounding, far below anything physical."""
CELL_M = 0.055
"""Target piece size for the k-means cut (m): about one sphere per cube of this edge."""
MAX_PER_GEOMETRY = 16
"""Most spheres for one geometry."""
MODULE = Path(__file__).with_name("panda_spheres.py")
"""Where ``--write`` puts the fitted spheres."""


# --- fitting ---------------------------------------------------------------------------------


def geometry_vertices() -> list[tuple[str, int, np.ndarray]]:
    """(geometry name, parent joint, vertices (V, 3) in the parent joint's frame) for every
    collision geometry of the loaded Panda: the convex hulls' points, the finger boxes' corners."""
    import coal

    from handover.shared.panda import load_panda

    out = []
    for obj in load_panda().collision_model.geometryObjects:
        shape = obj.geometry
        if isinstance(shape, coal.ConvexBase):
            local = np.array(shape.points(), dtype=float)
        elif isinstance(shape, coal.Box):
            h = np.array(shape.halfSide, dtype=float)
            local = np.array([[a, b, c] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)], dtype=float) * h
        else:
            raise RuntimeError(f"{obj.name}: collision shape {type(shape).__name__} has no sphere fitting")
        M = obj.placement
        out.append((obj.name, int(obj.parentJoint), local @ M.rotation.T + M.translation))
    return out


def _enclosing_ball(points: np.ndarray) -> tuple[np.ndarray, float]:
    """A small ball holding every point: the centre minimising the farthest distance (Nelder-
    Mead from the box centre). Its radius is the true farthest distance, so it always covers."""
    from scipy.optimize import minimize

    start = 0.5 * (points.min(0) + points.max(0))

    def far(c):
        return float(np.sqrt(((points - c) ** 2).sum(1).max()))

    res = minimize(far, start, method="Nelder-Mead", options={"xatol": 1e-6, "fatol": 1e-7, "maxiter": 2000})
    centre = res.x if far(res.x) < far(start) else start
    return centre, far(centre)


def _pieces(vertices: np.ndarray, k: int, rng: np.random.Generator) -> list[np.ndarray]:
    """The vertices of each convex piece hull ∩ Voronoi cell of k k-means centres."""
    from scipy.cluster.vq import kmeans2
    from scipy.optimize import linprog
    from scipy.spatial import ConvexHull, HalfspaceIntersection

    hull = ConvexHull(vertices)
    if k == 1:
        return [vertices[hull.vertices]]
    lo, hi = vertices.min(0), vertices.max(0)
    draw = rng.uniform(lo, hi, size=(40000, 3))
    inside = draw[(draw @ hull.equations[:, :3].T + hull.equations[:, 3]).max(1) <= 0]
    centres, _ = kmeans2(inside, k, seed=rng, minit="++")
    out = []
    for i, ci in enumerate(centres):
        others = np.delete(centres, i, axis=0)
        # (cj - ci) . x <= (|cj|^2 - |ci|^2) / 2, as A x + b <= 0
        vor = np.column_stack([others - ci, -0.5 * ((others ** 2).sum(1) - ci @ ci)])
        hs = np.vstack([hull.equations, vor])
        norms = np.linalg.norm(hs[:, :3], axis=1)
        # Chebyshev centre: max t with A x + t |A| <= -b
        lp = linprog(np.r_[0, 0, 0, -1.0], A_ub=np.column_stack([hs[:, :3], norms]), b_ub=-hs[:, 3],
                     bounds=[(None, None)] * 3 + [(0, None)], method="highs")
        if lp.status != 0 or lp.x[3] < 1e-6:
            continue  # empty, or no interior: covered by the neighbouring pieces
        piece = HalfspaceIntersection(hs, lp.x[:3]).intersections
        out.append(piece)
    return out


def fit_geometry(vertices: np.ndarray, seed: int = 0, cell_m: float = CELL_M,
                 max_spheres: int = MAX_PER_GEOMETRY) -> np.ndarray:
    """Spheres (n, 4: x, y, z, r) covering the convex hull of ``vertices`` (see the module
    docstring for why the cover is exact)."""
    from scipy.spatial import ConvexHull

    vertices = np.asarray(vertices, dtype=float)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) < 4:
        raise ValueError(f"vertices must be (V >= 4, 3), got shape {vertices.shape}")
    volume = ConvexHull(vertices).volume
    k = int(min(max_spheres, max(1, round(volume / cell_m ** 3))))
    rng = np.random.default_rng(seed)
    balls = []
    for piece in _pieces(vertices, k, rng):
        centre, radius = _enclosing_ball(piece)
        balls.append([*centre, radius + MARGIN_M])
    return np.array(balls)


def fit_all(seed: int = 0, cell_m: float = CELL_M) -> list[dict]:
    """Fitted spheres of every collision geometry: [{name, joint, spheres [[x, y, z, r], ...]}]."""
    return [{"name": name, "joint": joint, "spheres": fit_geometry(v, seed, cell_m).round(6).tolist()}
            for name, joint, v in geometry_vertices()]


def write_module(path: Path = MODULE, seed: int = 0, cell_m: float = CELL_M) -> list[dict]:
    """Fit the spheres and write them as the module constant ``SPHERES`` of ``path``."""
    fitted = fit_all(seed, cell_m)
    from handover.shared.panda import load_panda

    lines = ['"""The fitted sphere model of the Panda. Generated; do not edit by hand:',
             f"python -m handover.services.planner.spheres --write (seed {seed}, cell {cell_m} m), from",
             f"{load_panda().urdf.name}'s collision meshes as example-robot-data ships them. Each entry is one",
             "collision geometry: its name, its parent joint in the full (9-joint) model, and its",
             'spheres (x, y, z, radius) in that joint\'s frame, metres. See spheres.py."""', "",
             "SPHERES = ["]
    for g in fitted:
        lines.append(f"    {{\"name\": {json.dumps(g['name'])}, \"joint\": {g['joint']}, \"spheres\": [")
        lines += [f"        ({', '.join(f'{x:.6f}' for x in s)})," for s in g["spheres"]]
        lines.append("    ]},")
    lines.append("]")
    Path(path).write_text("\n".join(lines) + "\n")
    return fitted


def uncovered(spheres: Sequence[dict] | None = None, samples: int = 2000, seed: int = 0) -> list[str]:
    """Lines naming every vertex of a collision geometry outside all of its spheres, and every
    sampled point of its hull (random convex combinations) outside them; empty when covered."""
    spheres = load_spheres() if spheres is None else spheres
    by_name = {g["name"]: np.asarray(g["spheres"], dtype=float).reshape(-1, 4) for g in spheres}
    rng = np.random.default_rng(seed)
    problems = []
    for name, _, v in geometry_vertices():
        if name not in by_name:
            problems.append(f"{name}: no spheres")
            continue
        s = by_name[name]
        w = rng.dirichlet(np.full(len(v), 0.3), size=samples)
        for what, pts in (("vertex", v), ("hull point", w @ v)):
            d = np.sqrt(((pts[:, None, :] - s[None, :, :3]) ** 2).sum(2)) - s[None, :, 3]
            bad = np.flatnonzero(d.min(1) > 0)
            if bad.size:
                problems.append(f"{name}: {bad.size} {what}(s) outside every sphere, e.g. {pts[bad[0]].round(4).tolist()} "
                                f"by {1000 * d[bad[0]].min():.2f} mm")
    return problems


@functools.cache
def load_spheres() -> tuple[dict, ...]:
    """The shipped spheres (``panda_spheres.SPHERES``)."""
    from handover.services.planner.panda_spheres import SPHERES

    return tuple(SPHERES)


# --- the model: batched forward kinematics and the spheres at a gripper width ---------------


@dataclass(frozen=True)
class ArmSpheres:
    """The spheres of every collision geometry with the fingers at one width, each attached to
    one of the frames 0 (the base) .. 7 (joint 7, which carries the hand and the fingers)."""

    frame: np.ndarray
    """(S,) frame index 0..7 of each sphere."""
    local: np.ndarray
    """(S, 3) centres in their frame."""
    radius: np.ndarray
    """(S,) radii."""
    geometry: np.ndarray
    """(S,) index of the collision geometry each sphere covers."""
    names: tuple[str, ...]
    """Geometry names, by geometry index."""
    bound_local: np.ndarray
    """(G, 3) per geometry, the centre of a ball holding all its spheres, in its frame."""
    bound_radius: np.ndarray
    """(G,) its radius."""
    bound_frame: np.ndarray
    """(G,) its frame."""


class Kinematics:
    """Forward kinematics of the seven arm joints for many states at once (numpy), from the
    pinocchio model's own joint placements (every arm joint is a revolute about its local z).

    Each step is one BLAS product over all states ((N*3, 3) @ (3, 3)) and a few elementwise
    operations: numpy's stacked matmul on 3x3 blocks measured 3-4x slower than that."""

    def __init__(self):
        from handover.shared.panda import load_panda

        full = load_panda().full_model
        for j in range(1, 8):
            if full.joints[j].shortname() != "JointModelRZ" or full.parents[j] != j - 1:
                raise RuntimeError(f"joint {full.names[j]} is not a revolute about z after joint {j - 1}")
        self.rot = np.array([full.jointPlacements[j].rotation for j in range(1, 8)])
        self.trans = np.array([full.jointPlacements[j].translation for j in range(1, 8)])

    def frames(self, qs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(R (N, 8, 3, 3), t (N, 8, 3)): the base (identity) and joints 1..7 in panda_link0."""
        n = len(qs)
        R = np.empty((n, 8, 3, 3))
        t = np.empty((n, 8, 3))
        R[:, 0] = np.eye(3)
        t[:, 0] = 0.0
        c, s = np.cos(qs), np.sin(qs)
        Rp, tp = np.broadcast_to(np.eye(3), (n, 3, 3)), np.zeros((n, 3))
        for j in range(7):
            Rj = (Rp.reshape(-1, 3) @ self.rot[j]).reshape(n, 3, 3)
            tp = tp + Rp @ self.trans[j]
            cj, sj = c[:, j, None], s[:, j, None]
            out = np.empty((n, 3, 3))
            out[:, :, 0] = Rj[:, :, 0] * cj + Rj[:, :, 1] * sj
            out[:, :, 1] = Rj[:, :, 1] * cj - Rj[:, :, 0] * sj
            out[:, :, 2] = Rj[:, :, 2]
            R[:, j + 1], t[:, j + 1] = out, tp
            Rp = out
        return R, t


@functools.cache
def kinematics() -> Kinematics:
    return Kinematics()


@functools.lru_cache(maxsize=16)
def arm_spheres(width: float) -> ArmSpheres:
    """The shipped spheres with the fingers opened to ``width`` (each finger at width / 2 along
    its joint's axis), all attached to frames 0..7."""
    import pinocchio as pin

    from handover.shared.panda import GRIPPER_WIDTH_MAX, GRIPPER_WIDTH_MIN, load_panda

    w = float(width)
    if not (GRIPPER_WIDTH_MIN <= w <= GRIPPER_WIDTH_MAX):
        raise ValueError(f"gripper width must be in [{GRIPPER_WIDTH_MIN}, {GRIPPER_WIDTH_MAX}] m, got {w}")
    panda = load_panda()
    full = panda.full_model
    geoms = panda.collision_model.geometryObjects
    fitted = {g["name"]: g for g in load_spheres()}
    data = full.createData()
    q = pin.neutral(full)
    q[7:] = 0.5 * w
    pin.forwardKinematics(full, data, q)
    frame, local, radius, geometry, names = [], [], [], [], []
    bl, br, bf = [], [], []
    for gi, obj in enumerate(geoms):
        if obj.name not in fitted:
            raise RuntimeError(f"no fitted spheres for collision geometry {obj.name}: rerun "
                               "python -m handover.services.planner.spheres --write")
        g = fitted[obj.name]
        if g["joint"] != obj.parentJoint:
            raise RuntimeError(f"{obj.name}: fitted on joint {g['joint']}, the model has {obj.parentJoint}")
        s = np.asarray(g["spheres"], dtype=float).reshape(-1, 4)
        c, r = s[:, :3], s[:, 3]
        j = int(obj.parentJoint)
        if j > 7:  # a finger: its joint's pose in joint 7's frame at this width
            M = data.oMi[7].inverse() * data.oMi[j]
            c = c @ M.rotation.T + M.translation
            j = 7
        frame += [j] * len(r)
        local.append(c)
        radius.append(r)
        geometry += [gi] * len(r)
        names.append(obj.name)
        centre, rad = _enclosing_ball_of_balls(c, r)
        bl.append(centre)
        br.append(rad)
        bf.append(j)
    return ArmSpheres(np.array(frame), np.vstack(local), np.concatenate(radius), np.array(geometry), tuple(names),
                      np.array(bl), np.array(br), np.array(bf))


def _enclosing_ball_of_balls(c: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, float]:
    centre = 0.5 * ((c - r[:, None]).min(0) + (c + r[:, None]).max(0))
    return centre, float((np.linalg.norm(c - centre, axis=1) + r).max())


def sphere_centres(qs: np.ndarray, width: float) -> np.ndarray:
    """World centres (N, S, 3) of every sphere for the states ``qs`` (N, 7): pinocchio-free."""
    arm = arm_spheres(width)
    R, t = kinematics().frames(np.asarray(qs, dtype=float).reshape(-1, 7))
    return np.einsum("nsij,sj->nsi", R[:, arm.frame], arm.local) + t[:, arm.frame]


# --- obstacles --------------------------------------------------------------------------------


@dataclass
class Obstacles:
    """Primitives as arrays, in panda_link0 (padding already applied by whoever built them)."""

    sphere_c: np.ndarray
    sphere_r: np.ndarray
    capsule_a: np.ndarray
    capsule_b: np.ndarray
    capsule_r: np.ndarray
    box_R: np.ndarray
    box_t: np.ndarray
    box_half: np.ndarray
    cyl_R: np.ndarray
    cyl_t: np.ndarray
    cyl_r: np.ndarray
    cyl_half: np.ndarray

    def __post_init__(self):
        # every box (cylinder) frame side by side, (3, 3K): one product takes points into all
        # of them, p_k = (c - t_k) R_k = c R_k - t_k R_k
        self.box_frame = self.box_R.transpose(1, 0, 2).reshape(3, -1)
        self.box_offset = np.einsum("kj,kji->ki", self.box_t, self.box_R).ravel()
        self.cyl_frame = self.cyl_R.transpose(1, 0, 2).reshape(3, -1)
        self.cyl_offset = np.einsum("kj,kji->ki", self.cyl_t, self.cyl_R).ravel()

    @property
    def count(self) -> int:
        return len(self.sphere_r) + len(self.capsule_r) + len(self.box_half) + len(self.cyl_r)

    @classmethod
    def empty(cls) -> Obstacles:
        z3, z1, z33 = np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3, 3))
        return cls(z3, z1, z3, z3, z1, z33, z3, z3, z33, z3, z1, z1)


def obstacles_from_primitives(spheres=(), capsules=(), boxes=(), cylinders=()) -> Obstacles:
    """The request's primitive tuples (handover.shared.panda.obstacle_shapes' forms, which
    validates them and names a bad one) as arrays."""
    from handover.shared.panda import obstacle_shapes

    return obstacles_from_shapes([(geometry, T) for _, geometry, T in obstacle_shapes(spheres, capsules, boxes, cylinders)])


def obstacles_from_shapes(shapes) -> Obstacles:
    """(coal shape, 4x4 pose) pairs as arrays; a shape other than a sphere, capsule, box or
    cylinder is a ValueError that names it."""
    import coal

    sc, sr, ca, cb, cr, bR, bt, bh, yR, yt, yr, yh = ([] for _ in range(12))
    for k, (g, T) in enumerate(shapes):
        T = np.asarray(T, dtype=float)
        R, p = T[:3, :3], T[:3, 3]
        if isinstance(g, coal.Sphere):
            sc.append(p)
            sr.append(g.radius)
        elif isinstance(g, coal.Capsule):
            ca.append(p - g.halfLength * R[:, 2])
            cb.append(p + g.halfLength * R[:, 2])
            cr.append(g.radius)
        elif isinstance(g, coal.Box):
            bR.append(R)
            bt.append(p)
            bh.append(np.array(g.halfSide, dtype=float))
        elif isinstance(g, coal.Cylinder):
            yR.append(R)
            yt.append(p)
            yr.append(g.radius)
            yh.append(g.halfLength)
        else:
            raise ValueError(f"obstacle {k}: {type(g).__name__} has no sphere-model check (spheres, capsules, "
                             "boxes and cylinders do)")

    def a3(x):
        return np.array(x, dtype=float).reshape(-1, 3)

    def a33(x):
        return np.array(x, dtype=float).reshape(-1, 3, 3)

    return Obstacles(a3(sc), np.array(sr, dtype=float), a3(ca), a3(cb), np.array(cr, dtype=float), a33(bR), a3(bt),
                     a3(bh), a33(yR), a3(yt), np.array(yr, dtype=float), np.array(yh, dtype=float))


def _sq(x: np.ndarray) -> np.ndarray:
    """Squared norm over the last axis (of length 3): by components, several times faster than
    numpy's reduction over a length-3 axis."""
    return x[..., 0] * x[..., 0] + x[..., 1] * x[..., 1] + x[..., 2] * x[..., 2]


def _sq_dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Dot product over the last axis (of length 3), by components."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _near(c: np.ndarray, r: np.ndarray, ob: Obstacles) -> np.ndarray:
    """(M, K) True where ball m (centre c[m], radius r[m]) touches obstacle k; obstacles in the
    order spheres, capsules, boxes, cylinders."""
    out = []
    rr = r[:, None]
    x, y, z = c[:, 0:1], c[:, 1:2], c[:, 2:3]
    if len(ob.sphere_r):
        o = ob.sphere_c
        d2 = (x - o[:, 0]) ** 2 + (y - o[:, 1]) ** 2 + (z - o[:, 2]) ** 2
        out.append(d2 <= (rr + ob.sphere_r) ** 2)
    if len(ob.capsule_r):
        a, ab = ob.capsule_a, ob.capsule_b - ob.capsule_a
        px, py, pz = x - a[:, 0], y - a[:, 1], z - a[:, 2]
        u = np.clip((px * ab[:, 0] + py * ab[:, 1] + pz * ab[:, 2]) / np.maximum(_sq(ab), 1e-18), 0.0, 1.0)
        d2 = (px - u * ab[:, 0]) ** 2 + (py - u * ab[:, 1]) ** 2 + (pz - u * ab[:, 2]) ** 2
        out.append(d2 <= (rr + ob.capsule_r) ** 2)
    if len(ob.box_half):
        p = (c @ ob.box_frame - ob.box_offset).reshape(len(c), -1, 3)  # in each box's frame
        q = np.maximum(np.abs(p) - ob.box_half[None], 0.0)
        out.append(_sq(q) <= rr ** 2)
    if len(ob.cyl_r):
        p = (c @ ob.cyl_frame - ob.cyl_offset).reshape(len(c), -1, 3)
        radial = np.maximum(np.sqrt(p[..., 0] ** 2 + p[..., 1] ** 2) - ob.cyl_r[None], 0.0)
        axial = np.maximum(np.abs(p[..., 2]) - ob.cyl_half[None], 0.0)
        out.append(radial ** 2 + axial ** 2 <= rr ** 2)
    if not out:
        return np.zeros((len(c), 0), dtype=bool)
    return out[0] if len(out) == 1 else np.concatenate(out, axis=1)


def _touch_pairs(c: np.ndarray, r: np.ndarray, k: np.ndarray, ob: Obstacles) -> np.ndarray:
    """(M,) True where ball m touches obstacle k[m] (one obstacle per ball, index as in _near)."""
    hit = np.zeros(len(c), dtype=bool)
    lo = 0
    for kind, size in (("sphere", len(ob.sphere_r)), ("capsule", len(ob.capsule_r)), ("box", len(ob.box_half)),
                       ("cylinder", len(ob.cyl_r))):
        if not size:
            continue
        sel = np.flatnonzero((k >= lo) & (k < lo + size))
        if sel.size:
            j, cc, rr = k[sel] - lo, c[sel], r[sel]
            if kind == "sphere":
                ok = _sq(cc - ob.sphere_c[j]) <= (rr + ob.sphere_r[j]) ** 2
            elif kind == "capsule":
                a, ab = ob.capsule_a[j], ob.capsule_b[j] - ob.capsule_a[j]
                ap = cc - a
                u = np.clip(_sq_dot(ap, ab) / np.maximum(_sq(ab), 1e-18), 0.0, 1.0)
                ok = _sq(ap - u[:, None] * ab) <= (rr + ob.capsule_r[j]) ** 2
            elif kind == "box":
                p = ((cc - ob.box_t[j])[:, None, :] @ ob.box_R[j])[:, 0]
                q = np.maximum(np.abs(p) - ob.box_half[j], 0.0)
                ok = _sq(q) <= rr ** 2
            else:
                p = ((cc - ob.cyl_t[j])[:, None, :] @ ob.cyl_R[j])[:, 0]
                radial = np.maximum(np.sqrt(p[:, 0] ** 2 + p[:, 1] ** 2) - ob.cyl_r[j], 0.0)
                axial = np.maximum(np.abs(p[:, 2]) - ob.cyl_half[j], 0.0)
                ok = radial ** 2 + axial ** 2 <= rr ** 2
            hit[sel] = ok
        lo += size
    return hit


def _expand(group: np.ndarray, offset: np.ndarray, count: np.ndarray, members: np.ndarray):
    """For rows with group ids ``group`` (M,): (row of each member, member) of every member of
    each row's group, groups stored flat as members[offset[g]:offset[g] + count[g]]."""
    counts = count[group]
    row = np.repeat(np.arange(len(group)), counts)
    pos = np.arange(len(row)) - np.repeat(np.cumsum(counts) - counts, counts)
    return row, members[offset[group][row] + pos]


# --- the scene --------------------------------------------------------------------------------


def geometry_levers(arm: ArmSpheres) -> np.ndarray:
    """(G, 7): lever[g, i] bounds the distance from joint i+1's axis of every point of geometry
    g's spheres, so a joint step dq moves no point of them more than ``lever[g] @ |dq|`` (the
    bound rrt.LEVER makes for the whole arm, per geometry). The chain of joint offsets from joint
    i+1 to the geometry's frame, plus the farthest reach of its spheres in that frame."""
    from handover.shared.panda import load_panda

    full = load_panda().full_model
    hop = [0.0] + [float(np.linalg.norm(full.jointPlacements[j].translation)) for j in range(1, 8)]
    reach = np.linalg.norm(arm.bound_local, axis=1) + arm.bound_radius
    lever = np.zeros((len(reach), 7))
    for g, f in enumerate(arm.bound_frame):
        for i in range(1, int(f) + 1):  # joints 1..f move frame f
            lever[g, i - 1] = sum(hop[i + 1:int(f) + 1]) + reach[g]
    return lever


KERNELS = ("numba", "numpy")
"""The implementations of SphereScene's checks (see the module docstring)."""


_CHOSEN: list[str | None] = [None]


def resolve_kernel(kernel: str | None = None) -> str:
    """``kernel`` checked, or for None the default: as ``use_kernel`` says, else numba where it
    imports, else numpy."""
    kernel = _CHOSEN[0] if kernel is None else kernel
    if kernel is None:
        return "numba" if importlib.util.find_spec("numba") is not None else "numpy"
    if kernel not in KERNELS:
        raise ValueError(f"sphere kernel must be one of {', '.join(KERNELS)}, got {kernel!r}")
    return kernel


@functools.cache
def _warn_once(message: str) -> None:
    logging.getLogger("handover.planner").warning("%s", message)


@contextlib.contextmanager
def use_kernel(kernel: str | None):
    """Within the block, sphere scenes built without a kernel named use ``kernel`` (None: the
    default). The bench's ``--sphere-kernel`` compares the two this way."""
    before = _CHOSEN[0]
    _CHOSEN[0] = None if kernel is None else resolve_kernel(kernel)
    try:
        yield
    finally:
        _CHOSEN[0] = before


@dataclass(frozen=True)
class _Tables:
    """What a SphereScene needs of the arm alone (not of the obstacles), built once per gripper
    width and self setting: building it took most of a scene's 1-2 ms."""

    scene_geoms: np.ndarray
    pairs: np.ndarray
    g_count: np.ndarray
    g_offset: np.ndarray
    g_members: np.ndarray
    p_count: np.ndarray
    p_offset: np.ndarray
    p_a: np.ndarray
    p_b: np.ndarray
    p_members: np.ndarray
    frame_spheres: list
    local_T: list
    lever: np.ndarray


@functools.lru_cache(maxsize=32)
def _tables(width: float, include_self: bool) -> _Tables:
    from handover.shared.panda import load_panda

    arm = arm_spheres(width)
    panda = load_panda()
    pairs = [(int(cp.first), int(cp.second)) for cp in panda.collision_model.collisionPairs] if include_self else []
    pairs = np.array(pairs, dtype=int).reshape(-1, 2)
    # flat member lists, so that flagged (state, geometry) or (state, pair) rows expand to
    # their spheres or sphere pairs with np.repeat instead of a Python loop
    G = len(arm.names)
    g_count = np.bincount(arm.geometry, minlength=G)
    pa, pb = [], []
    for a, b in pairs:
        ia, ib = np.flatnonzero(arm.geometry == a), np.flatnonzero(arm.geometry == b)
        A, B = np.meshgrid(ia, ib, indexing="ij")
        pa.append(A.ravel())
        pb.append(B.ravel())
    p_count = np.array([len(x) for x in pa], dtype=int)
    p_a = np.concatenate(pa) if pa else np.zeros(0, dtype=int)
    frame_spheres = [np.flatnonzero(arm.frame == f) for f in range(8)]
    out = _Tables(np.array(panda.scene_geometries), pairs, g_count, np.cumsum(g_count) - g_count,
                  np.argsort(arm.geometry, kind="stable"), p_count, np.cumsum(p_count) - p_count, p_a,
                  np.concatenate(pb) if pb else np.zeros(0, dtype=int), np.arange(len(p_a)), frame_spheres,
                  [arm.local[idx].T.copy() for idx in frame_spheres], geometry_levers(arm))
    for a in (out.scene_geoms, out.pairs, out.g_count, out.g_offset, out.g_members, out.p_count, out.p_offset, out.p_a,
              out.p_b, out.p_members, out.lever, *out.frame_spheres, *out.local_T):
        a.setflags(write=False)  # shared by every scene of this width
    return out


class SphereScene:
    """The sphere model of the Panda against fixed primitives: ``collides(qs)`` answers for many
    states at once, ``edge_collides`` for the states of a straight joint segment. Conservative:
    False means free under the exact meshes too (the spheres cover them); True means the
    spheres touch, which the exact model may or may not confirm.

    Two levels, so that far-away links cost little: a ball around each geometry's spheres
    first, then the spheres of the (state, geometry) pairs whose ball touches something. The
    scene pairs leave ``panda_link0`` out, as the exact model does (it is bolted to the world);
    the self pairs are the exact model's own (the SRDF's)."""

    STRIDE = 4
    """States per group in the edge check's first pass (see ``edge_collides``)."""

    def __init__(self, obstacles: Obstacles, include_self: bool = True, width: float | None = None,
                 kernel: str | None = None):
        from handover.shared.panda import GRIPPER_WIDTH_MAX

        self.width = GRIPPER_WIDTH_MAX if width is None else float(width)
        self.arm = arm_spheres(self.width)
        self.obstacles = obstacles
        self.kin = kinematics()
        self.include_self = include_self
        self.checked = 0
        """States checked so far, one per state (for checks-per-second figures)."""
        t = _tables(self.width, bool(include_self))
        self._scene_geoms, self._pairs = t.scene_geoms, t.pairs
        self._g_count, self._g_offset, self._g_members = t.g_count, t.g_offset, t.g_members
        self._p_count, self._p_offset, self._p_a, self._p_b, self._p_members = t.p_count, t.p_offset, t.p_a, t.p_b, t.p_members
        self._frame_spheres, self._local_T = t.frame_spheres, t.local_T
        self._geom_frame = self.arm.bound_frame  # (G,)
        self.lever = t.lever  # (G, 7)
        self.kernel_name = resolve_kernel(kernel)
        self.kernel = None
        """The compiled twin of these checks (sphere_kernel.Kernel), or None: numpy answers."""
        if self.kernel_name == "numba":
            try:
                from handover.services.planner.sphere_kernel import Kernel
            except ImportError as exc:  # installed but broken: the default falls back, a request does not
                if kernel is not None or _CHOSEN[0] is not None:
                    raise
                _warn_once(f"the numba sphere kernel does not import ({exc}); checking spheres in numpy")
                self.kernel_name = "numpy"
            else:
                self.kernel = Kernel(self)

    @classmethod
    def from_primitives(cls, spheres=(), capsules=(), boxes=(), cylinders=(), include_self: bool = True,
                        width: float | None = None, kernel: str | None = None) -> SphereScene:
        return cls(obstacles_from_primitives(spheres, capsules, boxes, cylinders), include_self, width, kernel)

    @classmethod
    def from_collision_scene(cls, scene, width: float | None = None, kernel: str | None = None) -> SphereScene:
        """The same obstacles (already padded) and the same self pairs as an exact
        ``CollisionScene``. Reads the scene's geometry model: CollisionScene keeps no list of
        its primitives (a public accessor there would be cleaner; shared/panda.py is not this
        module's to change)."""
        from handover.shared.panda import load_panda

        n_robot = len(load_panda().collision_model.geometryObjects)
        geom = scene._geom
        shapes = [(obj.geometry, obj.placement.homogeneous) for obj in list(geom.geometryObjects)[n_robot:]]
        return cls(obstacles_from_shapes(shapes), include_self=scene._self_pairs > 0, width=width, kernel=kernel)

    def collides(self, qs) -> np.ndarray:
        """(N,) True where the spheres of state qs[n] (N, 7) touch an obstacle or each other."""
        qs = np.asarray(qs, dtype=float).reshape(-1, 7)
        self.checked += len(qs)
        return self.kernel.collides(qs) if self.kernel is not None else self._touch(qs, None)

    def _touch(self, qs: np.ndarray, grow: np.ndarray | None) -> np.ndarray:
        """(N,) True where the spheres of qs, each geometry's grown by grow[n, g] (m; None: 0),
        touch an obstacle or each other."""
        arm = self.arm
        R, t = self.kin.frames(qs)
        n = len(qs)
        hit = np.zeros(n, dtype=bool)
        gf = self._geom_frame
        bc = (R[:, gf] @ arm.bound_local[None, :, :, None])[..., 0] + t[:, gf]  # (N, G, 3)
        br = np.broadcast_to(arm.bound_radius[None] if grow is None else arm.bound_radius[None] + grow, (n, len(gf)))
        centres = None

        def world() -> np.ndarray:  # every sphere's centre, (N, S, 3): one BLAS product per frame
            C = np.empty((n, len(arm.radius), 3))
            for f, idx in enumerate(self._frame_spheres):
                if idx.size:
                    C[:, idx] = (R[:, f].reshape(-1, 3) @ self._local_T[f]).reshape(n, 3, -1).transpose(0, 2, 1) \
                        + t[:, f][:, None, :]
            return C

        if self.obstacles.count:
            g = self._scene_geoms
            near = _near(bc[:, g].reshape(-1, 3), br[:, g].ravel(), self.obstacles)  # (N * Gs, K)
            rows, ks = np.nonzero(near)
            if rows.size:
                ns, gs = rows // len(g), g[rows % len(g)]
                centres = world()
                row, sph = _expand(gs, self._g_offset, self._g_count, self._g_members)
                r = arm.radius[sph] if grow is None else arm.radius[sph] + grow[ns[row], gs[row]]
                touch = _touch_pairs(centres[ns[row], sph], r, ks[row], self.obstacles)
                hit[ns[row[touch]]] = True
        if len(self._pairs):
            a, b = self._pairs[:, 0], self._pairs[:, 1]
            d2 = _sq(bc[:, a] - bc[:, b])
            near = (d2 <= (br[:, a] + br[:, b]) ** 2) & ~hit[:, None]
            ns, ps = np.nonzero(near)
            if ns.size:
                centres = world() if centres is None else centres
                row, m = _expand(ps, self._p_offset, self._p_count, self._p_members)
                sa, sb = self._p_a[m], self._p_b[m]
                nr = ns[row]
                rs = arm.radius[sa] + arm.radius[sb]
                if grow is not None:
                    rs = rs + grow[nr, arm.geometry[sa]] + grow[nr, arm.geometry[sb]]
                touch = _sq(centres[nr, sa] - centres[nr, sb]) <= rs ** 2
                hit[nr[touch]] = True
        return hit

    def edge_collides(self, qa, qb, n: int) -> np.ndarray:
        """Indices k in 1..n of the states qa + (k / n)(qb - qa) the spheres call in contact
        (empty: the whole edge is free). The states the planner's step puts on the edge, all
        of them, in two passes: first one state per group of ``STRIDE`` with each geometry's
        spheres grown by how far its points can move to the group's other states (the lever
        bound), then one by one only inside the groups that touch. Exact for the states of
        the edge: the grown spheres hold every sphere of the group's states."""
        qa, qb = np.asarray(qa, dtype=float), np.asarray(qb, dtype=float)
        d = qb - qa
        n = int(n)
        self.checked += n
        if self.kernel is not None:  # every state as itself: the set the two passes below are exact for
            return self.kernel.edge_collides(qa, qb, n)
        ks = np.arange(1, n + 1)
        s = self.STRIDE
        if n <= 2 * s:
            return ks[self._touch(qa + (ks / n)[:, None] * d, None)]
        groups = (n + s - 1) // s
        first = 1 + s * np.arange(groups)
        last = np.minimum(first + s - 1, n)
        mid = 0.5 * (first + last)
        span = 0.5 * (last - first)  # steps from the middle to the group's ends
        step = np.abs(d) / n
        grow = span[:, None] * (self.lever @ step)[None, :]  # (groups, G)
        touched = self._touch(qa + (mid / n)[:, None] * d, grow)
        if not touched.any():
            return ks[:0]
        inner = np.concatenate([np.arange(f, l + 1) for f, l in zip(first[touched], last[touched], strict=True)])
        return inner[self._touch(qa + (inner / n)[:, None] * d, None)]


def _benchmark(n: int = 20000, seed: int = 0) -> dict[str, float]:
    """States per second of each sphere kernel (numpy, and numba where it imports) against the
    exact model's timing scene: in batches of the sizes edges have, and along random edges
    (``edge_collides``, every state of 100 edges); and of the exact model, state by state."""
    from handover.shared.panda import Q_MAX, Q_MIN, _handover_like_scene

    exact = _handover_like_scene()
    rng = np.random.default_rng(seed)
    qs = rng.uniform(Q_MIN, Q_MAX, size=(n, 7))
    edges = [(q, np.clip(q + rng.normal(0, 0.8, 7), Q_MIN, Q_MAX)) for q in qs[:100]]
    out = {}
    kernels = ["numpy"] + (["numba"] if resolve_kernel() == "numba" else [])
    hits = {}
    for kernel in kernels:
        fast = SphereScene.from_collision_scene(exact, kernel=kernel)
        fast.collides(qs[:2])  # compiled (or loaded from numba's cache) before the clock starts
        for batch in (1, 16, 64, 256):
            t0 = time.perf_counter()
            for i in range(0, n, batch):
                fast.collides(qs[i:i + batch])
            out[f"{kernel}_states_per_s_batch{batch}"] = n / (time.perf_counter() - t0)
        t0 = time.perf_counter()
        for qa, qb in edges:
            fast.edge_collides(qa, qb, 200)
        out[f"{kernel}_edge_states_per_s"] = 200 * len(edges) / (time.perf_counter() - t0)
        hits[kernel] = fast.collides(qs)
    t0 = time.perf_counter()
    exact_hit = np.array([exact.collides(q) for q in qs])
    out["exact_states_per_s"] = n / (time.perf_counter() - t0)
    out["exact_collision_fraction"] = float(exact_hit.mean())
    out["sphere_collision_fraction"] = float(hits["numpy"].mean())
    out["sphere_free_exact_collides"] = float((~hits["numpy"] & exact_hit).sum())
    if "numba" in hits:
        out["numba_numpy_disagree"] = float((hits["numba"] != hits["numpy"]).sum())
    return out


def main(argv: Sequence[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(description="Fit, check or time the Panda's sphere model.")
    ap.add_argument("--write", action="store_true", help=f"fit the spheres and write {MODULE.name}")
    ap.add_argument("--check", action="store_true", help="say whether the shipped spheres cover the installed meshes")
    ap.add_argument("--bench", action="store_true", help="states per second, sphere model (numpy, numba) against exact")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cell", type=float, default=CELL_M, help="target piece size (m)")
    a = ap.parse_args(argv)
    if not (a.write or a.check or a.bench):
        ap.error("give --write, --check or --bench")
    if not (math.isfinite(a.cell) and a.cell > 0):
        ap.error(f"--cell must be a positive length in metres, got {a.cell}")
    if a.write:
        fitted = write_module(seed=a.seed, cell_m=a.cell)
        print(f"wrote {sum(len(g['spheres']) for g in fitted)} spheres for {len(fitted)} geometries to {MODULE}")
        load_spheres.cache_clear()
        arm_spheres.cache_clear()
        spheres = fitted
    else:
        spheres = None
    if a.check or a.write:
        problems = uncovered(spheres)
        for line in problems:
            print(line)
        if problems:
            return 1
        print("the spheres cover every collision geometry")
    if a.bench:
        for key, value in _benchmark(seed=a.seed).items():
            print(f"{key:34s} {value:14.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
