"""The Franka Panda: limits, kinematics and collision geometry, loaded once per process.

This module is the project's one source of truth for the Panda's limits (Franka's datasheet;
the URDF carries the same position and velocity numbers, and the tests check it) and for its
geometry. Everything comes from the robot description shipped in the `example-robot-data`
wheel (franka_ros' `panda.urdf`, `panda.srdf` and collision meshes). Since 4.4 that wheel
ships only the data, not the Python loaders (`example_robot_data.load`/`getModelPath` live in
the separate `example-robot-data-loaders`, not installed here), so the files are found through
the installed distribution's own file list (`importlib.metadata`); nothing is downloaded.

Choices, and why:

- Two models. `PandaModel.model` is the 7-DoF arm (fingers locked), because IK, planning and
  time parameterization are over the seven arm joints only and the fingers do not move the
  TCP. `PandaModel.full_model` keeps the two finger joints (nq = 9) so the collision model can
  open the fingers to any width without mutating shared geometry: every collision function
  takes the arm's `q` (7,) and a gripper `width`, and each finger sits at width/2 (the URDF's
  `panda_finger_joint2` mimics `panda_finger_joint1`).
- The TCP is the URDF's `panda_hand_tcp`: 0.1034 m beyond the flange (`panda_link8`, which
  `panda_hand` shares, rotated -45 deg about z) along z, Franka's convention. z is the approach
  direction, y the fingers' closing axis, and the TCP sits between the middles of the two
  rubber pads.
- Collision meshes are used as convex shapes. The franka_ros collision meshes are convex
  already (their hulls keep every vertex), and as `coal.Convex` GJK/EPA gives exact *signed*
  distances and is ~3x faster to collide and ~70x faster to measure than the triangle BVH the
  URDF parser builds. The fingers are the URDF's four boxes each (mount, sledge, diagonal,
  rubber pad), which model the pads more tightly than `finger.stl`.
- Self-collision uses the SRDF's disabled pairs (44 pairs remain). Scene checks go through
  pinocchio's broad phase (coal's naive AABB manager, the fastest of coal's managers for these
  ~30 objects) with early exit; `panda_link0` is left out of scene pairs because it is bolted
  to the world (the table it stands on is not a motion collision).
- Kinematic scratch data is per thread; a `CollisionScene` owns its data and is for one thread.

`python -m handover.shared.panda` prints FK and collision checks per second on a handover-like scene.
"""

from __future__ import annotations

import functools
import importlib.metadata
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import coal
import numpy as np
import pinocchio as pin

# --- Franka's official limits (datasheet "Robot and interface specifications") -------------

ARM_JOINTS: tuple[str, ...] = tuple(f"panda_joint{i}" for i in range(1, 8))
"""The seven arm joints, in the order of every `q` in this project."""

FINGER_JOINTS: tuple[str, str] = ("panda_finger_joint1", "panda_finger_joint2")

Q_MIN = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
"""Lower joint position limits (rad)."""
Q_MAX = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
"""Upper joint position limits (rad)."""
V_MAX = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
"""Joint velocity limits (rad/s)."""
A_MAX = np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0])
"""Joint acceleration limits (rad/s^2)."""
GRIPPER_WIDTH_MIN = 0.0
"""Closed gripper: the finger pads touch (m)."""
GRIPPER_WIDTH_MAX = 0.08
"""Fully open gripper, distance between the pads (m); each finger travels width/2."""

Q_HOME = np.array([0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4])
"""Franka's ready pose (the SRDF's `default` state): hand above the table, pointing down."""

J_MAX = np.array([7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0])
"""Joint jerk limits (rad/s^3), the Panda's datasheet (libfranka's and franky's defaults too)."""
GRIPPER_SPEED_MAX = 0.1
"""Fastest the Franka Hand opens or closes (m/s, the ``speed`` of libfranka's gripper move and
grasp); franky-sim caps each finger at half of it."""
GRIPPER_FORCE_MAX = 70.0
"""Continuous grasping force of the Franka Hand (N; 140 N only briefly)."""

