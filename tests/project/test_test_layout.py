"""The tests' own layout (docs/architecture.md, "Tests"): tests/<package>/test_<module or
feature>.py, the shared fixtures and helpers in tests/conftest.py, no test module importing
another (at the top or inside a function), file names unique across the tree."""

from __future__ import annotations

import ast
from collections import Counter

from conftest import ROOT

TESTS = ROOT / "tests"


def _test_modules():
    return sorted(TESTS.rglob("test_*.py"))


def test_no_test_module_imports_another():
    found = []
    for path in _test_modules():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            found += [f"{path.relative_to(ROOT)}:{node.lineno} imports {n}"
                      for n in names if n.split(".")[-1].startswith("test_") or n.startswith("tests")]
    assert not found, "move what is shared into tests/conftest.py:\n" + "\n".join(found)


def test_test_files_have_unique_names_and_conftest_is_the_only_shared_module():
    counts = Counter(p.name for p in _test_modules())
    assert [n for n, c in counts.items() if c > 1] == []
    helpers = [p.relative_to(TESTS).as_posix() for p in TESTS.rglob("*.py")
               if not p.name.startswith("test_")]
    assert helpers == ["conftest.py"], helpers
