"""An import of an mmctl module inside a function hides the import graph: it is allowed only
where the imported module loads a heavy dependency that must stay lazy (so that ``mmctl
--help``, ``validate`` and ``import mmctl`` stay light; tests/test_startup.py measures that).

The check is static: a module is heavy when its top-level imports (not those under ``if
TYPE_CHECKING:``) reach scipy, matplotlib, h5py, numba, piqp, clarabel or dask, directly or
through another mmctl module. Every function-local ``from mmctl... import`` must name a heavy
module, or a package whose ``__getattr__`` defers its names (``mmctl`` itself). The command
line (``mmctl.cli``) and the package's facade (``mmctl/__init__.py``) are exempt: ``mmctl
--help`` and ``import mmctl`` import only typer (numpy, pydantic and yaml come with the first
command that needs them; importing the API and the study modules at the top of the CLI made
``python -c "import mmctl.cli"`` about 2x slower, measured on this project's 2-core machine).
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2] / "mmctl"
HEAVY = {"scipy", "matplotlib", "h5py", "numba", "llvmlite", "piqp", "clarabel", "dask",
         "distributed"}
LAZY_PACKAGES = {"mmctl"}  # its names are resolved on first use (mmctl/__init__.py __getattr__)
LAZY_SOURCES = ("mmctl.cli", "mmctl", "mmctl._entry")  # start-up: the CLI, `import mmctl`, the entry


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or \
        (isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING")


def _top_level_imports(tree: ast.Module, module: str) -> set[str]:
    """The modules a module's top level imports (also inside try/if at the top level, not
    under ``if TYPE_CHECKING:``), resolved to dotted names."""
    out: set[str] = set()

    def visit(body: list[ast.stmt]) -> None:
        for node in body:
            if isinstance(node, ast.Import):
                out.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module:
                base = node.module
                if node.level:
                    pkg = module.rsplit(".", node.level)[0]
                    base = f"{pkg}.{node.module}"
                out.add(base)
                out.update(f"{base}.{a.name}" for a in node.names)
            elif isinstance(node, ast.If) and not _is_type_checking(node):
                visit(node.body)
                visit(node.orelse)
            elif isinstance(node, ast.Try):
                visit(node.body)
                for h in node.handlers:
                    visit(h.body)
    visit(tree.body)
    return out


def _graph() -> tuple[dict[str, set[str]], dict[str, ast.Module]]:
    trees = {_module_name(p): ast.parse(p.read_text(encoding="utf-8"))
             for p in ROOT.rglob("*.py")}
    return {m: _top_level_imports(t, m) for m, t in trees.items()}, trees


def heavy_modules() -> set[str]:
    graph, _ = _graph()
    known = set(graph)
    heavy: set[str] = set()
    changed = True
    while changed:
        changed = False
        for mod, deps in graph.items():
            if mod in heavy:
                continue
            parents = {".".join(mod.split(".")[:i]) for i in range(1, mod.count(".") + 1)}
            reach = {d for d in deps if d in known} | (parents & known - {mod})
            if any(d.split(".")[0] in HEAVY for d in deps) or reach & heavy:
                heavy.add(mod)
                changed = True
    return heavy


def function_local_imports() -> list[tuple[str, int, str]]:
    _, trees = _graph()
    out = []
    for mod, tree in trees.items():
        for fn in ast.walk(tree):
            if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            for node in ast.walk(fn):
                if isinstance(node, ast.ImportFrom) and node.module and \
                        node.module.split(".")[0] == "mmctl":
                    out.append((mod, node.lineno, node.module))
                elif isinstance(node, ast.Import):
                    out += [(mod, node.lineno, a.name) for a in node.names
                            if a.name.split(".")[0] == "mmctl"]
    return out


def test_function_local_imports_are_only_of_heavy_modules():
    heavy = heavy_modules()
    bad = [f"{mod}:{line} imports {target} inside a function, but {target} is light: "
           "import it at the top of the module"
           for mod, line, target in function_local_imports()
           if target not in heavy and target not in LAZY_PACKAGES
           and not (mod in ("mmctl", "mmctl._entry") or mod.startswith("mmctl.cli"))]
    assert bad == [], "\n".join(bad)


def test_the_check_sees_heavy_and_light_modules():
    """The classification itself: the trace writer (h5py) and the design (scipy, piqp) are
    heavy, the configuration and the status are light."""
    heavy = heavy_modules()
    assert {"mmctl.trace.writer", "mmctl.core.riccati", "mmctl.build"} <= heavy
    assert not {"mmctl.config.schema", "mmctl.status", "mmctl.errors", "mmctl._io"} & heavy
