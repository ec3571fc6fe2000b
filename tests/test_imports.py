"""The trainlib import graph has no circle (tools/import_graph.py), and the tool does find circles."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from tools import import_graph as ig

REPO = Path(__file__).resolve().parents[1]


def test_trainlib_has_no_import_circle_and_cli_is_imported_by_nothing():
    run = subprocess.run([sys.executable, str(REPO / "tools" / "import_graph.py")], capture_output=True, text=True,
                         cwd=REPO)
    assert run.returncode == 0, run.stderr
    assert "0 import circle(s)" in run.stderr
    graph = ig.import_graph()
    assert "trainlib.cli" in graph and "trainlib.physics" in graph
    importers_of_cli = [m for m, d in graph.items() if "trainlib.cli" in d["top"] + d["in_functions"]]
    assert importers_of_cli == ["trainlib.__main__"]          # the CLI imports downward only
    assert graph["trainlib.physics"] == {"top": [], "in_functions": []}
    assert "trainlib.readers" not in graph["trainlib.route"]["top"] + graph["trainlib.route"]["in_functions"]


def test_commands_without_a_network_start_without_torch():
    """route, simulate, segment, baselines, optimum and calibrate never import torch (~3 s a start);
    train and the other network commands do, when they run."""
    probe = ("import sys, trainlib.cli as c; c.build_parser(); "
             "print(sorted(m for m in ('torch', 'optuna', 'trainlib.training', 'trainlib.study') if m in sys.modules))")
    run = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=REPO, check=True)
    assert run.stdout.strip() == "[]", run.stdout
    graph = ig.import_graph()["trainlib.cli"]
    assert "trainlib.training" not in graph["top"] and "trainlib.training" in graph["in_functions"]


def _package(root: Path, files: dict[str, str]) -> Path:
    pkg = root / "pkg"
    for name, text in files.items():
        path = pkg / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return pkg


def test_a_circle_through_an_import_inside_a_function_is_found(tmp_path):
    pkg = _package(tmp_path, {
        "__init__.py": "",
        "a.py": "from .b import f\n",
        "b.py": "def f():\n    from . import a\n    return a\n",
        "c.py": "import pkg.a\nfrom pkg.sub.d import g\n",
        "sub/__init__.py": "",
        "sub/d.py": "from ..a import f as g\n",
    })
    graph = ig.import_graph(pkg)
    assert graph["pkg.a"] == {"top": ["pkg.b"], "in_functions": []}
    assert graph["pkg.b"] == {"top": [], "in_functions": ["pkg.a"]}
    assert graph["pkg.c"]["top"] == ["pkg.a", "pkg.sub.d"]
    assert graph["pkg.sub.d"]["top"] == ["pkg.a"]
    assert ig.cycles(graph) == [["pkg.a", "pkg.b"]]


def test_a_graph_without_circles_has_none(tmp_path):
    pkg = _package(tmp_path, {"__init__.py": "from . import a\n", "a.py": "import os\n", "b.py": "from .a import x\n"})
    graph = ig.import_graph(pkg)
    assert graph["pkg"]["top"] == ["pkg.a"] and graph["pkg.b"]["top"] == ["pkg.a"]
    assert ig.cycles(graph) == []
