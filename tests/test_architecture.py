"""SPEC §1 dependency rules, checked on the source: protocol is the floor; firmware_py and
virtual_board import protocol and never each other; nothing imports host."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("protocol", "firmware_py", "virtual_board", "host")
ALLOWED = {
    "protocol": set(),
    "firmware_py": {"protocol"},
    "virtual_board": {"protocol"},
    "host": {"protocol", "firmware_py", "virtual_board"},
}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module.split(".")[0])
    return found & set(PACKAGES)


@pytest.mark.parametrize("package", PACKAGES)
def test_dependency_rules(package: str) -> None:
    files = sorted((ROOT / package).rglob("*.py"))
    assert files
    for path in files:
        bad = _imports(path) - ALLOWED[package] - {package}
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


def test_nothing_outside_host_imports_host() -> None:
    for package in ("protocol", "firmware_py", "virtual_board"):
        for path in (ROOT / package).rglob("*.py"):
            assert "host" not in _imports(path), path
