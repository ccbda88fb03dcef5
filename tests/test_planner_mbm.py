"""MotionBenchMaker's own spelling of MoveIt problems (lists, word types) imports like MoveIt's;
what cannot be imported is refused in one line naming the file, the object and the reason; the
MBM bench skips refused pairs with one counted line each and never raises for a bad file."""

import copy
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from handover.services.planner import moveit
from handover.services.planner.bench import run_mbm
from handover.services.planner.rrt import plan, segment_free
from handover.services.planner.scene import to_primitives

DATA = Path(__file__).parent / "data" / "mbm" / "box"
SCENE, REQUEST = DATA / "scene0001.yaml", DATA / "request0001.yaml"
START = np.array([-0.9, 0.3, 1e-05, -2.0, 0.0, 2.3, 0.785])
GOAL = np.array([0.9, 0.3, 0.0, -2.0, 0.0, 2.3, 0.785])


def _scene() -> dict:
    return yaml.safe_load(SCENE.read_text())


def _request() -> dict:
    return yaml.safe_load(REQUEST.read_text())


def _object(scene: dict, oid: str) -> dict:
    return next(o for o in scene["world"]["collision_objects"] if o["id"] == oid)


def _moveit_spelling(node):
    """The same document as MoveIt's rosmsg YAML writes it: points and quaternions as mappings,
    primitive types as integers."""
    if isinstance(node, list):
        return [_moveit_spelling(x) for x in node]
    if not isinstance(node, dict):
        return node
    out = {}
    for k, v in node.items():
        if k in ("position", "translation") and isinstance(v, list) and len(v) == 3:
            v = dict(zip("xyz", v))
        elif k in ("orientation", "rotation") and isinstance(v, list):
            v = dict(zip("xyzw", v))
        elif k == "type" and isinstance(v, str):
            v = {"box": moveit.BOX, "sphere": moveit.SPHERE, "cylinder": moveit.CYLINDER}[v]
        out[k] = _moveit_spelling(v)
    return out


def _write(tmp_path: Path, name: str, doc) -> Path:
    p = tmp_path / name
    p.write_text(doc if isinstance(doc, str) else yaml.safe_dump(doc, sort_keys=False))
    return p


def _refusal(path: Path, load=moveit.load_scene) -> str:
    with pytest.raises(ValueError) as info:
        load(path)
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(f"{path}: "), msg
    return msg


# -- the MBM spelling ------------------------------------------------------------------------


def test_mbm_fixture_imports_and_solves():
    prims = moveit.load_scene(SCENE)
    assert [(p.object_id, p.type, p.dimensions) for p in prims] == [
        ("table", moveit.BOX, (0.7, 1.4, 0.04)), ("Can1", moveit.CYLINDER, (0.14, 0.03)),
        ("wall", moveit.BOX, (0.3, 0.04, 0.35)), ("cover", moveit.BOX, (0.5, 0.5, 0.02))]
    np.testing.assert_allclose(prims[1].pose[:3, 3], [0.75, 0.3, 0.07])
    np.testing.assert_allclose(prims[2].pose[:3, 3], [0.55, 0.0, 0.175])  # object pose + primitive pose
    c, s = np.cos(np.pi / 8), np.sin(np.pi / 8)  # [0, 0.383, 0, 0.924] is 45 degrees about y
    np.testing.assert_allclose(prims[3].pose[:3, :3], [[c * c - s * s, 0, 2 * s * c], [0, 1, 0], [-2 * s * c, 0, c * c - s * s]], atol=1e-3)
    problem = moveit.load_request(REQUEST)
    np.testing.assert_allclose(problem.start, START)  # fingers first in the file; "1e-05" a string to PyYAML
    np.testing.assert_allclose(problem.goal, GOAL)
    scene = to_primitives(moveit.to_obstacles(prims)).scene()
    assert scene.names == ("box[0]", "box[1]", "box[2]", "cylinder[0]")
    assert not scene.collides(problem.start) and not scene.collides(problem.goal)
    assert not segment_free(scene, problem.start, problem.goal)  # the wall is in the way
    res = plan(scene, problem.start, problem.goal, 5.0, seed=0)
    assert res.ok and not res.direct, res.reason


