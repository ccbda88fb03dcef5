"""The project as pip installs it: a wheel in a fresh environment, beside registry packages
that take the folders' names.

``shared`` and ``services`` are taken on the package registry by unrelated projects. The
project installs under its own ``handover`` namespace (setup.py), so such packages cannot
shadow it. The fresh environment borrows the dependencies of the test's own environment
through a ``.pth`` line (nothing is downloaded), but not its editable install of the checkout.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("pyproject.toml", "setup.py", "README.md", "handover", "shared", "services", "world", "models", "data")
"""What a wheel is built from."""
SQUATTERS = ("shared", "services", "world")
"""Top-level names a registry package could hold; each fake one fails loudly when imported."""


def _run(*args, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([str(a) for a in args], capture_output=True, text=True, timeout=300, **kw)


def _squatter_wheel(tmp: Path) -> Path:
    """A wheel named ``shared`` whose top-level packages ``shared``, ``services`` and ``world``
    raise on import, as a registry package of that name would break an import of ours."""
    src = tmp / "squatter"
    for name in SQUATTERS:
        (src / name).mkdir(parents=True)
        (src / name / "__init__.py").write_text(f"raise ImportError('the registry package {name!r} was imported')\n")
    (src / "pyproject.toml").write_text(textwrap.dedent("""
        [build-system]
        requires = ["setuptools>=77"]
        build-backend = "setuptools.build_meta"
        [project]
        name = "shared"
        version = "9.9.9"
        [tool.setuptools]
        packages = ["shared", "services", "world"]
    """))
    out = tmp / "wheels"
    r = _run(sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", out, src)
    assert r.returncode == 0, r.stderr
    return next(out.glob("shared-*.whl"))


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """A fresh venv holding the project's wheel and the squatter; returns its ``bin`` folder."""
    tmp = tmp_path_factory.mktemp("install")
    wheels = tmp / "wheels"
    # a copy of what the wheel is built from, so the build's own files stay out of the checkout
    src = tmp / "src"
    src.mkdir()
    for name in SOURCES:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy2(ROOT / name, src / name)
    r = _run(sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", wheels, src)
    assert r.returncode == 0, r.stderr
    ours = next(wheels.glob("handover-*.whl"))
    squatter = _squatter_wheel(tmp)
    venv = tmp / "venv"
    assert _run(sys.executable, "-m", "venv", "--without-pip", venv).returncode == 0
    py = venv / "bin" / "python"
    site = Path(_run(py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])").stdout.strip())
    # this environment's import folders (site-packages and the ones its .pth files add, as the
    # cmeel packages of pinocchio and coal do), but not its editable finder for the checkout
    borrowed = [p for p in sys.path if p.startswith(sys.prefix) and Path(p).is_dir()]
    (site / "borrowed_dependencies.pth").write_text("\n".join(borrowed) + "\n")
    r = _run(sys.executable, "-m", "pip", "--python", py, "install", "-q", "--no-deps", "--no-index", ours, squatter)
    assert r.returncode == 0, r.stderr
    return venv / "bin"


def test_the_wheel_holds_the_namespace_and_not_the_bare_folder_names(installed):
    py = installed / "python"
    r = _run(py, "-c", "import handover.shared.messages, handover.services.tasker.core, handover.world.hand, handover.cli;"
                       "print(handover.shared.messages.__file__)", cwd="/")
    assert r.returncode == 0, r.stderr
    assert "site-packages/handover/shared/messages.py" in r.stdout and str(ROOT) not in r.stdout


def test_handover_help_runs_beside_a_registry_package_called_shared(installed, tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    r = _run(installed / "handover", "--help", cwd=tmp_path, env=env)
    assert r.returncode == 0, r.stderr
    assert "Usage" in r.stdout and "bench" in r.stdout
    # the squatter is really there, and would have broken an import by the bare name
    r = _run(installed / "python", "-c", "import shared", cwd=tmp_path, env=env)
    assert r.returncode != 0 and "the registry package 'shared' was imported" in r.stderr


def test_the_installed_demo_runs_from_another_folder_on_the_packaged_model_and_recording(installed, tmp_path):
    from tests.conftest import free_port_block

    from handover.shared.topics import SERVICES

    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH" and not k.startswith("HANDOVER_")}
    env |= {"HANDOVER_CACHE_DIR": str(tmp_path / "cache"), "HANDOVER_PANEL__PORT": str(free_port_block(1)),
            "HANDOVER_REPLAY__START_DELAY_S": "1.0"}
    r = _run(installed / "handover", "demo", "--no-telemetry", "--settle", "3", "--cell", "installed",
             "--base-port", free_port_block(len(SERVICES)), cwd=tmp_path, env=env)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    site = Path(_run(installed / "python", "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])").stdout.strip())
    assert f"replaying {site / 'handover' / 'data' / 'hold-pinch-side.mcap'}" in r.stdout, r.stdout[:500]
    assert "alive: " + ", ".join(sorted(SERVICES)) in r.stdout, r.stdout[-2000:]
    assert "feed finished" in r.stdout and "right hand: pinch-side" in r.stdout, r.stdout[-2000:]
    assert "trials (Table I columns, this run)" in r.stdout
