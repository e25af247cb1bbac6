"""The house plan: which package may import which, and no import circle between modules.

Package boundaries are process boundaries, as ARGoS splits controllers from loop functions: a
robot never sees the world's ground truth, the world never sees a robot's table. `swarm/` is the
library every process shares and imports none of them; `cli/` gathers every command and nothing
imports it. docs/ARCHITECTURE.md draws the same arrows.
"""

import ast
import graphlib
from pathlib import Path

import pytest

ROOT = Path(__file__).parent.parent
ALLOWED = {
    "swarm": set(),
    "world": {"swarm"},
    "robots": {"swarm"},
    "qserver": {"swarm"},
    "viz": {"swarm"},
    # The fork server runs robots; eval checks its table and up a --policy; `swarm up
    # --eval-every` evaluates the Q service's snapshots greedily in process after the run
    # (lab.checkpoints).
    "launch": {"swarm", "robots", "qserver", "lab"},
    # The cores, in process; the viewer's core draws the environment (lab/envs.py render).
    "lab": {"swarm", "world", "robots", "qserver", "viz"},
    "deploy": set(),  # data: scenarios, studies, fault schedules, zenoh configs
    "cli": {"swarm", "world", "robots", "qserver", "viz", "launch", "lab"},
}
"""Every arrow between the project's packages; any other import fails the test."""


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(path: Path) -> set[str]:
    """Every module `path` imports, wherever in the file (function-level imports count too)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module)
            found |= {f"{node.module}.{a.name}" for a in node.names}
    return found


def project_modules() -> dict[str, Path]:
    return {module_name(f): f for p in ALLOWED for f in sorted((ROOT / p).rglob("*.py"))}


def test_every_package_of_the_tree_is_in_the_plan():
    packages = {p.parent.name for p in ROOT.glob("*/__init__.py")} - {"tests"}
    assert packages == set(ALLOWED)


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_package_imports_only_what_the_plan_allows(package):
    modules = project_modules()
    bad = {}
    for name, path in modules.items():
        if name.split(".")[0] != package:
            continue
        other = {m.split(".")[0] for m in imports(path) if m in modules} - {package}
        if other - ALLOWED[package]:
            bad[name] = sorted(other - ALLOWED[package])
    assert bad == {}


def test_no_import_circle_between_modules():
    modules = project_modules()
    graph = {
        name: {m for m in imports(path) if m in modules} - {name} for name, path in modules.items()
    }
    # A module imports its package's __init__ too; that is not an arrow back.
    for name, deps in graph.items():
        deps -= {name.rsplit(".", 1)[0]} if "." in name else set()
    graphlib.TopologicalSorter(graph).prepare()  # raises CycleError, naming the circle
