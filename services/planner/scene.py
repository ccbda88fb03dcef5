"""The planning scene of one request: the request's obstacles as Panda collision scenes.

A request lists obstacles (spheres, capsules, boxes, cylinders in panda_link0) by name. Three
names mean something to the planner:

- ``block``: the object being handed over. It is an obstacle for every motion except the last
  few centimetres of the approach and the grasp itself, where the open fingers surround it.
  It is never padded (padding it would forbid the grasp the fingers are sized for).
- ``camera``: the depth camera. It is an obstacle like any other, and its position is the eye
  of the line-of-sight check (PlanRequest has no camera field; see ``camera_position``).
- ``table`` and every other name (hand, forearm, body...): plain obstacles.

Every obstacle but the block is grown by ``padding_m`` (tracking noise of the body tracker and
the calibration error of the camera). Three collision scenes serve a request, each built
when first needed: ``full`` (everything: the path to the standoff, the drop, joint goals),
``grasp`` (everything but the block: the grasp pose and the approach) and ``sight`` (only the
camera-to-block sight line, without self pairs: the occlusion test). Since issue 20 they share
one set of coal shapes (SceneOfShapes), and ``grasp`` is ``full`` with the block switched off
for each of its checks (SceneWithout) rather than a second scene: the scenes and gripper checks
of a grasp request cost about 2 ms to build and free, where they cost 4.6 (CPU time on a
loaded 2-core machine).
"""

from __future__ import annotations

import copy
import functools
import math
from dataclasses import dataclass, field

import numpy as np

import coal

from handover.shared.geometry import pose_matrix
from handover.shared.messages import Box, Capsule, Cylinder, Obstacle, Sphere
from handover.shared.panda import GRIPPER_WIDTH_MAX, GRIPPER_WIDTH_MIN, CollisionScene, load_panda, obstacle_shapes

BLOCK = "block"
"""Obstacle name of the object being handed over."""
CAMERA = "camera"
"""Obstacle name of the depth camera."""


@dataclass
class Primitives:
    """Obstacles as handover.shared.panda's primitive tuples, ready for a CollisionScene."""

    spheres: list
    capsules: list
    boxes: list
    cylinders: list = field(default_factory=list)
    """(pose 4x4 of the centre, its z the axis; radius; full length): true cylinders
    (handover.shared.panda.obstacle_shapes)."""

    def scene(self, include_self: bool = True) -> CollisionScene:
        return CollisionScene(self.spheres, self.capsules, self.boxes, include_self=include_self, cylinders=self.cylinders)

    def gripper_check(self) -> GripperCheck:
        return GripperCheck(self)


