"""The ordered notebooks that reproduce thesis chapter 3, and the machinery to run them.

Each notebook ``notebooks/NN_name.ipynb`` is paired with a jupytext percent
script ``notebooks/NN_name.py`` (the readable diff); the ``.ipynb`` is committed
without outputs.  Every notebook has a cell tagged ``parameters`` (``fast``,
``figures_dir`` and its own sizes) so papermill can shrink it, writes its
figures into ``figures_dir`` (the repository's ``figures/`` by default) and its
key numbers into ``figures_dir/NN_name.json``.

``python -m trainlib notebooks`` executes them with papermill into the ignored
folder ``notebooks/_executed/`` (fast mode, figures kept beside the executed
notebooks); ``--full`` runs the thesis-sized experiments and refreshes
``figures/``.

This module also holds the few helpers the notebooks share (saving numbers and
figures, the route maps of thesis Figs. 11 and 13, the smoothing figure and
roughness of Fig. 12) so that no notebook carries logic the tests cannot reach.
"""
from __future__ import annotations

import importlib.util
import json
import math
import os
import sys
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO_DIR = Path(__file__).resolve().parent.parent
NOTEBOOKS_DIR = REPO_DIR / "notebooks"
"""Folder holding the paired ``NN_name.py`` / ``NN_name.ipynb`` notebooks."""
EXECUTED_DIR = NOTEBOOKS_DIR / "_executed"
"""Ignored folder that receives executed notebooks (see .gitignore)."""
FIGURES_DIR = REPO_DIR / "figures"
"""Default destination of the notebooks' figures and JSON numbers."""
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
    requires: tuple[str, ...]
    """trainlib modules it needs (a notebook whose module is missing cannot run yet)."""

    @property
    def name(self) -> str:
        return f"{self.number}_{self.slug}"

    @property
    def py_path(self) -> Path:
        return NOTEBOOKS_DIR / f"{self.name}.py"

    @property
    def ipynb_path(self) -> Path:
        return NOTEBOOKS_DIR / f"{self.name}.ipynb"

    def missing_modules(self) -> list[str]:
        """Required trainlib modules that cannot be imported (not written yet)."""
        return [m for m in self.requires if importlib.util.find_spec(m) is None]


_RL = ("trainlib.env", "trainlib.dqn", "trainlib.training", "trainlib.plots.training")