# The Franka Research 3 (FR3), datasheet "Robot and interface specifications": what a
# deployment with an FR3 (franky-sim simulates one) checks its trajectories against. Its
# position range is narrower than the Panda's on joints 1, 4, 5 and 7 and shifted on 6; it is
# faster but accelerates at most 10 rad/s^2 on every joint.
FR3_Q_MIN = np.array([-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159])
FR3_Q_MAX = np.array([2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159])
FR3_V_MAX = np.array([2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26])
FR3_A_MAX = np.full(7, 10.0)
FR3_J_MAX = np.full(7, 5000.0)

for _limit in (Q_MIN, Q_MAX, V_MAX, A_MAX, J_MAX, Q_HOME, FR3_Q_MIN, FR3_Q_MAX, FR3_V_MAX, FR3_A_MAX, FR3_J_MAX):
    _limit.setflags(write=False)  # one source of truth: nobody edits it in place
del _limit


@dataclass(frozen=True)
class Limits:
    """One arm's joint limits, for code that serves either model (the Franka driver's checks).

    ``label`` names them in a refusal (empty for the Panda's own, so robot_sim's reasons read as
    they always did)."""

    q_min: np.ndarray
    q_max: np.ndarray
    v_max: np.ndarray
    a_max: np.ndarray
    j_max: np.ndarray
    label: str = ""

    def within(self, other: Limits) -> Limits:
        """The tighter of these and ``other`` on every joint and every limit (positions included)."""
        return Limits(np.maximum(self.q_min, other.q_min), np.minimum(self.q_max, other.q_max), np.minimum(self.v_max, other.v_max),
                      np.minimum(self.a_max, other.a_max), np.minimum(self.j_max, other.j_max), self.label)

    def scaled(self, factor: float, caps: Limits | None = None, label: str = "") -> Limits:
        """Velocity, acceleration and jerk at ``factor`` of these (within ``caps`` first, the
        most the controller will command); positions unchanged. Franky's dynamics factor scales
        its motion generators this way."""
        if not 0 < factor <= 1:
            raise ValueError(f"a dynamics factor is in (0, 1], got {factor}")
        c = caps or self
        return Limits(self.q_min, self.q_max, np.minimum(self.v_max, c.v_max) * factor, np.minimum(self.a_max, c.a_max) * factor,
                      np.minimum(self.j_max, c.j_max) * factor, label)


PANDA_LIMITS = Limits(Q_MIN, Q_MAX, V_MAX, A_MAX, J_MAX)
FR3_LIMITS = Limits(FR3_Q_MIN, FR3_Q_MAX, FR3_V_MAX, FR3_A_MAX, FR3_J_MAX, "fr3")
ROBOT_LIMITS = {"panda": PANDA_LIMITS, "fr3": FR3_LIMITS}
"""The models a Franka driver may be set to (``franka.model``), by name."""



def planning_limits(model: str = "panda", dynamics_factor: float = 1.0) -> Limits:
    """What a plan for ``model`` must keep to: its limits within the Panda's, at
    ``dynamics_factor``. Within the Panda's because the planner's kinematic model is the
    Panda's URDF (its IK and collision checks; the FR3's range reaches past it on joints 6 and 7
    and falls short on 1, 4, 5 and 6), and because the Franka driver checks a plan against the
    model's limits within franky's own caps, which are the Panda's on franky-sim (it refused an
    FR3-timed plan at 2.29 rad/s on joint 1 against its 2.175) and libfranka's defaults: a plan
    within both is one it takes. Raises ValueError for an unknown model."""
    if model not in ROBOT_LIMITS:
        raise ValueError(f"unknown robot model {model!r}; expected one of {', '.join(ROBOT_LIMITS)}")
    return ROBOT_LIMITS[model].within(PANDA_LIMITS).scaled(dynamics_factor, label=model if model != "panda" else "")


TCP_FRAME = "panda_hand_tcp"
FLANGE_FRAME = "panda_link8"
TCP_OFFSET = 0.1034
"""TCP distance beyond the flange along its z axis (m), Franka's default end effector."""