class GripperCheck:
    """The gripper alone (hand and fingers, no arm) against the obstacles: a TCP pose whose
    gripper already touches something needs no IK to be refused. Bounding spheres first, then
    coal's exact test on the pairs that might touch.

    The broad phase runs compiled (kinematics.gripper_near: the bounding spheres with the same
    formulas as the numpy it replaced, and each part's box against the obstacles' as coal's
    AABB test did): a request asks some 70 of these tests, and numpy's per-operation overhead
    and the AABB calls made each cost ~25 us before coal's exact test was asked anything
    (issue 20). Both filters only skip pairs that cannot touch; coal.collide decides the rest."""

    def __init__(self, prims: Primitives | None, shapes: list | None = None):
        """From the primitives, or from obstacle_shapes' output of them when the caller has it."""
        if shapes is None:
            shapes = obstacle_shapes(prims.spheres, prims.capsules, prims.boxes, prims.cylinders)
        from handover.services.planner.kinematics import gripper_near  # here: importing the planner must not load numba

        self._gripper_near = gripper_near
        self._objects = [coal.CollisionObject(shape, coal.Transform3s(T[:3, :3].copy(), T[:3, 3].copy()))
                         for _, shape, T in shapes]
        self._names = [name for name, _, _ in shapes]
        for obj in self._objects:
            obj.computeAABB()
        self._request = coal.CollisionRequest()
        # The gripper's parts, built once and moved for each test: building nine coal objects
        # per test was half of a grasp request that found nothing to plan (a profile of 40
        # refused lifting requests), and a planner asks thousands of tests a second.
        gripper = load_panda().gripper
        self._parts = [coal.CollisionObject(shape.geometry) for shape in gripper]
        self._table = _gripper_table()
        self._boxes = np.array([[*b.min_, *b.max_] for b in (obj.getAABB() for obj in self._objects)],
                               dtype=float).reshape(-1, 6)
        self._scratch()

    def _scratch(self) -> None:
        n = len(self._parts)
        self._Rl, self._tl = np.empty((n, 3, 3)), np.empty((n, 3))
        self._pairs = np.empty((n * len(self._objects), 2), dtype=np.int64)

    def without(self, drop: list[int]) -> GripperCheck:
        """The same check without the obstacles at positions ``drop`` (obstacle_shapes' order:
        spheres, capsules, boxes, cylinders), sharing the coal objects: the grasp's check is
        the standoff's without the block, and building a second one cost ~0.4 ms a request."""
        keep = [i for i in range(len(self._objects)) if i not in set(drop)]
        out = copy.copy(self)
        out._objects = [self._objects[i] for i in keep]
        out._names = [self._names[i] for i in keep]
        out._boxes = self._boxes[keep].copy()
        out._scratch()
        return out

    def touches(self, T_tcp: np.ndarray, width: float) -> bool:
        """True when the gripper with its TCP at T_tcp, open to ``width``, touches an obstacle.
        A part whose bounding sphere meets no obstacle's box is not tested further."""
        T = np.asarray(T_tcp, dtype=float)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError(f"T_tcp must be a finite 4x4 transform, got shape {T.shape}")
        w = float(width)
        if not (GRIPPER_WIDTH_MIN <= w <= GRIPPER_WIDTH_MAX):
            raise ValueError(f"gripper width must be in [{GRIPPER_WIDTH_MIN}, {GRIPPER_WIDTH_MAX}] m, got {w}")
        if not self._objects:
            return False
        Rl, tl, pairs = self._Rl, self._tl, self._pairs
        count = self._gripper_near(np.ascontiguousarray(T), w, self._table, self._boxes, Rl, tl, pairs)
        request, last = self._request, -1
        for k, i in pairs[:count].tolist():
            if k != last:
                part, last = self._parts[k], k
                part.setTransform(coal.Transform3s(Rl[k], tl[k]))
            if coal.collide(part, self._objects[i], request, coal.CollisionResult()):
                return True
        return False


@functools.cache
def _gripper_table() -> np.ndarray:
    """kinematics.gripper_near's rows, one per gripper part (process constants): its closed
    rotation (row-major) and translation in the TCP frame, slide per metre of opening,
    bounding-sphere centre and radius, and its own box's centre and half extents."""
    rows = []
    for shape in load_panda().gripper:
        shape.geometry.computeLocalAABB()
        lo = np.asarray(shape.geometry.aabb_local.min_, dtype=float)
        hi = np.asarray(shape.geometry.aabb_local.max_, dtype=float)
        rows.append([*shape.closed[:3, :3].ravel(), *shape.closed[:3, 3], *shape.slide, *shape.center, shape.radius,
                     *(0.5 * (lo + hi)), *(0.5 * (hi - lo))])
    return np.array(rows, dtype=float)  # writable: numba compiles anew for read-only arrays


class SceneOfShapes(CollisionScene):
    """A CollisionScene built from obstacle_shapes' output, so that one request's scenes share
    one set of coal shapes.

    Why: the planner builds two scenes of nearly the same obstacles for every grasp request
    (``full`` and ``grasp``, the latter without the block) and checks the gripper against the
    same shapes. Each CollisionScene converts the primitives to coal shapes again (~0.2 ms): a
    share of a 10-15 ms request (issue 20). Everything else is CollisionScene's own (its
    construction ``_build``, ``collides``, ``checker``, ``min_distance``)."""

    def __init__(self, shapes: list[tuple[str, coal.CollisionGeometry, np.ndarray]], include_self: bool = True):
        self._build(shapes, include_self)


