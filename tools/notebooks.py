"""The notebook tools: run the thesis notebooks, check their pairs, the README table.

``python tools/notebooks.py [--full] [--only NN ...] [--out DIR] [--figures DIR] [--check] [--table]``
executes ``notebooks/NN_*.ipynb`` in order with papermill.  Only a full run (``make notebooks``,
``--full``) writes the tracked ``figures/``; a fast run writes into the ignored
``notebooks/_executed/``, and a notebook run by hand in JupyterLab or by papermill with
``figures_dir=None`` into ``notebooks/_executed/figures/`` (``trainlib.notebooks.DEFAULT_OUT_DIR``),
so trying a notebook never overwrites the committed results.  The runner has a kernel start
timeout and a per-cell timeout and names the notebook and cell that exceeded it.

Also here: the .py/.ipynb pair check (``--check``), :func:`stripped_on_commit` and the JupyterLab
post-save hook :func:`lab_post_save` that ``make lab`` installs, and :func:`readme_table`
(``--table``).  These are tools around the library: trainlib never imports this module.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from trainlib.notebooks import EXECUTED_DIR, FIGURES_DIR, NOTEBOOKS_DIR, figures_path

FAST_CELL_TIMEOUT_S = 300.0
"""Per-cell execution timeout in fast mode (a stuck cell fails instead of hanging the suite)."""
FULL_CELL_TIMEOUT_S = 4 * 3600.0
"""Per-cell execution timeout in full mode (the longest cell trains 5000 episodes)."""
START_TIMEOUT_S = 120.0
"""How long the kernel may take to start and answer."""
KERNEL_NAME = "python3"
"""Kernel spec the notebooks declare and papermill uses (ipykernel's default)."""


@dataclass(frozen=True)
class NotebookInfo:
    """One notebook of the ordered list."""

    number: str
    """Two-digit order number, e.g. "03"."""
    slug: str
    """File stem after the number, e.g. "train_simulation"."""
    title: str
    """Short human title."""
    section: str
    """Thesis section it reproduces, e.g. "3.2"."""
    figures: str
    """Thesis figures it reproduces, e.g. "Fig. 14"."""

    @property
    def name(self) -> str:
        return f"{self.number}_{self.slug}"

    @property
    def py_path(self) -> Path:
        return NOTEBOOKS_DIR / f"{self.name}.py"

    @property
    def ipynb_path(self) -> Path:
        return NOTEBOOKS_DIR / f"{self.name}.ipynb"


NOTEBOOKS: tuple[NotebookInfo, ...] = (
    NotebookInfo("01", "route_map", "Route map", "3.1", "Figs. 11, 13"),
    NotebookInfo("02", "height_smoothing", "Height smoothing", "3.1", "Fig. 12"),
    NotebookInfo("03", "train_simulation", "Train simulation", "3.2", "Fig. 14"),
    NotebookInfo("04", "resistance_estimation", "Resistance estimation", "3.3", "Figs. 15-16"),
    NotebookInfo("05", "route_segmentation", "Route segmentation", "3.4", "Figs. 17-19"),
    NotebookInfo("06", "reward_functions", "Reward functions", "3.5", "Eqs. 33-37"),
    NotebookInfo("07", "rl_baseline", "RL baseline", "3.6", "Figs. 20-21"),
    NotebookInfo("08", "iteration1_state", "Iteration 1: state and simulation", "3.7", "Figs. 22-27"),
    NotebookInfo("09", "iteration2_energy_reward", "Iteration 2: energy reward", "3.8", "Figs. 28-29"),
    NotebookInfo("10", "iteration3_mass_dropout", "Iteration 3: mass, slope segments, dropout, soft updates",
                 "3.9", "Figs. 30-34"),
    NotebookInfo("11", "iteration4_segmentation", "Iteration 4: three-stage segmentation", "3.10",
                 "Figs. 35-40"),
    NotebookInfo("12", "evaluation", "Evaluation", "3.11", "energy-time curve, masses, table"),
    NotebookInfo("13", "real_tracks", "Real tracks (TTOBench)", "beyond", "tracks"),
    NotebookInfo("14", "general_policy", "One policy for every route", "beyond (limitation 3)",
                 "generated routes, gap histogram"),
    NotebookInfo("15", "hyperparameter_study", "Hyper-parameter study", "beyond (limitation 4)",
                 "optimisation history, importances"),
    NotebookInfo("16", "real_journeys", "Real journeys: stops, braking, timing points", "beyond (limitation 1)",
                 "speed profile, energy breakdown, thesis vs journey"),
)


def get_notebook(key: str) -> NotebookInfo:
    """Look a notebook up by number ("03", "3"), full name ("03_train_simulation") or slug."""
    k = str(key).strip()
    if k.endswith((".py", ".ipynb")):
        k = Path(k).stem
    for nb in NOTEBOOKS:
        if k in (nb.number, nb.name, nb.slug) or (k.isdigit() and int(k) == int(nb.number)):
            return nb
    raise ValueError(f"notebook {key!r}: no such notebook; known: {', '.join(n.name for n in NOTEBOOKS)}")


# ---------------------------------------------------------------------------
# Pairing check
# ---------------------------------------------------------------------------

def _cells(nb) -> list[tuple[str, str, tuple[str, ...]]]:
    return [(c.cell_type, c.source.strip(), tuple(sorted(c.get("metadata", {}).get("tags", []))))
            for c in nb.cells]


def stripped_on_commit(ipynb_path) -> bool:
    """Whether git strips this notebook's outputs when it is added (the nbstripout filter is set up for it).

    True when ``.gitattributes`` gives the path ``filter=nbstripout`` and the
    repository's git config defines that filter's clean command (``make lab`` and
    ``make notebooks`` set it up); then outputs saved by JupyterLab never reach a commit.
    """
    path = Path(ipynb_path).resolve()
    try:
        attr = subprocess.run(["git", "check-attr", "filter", "--", path.name], cwd=path.parent,
                              capture_output=True, text=True, timeout=10)
        clean = subprocess.run(["git", "config", "--get", "filter.nbstripout.clean"], cwd=path.parent,
                               capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return False
    return attr.returncode == 0 and attr.stdout.strip().endswith(": nbstripout") and \
        clean.returncode == 0 and bool(clean.stdout.strip())


LAB_POST_SAVE_HOOK = "tools.notebooks.lab_post_save"
"""JupyterLab's ``FileContentsManager.post_save_hook`` as ``make lab`` sets it (see :func:`lab_post_save`)."""


def lab_post_save(model=None, os_path=None, contents_manager=None, **_) -> bool:
    """After JupyterLab saves a tracked notebook, refresh git's index entry when only outputs changed.

    With the nbstripout filter git stores a notebook without outputs, but ``git status``
    still lists a saved notebook as modified when its size changed, until it is added
    again.  When the stripped file is exactly the staged blob, adding it changes no
    content and only refreshes the file's recorded size and time, so ``git status``
    stays clean; an edit the user made on purpose is left alone (and still shows).
    Returns whether the index entry was refreshed.
    """
    if not os_path or not str(os_path).endswith(".ipynb") or not stripped_on_commit(os_path):
        return False
    path = Path(os_path).resolve()
    try:
        def git(*args):
            return subprocess.run(["git", *args], cwd=path.parent, capture_output=True, text=True, timeout=60)

        staged = git("rev-parse", "--verify", "-q", f":./{path.name}")
        if staged.returncode != 0:
            return False                                  # not tracked: nothing to keep clean
        stored = git("hash-object", f"--path={path.name}", path.name)   # through the clean filter
        if stored.returncode != 0 or stored.stdout.strip() != staged.stdout.strip():
            return False
        return git("update-index", "--", path.name).returncode == 0
    except (OSError, subprocess.SubprocessError):
        return False


def check_files(py_path, ipynb_path, outputs_stripped: bool = False) -> list[str]:
    """Problems with one .py/.ipynb pair: missing file, cells out of sync, outputs left in the .ipynb.

    With ``outputs_stripped`` (git strips them on commit, :func:`stripped_on_commit`)
    outputs in the working file are not a problem: they never reach a commit.
    """
    import jupytext       # jupytext, nbformat, papermill: slow to import, needed only here
    import nbformat

    py_path, ipynb_path = Path(py_path), Path(ipynb_path)
    problems = [f"{p.name}: missing" for p in (py_path, ipynb_path) if not p.exists()]
    if problems:
        return problems
    py = jupytext.read(py_path)
    ipynb = nbformat.read(ipynb_path, as_version=4)
    a, b = _cells(py), _cells(ipynb)
    if len(a) != len(b):
        problems.append(f"{py_path.stem}: {py_path.name} has {len(a)} cells, "
                        f"{ipynb_path.name} has {len(b)} (run jupytext --sync)")
    for i, (ca, cb) in enumerate(zip(a, b)):
        if ca != cb:
            problems.append(f"{py_path.stem}: cell {i} differs between {py_path.name} and {ipynb_path.name} "
                            f"(run jupytext --sync)")
            break
    for i, c in enumerate(ipynb.cells):
        if not outputs_stripped and c.cell_type == "code" and (c.get("outputs") or
                                                                c.get("execution_count") is not None):
            problems.append(f"{ipynb_path.name}: cell {i} has outputs; commit it without outputs "
                            f"(`make lab` sets up git's nbstripout filter, which strips them on every commit)")
            break
    if not any("parameters" in t for _, _, t in b):
        problems.append(f"{ipynb_path.name}: no cell tagged 'parameters'")
    kernel = ipynb.metadata.get("kernelspec", {})
    if kernel.get("name") != KERNEL_NAME or kernel.get("language") != "python":
        problems.append(f"{ipynb_path.name}: kernelspec must be {KERNEL_NAME!r} (python), got {dict(kernel)!r}")
    return problems


def check_pair(info: NotebookInfo) -> list[str]:
    """Problems with one listed notebook's pair (see :func:`check_files`); outputs count only if git keeps them."""
    return check_files(info.py_path, info.ipynb_path, outputs_stripped=stripped_on_commit(info.ipynb_path))


def sync_check(names=None) -> list[str]:
    """Check every notebook pair (or the named ones); an empty list means all are in sync and clean."""
    infos = NOTEBOOKS if names is None else [get_notebook(n) for n in names]
    problems = []
    for info in infos:
        problems.extend(check_pair(info))
    return problems


# ---------------------------------------------------------------------------
# Execution
# ---------------------------------------------------------------------------

@contextmanager
def _kernel(kernel_name: str | None):
    """Yield a kernel name whose spec runs the current interpreter.

    ipykernel's default ``python3`` spec (``argv[0] == "python"``) is launched by
    jupyter_client as ``sys.executable``; if the spec found points elsewhere (a
    user-level spec shadowing the venv's) or is absent, a private spec for this
    interpreter is written to a temporary JUPYTER_PATH entry for the run.
    """
    from jupyter_client.kernelspec import KernelSpecManager, NoSuchKernel

    name = kernel_name or KERNEL_NAME
    try:
        spec = KernelSpecManager().get_kernel_spec(name)
        exe = spec.argv[0] if spec.argv else ""
        ok = exe in {"python", f"python{sys.version_info[0]}", "python%i.%i" % sys.version_info[:2]} or \
            (Path(exe).exists() and Path(exe).resolve() == Path(sys.executable).resolve())
    except NoSuchKernel:
        ok = False
    if ok or kernel_name not in (None, KERNEL_NAME):
        yield name
        return
    with tempfile.TemporaryDirectory(prefix="trainlib-kernel-") as tmp:
        kdir = Path(tmp) / "kernels" / "trainlib-python"
        kdir.mkdir(parents=True)
        (kdir / "kernel.json").write_text(json.dumps({
            "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
            "display_name": "trainlib (current interpreter)", "language": "python"}))
        old = os.environ.get("JUPYTER_PATH")
        os.environ["JUPYTER_PATH"] = tmp + (os.pathsep + old if old else "")
        try:
            yield "trainlib-python"
        finally:
            if old is None:
                os.environ.pop("JUPYTER_PATH", None)
            else:
                os.environ["JUPYTER_PATH"] = old


@dataclass(frozen=True)
class NotebookRun:
    """Outcome of one executed notebook."""

    name: str
    output_path: Path
    """The executed notebook (with outputs)."""
    json_path: Path
    """Its key numbers."""
    numbers: dict
    seconds: float


class NotebookTimeout(RuntimeError):
    """A notebook's kernel did not start in time, or one of its cells ran too long."""


def _first_line(source: str) -> str:
    line = next((ln for ln in source.splitlines() if ln.strip()), "")
    return line if len(line) <= 70 else line[:67] + "..."


def _timed_out_cell(output_path: Path) -> tuple[int, str] | None:
    """(index in the source notebook, first line) of the last cell papermill started, from its output."""
    import nbformat

    try:
        nb = nbformat.read(output_path, as_version=4)
    except Exception:  # noqa: BLE001 - no output written: the cell stays unknown
        return None
    started = [(i, c) for i, c in enumerate(nb.cells)
               if c.get("metadata", {}).get("papermill", {}).get("start_time")]
    if not started:
        return None
    i, cell = started[-1]
    injected = [j for j, c in enumerate(nb.cells) if "injected-parameters" in c.get("metadata", {}).get("tags", [])]
    if injected and i > injected[0]:
        i -= 1                                        # count cells as in the notebook the user reads
    return i, _first_line(cell.source)


def execute(ipynb_path, output_path, parameters: dict, *, name: str | None = None,
            kernel_name: str | None = None, cell_timeout_s: float | None = None,
            start_timeout_s: float = START_TIMEOUT_S, log_output: bool = False) -> float:
    """Run one notebook file with papermill (cwd ``notebooks/``); return the wall time in seconds.

    A kernel that does not answer within ``start_timeout_s`` or a cell running longer
    than ``cell_timeout_s`` (None: no limit) raises :class:`NotebookTimeout` with a
    message naming the notebook and the cell (its number and first line).
    """
    import papermill as pm
    from nbclient.exceptions import CellTimeoutError

    ipynb_path, output_path = Path(ipynb_path), Path(output_path)
    name = name or ipynb_path.stem
    t0 = time.perf_counter()
    with _kernel(kernel_name) as kname:
        try:
            pm.execute_notebook(str(ipynb_path), str(output_path), parameters=parameters, kernel_name=kname,
                                cwd=str(NOTEBOOKS_DIR), progress_bar=False, log_output=log_output,
                                execution_timeout=cell_timeout_s, start_timeout=start_timeout_s)
        except CellTimeoutError:
            where = _timed_out_cell(output_path)
            cell = f"cell {where[0]} ({where[1]!r})" if where else "a cell"
            raise NotebookTimeout(f"notebook {name}: {cell} ran longer than the per-cell timeout of "
                                  f"{cell_timeout_s:g} s; see {output_path}") from None
        except RuntimeError as exc:
            if "didn't respond" in str(exc) or "did not respond" in str(exc) or "died" in str(exc).lower():
                raise NotebookTimeout(f"notebook {name}: the kernel {kname!r} did not start within "
                                      f"{start_timeout_s:g} s ({exc})") from None
            raise
    return time.perf_counter() - t0


OWN_RUNS_IN_FULL_MODE = {"15"}
"""Notebooks whose full mode keeps its own runs folder (15: the studies in runs/studies, where
``python -m trainlib study`` continues them) instead of one under the output folder."""


def run_notebook(name: str, out_dir, parameters: dict | None = None, *, figures_dir=None,
                 fast: bool = True, kernel_name: str | None = None, timeout_s: float | None = None,
                 start_timeout_s: float = START_TIMEOUT_S, log_output: bool = False) -> NotebookRun:
    """Execute one notebook with papermill into ``out_dir`` and return its JSON numbers.

    ``parameters`` override the notebook's ``parameters`` cell; ``fast`` and
    ``figures_dir`` (default ``out_dir/figures``) are always injected.  The
    kernel is the current interpreter (see :func:`_kernel`); the working
    directory is ``notebooks/``.  A cell may take at most ``timeout_s``
    (default :data:`FAST_CELL_TIMEOUT_S` in fast mode, :data:`FULL_CELL_TIMEOUT_S`
    otherwise) and the kernel ``start_timeout_s`` to start; else
    :class:`NotebookTimeout` names the notebook and the cell.
    """
    info = get_notebook(name)
    if not info.ipynb_path.exists():
        raise ValueError(f"notebook {info.name}: {info.ipynb_path} does not exist")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fig_dir = figures_path(out / "figures" if figures_dir is None else figures_dir)
    params = {"fast": bool(fast)}
    params.update(parameters or {})
    params["figures_dir"] = str(fig_dir)
    if info.number >= "07" and (fast or info.number not in OWN_RUNS_IN_FULL_MODE):
        params.setdefault("runs_dir", str(out / "runs"))
    output = out / info.ipynb_path.name
    if timeout_s is None:
        timeout_s = FAST_CELL_TIMEOUT_S if fast else FULL_CELL_TIMEOUT_S
    seconds = execute(info.ipynb_path, output, params, name=info.name, kernel_name=kernel_name,
                      cell_timeout_s=timeout_s, start_timeout_s=start_timeout_s, log_output=log_output)
    json_path = fig_dir / f"{info.name}.json"
    if not json_path.exists():
        raise ValueError(f"notebook {info.name}: ran but wrote no {json_path}")
    numbers = json.loads(json_path.read_text())
    return NotebookRun(info.name, output, json_path, numbers, seconds)


def _fmt(x):
    """A number as the README shows it: 1 decimal from 1000 up, 2 from 10, 3 below."""
    if isinstance(x, float):
        return f"{x:.1f}" if abs(x) >= 1000 else f"{x:.2f}" if abs(x) >= 10 else f"{x:.3f}"
    return "" if x is None else x


def readme_table(figures_dir=None) -> str:
    """Markdown rows for the README: notebook, thesis section, figures, headline (thesis vs ours)."""
    fig_dir = FIGURES_DIR if figures_dir is None else Path(figures_dir)
    rows = ["| notebook | thesis section | figures | headline | thesis | ours |",
            "|---|---|---|---|---|---|"]
    for info in NOTEBOOKS:
        path = fig_dir / f"{info.name}.json"
        heads = []
        if path.exists():
            data = json.loads(path.read_text())
            heads = data.get("headline", [])
            heads = [heads] if isinstance(heads, dict) else heads
        if not heads:
            heads = [{"label": "(not run)", "thesis": "", "ours": "", "unit": ""}]
        for h in heads:
            unit = h.get("unit") or ""

            def cell(x):
                num = isinstance(x, (int, float)) and not isinstance(x, bool)
                return f"{_fmt(x)} {unit}".strip() if num else _fmt(x)

            rows.append(f"| {info.name} | {info.section} | {info.figures} | {h.get('label')} | "
                        f"{cell(h.get('thesis'))} | {cell(h.get('ours'))} |")
    return "\n".join(rows)


# ---------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------

def _print_json(obj) -> None:
    print(json.dumps(obj, default=float, allow_nan=False))


def main(argv=None) -> int:
    """``[--full] [--only NN ...] [--out DIR] [--figures DIR] [--check] [--table] [--verbose] [--json]``."""
    p = argparse.ArgumentParser(prog="tools/notebooks.py", description="Execute notebooks/NN_*.ipynb in order "
                                "with papermill into notebooks/_executed/ (fast parameters unless --full; --full "
                                "refreshes figures/).")
    p.add_argument("--full", action="store_true", help="thesis-sized parameters; figures go to figures/")
    p.add_argument("--only", nargs="+", metavar="NN", help="only these notebooks (numbers or names)")
    p.add_argument("--out", metavar="DIR", help="folder for executed notebooks (default notebooks/_executed)")
    p.add_argument("--figures", metavar="DIR",
                   help="folder for figures and JSON (default: figures/ with --full, else OUT/figures)")
    p.add_argument("--check", action="store_true", help="only check that .py/.ipynb pairs are in sync")
    p.add_argument("--table", action="store_true", help="print the README table from the JSON numbers")
    p.add_argument("--verbose", action="store_true", help="stream the notebooks' output")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    args = p.parse_args(argv)
    try:
        if args.check:
            problems = sync_check(args.only)
            if args.json:
                _print_json({"problems": problems})
            else:
                print("\n".join(problems) if problems else "all notebook pairs in sync and without outputs")
            return 1 if problems else 0
        if args.table:
            print(readme_table(args.figures))
            return 0
        infos = NOTEBOOKS if not args.only else [get_notebook(k) for k in args.only]
    except ValueError as exc:  # an unknown notebook: one line, no traceback
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else EXECUTED_DIR
    figures = args.figures if args.figures else (FIGURES_DIR if args.full else out / "figures")
    results, failed = [], 0
    for info in infos:
        print(f"[notebooks] {info.name} ({'full' if args.full else 'fast'}) ...", file=sys.stderr, flush=True)
        try:
            run = run_notebook(info.name, out, figures_dir=figures, fast=not args.full,
                               log_output=args.verbose)
            results.append({"name": info.name, "seconds": round(run.seconds, 1),
                            "output": str(run.output_path), "json": str(run.json_path),
                            "headline": run.numbers.get("headline")})
            print(f"[notebooks] {info.name} done in {run.seconds:.1f} s", file=sys.stderr, flush=True)
        except Exception as exc:  # report every notebook, then fail at the end
            failed += 1
            results.append({"name": info.name, "error": f"{type(exc).__name__}: {str(exc)[:2000]}"})
            print(f"[notebooks] {info.name} FAILED: {type(exc).__name__}: {str(exc)[:2000]}",
                  file=sys.stderr, flush=True)
    if args.json:
        _print_json({"figures_dir": str(figures), "results": results, "failed": failed})
    else:
        for r in results:
            print(f"{r['name']}: " + (f"{r['seconds']} s -> {r['output']}" if "error" not in r
                                      else f"FAILED {r['error'].splitlines()[0]}"))
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