GRIPPER_LINKS: tuple[str, ...] = ("panda_hand", "panda_leftfinger", "panda_rightfinger")
BASE_LINK = "panda_link0"

_DESCRIPTION = "example-robot-data/robots/panda_description"
_JACOBIAN_FRAMES = {
    "local": pin.LOCAL,
    "world": pin.WORLD,
    "local_world_aligned": pin.LOCAL_WORLD_ALIGNED,
}
_ROTATION_TOL = 1e-6
_EYE3 = np.eye(3)
_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])

Sphere = tuple[Sequence[float], float]
"""(center (3,), radius) in the robot base frame `panda_link0`, metres."""
Capsule = tuple[Sequence[float], Sequence[float], float]
"""(end point a (3,), end point b (3,), radius): the points within radius of segment ab."""
Box = tuple[np.ndarray, Sequence[float]]
"""(pose 4x4 of the box centre in `panda_link0`, full side lengths (3,))."""


# --- the model, loaded once -----------------------------------------------------------------


class GripperShape(NamedTuple):
    """One hand or finger shape relative to the TCP. A prismatic finger moves linearly, so
    `closed` and `slide` place it at any width: pose = closed shifted by width * slide."""

    geometry: coal.CollisionGeometry
    closed: np.ndarray
    """4x4 pose in the TCP frame at width 0."""
    slide: np.ndarray
    """Its shift (3,) in the TCP frame per metre of width: (0, +-0.5, 0) for a finger."""
    center: np.ndarray
    """Centre (3,) of a sphere bounding the shape, in the shape's frame."""
    radius: float


@dataclass(frozen=True)
class PandaModel:
    """The loaded Panda. Immutable after loading; share it, but not its `Data` objects."""

    model: pin.Model
    """7-DoF arm with the fingers locked: kinematics, IK, Jacobians."""
    tcp_frame: int
    """Index of `panda_hand_tcp` in `model.frames`."""
    full_model: pin.Model
    """Arm plus both finger joints (nq = 9), the parent of `collision_model`."""
    collision_model: pin.GeometryModel
    """Convex collision geometry on `full_model`, self pairs minus the SRDF's disabled ones."""
    scene_geometries: tuple[int, ...]
    """Geometry indices that may touch the scene (every link but `panda_link0`)."""
    gripper: tuple[GripperShape, ...]
    """The hand and the finger boxes, placed relative to the TCP."""
    urdf: Path
    srdf: Path


def description_dir() -> Path:
    """The installed `panda_description` folder of the example-robot-data wheel.

    Found through the distribution's file list rather than a hard-coded site-packages path, so
    it works in any venv the wheel is installed into."""
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError as exc:
        raise RuntimeError("the example-robot-data package is not installed in this environment") from exc
    share = Path(str(dist.locate_file("cmeel.prefix/share")))
    path = share / _DESCRIPTION
    if not (path / "urdf" / "panda.urdf").is_file():
        raise RuntimeError(f"example-robot-data is installed but has no Panda description at {path}")
    return path


@functools.cache
def load_panda() -> PandaModel:
    """Load the Panda once per process (later calls return the same object)."""
    root = description_dir()
    urdf, srdf = root / "urdf" / "panda.urdf", root / "srdf" / "panda.srdf"
    package_dir = str(root.parents[2])  # mesh URIs are package://example-robot-data/robots/...

    full = pin.buildModelFromUrdf(str(urdf))
    geom = pin.buildGeomFromUrdf(full, str(urdf), pin.COLLISION, package_dirs=[package_dir])
    for obj in geom.geometryObjects:
        if isinstance(obj.geometry, coal.BVHModelBase):
            obj.geometry.buildConvexHull(True, "Qt")
            obj.geometry = obj.geometry.convex
    geom.addAllCollisionPairs()
    pin.removeCollisionPairs(full, geom, str(srdf))

    finger_ids = [full.getJointId(name) for name in FINGER_JOINTS]
    arm = pin.buildReducedModel(full, finger_ids, pin.neutral(full))
    tcp = arm.getFrameId(TCP_FRAME)
    if tcp >= len(arm.frames):
        raise RuntimeError(f"{urdf} has no {TCP_FRAME} frame")

    frame_names = [full.frames[obj.parentFrame].name for obj in geom.geometryObjects]
    scene = tuple(i for i, name in enumerate(frame_names) if name != BASE_LINK)
    gripper_ids = [i for i, name in enumerate(frame_names) if name in GRIPPER_LINKS]
    return PandaModel(
        model=arm,
        tcp_frame=tcp,
        full_model=full,
        collision_model=geom,
        scene_geometries=scene,
        gripper=_gripper_shapes(full, geom, gripper_ids),
        urdf=urdf,
        srdf=srdf,
    )