NOTEBOOKS: tuple[NotebookInfo, ...] = (
    NotebookInfo("01", "route_map", "Route map", "3.1", "Figs. 11, 13", ("trainlib.readers",)),
    NotebookInfo("02", "height_smoothing", "Height smoothing", "3.1", "Fig. 12", ("trainlib.readers",)),
    NotebookInfo("03", "train_simulation", "Train simulation", "3.2", "Fig. 14",
                 ("trainlib.readers", "trainlib.plots.trip")),
    NotebookInfo("04", "resistance_estimation", "Resistance estimation", "3.3", "Figs. 15-16",
                 ("trainlib.calibration", "trainlib.plots.calibration")),
    NotebookInfo("05", "route_segmentation", "Route segmentation", "3.4", "Figs. 17-19",
                 ("trainlib.readers", "trainlib.segmentation", "trainlib.plots.segmentation")),
    NotebookInfo("06", "reward_functions", "Reward functions", "3.5", "Eqs. 33-37",
                 ("trainlib.readers", "trainlib.segmentation", "trainlib.env")),
    NotebookInfo("07", "rl_baseline", "RL baseline", "3.6", "Figs. 20-21", ("trainlib.readers",) + _RL),
    NotebookInfo("08", "iteration1_state", "Iteration 1: state and simulation", "3.7", "Figs. 22-27",
                 ("trainlib.readers",) + _RL),
    NotebookInfo("09", "iteration2_energy_reward", "Iteration 2: energy reward", "3.8", "Figs. 28-29",
                 ("trainlib.readers",) + _RL),
    NotebookInfo("10", "iteration3_mass_dropout", "Iteration 3: mass, slope segments, dropout, soft updates",
                 "3.9", "Figs. 30-34", ("trainlib.readers",) + _RL),
    NotebookInfo("11", "iteration4_segmentation", "Iteration 4: three-stage segmentation", "3.10",
                 "Figs. 35-40", ("trainlib.readers",) + _RL),
    NotebookInfo("12", "evaluation", "Evaluation", "3.11", "energy-time curve, masses, table",
                 ("trainlib.readers", "trainlib.baselines", "trainlib.optimal") + _RL),
    NotebookInfo("13", "real_tracks", "Real tracks (TTOBench)", "beyond", "tracks",
                 ("trainlib.readers", "trainlib.baselines", "trainlib.optimal", "trainlib.segmentation")
                 + _RL),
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
# Helpers used inside the notebooks
# ---------------------------------------------------------------------------

def figures_path(figures_dir=None) -> Path:
    """The folder a notebook writes into (created): ``figures_dir`` or the repository's figures/."""
    path = FIGURES_DIR if figures_dir in (None, "") else Path(figures_dir)
    path.mkdir(parents=True, exist_ok=True)
    return path


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if math.isfinite(f) else None
    return obj


def save_numbers(name: str, numbers: dict, figures_dir=None) -> Path:
    """Write a notebook's key numbers to ``figures_dir/NAME.json`` (numpy values converted)."""
    path = figures_path(figures_dir) / f"{Path(name).stem}.json"
    path.write_text(json.dumps(_jsonable(numbers), indent=1, allow_nan=False) + "\n")
    return path


def save_figure(fig, filename: str, figures_dir=None, dpi: int = 120) -> Path:
    """Save a matplotlib figure as PNG into the figures folder and return its path."""
    path = figures_path(figures_dir) / filename
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    return path


def headline(label: str, thesis, ours, unit: str = "") -> dict:
    """One row of the README table: what the thesis reports next to what we get."""
    return {"label": label, "thesis": thesis, "ours": ours, "unit": unit}


def show(widget) -> None:
    """Display a widget in a notebook; a no-op outside IPython (headless-safe, never blocks)."""
    try:
        from IPython import get_ipython
        from IPython.display import display
    except ImportError:  # pragma: no cover - IPython ships with the notebooks extra
        return
    if get_ipython() is not None:
        display(widget)


def profile_roughness_m(elevation_m) -> float:
    """Roughness of a height profile on a uniform grid: RMS of its second difference, in m.

    ``sqrt(mean((h[k+1] - 2 h[k] + h[k-1])^2))``: zero for a straight line, and it
    falls as the Gaussian smoothing (thesis Eqs. 8-9) widens.
    """
    h = np.asarray(elevation_m, float)
    if h.ndim != 1 or h.size < 3:
        raise ValueError(f"elevation_m: need a 1-D profile of at least 3 points, got shape {h.shape}")
    return float(np.sqrt(np.mean(np.square(np.diff(h, 2)))))


def fit_deviation_m(route) -> float:
    """RMS difference between the raw elevation points and the smoothed profile at them, in m."""
    raw = route.raw
    return float(np.sqrt(np.mean(np.square(route.height_at(raw.distance_m) - raw.elevation_m))))


def smoothing_study(raw, sigmas_m, ds_m: float = 50.0) -> dict:
    """Build the route at each sigma (thesis 3.1, Fig. 12): roughness and fit deviation per sigma.

    Returns ``{"sigma_m": [...], "roughness_m": [...], "deviation_m": [...], "routes": [Route, ...]}``.
    """
    from .route import build_route

    sigmas = [float(s) for s in sigmas_m]
    if not sigmas or any(not (math.isfinite(s) and s > 0) for s in sigmas):
        raise ValueError(f"sigmas_m: need positive finite values, got {sigmas_m!r}")
    routes = [build_route(raw, sigma_m=s, ds_m=ds_m) for s in sigmas]
    return {"sigma_m": sigmas,
            "roughness_m": [profile_roughness_m(r.elevation_m) for r in routes],
            "deviation_m": [fit_deviation_m(r) for r in routes],
            "routes": routes}


def plot_smoothing(raw, routes, ax=None, highlight_sigma_m: float | None = 1000.0):
    """Thesis Fig. 12: raw elevation points and the smoothed profiles for several sigmas."""
    from .plots import use_agg_if_headless

    use_agg_if_headless()
    import matplotlib.pyplot as plt

    if ax is None:
        fig, ax = plt.subplots(figsize=(11, 4))
    else:
        fig = ax.figure
    ax.scatter(raw.distance_m / 1000.0, raw.elevation_m, s=3, c="0.6", label="raw points", zorder=1)
    cmap = plt.get_cmap("viridis")
    for i, r in enumerate(routes):
        lw = 2.2 if highlight_sigma_m is not None and r.sigma_m == highlight_sigma_m else 1.0
        ax.plot(r.x_m / 1000.0, r.elevation_m, lw=lw, color=cmap(i / max(len(routes) - 1, 1)),
                label=f"sigma = {r.sigma_m:g} m", zorder=2)
    ax.set_xlabel("distance along the route, km")
    ax.set_ylabel("height, m")
    ax.legend(loc="best", fontsize=8, ncol=2)
    ax.set_title("Height profile smoothing (thesis Fig. 12)")
    return fig


def route_map(raw, values, caption: str, colors=("blue", "green", "yellow", "orange", "red"),
              max_points: int = 4000, zoom_start: int = 8):
    """A folium map of the route's points coloured by ``values`` with a legend (thesis Figs. 11, 13).

    ``values`` has one entry per raw point (e.g. ``raw.elevation_m`` or the speed
    limit there in km/h).  At most ``max_points`` evenly spaced points are drawn.
    """
    import branca.colormap as cm
    import folium

    if raw.lat_deg is None or raw.lon_deg is None:
        raise ValueError(f"{raw.source}: route_map needs lat/lon for every point; this route has none")
    vals = np.asarray(values, float)
    if vals.shape != np.shape(raw.distance_m):
        raise ValueError(f"{raw.source}: values for the map must have one entry per point "
                         f"({np.size(raw.distance_m)}), got shape {vals.shape}")
    lat, lon = np.asarray(raw.lat_deg, float), np.asarray(raw.lon_deg, float)
    idx = np.unique(np.linspace(0, lat.size - 1, min(lat.size, max_points)).round().astype(int))
    lo, hi = float(np.min(vals)), float(np.max(vals))
    if hi <= lo:
        hi = lo + 1.0
    cmap = cm.LinearColormap(list(colors), vmin=lo, vmax=hi, caption=caption)
    fmap = folium.Map(location=[float(lat.mean()), float(lon.mean())], zoom_start=zoom_start,
                      tiles="OpenStreetMap")
    for i in idx:
        folium.CircleMarker([float(lat[i]), float(lon[i])], radius=3, weight=0, fill=True,
                            fill_opacity=0.9, fill_color=cmap(float(vals[i])),
                            tooltip=f"{raw.distance_m[i] / 1000:.2f} km: {vals[i]:.1f}").add_to(fmap)
    cmap.add_to(fmap)
    fmap.fit_bounds([[float(lat.min()), float(lon.min())], [float(lat.max()), float(lon.max())]])
    return fmap


# ---------------------------------------------------------------------------
# Pairing check
# ---------------------------------------------------------------------------

def _cells(nb) -> list[tuple[str, str, tuple[str, ...]]]:
    return [(c.cell_type, c.source.strip(), tuple(sorted(c.get("metadata", {}).get("tags", []))))
            for c in nb.cells]


def check_files(py_path, ipynb_path) -> list[str]:
    """Problems with one .py/.ipynb pair: missing file, cells out of sync, outputs left in the .ipynb."""
    import jupytext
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
        if c.cell_type == "code" and (c.get("outputs") or c.get("execution_count") is not None):
            problems.append(f"{ipynb_path.name}: cell {i} has outputs; commit it without outputs")
            break
    if not any("parameters" in t for _, _, t in b):
        problems.append(f"{ipynb_path.name}: no cell tagged 'parameters'")
    kernel = ipynb.metadata.get("kernelspec", {})
    if kernel.get("name") != KERNEL_NAME or kernel.get("language") != "python":
        problems.append(f"{ipynb_path.name}: kernelspec must be {KERNEL_NAME!r} (python), got {dict(kernel)!r}")
    return problems


def check_pair(info: NotebookInfo) -> list[str]:
    """Problems with one listed notebook's pair (see :func:`check_files`)."""
    return check_files(info.py_path, info.ipynb_path)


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


def run_notebook(name: str, out_dir, parameters: dict | None = None, *, figures_dir=None,
                 fast: bool = True, kernel_name: str | None = None, timeout_s: float | None = None,
                 log_output: bool = False) -> NotebookRun:
    """Execute one notebook with papermill into ``out_dir`` and return its JSON numbers.

    ``parameters`` override the notebook's ``parameters`` cell; ``fast`` and
    ``figures_dir`` (default ``out_dir/figures``) are always injected.  The
    kernel is the current interpreter (see :func:`_kernel`); the working
    directory is ``notebooks/``.
    """
    import papermill as pm

    info = get_notebook(name)
    missing = info.missing_modules()
    if missing:
        raise ValueError(f"notebook {info.name}: needs {', '.join(missing)}, which does not exist yet")
    if not info.ipynb_path.exists():
        raise ValueError(f"notebook {info.name}: {info.ipynb_path} does not exist")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fig_dir = figures_path(out / "figures" if figures_dir is None else figures_dir)
    params = {"fast": bool(fast)}
    params.update(parameters or {})
    params["figures_dir"] = str(fig_dir)
    output = out / info.ipynb_path.name
    t0 = time.perf_counter()
    with _kernel(kernel_name) as kname:
        pm.execute_notebook(str(info.ipynb_path), str(output), parameters=params, kernel_name=kname,
                            cwd=str(NOTEBOOKS_DIR), progress_bar=False, log_output=log_output,
                            execution_timeout=timeout_s)
    seconds = time.perf_counter() - t0
    json_path = fig_dir / f"{info.name}.json"
    if not json_path.exists():
        raise ValueError(f"notebook {info.name}: ran but wrote no {json_path}")
    numbers = json.loads(json_path.read_text())
    return NotebookRun(info.name, output, json_path, numbers, seconds)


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
            unit = f" {h.get('unit')}" if h.get("unit") else ""
            ours = h.get("ours")
            ours = f"{ours:.4g}" if isinstance(ours, float) else ours
            rows.append(f"| {info.name} | {info.section} | {info.figures} | {h.get('label')} | "
                        f"{h.get('thesis')}{unit if h.get('thesis') not in ('', None) else ''} | "
                        f"{ours}{unit if ours not in ('', None) else ''} |")
    return "\n".join(rows)


# ---------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------

def _cmd(args) -> int:
    from .cli import print_json

    if args.check:
        problems = sync_check(args.only)
        if args.json:
            print_json({"problems": problems})
        else:
            print("\n".join(problems) if problems else "all notebook pairs in sync and without outputs")
        return 1 if problems else 0
    if args.table:
        print(readme_table(args.figures))
        return 0
    infos = NOTEBOOKS if not args.only else [get_notebook(k) for k in args.only]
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
        print_json({"figures_dir": str(figures), "results": results, "failed": failed})
    else:
        for r in results:
            print(f"{r['name']}: " + (f"{r['seconds']} s -> {r['output']}" if "error" not in r
                                      else f"FAILED {r['error'].splitlines()[0]}"))
    return 1 if failed else 0


def register_cli(subparsers) -> None:
    """Add ``notebooks [--full] [--only NN ...] [--out DIR] [--figures DIR] [--check] [--table]``."""
    p = subparsers.add_parser("notebooks", help="execute the thesis notebooks with papermill",
                              description="Execute notebooks/NN_*.ipynb in order with papermill into "
                                          "notebooks/_executed/ (fast parameters unless --full; --full "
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
    p.set_defaults(func=_cmd)