class SceneWithout:
    """A SceneOfShapes with some of its obstacles left out, without a second scene: the grasp
    scene is the full one without the block. Each check switches those obstacles' collisions
    off for its own duration (pinocchio's GeometryObject.disableCollision, which its collision
    and distance loops read at every pair) and back on after, so the full scene itself is never
    changed between checks.

    Why: building the grasp scene was the largest share of building a request's scenes, a
    geometry data of some two hundred pairs, for a scene that differs from the full one by one
    obstacle (issue 20; measured 0.7 ms of CPU a request saved, on the planner bench's scenes). Switching costs about a
    microsecond a check. It offers CollisionScene's checks (``collides``, ``checker``,
    ``min_distance``), the same answers as a CollisionScene of the remaining obstacles
    (tests/test_planner_speed.py), but it is not one: no sphere model is built from it (only
    the full scene is searched)."""

    def __init__(self, scene: SceneOfShapes, geometries: list[int]):
        self._scene = scene
        self._off = [scene._geom.geometryObjects[i] for i in geometries]
        n_robot = len(load_panda().collision_model.geometryObjects)
        drop = {i - n_robot for i in geometries}
        left = [(name, None, None) for k, name in enumerate(scene.names) if k not in drop]
        self.names = tuple(name for name, _, _ in _renamed(left))
        """The remaining obstacles' names, as a CollisionScene of them would name them."""
        self._any = bool(left)

    def _switch(self, off: bool) -> None:
        for obj in self._off:
            obj.disableCollision = off

    def collides(self, q, width: float = GRIPPER_WIDTH_MAX) -> bool:
        """CollisionScene.collides without the obstacles left out."""
        self._switch(True)
        try:
            return self._scene.collides(q, width)
        finally:
            self._switch(False)

    def checker(self, width: float = GRIPPER_WIDTH_MAX):
        """CollisionScene.checker without the obstacles left out."""
        inner, switch = self._scene.checker(width), self._switch

        def collides(q) -> bool:
            switch(True)
            try:
                return inner(q)
            finally:
                switch(False)

        return collides

    def min_distance(self, q, width: float = GRIPPER_WIDTH_MAX) -> float:
        """CollisionScene.min_distance without the obstacles left out (inf when none is left)."""
        if not self._any:
            return math.inf
        self._switch(True)
        try:
            return self._scene.min_distance(q, width)
        finally:
            self._switch(False)


def _renamed(shapes: list) -> list:
    """obstacle_shapes' names ("box[i]": the i-th of its kind) for a subset of its output."""
    seen: dict[str, int] = {}
    out = []
    for name, shape, T in shapes:
        kind = name.split("[", 1)[0]
        out.append((f"{kind}[{seen.get(kind, 0)}]", shape, T))
        seen[kind] = seen.get(kind, 0) + 1
    return out


def to_primitives(obstacles: list[Obstacle], padding: float = 0.0, skip: tuple[str, ...] = (),
                  unpadded=lambda ob: ob.name == BLOCK) -> Primitives:
    """Message obstacles -> primitive tuples, each grown by ``padding`` but those ``unpadded``
    says (by default the block, which never is)."""
    out = Primitives([], [], [])
    for i, ob in enumerate(obstacles):
        if ob.name in skip:
            continue
        pad = 0.0 if unpadded(ob) else padding
        where = f"obstacle {i} ({ob.name or ob.kind})"
        if isinstance(ob, Sphere):
            out.spheres.append((_finite(ob.center, where), ob.radius + pad))
        elif isinstance(ob, Capsule):
            out.capsules.append((_finite(ob.a, where), _finite(ob.b, where), ob.radius + pad))
        elif isinstance(ob, Box):
            try:
                T = pose_matrix(ob.pose)
            except ValueError as exc:
                raise ValueError(f"{where}: {exc}") from None
            out.boxes.append((T, tuple(s + 2 * pad for s in ob.size)))
        elif isinstance(ob, Cylinder):
            try:
                T = pose_matrix(ob.pose)
            except ValueError as exc:
                raise ValueError(f"{where}: {exc}") from None
            out.cylinders.append((T, ob.radius + pad, ob.length + 2 * pad))
        else:  # pydantic guarantees the union; a new kind must be taught here
            raise ValueError(f"{where}: unknown obstacle kind {type(ob).__name__}")
    return out