def _gripper_shapes(full: pin.Model, geom: pin.GeometryModel, ids: list[int]):
    """Each gripper shape's pose in the TCP frame, at width 0 and its slope in width."""
    data, gdata = full.createData(), geom.createData()
    tcp = full.getFrameId(TCP_FRAME)

    def poses(width: float) -> list[np.ndarray]:
        q = _full_q(full, Q_HOME, width)
        pin.framesForwardKinematics(full, data, q)
        pin.updateGeometryPlacements(full, data, geom, gdata)
        tcp_inv = data.oMf[tcp].inverse()
        return [(tcp_inv * gdata.oMg[i]).homogeneous for i in ids]

    closed, opened = poses(0.0), poses(GRIPPER_WIDTH_MAX)
    shapes = []
    for i, c, o in zip(ids, closed, opened, strict=True):
        shape = geom.geometryObjects[i].geometry
        shape.computeLocalAABB()
        slide = (o[:3, 3] - c[:3, 3]) / GRIPPER_WIDTH_MAX
        shapes.append(GripperShape(shape, c, slide, np.array(shape.aabb_center), float(shape.aabb_radius)))
    return tuple(shapes)


def _full_q(full: pin.Model, q: np.ndarray, width: float) -> np.ndarray:
    out = np.empty(full.nq)
    out[:7] = q
    out[7:] = 0.5 * width
    return out


# --- input checks ---------------------------------------------------------------------------


def _arm_q(q) -> np.ndarray:
    arr = np.asarray(q, dtype=float)
    if arr.shape != (7,):
        raise ValueError(f"q must have shape (7,) (one angle per arm joint), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"q must be finite, got {arr.tolist()}")
    return arr


def _width(width) -> float:
    w = float(width)
    if not (GRIPPER_WIDTH_MIN <= w <= GRIPPER_WIDTH_MAX):
        raise ValueError(f"gripper width must be in [{GRIPPER_WIDTH_MIN}, {GRIPPER_WIDTH_MAX}] m, got {w}")
    return w


def _point(p, what: str) -> np.ndarray:
    arr = np.asarray(p, dtype=float)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} must be 3 finite numbers, got {p!r}")
    return arr


def _positive(x, what: str) -> float:
    v = float(x)
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{what} must be a positive finite number, got {x!r}")
    return v


def _pose(T, what: str) -> np.ndarray:
    arr = np.asarray(T, dtype=float)
    if arr.shape != (4, 4) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} must be a finite 4x4 homogeneous transform, got shape {arr.shape}")
    R = arr[:3, :3]
    # plain max-abs checks: np.allclose costs ~30 us, which adds up in grasp-candidate loops
    if np.abs(arr[3] - _LAST_ROW).max() > _ROTATION_TOL or np.abs(R.T @ R - _EYE3).max() > _ROTATION_TOL \
            or np.linalg.det(R) < 0:
        raise ValueError(f"{what} is not a rigid transform (rotation not orthonormal or last row not 0 0 0 1)")
    return arr


# --- kinematics -----------------------------------------------------------------------------

_scratch = threading.local()


def arm_data() -> pin.Data:
    """Kinematics scratch of the arm model, one per thread (making one costs about as much as
    the forward kinematics it serves): for tcp_pose, tcp_jacobian and handover.world.robot."""
    data = getattr(_scratch, "arm", None)
    if data is None:
        data = _scratch.arm = load_panda().model.createData()
    return data


