"""Every folder with an ``__init__.py`` is a declared package, so a plain install ships it."""

from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_subpackage_is_declared_in_pyproject():
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    declared = set(cfg["packages"])
    folder_of = {pkg: Path(folder) for pkg, folder in cfg["package-dir"].items()}
    found = set()
    for pkg, folder in folder_of.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder)
            found.add(".".join([pkg, *rel.parts]))
    assert found - declared == set(), f"add these to [tool.setuptools] packages: {sorted(found - declared)}"
