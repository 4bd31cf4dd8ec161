"""The import graph of torchcont's modules, read with ``ast`` (module-level and function-level imports)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "torchcont"


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _resolve(importer: str, is_package: bool, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    base = importer.split(".")
    base = base if is_package else base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def imports(path: Path) -> list[tuple[str, bool]]:
    """(imported torchcont module, inside a function) for every import statement of ``path``.

    ``from X import name`` counts as an import of X.name where that is a module, else of X."""
    me = module_name(path)
    tree = ast.parse(path.read_text(encoding="utf-8"))
    nested: set[int] = set()
    for fn in ast.walk(tree):
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            nested |= {id(n) for n in ast.walk(fn) if n is not fn}
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            mod = _resolve(me, path.name == "__init__.py", node)
            names = [f"{mod}.{a.name}" if _exists(f"{mod}.{a.name}") else mod for a in node.names]
        else:
            continue
        out += [(n, id(node) in nested) for n in names if n == "torchcont" or n.startswith("torchcont.")]
    return out


def _exists(module: str) -> bool:
    rel = Path(*module.split(".")[1:])
    return (ROOT / rel).with_suffix(".py").is_file() or (ROOT / rel / "__init__.py").is_file()


def graph(package: str) -> dict[str, set[str]]:
    """Module → the torchcont modules it imports, for the modules of ``package`` (e.g. "reproduce")."""
    files = sorted((ROOT / package).rglob("*.py"))
    return {module_name(f): {m for m, _ in imports(f)} for f in files}


def cycle(g: dict[str, set[str]]) -> list[str] | None:
    """A cycle among the keys of ``g`` (edges to other modules are ignored), or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(u: str) -> list[str] | None:
        state[u] = 1
        stack.append(u)
        for v in sorted(g.get(u, ())):
            if v not in g:
                continue
            if state.get(v) == 1:
                return stack[stack.index(v) :] + [v]
            if v not in state and (c := visit(v)):
                return c
        state[u] = 2
        stack.pop()
        return None

    for u in sorted(g):
        if u not in state and (c := visit(u)):
            return c
    return None