def test_both_spellings_read_the_same():
    mbm, ros = _scene(), _moveit_spelling(_scene())
    assert ros["world"]["collision_objects"][1]["primitive_poses"][0]["position"] == {"x": 0.75, "y": 0.3, "z": 0.07}
    assert ros["world"]["collision_objects"][1]["primitives"][0]["type"] == 3
    a, b = moveit.parse_scene(mbm), moveit.parse_scene(ros)
    assert [(p.object_id, p.type, p.dimensions) for p in a] == [(p.object_id, p.type, p.dimensions) for p in b]
    for p, q in zip(a, b):
        np.testing.assert_array_equal(p.pose, q.pose)
    # and what this module writes (MoveIt's spelling) reads back the same too
    back = moveit.parse_scene(moveit.scene_dict(a))
    for p, q in zip(a, back):
        np.testing.assert_allclose(p.pose, q.pose, atol=1e-12)


@pytest.mark.parametrize("word, kind", [("box", 1), ("BOX", 1), (" Cylinder ", 3), ("Sphere", 2), (1, 1), (3, 3), ("2", 2)])
def test_primitive_types_as_words_any_case_or_integers(word, kind):
    scene = _scene()
    prim = _object(scene, "Can1")["primitives"][0]
    prim["type"] = word
    prim["dimensions"] = {1: [0.1, 0.1, 0.1], 2: [0.05], 3: [0.14, 0.03]}[kind]
    [p] = [p for p in moveit.parse_scene(scene) if p.object_id == "Can1"]
    assert p.type == kind


@pytest.mark.parametrize("op", [None, 0, "add", "ADD", "\x00"])
def test_add_operations_in_every_spelling(op):
    scene = _scene()
    _object(scene, "wall")["operation"] = op
    assert len(moveit.parse_scene(scene)) == 4


def test_pose_mappings_may_leave_fields_out_and_lists_may_not():
    scene = _scene()
    _object(scene, "Can1")["primitive_poses"][0] = {"position": {"x": 0.75, "y": 0.3}}  # z = 0, w = 1
    [p] = [p for p in moveit.parse_scene(scene) if p.object_id == "Can1"]
    np.testing.assert_allclose(p.pose, np.array([[1, 0, 0, 0.75], [0, 1, 0, 0.3], [0, 0, 1, 0], [0, 0, 0, 1.0]]))
    _object(scene, "Can1")["primitive_poses"][0] = {"position": [0.75, 0.3]}
    with pytest.raises(ValueError, match=r"'Can1' primitive 0 pose\.position: expected 3 values"):
        moveit.parse_scene(scene)


# -- refusals: one line, the file, the object, the reason --------------------------------------


def _mesh(scene):
    _object(scene, "Can1")["meshes"] = [{"resource": "package://motion_bench_maker/meshes/can.stl", "dimensions": [1, 1, 1]}]
    _object(scene, "Can1")["mesh_poses"] = [{"position": [0, 0, 0], "orientation": [0, 0, 0, 1]}]


def _plane(scene):
    _object(scene, "table")["planes"] = [{"coef": [0, 0, 1, 0]}]
    _object(scene, "table")["plane_poses"] = [{"position": [0, 0, 0], "orientation": [0, 0, 0, 1]}]


def _set(oid, key, value):
    def edit(scene):
        _object(scene, oid)["primitives"][0][key] = value
    return edit


def _remove(scene):
    _object(scene, "wall")["operation"] = "remove"


def _frame(scene):
    _object(scene, "wall")["header"]["frame_id"] = "shelf"


