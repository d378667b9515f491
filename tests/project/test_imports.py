"""The layering holds: the import contracts of pyproject.toml ([tool.importlinter]) are kept
(the core imports nothing else of mmctl but the errors; traces and figures do not import the
configuration layer; the CLI is imported by nothing), and no module of the core imports
another in a cycle."""


from __future__ import annotations

import ast
import subprocess
import sys

from conftest import ROOT


def _core_imports() -> dict[str, set[str]]:
    """Module -> the mmctl.core modules it imports anywhere (function bodies included: a lazy
    import is still a dependency), except under ``if TYPE_CHECKING:``."""
    graph = {}
    for path in (ROOT / "mmctl" / "core").glob("*.py"):
        tree = ast.parse(path.read_text())
        skip = {id(n) for node in ast.walk(tree) if isinstance(node, ast.If)
                and getattr(node.test, "id", None) == "TYPE_CHECKING"
                for n in ast.walk(node)}
        deps = set()
        for node in ast.walk(tree):
            if id(node) in skip or not isinstance(node, ast.ImportFrom) or not node.module:
                continue
            if node.module.startswith("mmctl.core."):
                deps.add(node.module.split(".")[2])
            elif node.module == "mmctl.core":
                deps |= {a.name for a in node.names}
        graph[path.stem] = deps - {path.stem}
    return graph


def test_import_contracts_are_kept():
    code = "import sys; from importlinter.cli import lint_imports; sys.exit(lint_imports())"
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "0 broken" in res.stdout


def test_no_import_cycle_in_the_core():
    graph = _core_imports()
    state: dict[str, int] = {}

    def visit(m: str, stack: list[str]) -> None:
        state[m] = 1
        for d in graph.get(m, ()):
            assert state.get(d) != 1, f"import cycle: {' -> '.join([*stack, m, d])}"
            if d not in state:
                visit(d, [*stack, m])
        state[m] = 2

    for m in graph:
        if m not in state:
            visit(m, [])
