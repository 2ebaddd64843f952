"""The roles stay apart in the tree: every import statement of every module (also
the ones inside functions) is read, and the plant never imports a controller,
controllers never import the plant, and only robot_emu wires them together."""
import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROJECT = ("c_kernels", "joint_dsp", "plant", "robot_bus", "robot_controller", "robot_model",
           "robot_emu", "robot_errors")
ROOT_ERROR = "robot_errors"       # the exception root: every package may import it
# package -> the project packages it must never import
FORBIDDEN = {
    "plant": {"joint_dsp", "robot_controller", "c_kernels", "robot_emu"},
    "joint_dsp": {"plant", "robot_controller", "robot_emu"},
    "robot_controller": {"plant", "robot_emu"},
    "robot_bus": set(PROJECT) - {"robot_bus", ROOT_ERROR},
    "robot_model": set(PROJECT) - {"robot_model", ROOT_ERROR},
    "c_kernels": set(PROJECT) - {"c_kernels"},
    ROOT_ERROR: set(PROJECT) - {ROOT_ERROR},
}


def project_imports(package: str) -> dict[str, set[str]]:
    """module path -> the project packages its import statements name."""
    out = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        names = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names |= {alias.name.split(".")[0] for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module.split(".")[0])
        out[str(path.relative_to(ROOT))] = names & set(PROJECT)
    return out


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_a_package_imports_none_of_the_roles_it_must_not_know(package):
    imports = project_imports(package)
    assert imports, f"no modules found in {package}"
    bad = {module: sorted(names & FORBIDDEN[package])
           for module, names in imports.items() if names & FORBIDDEN[package]}
    assert bad == {}


def test_the_check_sees_an_import_inside_a_function(tmp_path, monkeypatch):
    pkg = tmp_path / "plant"
    pkg.mkdir()
    (pkg / "x.py").write_text("def f():\n    from joint_dsp import kernel\n")
    monkeypatch.setattr(__import__(__name__), "ROOT", tmp_path)
    assert project_imports("plant") == {"plant/x.py": {"joint_dsp"}}


def test_the_readmes_import_column_is_what_the_code_imports():
    import re
    rows = re.findall(r"^\| `(\w+)/` \| .*? \| (.*?) \|$", (ROOT / "README.md").read_text(), re.M)
    assert {name for name, _ in rows} == set(PROJECT)
    for name, cell in rows:
        actual = set().union(*project_imports(name).values()) - {name, ROOT_ERROR}
        claimed = {n.split(".")[0] for n in re.findall(r"`([\w.]+)`", cell)} & set(PROJECT)
        assert claimed == actual, f"README says {name} imports {sorted(claimed)}"


def test_every_public_exception_of_the_project_is_a_robot_emu_error():
    import importlib
    import inspect
    import pkgutil

    from robot_errors import RobotEmuError
    outside = []
    for package in PROJECT:
        module = importlib.import_module(package)
        names = [package] + [m.name for m in pkgutil.walk_packages(
            getattr(module, "__path__", []), package + ".")
            if not m.name.endswith("__main__") and ".build_" not in m.name]
        for name in names:
            for attr, obj in vars(importlib.import_module(name)).items():
                if (inspect.isclass(obj) and issubclass(obj, BaseException)
                        and obj.__module__ == name and not attr.startswith("_")
                        and not issubclass(obj, RobotEmuError)):
                    outside.append(f"{name}.{attr}")
    assert outside == [], "the CLI catches RobotEmuError: these escape it"
