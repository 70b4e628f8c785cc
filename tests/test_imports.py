"""The import graph of mavguard and sitl_mock: no cycles, no upward imports.

A cycle between modules is what forces imports into function bodies (and makes the
order in which modules happen to be imported matter), so the graph is read from the
source with ``ast`` and every import counts, the ones inside functions included: an
import that runs later is still an edge.  No module is imported and no socket opened,
so this runs in well under a second.

The rules checked:

* the module graph has no cycle;
* only the entry point (``mavguard.__main__``) imports the dispatcher ``mavguard.cli``:
  the commands sit below it, it imports them, never the other way round;
* the mock vehicle (``sitl_mock``) never imports ``mavguard``: it stands in for a
  vehicle and must not share the guard's code.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("mavguard", "sitl_mock")
DISPATCHER = "mavguard.cli"
ENTRY_POINT = "mavguard.__main__"


def _module_name(path: Path) -> tuple[str, bool]:
    """The dotted name of a source file, and whether it is a package's __init__."""
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        return ".".join(parts[:-1]), True
    return ".".join(parts), False


def _sources() -> dict[str, tuple[Path, bool]]:
    mods = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            name, is_pkg = _module_name(path)
            mods[name] = (path, is_pkg)
    return mods


def _known(name: str, modules) -> str | None:
    """The longest prefix of ``name`` that is one of our modules (None: not ours)."""
    parts = name.split(".")
    while parts:
        cand = ".".join(parts)
        if cand in modules:
            return cand
        parts.pop()
    return None


def _imports(name: str, path: Path, is_pkg: bool, modules) -> set[str]:
    """Every module of ours this file imports, wherever in the file the import is."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = name if is_pkg else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                target = _known(alias.name, modules)
                if target:
                    out.add(target)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module
            # `from pkg import name` is an edge to pkg.name when that is a module,
            # else to pkg (a name defined in, or re-exported by, pkg/__init__.py)
            for alias in node.names:
                sub = f"{source}.{alias.name}"
                target = sub if sub in modules else _known(source, modules)
                if target:
                    out.add(target)
    out.discard(name)
    return out


def import_graph() -> dict[str, set[str]]:
    modules = _sources()
    return {name: _imports(name, path, is_pkg, modules) for name, (path, is_pkg) in modules.items()}


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Cycles (each a closed path of modules), enough to show every module that is on
    one: the shortest cycle through each module of each strongly connected component
    of more than one module (Tarjan's algorithm, iteratively), without repeats."""
    cycles = []
    for scc in _components(graph):
        for start in sorted(scc):
            cycle = _shortest_cycle(graph, scc, start)
            k = cycle.index(min(cycle[:-1]))
            rotated = cycle[k:-1] + cycle[:k] + [cycle[k]]
            if rotated not in cycles:
                cycles.append(rotated)
    return cycles


def _components(graph: dict[str, set[str]]) -> list[set[str]]:
    index, low, on_stack, stack, sccs = {}, {}, set(), [], []
    for root in sorted(graph):
        if root in index:
            continue
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        work = [(root, iter(sorted(graph[root])))]
        while work:
            node, children = work[-1]
            for child in children:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                    break
                if child in on_stack:
                    low[node] = min(low[node], index[child])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    scc = set()
                    while True:
                        m = stack.pop()
                        on_stack.discard(m)
                        scc.add(m)
                        if m == node:
                            break
                    if len(scc) > 1:
                        sccs.append(scc)
    return sccs


def _shortest_cycle(graph, scc: set[str], start: str) -> list[str]:
    """The shortest closed path from ``start`` back to it inside its component (breadth-first)."""
    prev = {start: None}
    queue = [start]
    while queue:
        node = queue.pop(0)
        for child in sorted(graph[node] & scc):
            if child == start:
                path = [node]
                while prev[path[-1]] is not None:
                    path.append(prev[path[-1]])
                return path[::-1] + [start]
            if child not in prev:
                prev[child] = node
                queue.append(child)
    raise AssertionError(f"{start} is on no cycle of its component {sorted(scc)}")


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    return import_graph()


def test_graph_covers_both_packages(graph):
    assert {"mavguard", "mavguard.cli", "sitl_mock"} <= set(graph)
    assert "mavguard.proxy.daemon" in graph[DISPATCHER]


def test_no_import_cycle(graph):
    cycles = find_cycles(graph)
    assert not cycles, "import cycles:\n" + "\n".join("  " + " -> ".join(c) for c in cycles)


def test_only_the_entry_point_imports_the_dispatcher(graph):
    bad = sorted(m for m, deps in graph.items() if DISPATCHER in deps and m != ENTRY_POINT)
    assert not bad, f"these import {DISPATCHER} (import the helpers from mavguard.options): {bad}"


def test_sitl_mock_never_imports_mavguard(graph):
    bad = sorted(f"{m} -> {d}" for m, deps in graph.items() if m.split(".")[0] == "sitl_mock"
                 for d in deps if d.split(".")[0] == "mavguard")
    assert not bad, "sitl_mock imports mavguard: " + ", ".join(bad)


def test_the_checker_counts_function_local_and_relative_imports(tmp_path):
    """The checker itself: an import inside a function is an edge, relative imports
    resolve against the package, and `from pkg import name` names the submodule when
    there is one."""
    src = tmp_path / "m.py"
    src.write_text("from . import sib, CONST\n"
                   "def f():\n"
                   "    from ..other import thing\n"
                   "    import pkg.deep.leaf\n")
    modules = {"pkg", "pkg.sub", "pkg.sub.m", "pkg.sub.sib", "pkg.other", "pkg.deep"}
    assert _imports("pkg.sub.m", src, False, modules) == {"pkg.sub", "pkg.sub.sib", "pkg.other",
                                                          "pkg.deep"}
    assert find_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c", "a"]]
    assert find_cycles({"hub": {"x", "y"}, "x": {"hub"}, "y": {"hub"}}) == [
        ["hub", "x", "hub"], ["hub", "y", "hub"]]
    assert find_cycles({"a": {"b"}, "b": set()}) == []
