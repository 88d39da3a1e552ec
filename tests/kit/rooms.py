"""The package's rooms and the imports between them, read from the source (AST), not from a list.

A room is a folder of modules that holds one kind of thing along the data's path (docs/design.md):
formats in and out, the bake, its ruler, the demo volumes, the service, the Python API and the
command line. `room_imports` gives every import of one of our modules, at module level or inside a
function, as (importing module, imported module); `room_edges` folds them into rooms.
"""
from __future__ import annotations

import ast
from collections import Counter
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

# (room, folder, dotted prefix); a module belongs to the first room whose folder holds it.
ROOMS = [
    ("formats", "worker/formats", "illumgrid.worker.formats"),
    ("ruler", "worker/ruler", "illumgrid.worker.ruler"),
    ("demos", "worker/demos", "illumgrid.worker.demos"),
    ("bake", "worker", "illumgrid.worker"),
    ("service", "service", "illumgrid.service"),
    ("cli", "cli", "illumgrid.cli"),
    ("api", "api", "illumgrid"),
]

# The one-way order: a room may import only rooms to its left (and itself). The bake's modules
# hold the types every room shares (`Volume`, the grid, the grid file), so the formats read into
# them and write out of them; nothing in the bake imports a format, the ruler, the service or the
# command line.
ORDER = ["bake", "formats", "demos", "ruler", "api", "service", "cli"]


def module_name(path: Path) -> str:
    """The dotted name `path` (a .py file under the repository) installs as."""
    rel = path.relative_to(REPO).with_suffix("")
    for _, folder, prefix in ROOMS:
        if rel.is_relative_to(folder):
            parts = [prefix, *rel.relative_to(folder).parts]
            if parts[-1] == "__init__":
                parts.pop()
            return ".".join(parts)
    raise ValueError(f"{path} is in no room")


def room_of(module: str) -> str | None:
    """The room a dotted module name belongs to, or None for a module that is not ours."""
    for room, _, prefix in ROOMS:
        if module == prefix or module.startswith(prefix + "."):
            return room
    return None


def package_files() -> list[Path]:
    """Every .py file of the installed package, in repository order."""
    folders = sorted({folder.split("/")[0] for _, folder, _ in ROOMS})
    return sorted(p for f in folders for p in (REPO / f).rglob("*.py"))


def imports_of(path: Path) -> list[tuple[str, bool]]:
    """(module, at module level?) for every `import` / `from ... import` of an `illumgrid` module."""
    tree = ast.parse(path.read_text(), filename=str(path))
    top = {id(node) for node in tree.body}
    found = []
    for node in ast.walk(tree):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module]
        found += [(n, id(node) in top) for n in names if n == "illumgrid" or n.startswith("illumgrid.")]
    return found


def room_imports() -> list[tuple[str, str, bool]]:
    """(importer, imported, at module level?) over the whole package."""
    return [(module_name(p), m, top) for p in package_files() for m, top in imports_of(p)]


def room_edges() -> Counter:
    """Imports between rooms: {(from room, to room): count}, a room's own imports left out."""
    edges = Counter()
    for src, dst, _ in room_imports():
        a, b = room_of(src), room_of(dst)
        if a != b:
            edges[(a, b)] += 1
    return edges


def backward_edges() -> list[tuple[str, str]]:
    """The imports that go against `ORDER`, as (importer, imported) module names."""
    rank = {room: i for i, room in enumerate(ORDER)}
    return [(s, d) for s, d, _ in room_imports() if rank[room_of(d)] > rank[room_of(s)]]


def module_cycles() -> list[list[str]]:
    """Cycles among our modules' imports (strongly connected components of more than one module)."""
    graph: dict[str, set[str]] = {}
    known = {module_name(p) for p in package_files()}
    for s, d, _ in room_imports():
        while d not in known and "." in d:  # `from pkg.mod import name` names a module; `pkg.mod.name` a symbol
            d = d.rsplit(".", 1)[0]
        if d != s and not s.startswith(d + ".") and not d.startswith(s + "."):
            graph.setdefault(s, set()).add(d)
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):  # Tarjan's algorithm
        index[v] = low[v] = len(index)
        stack.append(v); on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w); low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop(); on.discard(w); comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out
