"""The import graph of the package, read by AST: no circles, no upward imports.

The house is one-way: each room (a top-level module or a subpackage) has a
floor, and a module may import only from its own room or a lower floor.
Imports inside functions count too (a lazy import is still a dependency);
``if TYPE_CHECKING:`` blocks do not. The package face (``d3dfacs/__init__``)
and ``__main__`` stand outside the floors: they only hand names on.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "d3dfacs"

#: Floor of each room, from the ground up (see README, "The house").
FLOORS = {
    "errors": 0, "names": 0, "units": 0, "facs": 0, "conventions": 0, "_compat": 0,
    "runtime": 1,
    "io": 2,
    "geometry": 3,
    "registration": 4,
    "store": 5,
    "synth": 6,
    "ingest": 7,
    "model": 8,
    "transforms": 9,
    "access": 10,
    "materialise": 11, "splits": 11,
    "evaluation": 12,
    "viewer": 13,
    "demo": 14, "precompile": 14, "testing": 14,
    "cli": 15,
}
OUTSIDE = {"__init__", "__main__"}


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _type_checking(node) -> bool:
    test = getattr(node, "test", None)
    return isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(test)


def imports_of(path: Path, root: Path, known: set[str]) -> set[str]:
    """Modules of the package that ``path`` imports (``from .x import y`` is
    ``x.y`` where that is a module, else ``x``)."""
    name = module_name(path, root)
    is_pkg = path.name == "__init__.py"
    tree = ast.parse(path.read_text())
    skip = {id(n) for node in ast.walk(tree) if _type_checking(node) for n in ast.walk(node)}
    found = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                base = base[:len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                found.add(sub if sub in known else target)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
    return {m for m in found if m in known and m != name}


def graph(root: Path = PACKAGE) -> dict[str, set[str]]:
    paths = [p for p in root.rglob("*.py") if "__pycache__" not in p.parts]
    known = {module_name(p, root) for p in paths}
    return {module_name(p, root): imports_of(p, root, known) for p in paths}


def room(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def circles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def upward(edges: dict[str, set[str]]) -> list[str]:
    bad = []
    for source, targets in sorted(edges.items()):
        if room(source) in OUTSIDE:
            continue
        for target in sorted(targets):
            if room(target) in OUTSIDE and target != "d3dfacs":
                continue
            if target == "d3dfacs":  # __version__ from the face
                continue
            if FLOORS[room(target)] > FLOORS[room(source)]:
                bad.append(f"{source} -> {target}")
    return bad


def test_every_room_has_a_floor():
    rooms = {room(m) for m in graph()} - OUTSIDE
    assert rooms <= set(FLOORS), f"rooms without a floor: {sorted(rooms - set(FLOORS))}"


def test_the_package_has_no_import_circles():
    assert circles(graph()) == []


def test_no_import_runs_upward():
    assert upward(graph()) == []


def test_a_planted_circle_and_upward_import_are_found(tmp_path):
    """The checks are not vacuous: a copy of a tiny package with a circle
    (a -> b -> a) and an import from io up to cli fails both."""
    root = tmp_path / "d3dfacs"
    (root / "io").mkdir(parents=True)
    (root / "cli").mkdir()
    for path in (root / "__init__.py", root / "io" / "__init__.py", root / "cli" / "__init__.py"):
        path.write_text("")
    (root / "io" / "a.py").write_text("from . import b\n")
    (root / "io" / "b.py").write_text("def f():\n    from .a import x\n")
    (root / "io" / "c.py").write_text("from ..cli import main\n")
    edges = graph(root)
    assert circles(edges) == [["d3dfacs.io.a", "d3dfacs.io.b"]]
    assert upward(edges) == ["d3dfacs.io.c -> d3dfacs.cli"]