def _offset_base(scene):
    scene["fixed_frame_transforms"][1]["transform"]["translation"] = [0, 0, 1.02]


def _bad_position(scene):
    _object(scene, "Can1")["primitive_poses"][0]["position"] = [0.75, "a lot", 0.07]


def _zero_quaternion(scene):
    _object(scene, "Can1")["primitive_poses"][0]["orientation"] = [0, 0, 0, 0]


REFUSALS = [
    (_mesh, "'Can1': meshes are not supported"),
    (_plane, "'table': planes are not supported"),
    (_set("Can1", "type", "cone"), "'Can1' primitive 0: cones are not supported"),
    (_set("Can1", "type", 4), "'Can1' primitive 0: cones are not supported"),
    (_set("Can1", "type", "torus"), "'Can1' primitive 0: unknown primitive type 'torus'"),
    (_set("Can1", "type", True), "'Can1' primitive 0: unknown primitive type True"),
    (_set("Can1", "dimensions", [0.14]), "'Can1' primitive 0: a cylinder needs 2 positive dimensions"),
    (_set("table", "dimensions", [0.7, -1.4, 0.04]), "'table' primitive 0: a box needs 3 positive dimensions"),
    (_remove, "'wall': only ADD .* got 'remove'"),
    (_frame, "'wall': unknown frame 'shelf'"),
    (_offset_base, r"fixed_frame_transforms\[1\]: panda_link0 is not at world's origin"),
    (_bad_position, r"'Can1' primitive 0 pose\.position\[1\]: expected a number, got 'a lot'"),
    (_zero_quaternion, r"'Can1' primitive 0 pose\.orientation: quaternion .* is not a rotation"),
]


@pytest.mark.parametrize("edit, reason", REFUSALS, ids=[r.split(":")[-1].strip()[:30] for _, r in REFUSALS])
def test_what_cannot_be_imported_is_refused_in_one_line(tmp_path, edit, reason):
    scene = _scene()
    edit(scene)
    msg = _refusal(_write(tmp_path, "scene0001.yaml", scene))
    assert msg.count(": ") >= 2  # file: object: reason
    assert re.search(reason, msg), msg


@pytest.mark.parametrize("text, reason", [
    ("world:\n  collision_objects:\n    - id: [unclosed\n", r"not YAML: .* at line \d+, column \d+"),
    ("", "empty file"),
    ("- just\n- a list\n", "a PlanningScene must be a mapping"),
    ("world: 3\n", "world: expected a mapping, got 3"),
    ("world:\n  collision_objects: {id: a}\n", "world.collision_objects: expected a list"),
    ("!!python/object:os.system {}\n", "not YAML"),
])
def test_malformed_scene_files_are_refused_in_one_line(tmp_path, text, reason):
    msg = _refusal(_write(tmp_path, "scene0001.yaml", text))
    assert re.search(reason, msg), msg


def test_a_binary_file_is_refused_in_one_line(tmp_path):
    p = tmp_path / "scene0001.yaml"
    p.write_bytes(b"\xff\xfe\x00\x81garbage")
    assert "cannot be read" in _refusal(p) or "not YAML" in _refusal(p)


@pytest.mark.parametrize("edit, reason", [
    (lambda r: r.update(group_name="fr3_arm"), "group_name 'fr3_arm' is not 'panda_arm'"),
    (lambda r: r["goal_constraints"][0]["joint_constraints"].pop(), "missing panda_joint7"),
    (lambda r: r["start_state"]["joint_state"]["position"].pop(), "9 names but 8 positions"),
    (lambda r: r["start_state"]["joint_state"]["position"].__setitem__(4, "x"), "panda_joint3: expected a number, got 'x'"),
    (lambda r: r.update(goal_constraints=[{"position_constraints": [{"link_name": "panda_hand"}]}]), "pose goals are not supported"),
    (lambda r: r["goal_constraints"][0]["joint_constraints"][0].update(joint_name=["panda_joint1"]), "expected a joint name"),
])
def test_bad_requests_are_refused_in_one_line(tmp_path, edit, reason):
    req = _request()
    edit(req)
    msg = _refusal(_write(tmp_path, "request0001.yaml", req), moveit.load_request)
    assert reason in msg, msg


