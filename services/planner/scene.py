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
the calibration error of the camera). Three :class:`handover.shared.panda.CollisionScene` objects serve
a request, each built when first needed (a few milliseconds each): ``full`` (everything: the
path to the standoff, the drop, joint goals), ``grasp`` (everything but the block: the grasp
pose and the approach) and ``sight`` (only the camera-to-block sight line, without self pairs:
the occlusion test).
"""

from __future__ import annotations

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
    coal's exact test on the pairs that might touch."""

    def __init__(self, prims: Primitives):
        shapes = obstacle_shapes(prims.spheres, prims.capsules, prims.boxes, prims.cylinders)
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
        self._R0 = np.stack([shape.closed[:3, :3] for shape in gripper])  # (parts, 3, 3) in the TCP frame, closed
        self._t0 = np.stack([shape.closed[:3, 3] for shape in gripper])
        self._slide = np.stack([shape.slide for shape in gripper])
        self._centre = np.stack([shape.center for shape in gripper])
        self._radius = np.array([shape.radius for shape in gripper])[:, None, None]
        boxes = [obj.getAABB() for obj in self._objects]
        self._lo = np.array([b.min_ for b in boxes]).reshape(1, -1, 3)
        self._hi = np.array([b.max_ for b in boxes]).reshape(1, -1, 3)

    def touches(self, T_tcp: np.ndarray, width: float) -> bool:
        """True when the gripper with its TCP at T_tcp, open to ``width``, touches an obstacle.
        A part whose bounding sphere meets no obstacle's box is not tested further."""
        T = np.asarray(T_tcp, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T_tcp must be a finite 4x4 transform, got shape {T.shape}")
        w = float(width)
        if not (GRIPPER_WIDTH_MIN <= w <= GRIPPER_WIDTH_MAX):
            raise ValueError(f"gripper width must be in [{GRIPPER_WIDTH_MIN}, {GRIPPER_WIDTH_MAX}] m, got {w}")
        if not self._objects:
            return False
        R, p = T[:3, :3], T[:3, 3]
        Rl = R @ self._R0  # every part's pose in one go
        tl = (self._t0 + w * self._slide) @ R.T + p
        c = np.einsum("kij,kj->ki", Rl, self._centre) + tl
        near = np.all((c[:, None, :] + self._radius >= self._lo) & (c[:, None, :] - self._radius <= self._hi), axis=2)
        request = self._request
        for k in np.flatnonzero(near.any(axis=1)):
            part = self._parts[k]
            part.setTransform(coal.Transform3s(np.ascontiguousarray(Rl[k]), tl[k]))
            part.computeAABB()
            box = part.getAABB()
            for i in np.flatnonzero(near[k]):
                obj = self._objects[i]
                if box.overlap(obj.getAABB()) and coal.collide(part, obj, request, coal.CollisionResult()):
                    return True
        return False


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

    def __init__(self, full: Primitives, grasp: Primitives, sight_line: tuple | None):
        self._full, self._grasp, self._line = full, grasp, sight_line

    @functools.cached_property
    def full(self) -> CollisionScene:
        """Everything: the path to the standoff, the drop, joint goals."""
        return self._full.scene()

    @functools.cached_property
    def grasp(self) -> CollisionScene:
        """Everything but the block: the grasp pose and the approach."""
        return self.full if self._grasp is self._full else self._grasp.scene()

    @functools.cached_property
    def sight(self) -> CollisionScene | None:
        """The camera-to-block sight line alone; None when there is no camera or no block pose."""
        return None if self._line is None else CollisionScene(capsules=[self._line], include_self=False)

    @functools.cached_property
    def gripper_full(self) -> GripperCheck:
        """The gripper alone against everything (standoff pre-check)."""
        return self._full.gripper_check()

    @functools.cached_property
    def gripper_grasp(self) -> GripperCheck:
        """The gripper alone against everything but the block (grasp pre-check)."""
        return self.gripper_full if self._grasp is self._full else self._grasp.gripper_check()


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
    return PlanScene(full, grasp, line)
