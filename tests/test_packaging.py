"""Every package in the tree ships in a (non-editable) install.

Editable installs map whole directories, so a subpackage missing from the
pyproject's package list only shows up for users of `pip install .`."""
import tomllib
from pathlib import Path

from setuptools import find_packages

ROOT = Path(__file__).resolve().parents[1]


def test_every_package_is_in_the_distribution():
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    include = config["tool"]["setuptools"]["packages"]["find"]["include"]
    shipped = set(find_packages(str(ROOT), include=include))
    in_tree = set()
    for init in ROOT.glob("**/__init__.py"):
        parts = init.parent.relative_to(ROOT).parts
        if parts and parts[0] not in ("tests", "build") and not any(p.startswith(".") for p in parts):
            in_tree.add(".".join(parts))
    assert "robot_emu.commands" in in_tree
    assert in_tree <= shipped, f"not shipped: {sorted(in_tree - shipped)}"
