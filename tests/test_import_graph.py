"""The import graph of torchcont has no cycle: every module's imports, at module level and inside
functions (read with ast, not executed), form a DAG. (``if TYPE_CHECKING:`` imports never run and
are left out.)"""

from __future__ import annotations

import ast
import pathlib

import torchcont

ROOT = pathlib.Path(torchcont.__file__).resolve().parent
# Cycles whose modules are being split in another branch of issue #22 (reproduce into experiments,
# report and figures); delete the entry when that lands.
KNOWN = {frozenset({"torchcont.reproduce", "torchcont.figures"})}


def _modules() -> dict[str, pathlib.Path]:
    out = {}
    for path in sorted(ROOT.rglob("*.py")):
        parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    skip = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            skip |= {id(n) for stmt in node.body for n in ast.walk(stmt)}
    return skip


def _imports(name: str, path: pathlib.Path, modules: dict) -> set[str]:
    """The torchcont modules that ``name`` imports (a name imported from a package that is itself
    a module counts as that module)."""
    tree = ast.parse(path.read_text())
    skip = _type_checking_nodes(tree)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            for a in node.names:
                sub = f"{mod}.{a.name}"
                found.add(sub if sub in modules else mod)
    return {m for m in found if m in modules and m != name}


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: _imports(name, path, modules) for name, path in modules.items()}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of the graph (as a list of modules, first = last), or None."""
    state, stack = {}, []

    def visit(u):
        state[u] = 1
        stack.append(u)
        for v in sorted(graph[u]):
            if state.get(v) == 1:
                return stack[stack.index(v) :] + [v]
            if v not in state:
                found = visit(v)
                if found:
                    return found
        state[u] = 2
        stack.pop()
        return None

    for u in sorted(graph):
        if u not in state:
            found = visit(u)
            if found:
                return found
    return None


def test_the_graph_sees_module_and_function_level_imports():
    graph = _graph()
    assert "torchcont.solver.lm" in graph["torchcont.solver.contact"]  # module level
    assert {"torchcont.model", "torchcont.solver", "torchcont.compiled"} <= set(graph)
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_cycle():
    graph = _graph()
    for known in KNOWN:  # cut the known cycle's edges between its own modules
        for name in known & set(graph):
            graph[name] = graph[name] - known
    cycle = _cycle(graph)
    assert cycle is None, "import cycle: " + " → ".join(cycle)


def test_the_model_knows_no_solver_and_only_the_bridge_is_called():
    graph = _graph()
    for name, deps in graph.items():
        if name.startswith("torchcont.model"):
            assert not any(d.startswith(("torchcont.solver", "torchcont.compiled")) for d in deps), name
        if not name.startswith("torchcont.compiled"):
            inner = {d for d in deps if d.startswith("torchcont.compiled.")} - {"torchcont.compiled.bridge"}
            assert not inner, f"{name} imports {inner}: only torchcont.compiled.bridge is the compiled backend's door"