def within_limits(q, tol: float = 0.0) -> bool:
    """True when every joint of `q` lies in [Q_MIN - tol, Q_MAX + tol]."""
    arr = _arm_q(q)
    return bool(np.all(arr >= Q_MIN - tol) and np.all(arr <= Q_MAX + tol))


def tcp_pose(q) -> np.ndarray:
    """Pose (4x4) of the TCP frame in the base frame `panda_link0` for arm configuration q."""
    panda, data = load_panda(), arm_data()
    pin.framesForwardKinematics(panda.model, data, _arm_q(q))
    return data.oMf[panda.tcp_frame].homogeneous.copy()


def tcp_jacobian(q, reference: str = "local") -> np.ndarray:
    """6x7 frame Jacobian of the TCP, rows (linear, angular).

    `reference` is pinocchio's frame convention: "local" (twist in the TCP frame; pairs with
    the SE(3) log error of pinocchio's damped least squares IK), "world" or
    "local_world_aligned" (TCP origin velocity in base axes)."""
    if reference not in _JACOBIAN_FRAMES:
        raise ValueError(f"unknown Jacobian reference {reference!r}; expected one of {', '.join(_JACOBIAN_FRAMES)}")
    panda, data = load_panda(), arm_data()
    return pin.computeFrameJacobian(panda.model, data, _arm_q(q), panda.tcp_frame, _JACOBIAN_FRAMES[reference])


# --- collision ------------------------------------------------------------------------------


def _self_checker():
    """Per-thread (data, geometry data, broad phase) for self-collision. The naive AABB broad
    phase measured 3.6x faster than testing the 44 pairs one by one, with identical answers."""
    state = getattr(_scratch, "self", None)
    if state is None:
        panda = load_panda()
        gdata = panda.collision_model.createData()
        broad = pin.BroadPhaseManager_NaiveCollisionManager(panda.full_model, panda.collision_model, gdata)
        state = _scratch.self = (panda.full_model.createData(), gdata, broad)
    return state


def self_collision(q, width: float = GRIPPER_WIDTH_MAX) -> bool:
    """True when the arm at q (fingers open to `width`) touches itself, SRDF pairs excluded."""
    panda = load_panda()
    data, _, broad = _self_checker()
    qf = _full_q(panda.full_model, _arm_q(q), _width(width))
    return bool(pin.computeCollisions(panda.full_model, data, broad, qf, True))


def _capsule_pose(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, float]:
    """Rotation taking z onto b - a, and the segment length (coal's capsule runs along z)."""
    axis = b - a
    length = float(np.linalg.norm(axis))
    if length < 1e-9:
        return np.eye(3), 0.0
    zx, zy, zz = axis / length
    # x = helper cross z, with helper the base axis least aligned with z (np.cross is slow)
    x = np.array([0.0, -zz, zy]) if abs(zx) < 0.9 else np.array([zz, 0.0, -zx])
    x /= math.sqrt(x @ x)
    y = np.array([zy * x[2] - zz * x[1], zz * x[0] - zx * x[2], zx * x[1] - zy * x[0]])
    return np.column_stack([x, y, (zx, zy, zz)]), length


