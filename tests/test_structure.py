"""The package's import structure: no import cycles (at the top of files or inside functions), and none of the project's modules imported
inside functions in the modules listed here (issue 12: the dependency graph is visible at the top of each file)."""

from __future__ import annotations

import ast
from pathlib import Path

import kinofleet

ROOT = Path(kinofleet.__file__).parent
# modules whose project imports are all at the top (extend as the other modules are moved over)
TOP_LEVEL_ONLY = sorted(str(p.relative_to(ROOT)) for p in ROOT.rglob("*.py"))  # every module of the package


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _project_imports(node: ast.AST) -> list[str]:
    """Names of the kinofleet modules an import statement imports (``from kinofleet import x`` -> kinofleet.x if a module)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names if a.name.startswith("kinofleet")]
    if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("kinofleet"):
        out = [node.module]
        for a in node.names:
            sub = f"{node.module}.{a.name}"
            if (ROOT.parent / sub.replace(".", "/")).with_suffix(".py").is_file() or (
                ROOT.parent / sub.replace(".", "/") / "__init__.py"
            ).is_file():
                out.append(sub)
        return out
    return []


def _graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for path in ROOT.rglob("*.py"):
        tree = ast.parse(path.read_text())
        deps: set[str] = set()
        for node in ast.walk(tree):  # at the top and inside functions: a cycle either way
            deps.update(_project_imports(node))
        name = _module_name(path)
        graph[name] = {d for d in deps if d not in ("kinofleet", name)}
    return graph


def test_no_import_cycles():
    graph = _graph()
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for d in sorted(graph.get(m, ())):
            if state.get(d) == 1:
                raise AssertionError("import cycle: " + " -> ".join([*stack[stack.index(d) :], d]))
            if d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)


def test_cycle_detection_sees_a_known_edge():
    """The graph is built from real imports (a guard against a test that cannot fail)."""
    graph = _graph()
    assert "kinofleet.experiments.report" in graph["kinofleet.experiments.reproduce"]
    assert "kinofleet.methods" in graph["kinofleet.experiments.cells"]
    assert "kinofleet.experiments.reproduce" not in graph["kinofleet.experiments.report"]


def test_project_modules_imported_at_the_top():
    inside = []
    for rel in TOP_LEVEL_ONLY:
        tree = ast.parse((ROOT / rel).read_text())
        for fn in ast.walk(tree):
            if isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef):
                for node in ast.walk(fn):
                    if _project_imports(node):
                        inside.append(f"{rel}:{node.lineno}")
    assert not inside, f"project modules imported inside functions: {inside}"
