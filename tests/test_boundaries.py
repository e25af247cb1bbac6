"""Package boundaries are process boundaries: a robot never sees the world's ground truth."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).parent.parent
# swarm/cli.py is the one exception: it starts whichever process the user asked for.
FORBIDDEN = {
    "robots": {"world", "qserver"},
    "world": {"robots", "qserver"},
    "qserver": {"robots", "world"},
    "swarm": {"robots", "world", "qserver", "viz"},
    "viz": {"robots", "world", "qserver", "deploy"},
}


def imported_packages(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module.split(".")[0])
    return found


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_package_imports_stay_inside_its_process(package):
    files = [f for f in sorted((ROOT / package).rglob("*.py")) if f != ROOT / "swarm" / "cli.py"]
    assert files
    bad = {str(f.relative_to(ROOT)): imported_packages(f) & FORBIDDEN[package] for f in files}
    assert {f: p for f, p in bad.items() if p} == {}
