"""The layout's rules, read from the code's own imports (docs/architecture.md, "Layout").

Every ``import`` and ``from ... import`` in the project's source counts, the lazy ones inside
functions included, so a rule cannot be dodged by importing late.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = {"shared": "handover.shared", "services": "handover.services", "world": "handover.world", "handover": "handover",
           "tests": "tests"}
"""Source folder -> the import name it installs as (setup.py's mapping)."""
SERVICES = ("camera_replay", "classifier", "planner", "tasker", "robot_sim", "franka", "panel", "ros_bridge")
"""Every package under services/: the six of the system, and franka, which stands in for robot_sim."""
LAYERS = ("handover.shared", "handover.services", "handover.world")


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT)
    parts = [FOLDERS[rel.parts[0]], *rel.parts[1:]]
    parts[-1] = parts[-1].removesuffix(".py")
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path, text: str | None = None) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in ``path`` (or in ``text`` as though it
    stood there), relative ones resolved."""
    tree = ast.parse(path.read_text() if text is None else text, filename=str(path))
    package = _module_name(path) if path.name == "__init__.py" else _module_name(path).rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            out.append((node.lineno, name))
            # ``from handover.services import tasker`` names a package through its parent
            out += [(node.lineno, f"{name}.{a.name}") for a in node.names if name in LAYERS or name == "handover"]
    return out


def _project_import(name: str) -> str | None:
    """What part of the project ``name`` belongs to: a layer, a service, or the composition."""
    if name in ("shared", "services", "world") or name.startswith(("shared.", "services.", "world.")):
        return "bare"  # the folders' own names are not importable once installed
    if name == "handover" or not name.startswith("handover."):
        return None
    for layer in LAYERS:
        if name == layer or name.startswith(layer + "."):
            if layer == "handover.services":
                rest = name.removeprefix("handover.services").lstrip(".")
                return f"service:{rest.split('.')[0]}" if rest else "services"
            return layer.removeprefix("handover.")
    return "composition"


def _sources(folder: str) -> list[Path]:
    return sorted((ROOT / folder).rglob("*.py"))


def _violations(paths, allowed) -> list[str]:
    bad = []
    for path in paths:
        for line, name in _imports(path):
            kind = _project_import(name)
            if kind is not None and not allowed(path, kind):
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {name} ({kind})")
    return bad


def test_a_service_imports_only_itself_and_the_shared_contract():
    def allowed(path: Path, kind: str) -> bool:
        own = path.relative_to(ROOT / "services").parts[0]
        if kind in ("shared", f"service:{own}"):
            return True
        # the classifier's offline training and evaluation learn from the simulated world
        training = path.is_relative_to(ROOT / "services" / "classifier" / "training")
        return kind == "world" and training

    paths = [p for p in _sources("services") if p.parent != ROOT / "services"]
    assert len(paths) > 40
    assert _violations(paths, allowed) == []


def test_the_shared_contract_imports_nothing_above_it():
    assert _violations(_sources("shared"), lambda _p, kind: kind == "shared") == []


def test_the_world_builds_on_the_contract_alone():
    assert _violations(_sources("world"), lambda _p, kind: kind in ("shared", "world")) == []


def test_nothing_imports_the_folders_by_their_bare_names():
    paths = [p for f in FOLDERS for p in _sources(f)]
    assert _violations(paths, lambda _p, kind: kind != "bare") == []


def test_services_holds_only_the_deployed_processes():
    packages = sorted(p.name for p in (ROOT / "services").iterdir() if (p / "__init__.py").is_file())
    modules = sorted(p.name for p in (ROOT / "services").glob("*.py") if p.name != "__init__.py")
    assert packages == sorted(SERVICES) and modules == []
    for name in SERVICES:
        assert (ROOT / "services" / name / "__main__.py").is_file(), f"python -m handover.services.{name} has no entry"


@pytest.mark.parametrize("source, expected", [
    ("from handover.services.planner.core import Planner", "service:planner"),
    ("from handover.services import tasker", "service:tasker"),
    ("from ..tasker import core", "service:tasker"),
    ("import handover.world.hand", "world"),
    ("from handover import launcher", "composition"),
    ("from shared.messages import Pose", "bare"),
])
def test_the_rule_reader_sees_each_kind_of_import(source, expected):
    """The checker itself: a lazy import counts, relative imports resolve, and ``from pkg import
    module`` names the module."""
    here = ROOT / "services" / "panel" / "app.py"
    kinds = {_project_import(name) for _line, name in _imports(here, f"def later():\n    {source}\n")}
    assert expected in kinds


def _layout_tree() -> list[str]:
    """The paths the layout tree in docs/architecture.md names, relative to the repository."""
    text = (ROOT / "docs" / "architecture.md").read_text()
    block = text.split("## Layout", 1)[1].split("```", 2)[1]
    paths, parent = [], ""
    for line in block.splitlines():
        if not line.strip() or line.startswith(" " * 10):  # blank, or a description running on
            continue
        indented = line.startswith("  ")
        names = line.strip().split("  ")[0].replace(",", " ").split()
        if not indented:
            parent = names[0] if names[0].endswith("/") else ""
        paths += [(parent if indented else "") + n for n in names]
    return paths


def test_the_layout_tree_in_the_architecture_page_matches_the_repository():
    named = _layout_tree()
    missing = [p for p in named if not (ROOT / p).exists()]
    assert missing == [], f"docs/architecture.md names paths that do not exist: {missing}"
    tracked_top = {p.name + "/" for p in ROOT.iterdir() if p.is_dir() and not p.name.startswith(".")
                   and p.name not in ("build", "runs", "out") and not p.name.endswith(".egg-info")}
    assert tracked_top <= set(named), f"top-level folders missing from the tree: {sorted(tracked_top - set(named))}"
    for name in SERVICES:
        assert f"services/{name}/" in named
    for module in sorted((ROOT / "shared").iterdir()):
        if module.name != "__init__.py" and (module.suffix == ".py" or (module / "__init__.py").is_file()):
            assert f"shared/{module.name}" + ("/" if module.is_dir() else "") in named, f"shared/{module.name} is not in the tree"