WRONG = [None, "x", -1.5, True, [], [1], {}, {"x": 1}]


def _paths(node, at=()):
    yield at
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, at + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _paths(v, at + (i,))


def _replaced(doc, at, value):
    doc = copy.deepcopy(doc)
    if not at:
        return value
    node = doc
    for k in at[:-1]:
        node = node[k]
    node[at[-1]] = value
    return doc


@pytest.mark.parametrize("doc, parse", [(_scene(), moveit.parse_scene), (_request(), moveit.parse_request)], ids=["scene", "request"])
def test_any_node_replaced_by_a_wrong_value_imports_or_is_refused_in_one_line(doc, parse):
    """Every node of the fixtures, replaced by each of several wrong values: the importer either
    takes it (a default, a number in a string...) or refuses it with a one-line ValueError."""
    refused = 0
    for at in _paths(doc):
        for value in WRONG:
            try:
                parse(_replaced(doc, at, value))
            except ValueError as exc:
                assert "\n" not in str(exc) and len(str(exc)) < 300, (at, value, str(exc))
                refused += 1
    assert refused > 100


# -- the bench: refused pairs are skipped, one counted line each ------------------------------


def test_bench_skips_refused_pairs_with_one_line_each(tmp_path):
    good, bad = tmp_path / "box", tmp_path / "broken"
    good.mkdir()
    shutil.copy(SCENE, good / "scene0001.yaml")
    shutil.copy(REQUEST, good / "request0001.yaml")
    bad.mkdir()
    mesh = _scene()
    _mesh(mesh)
    _write(bad, "scene0001.yaml", mesh)
    _write(bad, "scene0002.yaml", "world:\n  collision_objects:\n  - id: [oops\n")
    _write(bad, "scene0003.yaml", _scene())
    for i in (1, 2):
        shutil.copy(REQUEST, bad / f"request000{i}.yaml")
    req = _request()
    req["group_name"] = "fr3_arm"
    _write(bad, "request0003.yaml", req)
    lines, seen = [], []
    out = run_mbm(tmp_path, time_limit_s=1.0, progress=lambda d, t: seen.append((d, t)), report=lines.append)
    assert lines == [
        f"skipped {bad / 'scene0001.yaml'}: collision object 'Can1': meshes are not supported (boxes, spheres and cylinders only)",
        lines[1], f"skipped {bad / 'request0003.yaml'}: group_name 'fr3_arm' is not 'panda_arm'",
        "skipped 3 of 4 problem pairs (refused files, one line each above)"]
    assert lines[1].startswith(f"skipped {bad / 'scene0002.yaml'}: not YAML: ")
    assert out["refused"] == lines[:3]
    assert out["sets"]["broken"] == {**out["sets"]["broken"], "problems": 0, "refused": 3, "solved": 0, "success_rate": None}
    assert out["sets"]["box"]["problems"] == 1 and out["sets"]["box"]["refused"] == 0
    assert out["overall"]["problems"] == 1 and out["overall"]["refused"] == 3
    assert out["overall"]["success_rate"] == out["sets"]["box"]["success_rate"]
    assert seen[-1] == (4, 4)


def test_bench_reports_to_stderr_by_default(tmp_path, capsys):
    _write(tmp_path, "scene0001.yaml", "[1, 2")
    shutil.copy(REQUEST, tmp_path / "request0001.yaml")
    out = run_mbm(tmp_path)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and err[0].startswith(f"skipped {tmp_path / 'scene0001.yaml'}: not YAML") and err[1].startswith("skipped 1 of 1")
    assert out["overall"] == {**out["overall"], "problems": 0, "refused": 1, "success_rate": None}
