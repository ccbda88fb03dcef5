"""Maps the repository's top-level folders into the one ``handover`` import namespace.

pyproject.toml holds everything else; only the package mapping needs code. A folder that is
absent is left out, so the service image, which copies no ``world/``, installs without it.
"""

from pathlib import Path

from setuptools import find_packages, setup

ROOTS = {"handover": "handover", "handover.shared": "shared", "handover.services": "services", "handover.world": "world"}
"""Import name -> folder. The folders keep the names the project's brief gives them."""
DATA = {"handover.models": "models", "handover.data": "data"}
"""Folders of data, not code, that travel as package data (pyproject.toml says which files):
the shipped model and its card, the bundled recording. Installed, they sit at
``handover/models`` and ``handover/data``, two levels above the modules that find them
(``services/classifier/model.py``, ``shared/feed/contract.py``), as in the clone."""

here = Path(__file__).parent
package_dir: dict[str, str] = {}
packages: list[str] = []
for name, folder in ROOTS.items():
    if not (here / folder / "__init__.py").is_file():
        continue
    package_dir[name] = folder
    packages += [name, *(f"{name}.{sub}" for sub in find_packages(str(here / folder)))]

for name, folder in DATA.items():
    if (here / folder).is_dir():
        package_dir[name] = folder
        packages.append(name)

setup(package_dir=package_dir, packages=packages)
