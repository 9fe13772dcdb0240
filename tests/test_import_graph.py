"""No module of python/srcloc imports one that imports it back (docs/design.md §2): the
import graph read from the source, function-level and relative imports and a package
``__init__``'s re-exports included, has no cycle. Read with :mod:`ast`, nothing is run.

``import a.b.c`` runs ``a``, ``a.b`` and ``a.b.c``, so each is an edge, but a package that
holds the importing module is never one: Python has started it before the module runs. It is
an edge only where the module takes a name from it that is no submodule (``from srcloc.bench
import run_bench`` inside ``srcloc.bench.views``), as that name must be bound by then.
``srcloc.__getattr__``'s lazy ``importlib`` imports are strings and are not followed."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "python" / "srcloc"


def _modules(root: Path) -> dict[str, tuple[Path | None, bool]]:
    """Dotted module name → (file, is a package), for every .py file below ``root``, and
    (None, False) for a compiled module (``srcloc._core``, known by its .pyi stub): it is
    Rust and imports nothing of the package."""
    modules = {}
    for path in sorted([*root.rglob("*.py"), *root.rglob("*.pyi")]):
        parts = [root.name, *path.relative_to(root).with_suffix("").parts]
        is_package = parts[-1] == "__init__"
        name = ".".join(parts[:-1] if is_package else parts)
        if path.suffix == ".py":
            modules[name] = (path, is_package)
        else:
            modules.setdefault(name, (None, False))
    return modules


def _prefixes(name: str) -> list[str]:
    parts = name.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts) + 1)]


def _source(node: ast.ImportFrom, module: str, is_package: bool) -> str:
    """The module a ``from ... import`` statement in ``module`` reads, relative ones resolved."""
    if not node.level:
        return node.module
    # `from . import x` in a package's __init__ is relative to the package itself.
    base = module.split(".")
    base = base[: len(base) - node.level + (1 if is_package else 0)]
    return ".".join(base + ([node.module] if node.module else []))


def import_graph(root: Path) -> dict[str, dict[str, int]]:
    """Module → {module it imports: line of the first such import} within ``root``'s package."""
    modules = _modules(root)
    graph: dict[str, dict[str, int]] = {}
    for module, (path, is_package) in modules.items():
        ancestors = set(_prefixes(module)) if is_package else set(_prefixes(module)[:-1])
        edges = graph.setdefault(module, {})
        tree = ast.parse(path.read_text(), str(path)) if path else ast.Module([], [])
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                targets = [t for alias in node.names for t in _prefixes(alias.name)]
                needed = set()
            elif isinstance(node, ast.ImportFrom):
                source = _source(node, module, is_package)
                submodules = [f"{source}.{alias.name}" for alias in node.names]
                targets = [*_prefixes(source), *submodules]
                # Names that are no submodule must be bound in `source` by now.
                needed = {source} if any(m not in modules for m in submodules) else set()
            else:
                continue
            for target in targets:
                if target in modules and target != module:
                    if target not in ancestors or target in needed:
                        edges.setdefault(target, node.lineno)
    return graph


def cycles(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """One cycle (its modules in import order, the first again at the end) per strongly
    connected set of modules (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            members = {stack.pop()}
            while v not in members:
                members.add(stack.pop())
            if len(members) > 1:
                found.append(_cycle_through(v, members, graph))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def _cycle_through(start: str, members: set[str], graph: dict[str, dict[str, int]]) -> list[str]:
    """The shortest path from ``start`` back to itself inside ``members`` (breadth first)."""
    came_from = {start: None}
    queue = [start]
    for v in queue:
        for w in sorted(graph[v]):
            if w == start:
                path = [v]
                while came_from[path[-1]] is not None:
                    path.append(came_from[path[-1]])
                return [*reversed(path), start]
            if w in members and w not in came_from:
                came_from[w] = v
                queue.append(w)
    raise AssertionError(f"{start}: no cycle in {sorted(members)}")


def _describe(cycle: list[str], graph: dict[str, dict[str, int]]) -> str:
    steps = [f"{a} (line {graph[a][b]})" for a, b in zip(cycle, cycle[1:], strict=False)]
    return " → ".join([*steps, cycle[-1]])


def test_the_package_has_no_import_cycle():
    graph = import_graph(PACKAGE)
    assert {"srcloc.cli", "srcloc.cli.commands", "srcloc.bench.tables"} <= set(graph)
    # The checker sees the edges this layout is made of, lazy ones and re-exports included.
    assert "srcloc.cli.commands" in graph["srcloc.cli"]
    assert "srcloc.bench" in graph["srcloc.cli.commands"]  # inside _cmd_bench
    assert "srcloc.cli" not in graph["srcloc.cli.commands"]  # its own package
    assert set(graph["srcloc.partition"]) == {"srcloc._core", "srcloc.errors"}
    found = cycles(graph)
    assert not found, "\n".join(_describe(c, graph) for c in found)


def _write(root: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return root / "pkg"


def test_a_cycle_through_a_function_level_relative_import_is_found(tmp_path):
    root = _write(
        tmp_path,
        {
            "pkg/__init__.py": "",
            "pkg/a.py": "from pkg.b import f\n",
            "pkg/b.py": "def f():\n    from . import a\n",
            "pkg/c.py": "import pkg.a\n",
        },
    )
    graph = import_graph(root)
    assert graph["pkg.b"] == {"pkg.a": 2}
    assert cycles(graph) == [["pkg.a", "pkg.b", "pkg.a"]]


def test_a_package_init_that_re_exports_a_module_importing_its_names_is_a_cycle(tmp_path):
    files = {
        "pkg/__init__.py": "",
        "pkg/sub/__init__.py": "from .x import run\nfrom pkg.sub.y import helper\n",
        "pkg/sub/x.py": "from pkg.sub.y import helper\n",
        "pkg/sub/y.py": "def helper():\n    pass\n",
    }
    # Siblings importing each other by their full names: no cycle through the package.
    assert cycles(import_graph(_write(tmp_path / "ok", files))) == []
    # A sibling taking a name the package's __init__ re-exports: a cycle.
    files["pkg/sub/y.py"] = "from pkg.sub import run\n"
    graph = import_graph(_write(tmp_path / "bad", files))
    assert cycles(graph) == [["pkg.sub", "pkg.sub.y", "pkg.sub"]]
