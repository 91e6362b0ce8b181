"""The shape of the code: no class over 300 lines, no function body over 80 lines, no import
cycle between lineslam's modules (imports inside functions count; ``if TYPE_CHECKING`` blocks,
which never run, do not). Parsed with ast, nothing is imported."""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "lineslam"
MAX_CLASS_LINES = 300
MAX_FUNCTION_BODY_LINES = 80


def _modules() -> dict[str, Path]:
    out = {}
    for path in sorted(SRC.rglob("*.py")):
        parts = list(path.relative_to(SRC.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _runtime_nodes(tree: ast.AST) -> list[ast.AST]:
    """Every node except those inside ``if TYPE_CHECKING:`` blocks."""
    out: list[ast.AST] = []
    stack = [tree]
    while stack:
        node = stack.pop()
        out.append(node)
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _is_type_checking(child):
                stack.extend(child.orelse)
                continue
            stack.append(child)
    return out


def _imports(module: str, path: Path, known: set[str]) -> set[str]:
    """lineslam modules that ``module`` imports at run time (at any depth of the file)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    is_package = path.name == "__init__.py"
    found: set[str] = set()
    for node in _runtime_nodes(tree):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                pkg = module.split(".") if is_package else module.split(".")[:-1]
                pkg = pkg[: len(pkg) - (node.level - 1)]
                base = ".".join([*pkg, base] if base else pkg)
            names = [base] + [f"{base}.{a.name}" for a in node.names]
        for name in names:
            # The deepest known module the name refers to (a submodule, else its package).
            parts = name.split(".")
            while parts and ".".join(parts) not in known:
                parts.pop()
            if parts and ".".join(parts) != module:
                found.add(".".join(parts))
    return found


def import_graph() -> dict[str, set[str]]:
    modules = _modules()
    known = set(modules)
    return {m: _imports(m, p, known) for m, p in modules.items()}


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    out: list[list[str]] = []
    counter = 0

    def visit(v: str) -> None:
        nonlocal counter
        index[v] = low[v] = counter
        counter += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def _body_lines(node: ast.FunctionDef | ast.AsyncFunctionDef) -> int:
    """Lines of a function's body, from its first statement (the signature does not count)."""
    first = node.body[0]
    if (
        isinstance(first, ast.Expr)
        and isinstance(first.value, ast.Constant)
        and isinstance(first.value.value, str)
        and len(node.body) > 1
    ):
        first = node.body[1]  # the docstring does not count either
    assert node.end_lineno is not None
    return node.end_lineno - first.lineno + 1


def sizes() -> tuple[list[tuple[str, int]], list[tuple[str, int]]]:
    """(class, lines) and (function, body lines) of every definition under src/lineslam."""
    classes, functions = [], []
    for module, path in _modules().items():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ClassDef):
                assert node.end_lineno is not None
                classes.append((f"{module}.{node.name}", node.end_lineno - node.lineno + 1))
            elif isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                functions.append((f"{module}.{node.name}:{node.lineno}", _body_lines(node)))
    return classes, functions


def test_the_checker_sees_a_cycle_and_a_type_checking_import() -> None:
    # A cycle through a function-level import is found; a TYPE_CHECKING import is not an edge.
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert import_cycles(graph) == [["a", "b", "c"]]
    tree = ast.parse("if TYPE_CHECKING:\n    import x\ndef f():\n    import y\n")
    imported = {a.name for n in _runtime_nodes(tree) if isinstance(n, ast.Import) for a in n.names}
    assert imported == {"y"}


def test_no_import_cycles() -> None:
    graph = import_graph()
    assert graph.get("lineslam.slam.step")
    assert import_cycles(graph) == []


def test_the_filter_does_no_io_and_reads_no_simulator_settings() -> None:
    graph = import_graph()
    for module, imported in graph.items():
        if module.startswith("lineslam.slam"):
            outside = {m for m in imported if m.split(".")[1] in ("jobs", "cli", "ros", "viz")}
            assert not outside, (module, outside)
            text = _modules()[module].read_text(encoding="utf-8")
            assert "config.sim" not in text, module


def test_no_class_over_300_lines_and_no_function_body_over_80() -> None:
    classes, functions = sizes()
    assert len(classes) > 50 and len(functions) > 500  # the walk saw the package
    assert [c for c in classes if c[1] > MAX_CLASS_LINES] == []
    assert [f for f in functions if f[1] > MAX_FUNCTION_BODY_LINES] == []
