"""The tests use the project's public names only: a private name (``_x``) is free to change, so
a test that imports one pins an implementation detail, or tests what no caller can reach."""

from __future__ import annotations

import ast
from pathlib import Path

TESTS = Path(__file__).resolve().parent
PROJECT = ("service", "model_export", "bench", "mmrnet_client")


def private_uses(tree: ast.Module) -> list[str]:
    """``from <project module> import _x`` and ``<project module>._x``, with their lines."""
    modules: set[str] = set()  # local names bound to project modules
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            modules |= {a.asname or a.name for a in node.names if a.name.startswith(PROJECT)}
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith(PROJECT):
            for a in node.names:
                if a.name.startswith("_"):
                    found.append(f"{node.lineno}: from {node.module} import {a.name}")
                else:
                    modules.add(a.asname or a.name)  # may be a module (``import ... as x``)
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Attribute)
            and node.attr.startswith("_")
            and not node.attr.startswith("__")
            and ast.unparse(node.value) in modules
        ):
            found.append(f"{node.lineno}: {ast.unparse(node)}")
    return found


def test_no_test_uses_a_private_name_of_the_project() -> None:
    used = {
        str(path.relative_to(TESTS)): uses
        for path in sorted(TESTS.rglob("*.py"))
        if (uses := private_uses(ast.parse(path.read_text())))
    }
    assert used == {}


def test_the_check_finds_both_forms() -> None:
    code = "import service.dataplane.decode as d\nfrom service.x import _y\nd._f(1)\n"
    assert private_uses(ast.parse(code)) == ["2: from service.x import _y", "3: d._f"]
