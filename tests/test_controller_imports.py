"""The controller is a device under test: it must not reach into the simulated world.

Every module in controller/ may import the standard library, third-party
packages, protocol/ and controller/ itself, never emulators/ or tools/
(DESIGN.md, "Layers"). Checked on the source with `ast`, so a lazy import
inside a function counts too.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

CONTROLLER = Path(__file__).resolve().parents[1] / "controller"
FORBIDDEN = ("emulators", "tools", "tests")


def imported_modules(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:                    # relative: resolve against the package
                base = "controller" if node.level == 1 else ""
                name = ".".join(p for p in (base, node.module or "") if p)
            else:
                name = node.module or ""
            found.append((node.lineno, name))
            # `from . import x` / `from controller import x` names submodules too
            found += [(node.lineno, f"{name}.{alias.name}") for alias in node.names]
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) in (
                "import_module", "__import__") and node.args and isinstance(node.args[0], ast.Constant):
            found.append((node.lineno, str(node.args[0].value)))
    return found


def forbidden(name: str) -> bool:
    return name.split(".")[0] in FORBIDDEN


MODULES = sorted(CONTROLLER.glob("*.py"))


def test_there_are_controller_modules():
    names = {p.name for p in MODULES}
    assert {"supervisor.py", "loop.py", "algorithms.py"} <= names


@pytest.mark.parametrize("path", MODULES, ids=lambda p: p.name)
def test_controller_module_imports_neither_emulators_nor_tools(path):
    bad = [f"line {line}: {name}" for line, name in imported_modules(path) if forbidden(name)]
    assert not bad, f"{path.name} imports {', '.join(bad)}"


@pytest.mark.parametrize("source", [
    "import emulators.rig", "from emulators import pump_model", "from tools.cli import main",
    "def f():\n    import tools.metrics", "importlib.import_module('emulators.rig')",
    "from tests import x",
])
def test_the_check_catches_every_form(tmp_path, source):
    path = tmp_path / "m.py"
    path.write_text(source + "\n")
    assert any(forbidden(name) for _, name in imported_modules(path))


def test_the_check_allows_protocol_and_controller(tmp_path):
    path = tmp_path / "m.py"
    path.write_text("import math\nfrom protocol import asena\nfrom controller.supervisor import Supervisor\n"
                    "from . import algorithms\n")
    assert not any(forbidden(name) for _, name in imported_modules(path))