def _finite(p, where: str) -> tuple[float, float, float]:
    if not all(math.isfinite(c) for c in p):
        raise ValueError(f"{where}: non-finite coordinates {tuple(p)}")
    return tuple(float(c) for c in p)


def obstacle_center(ob: Obstacle) -> np.ndarray:
    """The centre of an obstacle (sphere centre, capsule midpoint, box or cylinder centre)."""
    if isinstance(ob, Sphere):
        return np.array(ob.center, dtype=float)
    if isinstance(ob, Capsule):
        return 0.5 * (np.array(ob.a, dtype=float) + np.array(ob.b, dtype=float))
    return np.array(ob.pose.position, dtype=float)


def camera_position(request) -> np.ndarray | None:
    """Where the camera's eye is: ``request.camera_position`` when the message has one, else
    the centre of the obstacle named ``camera``, else None (no occlusion check possible)."""
    explicit = getattr(request, "camera_position", None)
    if explicit is not None:
        return np.array(explicit, dtype=float)
    for ob in request.obstacles:
        if ob.name == CAMERA:
            return obstacle_center(ob)
    return None


def sight_line(eye: np.ndarray, target: np.ndarray, margin: float, radius: float):
    """The camera-to-block line of sight as a capsule (a, b, radius), stopping ``margin`` short
    of the target (the open fingers around the block must not count as occluding it) and
    ``radius`` + 5 cm short of the eye (the camera's own housing). None when too short."""
    d = target - eye
    length = float(np.linalg.norm(d))
    start, stop = radius + 0.05, length - margin
    if stop <= start:
        return None
    u = d / length
    return (tuple(eye + start * u), tuple(eye + stop * u), radius)


class PlanScene:
    """The collision scenes of a request (see the module docstring), each built on first use.

    Why lazily: in the closed-loop bench most failing grasp requests end at the gripper-alone
    pre-checks (all ten candidates touch the scene), and building the scenes they never use
    (``grasp`` and ``sight``, about 3 ms each, and one gripper check, 1.5 ms) was about a
    quarter of their cost (measured: 17-19 ms of CPU a request before, 13 ms after). A joint
    request needs only ``full``."""

    def __init__(self, full: Primitives, grasp: Primitives, sight_line: tuple | None, block_at: list[int] | None = None):
        self._full, self._grasp, self._line = full, grasp, sight_line
        self._block_at = block_at
        """Where the block's shapes sit among full's (obstacle_shapes' order), when grasp is
        full without them: the grasp's gripper check is then full's without those."""

    @functools.cached_property
    def _shapes(self) -> list:
        """full's obstacles as coal shapes, made once for the scenes and the gripper checks."""
        p = self._full
        return obstacle_shapes(p.spheres, p.capsules, p.boxes, p.cylinders)

    @functools.cached_property
    def full(self) -> CollisionScene:
        """Everything: the path to the standoff, the drop, joint goals."""
        return SceneOfShapes(self._shapes)

    @functools.cached_property
    def grasp(self) -> CollisionScene | SceneWithout:
        """Everything but the block: the grasp pose and the approach (the full scene with the
        block switched off, SceneWithout)."""
        if self._grasp is self._full:
            return self.full
        if self._block_at is not None:
            n_robot = len(load_panda().collision_model.geometryObjects)
            return SceneWithout(self.full, [n_robot + i for i in self._block_at])
        return self._grasp.scene()

    @functools.cached_property
    def sight(self) -> CollisionScene | None:
        """The camera-to-block sight line alone; None when there is no camera or no block pose."""
        return None if self._line is None else SceneOfShapes(obstacle_shapes(capsules=[self._line]), include_self=False)

    @functools.cached_property
    def gripper_full(self) -> GripperCheck:
        """The gripper alone against everything (standoff pre-check)."""
        return GripperCheck(None, self._shapes)

    @functools.cached_property
    def gripper_grasp(self) -> GripperCheck:
        """The gripper alone against everything but the block (grasp pre-check)."""
        if self._grasp is self._full:
            return self.gripper_full
        if self._block_at is not None:
            return self.gripper_full.without(self._block_at)
        return self._grasp.gripper_check()


