"""The trainlib import graph: which trainlib modules each module imports, and whether any import circle exists.

``python tools/import_graph.py [--json]`` parses every module of ``trainlib/`` (no module is
imported or run) and prints, per module, the trainlib modules it imports at the top level and
those it imports inside functions (marked ``(in functions)``).  Both kinds count for circles: an
import inside a function still ties the two modules together.  Exit code 1, with the circles
listed, if the graph has a circle; 0 otherwise.
"""
from __future__ import annotations

import argparse
import ast
import json
import sys
from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parents[1] / "trainlib"


def module_name(path: Path, package_dir: Path = PACKAGE_DIR) -> str:
    """``trainlib/plots/trip.py`` -> ``trainlib.plots.trip``; a package's ``__init__.py`` -> the package."""
    parts = list(path.relative_to(package_dir.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _resolve(node: ast.ImportFrom, here: str, is_package: bool) -> str:
    """The absolute module an ``from X import ...`` names (relative imports resolved)."""
    if not node.level:
        return node.module or ""
    base = here.split(".") if is_package else here.split(".")[:-1]
    base = base[:len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def imports_of(path: Path, modules: set[str], package_dir: Path = PACKAGE_DIR) -> tuple[set[str], set[str]]:
    """(modules imported at the top level, modules imported inside functions) among ``modules``."""
    here = module_name(path, package_dir)
    is_package = path.name == "__init__.py"
    tree = ast.parse(path.read_text(), filename=str(path))
    top, inner = set(), set()

    def visit(node, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inside = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            names = []
            if isinstance(child, ast.Import):
                names = [a.name for a in child.names]
            elif isinstance(child, ast.ImportFrom):
                base = _resolve(child, here, is_package)
                # "from . import x" / "from .plots import trip" name submodules; "from .route import f" a module
                names = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in child.names]
            for name in names:
                while name and name not in modules:      # "trainlib.plots.trip.plot_trip" -> its module
                    name = name.rpartition(".")[0]
                if name and name != here:
                    (inner if inside else top).add(name)
            visit(child, inside)

    visit(tree, False)
    return top, inner - top


def import_graph(package_dir: Path = PACKAGE_DIR) -> dict[str, dict[str, list[str]]]:
    """``{module: {"top": [...], "in_functions": [...]}}`` for every module of the package."""
    paths = sorted(package_dir.rglob("*.py"))
    modules = {module_name(p, package_dir) for p in paths}
    graph = {}
    for p in paths:
        top, inner = imports_of(p, modules, package_dir)
        graph[module_name(p, package_dir)] = {"top": sorted(top), "in_functions": sorted(inner)}
    return graph


def cycles(graph: dict[str, dict[str, list[str]]]) -> list[list[str]]:
    """Every elementary circle's strongly connected component (Tarjan), as sorted module lists.

    A package importing its own submodules (``trainlib.plots`` -> ``trainlib.plots.trip``) is not
    a circle unless the submodule imports the package back.
    """
    edges = {m: set(d["top"]) | set(d["in_functions"]) for m, d in graph.items()}
    index, low, stack, on_stack, out = {}, {}, [], set(), []
    counter = [0]

    def strong(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            strong(v)
    return sorted(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="tools/import_graph.py", description=__doc__.splitlines()[0])
    p.add_argument("--json", action="store_true", help="print the graph and the circles as JSON")
    args = p.parse_args(argv)
    graph = import_graph()
    circles = cycles(graph)
    if args.json:
        print(json.dumps({"graph": graph, "cycles": circles}, indent=1))
    else:
        short = lambda m: m.removeprefix("trainlib.") if m != "trainlib" else m    # noqa: E731
        for m, d in graph.items():
            parts = [", ".join(short(x) for x in d["top"])]
            if d["in_functions"]:
                parts.append("(in functions) " + ", ".join(short(x) for x in d["in_functions"]))
            print(f"{short(m)} -> {'; '.join(x for x in parts if x) or '-'}")
        for c in circles:
            print(f"CIRCLE: {' <-> '.join(short(m) for m in c)}", file=sys.stderr)
        print(f"{len(graph)} modules, {len(circles)} import circle(s)", file=sys.stderr)
    return 1 if circles else 0


if __name__ == "__main__":
    raise SystemExit(main())
