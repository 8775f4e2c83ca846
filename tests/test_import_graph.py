"""The package's import graph has no cycle, and every import of the package's own modules inside
a function says why it is there.

The graph is read from the source with `ast` (nothing is imported): an edge runs from a module
to each module of the package it imports, at module level or inside a function or class,
relative imports resolved. ``from P import n`` is an edge to the module ``P.n`` where that is a
module, else to ``P``; importing ``P.Q`` is not counted as an edge to its parent package ``P``
(Python runs ``P/__init__.py`` first, but a package's ``__init__`` importing its own modules
would otherwise make every package a cycle). Imports under ``if TYPE_CHECKING:`` are for type
checkers only (Python never runs them) and are not edges.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "anfc_jax"


def modules(root: Path = ROOT, package: str = PACKAGE) -> dict[str, tuple[Path, bool]]:
    """Dotted module name -> (its file, whether it is a package's __init__)."""
    out = {}
    for p in sorted((root / package).rglob("*.py")):
        parts = list(p.relative_to(root).with_suffix("").parts)
        is_pkg = parts[-1] == "__init__"
        out[".".join(parts[:-1] if is_pkg else parts)] = (p, is_pkg)
    return out


def _targets(node: ast.Import | ast.ImportFrom, name: str, is_pkg: bool,
             known: dict[str, tuple[Path, bool]]) -> list[str]:  # fmt: skip
    if isinstance(node, ast.Import):
        return [a.name for a in node.names if a.name in known]
    if node.level:
        base = name.split(".") if is_pkg else name.split(".")[:-1]
        base = base[: len(base) - (node.level - 1)]
        mod = ".".join(base + ([node.module] if node.module else []))
    else:
        mod = node.module or ""
    subs = [f"{mod}.{a.name}" for a in node.names if f"{mod}.{a.name}" in known]
    rest = len(subs) < len(node.names) and mod in known
    return subs + ([mod] if rest else [])


def _comment_says_why(lines: list[str], lineno: int) -> bool:
    """A comment on the import's line, or above it with only imports between."""
    if "#" in lines[lineno - 1]:
        return True
    i = lineno - 2
    while i >= 0:
        text = lines[i].strip()
        if text.startswith("#"):
            return True
        if not (text.startswith(("import ", "from ")) or text.endswith((",", "(")) or text == ")"):
            return False
        i -= 1
    return False


def import_graph(root: Path = ROOT, package: str = PACKAGE
                 ) -> tuple[dict[str, set[str]], list[tuple[str, int, str]]]:  # fmt: skip
    """The edges (module -> the package's modules it imports) and the imports of the package's
    modules inside functions that no comment explains: (module, line, target)."""
    known = modules(root, package)
    edges: dict[str, set[str]] = {m: set() for m in known}
    unexplained = []
    for name, (path, is_pkg) in known.items():
        source = path.read_text()
        tree = ast.parse(source)
        lines = source.splitlines()
        local = set()
        typing_only = set()
        for f in ast.walk(tree):
            if isinstance(f, ast.FunctionDef | ast.AsyncFunctionDef):
                local.update(id(n) for n in ast.walk(f))
            if isinstance(f, ast.If) and "TYPE_CHECKING" in ast.unparse(f.test):
                typing_only.update(id(n) for stmt in f.body for n in ast.walk(stmt))
        for node in ast.walk(tree):
            if not isinstance(node, ast.Import | ast.ImportFrom) or id(node) in typing_only:
                continue
            targets = _targets(node, name, is_pkg, known)
            edges[name].update(targets)
            if targets and id(node) in local and not _comment_says_why(lines, node.lineno):
                unexplained.extend((name, node.lineno, t) for t in targets)
    return edges, unexplained


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Each strongly connected component with a cycle, as one cycle through it (a path that
    returns to its first module)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1 or v in edges[v]:
                found.append(_cycle_in(edges, comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return found


def _cycle_in(edges: dict[str, set[str]], comp: set[str]) -> list[str]:
    """A shortest cycle through the component's first module (breadth-first)."""
    start = min(comp)
    paths = {start: [start]}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(edges[v] & comp):
                if w == start:
                    return [*paths[v], start]
                if w not in paths:
                    paths[w] = [*paths[v], w]
                    nxt.append(w)
        frontier = nxt
    return [start, start]


@pytest.fixture(scope="module")
def graph() -> tuple[dict[str, set[str]], list[tuple[str, int, str]]]:
    return import_graph()


def test_the_package_has_no_import_cycle(graph):
    edges, _ = graph
    assert len(edges) > 50  # the whole package was read
    found = cycles(edges)
    assert not found, "import cycles: " + "; ".join(" -> ".join(c) for c in found)


def test_every_function_level_import_of_the_package_says_why(graph):
    _, unexplained = graph
    assert not unexplained, "function-level imports without a comment saying why: " + ", ".join(
        f"{m}:{line} ({t})" for m, line, t in unexplained
    )


def test_the_checks_catch_a_cycle_and_an_unexplained_import(tmp_path):
    """A package of three modules in a circle (one link inside a function, relative) and a
    function-level import without a comment: both are found, the cycle named in order."""
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("from pkg.sub import c\n")
    (pkg / "a.py").write_text("from pkg import b\n")
    (pkg / "b.py").write_text("def f():\n    from .sub.c import x\n    return x\n")
    (pkg / "sub" / "c.py").write_text(
        "x = 1\n\n\ndef g():\n    # loaded late: it imports this module\n    import pkg.a\n"
    )
    edges, unexplained = import_graph(tmp_path, "pkg")
    assert edges["pkg.b"] == {"pkg.sub.c"} and edges["pkg.sub"] == {"pkg.sub.c"}
    assert cycles(edges) == [["pkg.a", "pkg.b", "pkg.sub.c", "pkg.a"]]
    assert unexplained == [("pkg.b", 2, "pkg.sub.c")]
    (pkg / "sub" / "c.py").write_text("x = 1\n")
    assert cycles(import_graph(tmp_path, "pkg")[0]) == []
    # an import for type checkers only is no edge; the same import at run time is
    typed = "from typing import TYPE_CHECKING\n\nif TYPE_CHECKING:\n    from pkg import a\n"
    (pkg / "sub" / "c.py").write_text(typed)
    assert cycles(import_graph(tmp_path, "pkg")[0]) == []
    (pkg / "sub" / "c.py").write_text(typed.replace("if TYPE_CHECKING:\n    ", ""))
    assert cycles(import_graph(tmp_path, "pkg")[0]) != []
