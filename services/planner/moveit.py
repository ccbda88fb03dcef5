"""MoveIt planning problems: PlanningScene and MotionPlanRequest YAML, read and written.

The format is what MoveIt's ``moveit_msgs`` serialise to YAML and what MotionBenchMaker
(Chamzas et al., RA-L 2022) ships as ``sceneNNNN.yaml`` / ``requestNNNN.yaml`` pairs:

- PlanningScene: ``world.collision_objects``, each with ``id``, ``header.frame_id``, an
  optional object ``pose`` (MoveIt >= 1.1: the primitives' poses are relative to it),
  ``primitives`` (``type`` BOX [x, y, z], SPHERE [r], CYLINDER [height, r], CONE) and
  ``primitive_poses``; ``fixed_frame_transforms`` may name frames other than the robot's.
- MotionPlanRequest: ``group_name`` (panda_arm), ``start_state.joint_state`` (names and
  positions; the fingers may be listed too) and ``goal_constraints[0].joint_constraints``.

Two spellings of the same messages are read, because both are what the files hold:
MoveIt's own (rosmsg) YAML writes points and quaternions as mappings (``position: {x:, y:,
z:}``) and primitive types as integers (shape_msgs/SolidPrimitive: BOX=1, SPHERE=2,
CYLINDER=3, CONE=4); MotionBenchMaker writes them through robowflex as lists (``position:
[x, y, z]``, ``orientation: [x, y, z, w]``), types and operations as words (``type: box``,
case-insensitive), and leaves out headers in the ``world`` frame. This module writes
MoveIt's spelling.

Reading gives :class:`Primitive` records (exact: the round trip is lossless) and
:func:`to_obstacles` turns them into the planner's obstacles, a cylinder as a true
:class:`~handover.shared.messages.Cylinder`. What the planner cannot take is refused with a
ValueError of one line naming the file, the object (its id) and the reason: cones, meshes,
planes, operations other than ADD, unknown frames, malformed YAML or values. A file is never
imported in part.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from handover.shared.geometry import matrix_pose, quat_matrix, quat_xyzw
from handover.shared.messages import Box, Cylinder, Obstacle, Sphere
from handover.shared.panda import ARM_JOINTS, BASE_LINK

BOX, SPHERE, CYLINDER, CONE = 1, 2, 3, 4
"""shape_msgs/SolidPrimitive types."""
TYPE_NAMES = {BOX: "box", SPHERE: "sphere", CYLINDER: "cylinder", CONE: "cone"}
"""The words MotionBenchMaker (robowflex) writes for the types."""
DIMENSIONS = {BOX: 3, SPHERE: 1, CYLINDER: 2}
"""Dimensions of the types the planner takes (a cone has none here: it is refused)."""
ADD = 0
OPERATIONS = {"add": 0, "remove": 1, "append": 2, "move": 3}
"""moveit_msgs/CollisionObject operations, as robowflex spells them."""
GROUP = "panda_arm"
ROOT_FRAMES = (BASE_LINK, "world", "")
"""Frames taken as panda_link0 (the Panda's virtual joint fixes link0 at the world origin;
robowflex leaves the header out for ``world``)."""
ROOT_TOLERANCE = 1e-6
"""How far from identity a transform between two root frames may be (m, and quaternion
components) before the file is refused: link0 must be at the world origin."""
JOINT_TOLERANCE = 1e-3
"""tolerance_above / below written into joint constraints (rad)."""


@dataclass
class Primitive:
    """One solid primitive of a collision object, its pose in panda_link0."""

    object_id: str
    type: int
    dimensions: tuple[float, ...]
    pose: np.ndarray
    """4x4 in panda_link0."""


@dataclass
class JointProblem:
    """A MotionPlanRequest reduced to what the planner needs."""

    start: np.ndarray
    goal: np.ndarray
    group: str = GROUP


# -- reading: typed access to loaded YAML, each failure one line naming where ----------------


def _show(x) -> str:
    """A value for an error message: one line, at most 60 characters."""
    s = " ".join(repr(x).split())
    return s if len(s) <= 60 else s[:57] + "..."


def _mapping(x, where: str) -> dict:
    if x is None:
        return {}
    if not isinstance(x, dict):
        raise ValueError(f"{where}: expected a mapping, got {_show(x)}")
    return x


def _sequence(x, where: str) -> list:
    if x is None:
        return []
    if not isinstance(x, (list, tuple)):
        raise ValueError(f"{where}: expected a list, got {_show(x)}")
    return list(x)


def _number(x, where: str) -> float:
    """A finite float. Strings are numbers too: PyYAML (YAML 1.1) reads ``1e-05``, which C++
    writers emit, as a string."""
    if isinstance(x, bool) or not isinstance(x, (int, float, str)):
        raise ValueError(f"{where}: expected a number, got {_show(x)}")
    try:
        v = float(x)
    except ValueError:
        raise ValueError(f"{where}: expected a number, got {_show(x)}") from None
    if not math.isfinite(v):
        raise ValueError(f"{where}: non-finite value {_show(x)}")
    return v


def _vector(x, keys: str, defaults: tuple[float, ...], where: str) -> list[float]:
    """A point or quaternion in either spelling: a list in ``keys`` order or a mapping of them
    (missing keys take ``defaults``, as rosmsg fields do)."""
    if isinstance(x, (list, tuple)):
        if len(x) != len(keys):
            raise ValueError(f"{where}: expected {len(keys)} values [{', '.join(keys)}], got {_show(x)}")
        return [_number(v, f"{where}[{i}]") for i, v in enumerate(x)]
    d = _mapping(x, where)
    return [_number(d[k], f"{where}.{k}") if k in d else dv for k, dv in zip(keys, defaults)]


def _pose(d, where: str, position: str = "position", orientation: str = "orientation") -> np.ndarray:
    """4x4 of a geometry_msgs Pose (or Transform, with ``translation`` / ``rotation``)."""
    m = _mapping(d, where)
    T = np.eye(4)
    T[:3, 3] = _vector(m.get(position), "xyz", (0.0, 0.0, 0.0), f"{where}.{position}")
    q = _vector(m.get(orientation), "xyzw", (0.0, 0.0, 0.0, 1.0), f"{where}.{orientation}")
    try:
        T[:3, :3] = quat_matrix(q)
    except ValueError as exc:
        raise ValueError(f"{where}.{orientation}: {exc}") from None
    return T


def _frame(header, where: str) -> str:
    frame = _mapping(header, f"{where}.header").get("frame_id") or ""
    if not isinstance(frame, str):
        raise ValueError(f"{where}.header.frame_id: expected a name, got {_show(frame)}")
    return frame.lstrip("/")


def _frames(scene: dict) -> dict[str, np.ndarray]:
    """Frame name -> its pose in panda_link0, from fixed_frame_transforms."""
    frames = {name: np.eye(4) for name in ROOT_FRAMES}
    for i, tf in enumerate(_sequence(scene.get("fixed_frame_transforms"), "fixed_frame_transforms")):
        where = f"fixed_frame_transforms[{i}]"
        tf = _mapping(tf, where)
        parent = _frame(tf.get("header"), where)
        child = tf.get("child_frame_id") or ""
        if not isinstance(child, str):
            raise ValueError(f"{where}.child_frame_id: expected a name, got {_show(child)}")
        child = child.lstrip("/")
        T = _pose(tf.get("transform"), f"{where}.transform", "translation", "rotation")
        if parent in ROOT_FRAMES and child in ROOT_FRAMES:
            if not np.allclose(T, np.eye(4), atol=ROOT_TOLERANCE):
                raise ValueError(f"{where}: {child or 'world'} is not at {parent or 'world'}'s origin "
                                 f"(the Panda's {BASE_LINK} must be the world origin)")
        elif parent in frames:
            frames[child] = frames[parent] @ T
    return frames


def _operation(op, where: str) -> None:
    """Only ADD describes a scene; MoveIt's Python writer spells it as a byte, robowflex as a word
    (and leaves it out)."""
    if op is None or op in (b"\x00", "\x00") or (isinstance(op, int) and not isinstance(op, bool) and op == ADD):
        return
    if isinstance(op, str) and OPERATIONS.get(op.strip().lower()) == ADD:
        return
    raise ValueError(f"{where}: only ADD (0) operations describe a scene, got {_show(op)}")


def _primitive_type(t, where: str) -> int:
    """The SolidPrimitive type of an integer or a (case-insensitive) word; a cone is refused."""
    kind = None
    if isinstance(t, int) and not isinstance(t, bool):
        kind = t
    elif isinstance(t, str):
        word = t.strip().lower()
        kind = int(word) if word.isdigit() else next((k for k, n in TYPE_NAMES.items() if n == word), None)
    if kind == CONE:
        raise ValueError(f"{where}: cones are not supported (boxes, spheres and cylinders only)")
    if kind not in DIMENSIONS:
        raise ValueError(f"{where}: unknown primitive type {_show(t)} (expected box, sphere, cylinder or 1-3)")
    return kind


def _object(obj, k: int, frames: dict[str, np.ndarray]) -> list[Primitive]:
    """The primitives of collision object ``k``, or a ValueError naming it by its id."""
    obj = _mapping(obj, f"collision object {k}")
    oid = obj.get("id")
    oid = f"object{k}" if oid is None or oid == "" else str(oid)
    where = f"collision object {oid!r}"
    _operation(obj.get("operation"), where)
    for part in ("meshes", "planes"):
        if _sequence(obj.get(part), f"{where}.{part}"):
            raise ValueError(f"{where}: {part} are not supported (boxes, spheres and cylinders only)")
    frame = _frame(obj.get("header"), where)
    if frame not in frames:
        raise ValueError(f"{where}: unknown frame {frame!r} (known: {', '.join(sorted(f for f in frames if f))})")
    T_obj = frames[frame] @ _pose(obj.get("pose"), f"{where}.pose")
    prims = _sequence(obj.get("primitives"), f"{where}.primitives")
    poses = _sequence(obj.get("primitive_poses"), f"{where}.primitive_poses")
    if len(prims) != len(poses):
        raise ValueError(f"{where}: {len(prims)} primitives but {len(poses)} primitive_poses")
    out = []
    for j, (prim, pose) in enumerate(zip(prims, poses)):
        at = f"{where} primitive {j}"
        prim = _mapping(prim, at)
        kind = _primitive_type(prim.get("type"), at)
        dims = [_number(x, f"{at}.dimensions[{i}]") for i, x in enumerate(_sequence(prim.get("dimensions"), f"{at}.dimensions"))]
        n = DIMENSIONS[kind]
        if len(dims) < n or not all(x > 0 for x in dims[:n]):
            raise ValueError(f"{at}: a {TYPE_NAMES[kind]} needs {n} positive dimensions, got {_show(dims)}")
        out.append(Primitive(oid, kind, tuple(dims[:n]), T_obj @ _pose(pose, f"{at} pose")))
    return out


def parse_scene(scene: dict) -> list[Primitive]:
    """The primitives of a PlanningScene mapping (as loaded from YAML), either spelling."""
    if scene is None:
        raise ValueError("empty file (a PlanningScene is a mapping)")
    if not isinstance(scene, dict):
        raise ValueError(f"a PlanningScene must be a mapping, got {_show(scene)}")
    world = _mapping(scene.get("world"), "world")
    frames = _frames(scene)
    out = []
    for k, obj in enumerate(_sequence(world.get("collision_objects"), "world.collision_objects")):
        out += _object(obj, k, frames)
    return out


def parse_request(req: dict) -> JointProblem:
    """Start and joint goal of a MotionPlanRequest mapping for group panda_arm."""
    if req is None:
        raise ValueError("empty file (a MotionPlanRequest is a mapping)")
    if not isinstance(req, dict):
        raise ValueError(f"a MotionPlanRequest must be a mapping, got {_show(req)}")
    group = req.get("group_name", GROUP)
    if group != GROUP:
        raise ValueError(f"group_name {_show(group)} is not {GROUP!r}")
    where = "start_state.joint_state"
    js = _mapping(_mapping(req.get("start_state"), "start_state").get("joint_state"), where)
    names = _sequence(js.get("name"), f"{where}.name")
    positions = _sequence(js.get("position"), f"{where}.position")
    if len(names) != len(positions):
        raise ValueError(f"{where}: {len(names)} names but {len(positions)} positions")
    if not all(isinstance(n, str) for n in names):
        raise ValueError(f"{where}.name: expected joint names, got {_show(names)}")
    start = _joints(dict(zip(names, positions)), where)
    goals = _sequence(req.get("goal_constraints"), "goal_constraints")
    if not goals:
        raise ValueError("goal_constraints is empty: a joint goal is needed")
    where = "goal_constraints[0].joint_constraints"
    jc = _sequence(_mapping(goals[0], "goal_constraints[0]").get("joint_constraints"), where)
    if not jc:
        raise ValueError("goal_constraints[0] has no joint_constraints (pose goals are not supported)")
    named = {}
    for i, c in enumerate(jc):
        c = _mapping(c, f"{where}[{i}]")
        if not isinstance(c.get("joint_name"), str):
            raise ValueError(f"{where}[{i}].joint_name: expected a joint name, got {_show(c.get('joint_name'))}")
        named[c["joint_name"]] = c.get("position")
    goal = _joints(named, where)
    return JointProblem(start, goal, group)


def _joints(named: dict, where: str) -> np.ndarray:
    missing = [j for j in ARM_JOINTS if j not in named]
    if missing:
        raise ValueError(f"{where}: missing {', '.join(missing)}")
    return np.array([_number(named[j], f"{where} {j}") for j in ARM_JOINTS])


def _load(path: str | Path):
    """The YAML document of a file; a ValueError of one line (not YAML, unreadable) if none."""
    try:
        with open(path, encoding="utf-8") as f:
            return yaml.safe_load(f)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise ValueError(f"{path}: not YAML: {exc.problem or exc.context}{at}") from None
    except (yaml.YAMLError, OSError, UnicodeDecodeError, RecursionError) as exc:
        raise ValueError(f"{path}: cannot be read: {' '.join(str(exc).split()) or type(exc).__name__}") from None


def load_scene(path: str | Path) -> list[Primitive]:
    """The primitives of a PlanningScene file; a ValueError ``path: object: reason`` if refused."""
    data = _load(path)
    try:
        return parse_scene(data)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def load_request(path: str | Path) -> JointProblem:
    """The joint problem of a MotionPlanRequest file; a ValueError ``path: reason`` if refused."""
    data = _load(path)
    try:
        return parse_request(data)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def to_obstacles(prims: list[Primitive]) -> list[Obstacle]:
    """Planner obstacles for the primitives, each its own kind (a cylinder is a Cylinder)."""
    out: list[Obstacle] = []
    for p in prims:
        if p.type == BOX:
            out.append(Box(name=p.object_id, pose=matrix_pose(p.pose), size=p.dimensions))
        elif p.type == SPHERE:
            out.append(Sphere(name=p.object_id, center=tuple(p.pose[:3, 3]), radius=p.dimensions[0]))
        elif p.type == CYLINDER:
            h, r = p.dimensions
            out.append(Cylinder(name=p.object_id, pose=matrix_pose(p.pose), radius=r, length=h))
        else:
            raise ValueError(f"collision object {p.object_id!r}: unsupported primitive type {p.type}")
    return out


# -- writing ---------------------------------------------------------------------------------


def _pose_dict(T: np.ndarray) -> dict:
    q = tuple(float(c) for c in quat_xyzw(T[:3, :3]))
    return {"position": {k: float(v) for k, v in zip("xyz", T[:3, 3])},
            "orientation": {k: float(v) for k, v in zip("xyzw", q)}}


def _header() -> dict:
    return {"frame_id": BASE_LINK, "seq": 0, "stamp": {"secs": 0, "nsecs": 0}}


def scene_dict(prims: list[Primitive], name: str = "scene") -> dict:
    """A PlanningScene mapping (MoveIt's YAML layout), one collision object per object id."""
    objects: dict[str, dict] = {}
    for p in prims:
        obj = objects.setdefault(p.object_id, {
            "header": _header(), "id": p.object_id, "pose": _pose_dict(np.eye(4)),
            "type": {"key": "", "db": ""}, "primitives": [], "primitive_poses": [], "meshes": [], "mesh_poses": [],
            "planes": [], "plane_poses": [], "subframe_names": [], "subframe_poses": [], "operation": 0,
        })
        obj["primitives"].append({"type": int(p.type), "dimensions": [float(x) for x in p.dimensions]})
        obj["primitive_poses"].append(_pose_dict(p.pose))
    return {
        "name": name,
        "robot_model_name": "panda",
        "fixed_frame_transforms": [{"header": _header(), "child_frame_id": BASE_LINK,
                                    "transform": {"translation": {"x": 0.0, "y": 0.0, "z": 0.0},
                                                  "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}}],
        "robot_state": {"is_diff": True},
        "allowed_collision_matrix": {"entry_names": [], "entry_values": [], "default_entry_names": [],
                                     "default_entry_values": []},
        "link_padding": [], "link_scale": [], "object_colors": [],
        "world": {"collision_objects": list(objects.values()), "octomap": {"header": _header(), "origin": _pose_dict(np.eye(4))}},
        "is_diff": False,
    }


def request_dict(start: np.ndarray, goal: np.ndarray, planning_time: float = 1.0) -> dict:
    """A MotionPlanRequest mapping (MoveIt's YAML layout) for panda_arm with a joint goal."""
    names = list(ARM_JOINTS) + ["panda_finger_joint1", "panda_finger_joint2"]
    return {
        "allowed_planning_time": float(planning_time),
        "group_name": GROUP,
        "planner_id": "RRTConnectkConfigDefault",
        "num_planning_attempts": 1,
        "max_velocity_scaling_factor": 1.0,
        "max_acceleration_scaling_factor": 1.0,
        "workspace_parameters": {"header": _header(), "min_corner": {"x": -1.0, "y": -1.0, "z": -1.0},
                                 "max_corner": {"x": 1.0, "y": 1.0, "z": 1.0}},
        "start_state": {
            "is_diff": False,
            "attached_collision_objects": [],
            "joint_state": {"header": _header(), "name": names,
                            "position": [float(x) for x in start] + [0.04, 0.04], "velocity": [], "effort": []},
            "multi_dof_joint_state": {"header": _header(), "joint_names": [], "transforms": [], "twist": [], "wrench": []},
        },
        "goal_constraints": [{
            "name": "",
            "joint_constraints": [{"joint_name": j, "position": float(x), "tolerance_above": JOINT_TOLERANCE,
                                   "tolerance_below": JOINT_TOLERANCE, "weight": 1.0}
                                  for j, x in zip(ARM_JOINTS, goal)],
            "position_constraints": [], "orientation_constraints": [], "visibility_constraints": [],
        }],
        "path_constraints": {"name": "", "joint_constraints": [], "position_constraints": [],
                             "orientation_constraints": [], "visibility_constraints": []},
        "trajectory_constraints": {"constraints": []},
    }


def write_problem(directory: str | Path, index: int, prims: list[Primitive], start: np.ndarray, goal: np.ndarray,
                  name: str = "scene") -> tuple[Path, Path]:
    """Write sceneNNNN.yaml and requestNNNN.yaml (NNNN = index, from 1 as MBM numbers them)."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    sp, rp = d / f"scene{index:04d}.yaml", d / f"request{index:04d}.yaml"
    sp.write_text(yaml.safe_dump(scene_dict(prims, name), sort_keys=False))
    rp.write_text(yaml.safe_dump(request_dict(start, goal), sort_keys=False))
    return sp, rp


def problem_pairs(directory: str | Path) -> list[tuple[Path, Path]]:
    """Every (sceneNNNN.yaml, requestNNNN.yaml) pair in a directory, by number."""
    d = Path(directory)
    pairs = []
    for sp in sorted(d.glob("scene[0-9]*.yaml")):
        rp = d / sp.name.replace("scene", "request", 1)
        if rp.is_file():
            pairs.append((sp, rp))
    return pairs
