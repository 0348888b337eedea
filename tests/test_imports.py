"""Dependencies run one way: the import graph of ``gluestick_loc/``, read from the source, has no cycle.

Every ``import`` / ``from ... import`` node counts, inside functions too (a lazy import still ties
two modules together); relative imports are resolved against the importing module's package. A
package's ``__init__`` importing its own submodules is no cycle for the submodule (importing
``a.b`` runs ``a/__init__`` first anyway).
"""

from __future__ import annotations

import ast
from pathlib import Path

import gluestick_loc

PACKAGE = Path(gluestick_loc.__file__).resolve().parent


def modules(root: Path = PACKAGE) -> dict[str, Path]:
    """Dotted module name -> source file, for every ``.py`` under ``root`` (a package ``a/__init__.py`` is ``a``)."""
    out = {}
    for path in sorted(root.rglob("*.py")):
        parts = (root.name, *path.relative_to(root).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def imported(name: str, path: Path, known: dict[str, Path]) -> set[str]:
    """The modules of ``known`` that ``name`` (its source at ``path``) imports anywhere in its code."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[:len(package.split(".")) - node.level + 1]
                base = ".".join(parts + ([base] if base else []))
            out |= {base} | {f"{base}.{a.name}" for a in node.names}  # ``from pkg import submodule``
    return {m for m in out if m in known and m != name
            and not (known[m].name == "__init__.py" and name.startswith(m + "."))}


def import_graph(root: Path = PACKAGE) -> dict[str, set[str]]:
    known = modules(root)
    return {name: imported(name, path, known) for name, path in known.items()}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle (``[a, b, ..., a]``) per strongly connected component of more than one module."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def component(v: str) -> None:  # Tarjan's algorithm
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                component(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            members = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                members.append(w)
                if w == v:
                    break
            if len(members) > 1:
                found.append(shortest_cycle(graph, set(members)))

    for v in sorted(graph):
        if v not in index:
            component(v)
    return found


def shortest_cycle(graph: dict[str, set[str]], members: set[str]) -> list[str]:
    """The shortest cycle through the first module (by name) of a strongly connected component."""
    start = min(members)
    parent = {start: None}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(graph[v] & members):
                if w == start:
                    path = [v]
                    while parent[path[-1]] is not None:
                        path.append(parent[path[-1]])
                    return [*reversed(path), start]
                if w not in parent:
                    parent[w] = v
                    nxt.append(w)
        frontier = nxt
    raise AssertionError(f"{sorted(members)} is not strongly connected")


def test_the_library_has_no_import_cycle():
    found = cycles(import_graph())
    assert not found, f"{len(found)} import cycle(s) in gluestick_loc/: " + "; ".join(" -> ".join(c) for c in found)


def test_config_imports_no_consumer():
    # config.py is the leaf every stage, model and pipeline loads its config with: it may import
    # only cli (ConfigError is a cli.BadInput); the kinds are imported by name when first used.
    assert import_graph()["gluestick_loc.config"] <= {"gluestick_loc.cli"}


def test_cycles_are_found_and_named(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("from . import a\n")
    (pkg / "a.py").write_text("def f():\n    from .sub import b\n")  # lazy imports count
    (pkg / "sub" / "__init__.py").write_text("from . import b\n")  # a package importing its own submodule
    (pkg / "sub" / "b.py").write_text("from ..c import x\n")
    (pkg / "c.py").write_text("import pkg.a\n")
    graph = import_graph(pkg)
    assert graph["pkg.a"] == {"pkg.sub", "pkg.sub.b"} and graph["pkg.sub.b"] == {"pkg.c"}
    assert cycles(graph) == [["pkg.a", "pkg.sub.b", "pkg.c", "pkg.a"]]
    (pkg / "c.py").write_text("x = 1\n")
    assert cycles(import_graph(pkg)) == []