def obstacle_shapes(
    spheres: Sequence[Sphere] = (), capsules: Sequence[Capsule] = (), boxes: Sequence[Box] = (),
    cylinders: Sequence[tuple] = (),
) -> list[tuple[str, coal.CollisionGeometry, np.ndarray]]:
    """Validate primitives and turn them into (name, coal shape, 4x4 pose) in `panda_link0`.

    Names are "sphere[i]", "capsule[i]", "box[i]", "cylinder[i]", so errors and results point at
    the input. A cylinder is (pose 4x4 of its centre, radius, full length) along the pose's z, as
    shape_msgs/SolidPrimitive's: a true cylinder, since the capsule of the same axis would close
    a radius beyond each flat end (paths beside a can)."""
    out = []
    for i, item in enumerate(spheres):
        try:
            center, radius = item
        except (TypeError, ValueError):
            raise ValueError(f"sphere[{i}] must be (center, radius), got {item!r}") from None
        T = np.eye(4)
        T[:3, 3] = _point(center, f"sphere[{i}] center")
        out.append((f"sphere[{i}]", coal.Sphere(_positive(radius, f"sphere[{i}] radius")), T))
    for i, item in enumerate(capsules):
        try:
            a, b, radius = item
        except (TypeError, ValueError):
            raise ValueError(f"capsule[{i}] must be (a, b, radius), got {item!r}") from None
        a, b = _point(a, f"capsule[{i}] end a"), _point(b, f"capsule[{i}] end b")
        r = _positive(radius, f"capsule[{i}] radius")
        R, length = _capsule_pose(a, b)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, 0.5 * (a + b)
        out.append((f"capsule[{i}]", coal.Capsule(r, length) if length > 0 else coal.Sphere(r), T))
    for i, item in enumerate(boxes):
        try:
            pose, size = item
        except (TypeError, ValueError):
            raise ValueError(f"box[{i}] must be (pose 4x4, size (3,)), got {item!r}") from None
        T = _pose(pose, f"box[{i}] pose")
        s = _point(size, f"box[{i}] size")
        if np.any(s <= 0):
            raise ValueError(f"box[{i}] size must be positive, got {s.tolist()}")
        out.append((f"box[{i}]", coal.Box(*s), T))
    for i, item in enumerate(cylinders):
        try:
            pose, radius, length = item
        except (TypeError, ValueError):
            raise ValueError(f"cylinder[{i}] must be (pose 4x4, radius, length), got {item!r}") from None
        T = _pose(pose, f"cylinder[{i}] pose")
        cyl = coal.Cylinder(_positive(radius, f"cylinder[{i}] radius"), _positive(length, f"cylinder[{i}] length"))
        out.append((f"cylinder[{i}]", cyl, T))
    return out


def _transform(T: np.ndarray) -> coal.Transform3s:
    return coal.Transform3s(np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]))


class CollisionScene:
    """The Panda against a fixed set of obstacles: build once, check many configurations.

    Obstacles are primitives in `panda_link0` (see `obstacle_shapes`); pad them before passing
    them in. `collides` is the planner's hot path: one broad-phase pass over self pairs (when
    `include_self`) and robot-obstacle pairs, stopping at the first contact. Not thread-safe:
    it owns its pinocchio data; build one per thread."""

    def __init__(
        self,
        spheres: Sequence[Sphere] = (),
        capsules: Sequence[Capsule] = (),
        boxes: Sequence[Box] = (),
        include_self: bool = True,
        cylinders: Sequence[tuple] = (),
    ):
        self._build(obstacle_shapes(spheres, capsules, boxes, cylinders), include_self)

    def _build(self, shapes: list[tuple[str, coal.CollisionGeometry, np.ndarray]], include_self: bool) -> None:
        """The arm's collision model with ``shapes`` (obstacle_shapes' output) added, and its
        pairs: the arm's own (when ``include_self``), then each robot part against each obstacle."""
        panda = load_panda()
        self._model = panda.full_model
        self.names: tuple[str, ...] = tuple(name for name, _, _ in shapes)
        """Obstacle names, spheres, capsules, boxes then cylinders: sphere[i], capsule[i], box[i], cylinder[i]."""
        geom = panda.collision_model.copy()
        if not include_self:
            geom.removeAllCollisionPairs()
        obstacles = [geom.addGeometryObject(pin.GeometryObject(name, 0, 0, pin.SE3(T), shape)) for name, shape, T in shapes]
        self._self_pairs = len(geom.collisionPairs)
        for i in panda.scene_geometries:
            for j in obstacles:
                geom.addCollisionPair(pin.CollisionPair(i, j))
        self._geom = geom
        self._data = self._model.createData()
        self._gdata = geom.createData()
        self._broad = pin.BroadPhaseManager_NaiveCollisionManager(self._model, geom, self._gdata)

    @functools.cached_property
    def _ddata(self):
        """The distance scratch, made on first use (``min_distance``; the planner never asks,
        and making it cost ~0.3 ms a scene): robot-obstacle pairs only, self-collision being
        ``collides``' business."""
        ddata = self._geom.createData()
        for k in range(self._self_pairs):
            ddata.deactivateCollisionPair(k)
        return ddata

    def collides(self, q, width: float = GRIPPER_WIDTH_MAX) -> bool:
        """True when the arm at q, fingers open to `width`, touches an obstacle (or itself)."""
        qf = _full_q(self._model, _arm_q(q), _width(width))
        return bool(pin.computeCollisions(self._model, self._data, self._broad, qf, True))

    def checker(self, width: float = GRIPPER_WIDTH_MAX) -> Callable[[Sequence[float]], bool]:
        """``collides`` for one fixed width, without the input checks: for the planner's
        validity checker, which calls it hundreds of thousands of times per plan with 7
        finite in-bounds values from OMPL. The checks and the per-call full-q array were half
        the cost of a call (7.6 against 3.1 us measured); this writes into one buffer."""
        model, data, broad = self._model, self._data, self._broad
        qf = _full_q(model, Q_HOME, _width(width))
        compute = pin.computeCollisions

        def collides(q: Sequence[float]) -> bool:
            qf[:7] = q
            return bool(compute(model, data, broad, qf, True))

        return collides

    def min_distance(self, q, width: float = GRIPPER_WIDTH_MAX) -> float:
        """Signed minimum distance (m) between the robot and the obstacles; <= 0 is contact,
        negative is penetration depth. `math.inf` when the scene is empty."""
        if len(self._geom.collisionPairs) == self._self_pairs:
            return math.inf
        qf = _full_q(self._model, _arm_q(q), _width(width))
        k = pin.computeDistances(self._model, self._data, self._geom, self._ddata, qf)
        return float(self._ddata.distanceResults[k].min_distance)