class GroupCheck:
    """The obstacles of one group (table, hand, body...) alone, to tell what a refused
    candidate touched: the gripper alone, and the arm without its self pairs. Built on first
    use (only a request with nothing to plan asks)."""

    def __init__(self, prims: Primitives):
        self._prims = prims

    @functools.cached_property
    def gripper(self) -> GripperCheck:
        return self._prims.gripper_check()

    @functools.cached_property
    def arm(self) -> CollisionScene:
        return self._prims.scene(include_self=False)


def group_checks(obstacles: list[Obstacle], padding: float, group_of) -> dict[str, GroupCheck]:
    """Per group (``group_of(name)``), the padded obstacles of that group as a GroupCheck; the
    block is left out (it is the object, not an obstacle of the grasp)."""
    names: dict[str, list[Obstacle]] = {}
    for ob in obstacles:
        if ob.name == BLOCK:
            continue
        names.setdefault(group_of(ob.name), []).append(ob)
    return {g: GroupCheck(to_primitives(obs, padding)) for g, obs in names.items()}


def with_block_size(obstacles: list[Obstacle], size) -> list[Obstacle]:
    """The obstacles with the box named block resized to ``size`` (full extents along its
    axes): a measured block replaces the request's nominal one. Unchanged without a size."""
    if size is None:
        return list(obstacles)
    out = []
    for ob in obstacles:
        if ob.name == BLOCK and isinstance(ob, Box):
            ob = ob.model_copy(update={"size": tuple(float(v) for v in size)})
        out.append(ob)
    return out


def build_scene(obstacles: list[Obstacle], padding: float, eye: np.ndarray | None = None,
                target: np.ndarray | None = None, sight_margin: float = 0.06, sight_radius: float = 0.01) -> PlanScene:
    """The request's scenes; raises ValueError naming a malformed obstacle (at once: the
    obstacles are converted here, only the collision structures wait for their first use)."""
    full = to_primitives(obstacles, padding)
    has_block = any(ob.name == BLOCK for ob in obstacles)
    grasp = to_primitives(obstacles, padding, skip=(BLOCK,)) if has_block else full
    line = sight_line(eye, target, sight_margin, sight_radius) if eye is not None and target is not None else None
    return PlanScene(full, grasp, line, _positions(obstacles, BLOCK) if has_block else None)


def _positions(obstacles: list[Obstacle], name: str) -> list[int]:
    """Where the obstacles called ``name`` land among to_primitives' shapes, in the order
    obstacle_shapes makes them (spheres, capsules, boxes, cylinders, each in input order)."""
    kinds = (Sphere, Capsule, Box, Cylinder)
    counts = [sum(isinstance(ob, k) for ob in obstacles) for k in kinds]
    offsets = [sum(counts[:i]) for i in range(len(kinds))]
    seen = [0] * len(kinds)
    out = []
    for ob in obstacles:
        k = next(i for i, kind in enumerate(kinds) if isinstance(ob, kind))
        if ob.name == name:
            out.append(offsets[k] + seen[k])
        seen[k] += 1
    return out