def scene_collision(
    q,
    spheres: Sequence[Sphere] = (),
    capsules: Sequence[Capsule] = (),
    boxes: Sequence[Box] = (),
    width: float = GRIPPER_WIDTH_MAX,
) -> tuple[bool, float]:
    """One-off check: (arm touches an obstacle or itself, signed min robot-obstacle distance).

    Builds a `CollisionScene` each call (about a millisecond); build one yourself to check
    many configurations against the same obstacles."""
    scene = CollisionScene(spheres, capsules, boxes)
    return scene.collides(q, width), scene.min_distance(q, width)


# --- the gripper on its own -----------------------------------------------------------------


def gripper_collision_objects(T_base_tcp: np.ndarray, width: float) -> list[coal.CollisionObject]:
    """The hand and both fingers' collision shapes, fingers opened to `width` (each moves
    width/2 along the TCP's y axis), with the TCP placed at T_base_tcp (4x4, base frame).

    Used to test grasp poses without solving IK: the gripper is the part that meets the hand."""
    return [coal.CollisionObject(shape.geometry, _transform(T)) for shape, T in _gripper_poses(T_base_tcp, width)]


def _gripper_poses(T_base_tcp, width) -> list[tuple[GripperShape, np.ndarray]]:
    T = _pose(T_base_tcp, "T_base_tcp")
    w = _width(width)
    out = []
    for shape in load_panda().gripper:
        local = shape.closed.copy()
        local[:3, 3] += w * shape.slide
        out.append((shape, T @ local))
    return out


def gripper_min_distance(
    T_base_tcp: np.ndarray,
    width: float,
    capsules: list[tuple[np.ndarray, np.ndarray, float]],
    spheres: list[tuple[np.ndarray, float]],
) -> float:
    """Signed minimum distance (m) between the Franka hand with its fingers and primitives.

    T_base_tcp: 4x4 pose of the TCP (`panda_hand_tcp`: z approach, y closing axis) in the
    frame the primitives are given in. width: opening between the finger pads in [0, 0.08] m.
    capsules: (a, b, radius) segments with radius; spheres: (center, radius).
    Returns > 0 when clear, <= 0 when touching or penetrating (minus the penetration depth),
    and `math.inf` when no primitive is given. Shapes: the convex hand mesh and the URDF's
    four boxes per finger (mount, sledge, diagonal, rubber pad).

    Exact, but pairs are visited nearest bounding sphere first and skipped once their bound
    cannot beat the best distance so far, so distant primitives cost almost nothing."""
    parts = _gripper_poses(T_base_tcp, width)
    others = obstacle_shapes(spheres=spheres, capsules=capsules)
    if not others:
        return math.inf
    part_c = np.array([T[:3, :3] @ shape.center + T[:3, 3] for shape, T in parts])
    part_r = np.array([shape.radius for shape, _ in parts])
    other_c = np.array([T[:3, 3] for _, _, T in others])
    other_r = np.array([_bounding_radius(geometry) for _, geometry, _ in others])
    bound = np.linalg.norm(part_c[:, None] - other_c[None], axis=2) - part_r[:, None] - other_r[None]
    part_tf, other_tf = [None] * len(parts), [None] * len(others)
    request, best = coal.DistanceRequest(), math.inf
    for flat in np.argsort(bound, axis=None):
        i, j = divmod(int(flat), len(others))
        if bound[i, j] >= best:
            break
        if part_tf[i] is None:
            part_tf[i] = _transform(parts[i][1])
        if other_tf[j] is None:
            other_tf[j] = _transform(others[j][2])
        d = coal.distance(parts[i][0].geometry, part_tf[i], others[j][1], other_tf[j], request, coal.DistanceResult())
        best = min(best, d)
    return float(best)


def _bounding_radius(geometry: coal.CollisionGeometry) -> float:
    """Radius of a sphere about the shape's origin that contains it (sphere or capsule)."""
    if isinstance(geometry, coal.Capsule):
        return geometry.halfLength + geometry.radius
    return geometry.radius


# --- measurement ----------------------------------------------------------------------------


def _handover_like_scene() -> CollisionScene:
    """A table, a block held out by a hand (spheres), forearm, upper arm and torso capsules, a
    head and a camera: the kind of scene the planner sees, for timing only."""
    table, block, camera = np.eye(4), np.eye(4), np.eye(4)
    table[:3, 3] = [0.5, 0.0, -0.03]
    block[:3, 3] = [0.6, 0.0, 0.35]
    camera[:3, 3] = [1.4, 0.0, 0.6]
    return CollisionScene(
        spheres=[((0.65, 0.05, 0.33), 0.04), ((0.66, -0.03, 0.32), 0.03), ((0.63, 0.0, 0.30), 0.05),
                 ((0.62, 0.04, 0.36), 0.02), ((1.2, 0.0, 0.9), 0.12)],
        capsules=[((0.68, 0.0, 0.3), (0.95, 0.0, 0.25), 0.05), ((0.95, 0.0, 0.25), (1.15, 0.0, 0.55), 0.06),
                  ((1.2, 0.0, 0.2), (1.2, 0.0, 0.7), 0.18)],
        boxes=[(table, (1.2, 1.6, 0.05)), (block, (0.05, 0.05, 0.05)), (camera, (0.1, 0.25, 0.05))],
    )


def _benchmark(n: int = 20000, seed: int = 0) -> dict[str, float]:
    """Checks per second on uniformly random in-limit configurations, one thread."""
    qs = np.random.default_rng(seed).uniform(Q_MIN, Q_MAX, size=(n, 7))
    scene = _handover_like_scene()
    rates = {}
    for name, fn, count in [
        ("fk_per_s", tcp_pose, n),
        ("self_checks_per_s", self_collision, n),
        ("scene_checks_per_s", scene.collides, n),
        ("scene_distances_per_s", scene.min_distance, n // 4),
    ]:
        start = time.perf_counter()
        for q in qs[:count]:
            fn(q)
        rates[name] = count / (time.perf_counter() - start)
    hit = np.array([scene.collides(q) for q in qs])
    rates["scene_collision_fraction"] = float(hit.mean())
    start = time.perf_counter()  # free configurations: no early exit, every candidate pair tested
    for q in qs[~hit]:
        scene.collides(q)
    rates["scene_checks_free_per_s"] = float((~hit).sum()) / (time.perf_counter() - start)
    return rates


if __name__ == "__main__":
    for key, value in _benchmark().items():
        print(f"{key:24s} {value:12.3f}")
