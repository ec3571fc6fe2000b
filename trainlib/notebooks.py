"""The ordered notebooks that reproduce thesis chapter 3, and the machinery to run them.

Each notebook ``notebooks/NN_name.ipynb`` is paired with a jupytext percent
script ``notebooks/NN_name.py`` (the readable diff); the ``.ipynb`` is committed
without outputs.  Every notebook has a cell tagged ``parameters`` (``fast``,
``figures_dir`` and its own sizes) so papermill can shrink it, writes its
figures into ``figures_dir`` (the repository's ``figures/`` by default) and its
key numbers into ``figures_dir/NN_name.json``.

Only a full run (``make notebooks``, ``python -m trainlib notebooks --full``)
writes the tracked ``figures/``.  Every other run writes into ignored folders:
``python -m trainlib notebooks`` (fast mode) into ``notebooks/_executed/``, and a
notebook run by hand in JupyterLab or by papermill with ``figures_dir=None`` into
``notebooks/_executed/figures/`` (:data:`DEFAULT_OUT_DIR`), so trying a notebook
never overwrites the committed results.  The runner has a kernel start timeout
and a per-cell timeout and names the notebook and cell that exceeded it.

This module also holds the few helpers the notebooks share (saving numbers and
figures, running an experiment, a rollout split into reward terms) (the route maps
live in ``trainlib.plots.route``, the smoothing study in ``trainlib.route``), so that no notebook carries logic the tests cannot reach.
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
"""The tracked figures and JSON numbers; only full runs (``make notebooks``) write here."""
DEFAULT_OUT_DIR = EXECUTED_DIR / "figures"
"""Where a notebook writes when ``figures_dir`` is None (JupyterLab, plain papermill): ignored by git."""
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
                 ("trainlib.readers", "trainlib.segmentation")),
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
    NotebookInfo("14", "general_policy", "One policy for every route", "beyond (limitation 3)",
                 "generated routes, gap histogram", ("trainlib.generator", "trainlib.general", "trainlib.general_training", "trainlib.optimal")),
    NotebookInfo("15", "hyperparameter_study", "Hyper-parameter study", "beyond (limitation 4)",
                 "optimisation history, importances", ("trainlib.study",) + _RL),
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
    """The folder a notebook writes into (created): ``figures_dir``, or the ignored :data:`DEFAULT_OUT_DIR`.

    The tracked ``figures/`` is written only when passed explicitly (``make notebooks`` does).
    """
    path = DEFAULT_OUT_DIR if figures_dir in (None, "") else Path(figures_dir)
    path.mkdir(parents=True, exist_ok=True)
    return path


def _jsonable(obj):
    if isinstance(obj, str) and obj.startswith(str(REPO_DIR) + os.sep):
        return os.path.relpath(obj, REPO_DIR)          # no machine-specific paths in committed JSON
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
    """Write a notebook's key numbers to ``figures_dir/NAME.json``.

    numpy values become plain JSON, NaN/inf become null, and paths inside the
    repository are written relative to it.
    """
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


def figure_png(fig, dpi: int = 90) -> bytes:
    """A matplotlib figure as PNG bytes; the figure is closed (so the inline backend shows it only once)."""
    import io

    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


class SliderFigure:
    """A figure drawn for a control's value, redrawn in place whenever the control moves.

    Made by :func:`slider_figure`; ``png`` is the latest drawing, ``value`` the value it shows.
    """

    def __init__(self, draw, control, handle=None):
        self.draw, self.control, self.handle = draw, control, handle
        self.value = control.value
        self.png = figure_png(draw(control.value))
        self.error: str | None = None

    def _changed(self, change) -> None:
        import traceback

        try:
            png = figure_png(self.draw(change["new"]))
        except Exception:  # shown instead of the figure: a callback's exception is otherwise lost
            self.error = traceback.format_exc()
            if self.handle is not None:
                from IPython.display import Pretty

                self.handle.update(Pretty(self.error))
            return
        self.value, self.png, self.error = change["new"], png, None
        if self.handle is not None:
            from IPython.display import Image

            self.handle.update(Image(data=png))


def slider_figure(draw, control) -> SliderFigure:
    """Show ``draw(control.value)`` (a matplotlib Figure) as an ordinary image output, the control below it.

    The image is a plain PNG output, so a papermill run or a saved and reopened
    notebook shows the default figure even where no kernel drives the widget; in a
    live kernel each move of the control replaces that image in place (a display id
    updated from the control's callback).  Outside IPython nothing is displayed.
    """
    try:
        from IPython import get_ipython
        from IPython.display import Image, display
    except ImportError:  # pragma: no cover - IPython ships with the notebooks extra
        get_ipython = None
    live = get_ipython is not None and get_ipython() is not None
    sf = SliderFigure(draw, control)
    if live:
        sf.handle = display(Image(data=sf.png), display_id=True)
        display(control)
    control.observe(sf._changed, names="value")
    return sf


def show_image(path) -> None:
    """Display a PNG inside a notebook (no-op outside IPython)."""
    try:
        from IPython import get_ipython
        from IPython.display import Image, display
    except ImportError:  # pragma: no cover
        return
    if get_ipython() is not None:
        display(Image(filename=str(path)))


def rollout(env, actions, mass_kg: float | None = None) -> dict:
    """Drive ``env`` (a :class:`trainlib.env.TrainPowerEnv`) through a fixed list of actions, one per segment.

    Returns the reward split into the terms of thesis Eq. (33): ``base`` = sum of
    c_frac r_base, ``punish`` = sum of c_frac r_punish, ``goal`` = r_goal, ``total``;
    the counts of each punishment, arrival, energy and the per-segment infos.
    Boundary noise is off and the mass nominal unless ``mass_kg`` is given.
    """
    acts = [int(a) for a in np.asarray(actions).ravel()]
    if len(acts) != env.n_segments:
        raise ValueError(f"rollout: {len(acts)} actions for {env.n_segments} segments")
    env.reset(options={"mass_kg": mass_kg, "noise": False})
    total, infos = 0.0, []
    for a in acts:
        _, r, done, _, info = env.step(a)
        total += r
        infos.append(info)
    if not done:  # pragma: no cover - guaranteed by the action count
        raise ValueError("rollout: episode did not end after the last segment")
    base = float(sum(i["c_frac"] * i["r_base"] for i in infos))
    punish = float(sum(i["c_frac"] * i["r_punish"] for i in infos))
    goal = float(sum(i["r_goal"] for i in infos))
    return {"total": float(total), "base": base, "punish": punish, "goal": goal,
            "not_on_schedule": int(sum(i["not_on_schedule"] for i in infos)),
            "already_late": int(sum(i["already_late"] for i in infos)),
            "speed_violated": int(sum(i["speed_violated"] for i in infos)),
            "arrival_s": float(infos[-1]["time_s"]), "energy_kwh": float(infos[-1]["energy_j"]) / 3.6e6,
            "levels_kw": [float(i["power_kw"]) for i in infos], "infos": infos}


def levels_to_actions(params, levels_kw) -> list[int]:
    """Indices of power levels given in kW (each must be one of ``params.power_levels_kw``)."""
    lv = np.asarray(params.power_levels_kw, float)
    out = []
    for i, p in enumerate(np.asarray(levels_kw, float).ravel()):
        hit = np.flatnonzero(np.isclose(lv, p))
        if not hit.size:
            raise ValueError(f"levels_kw[{i}] = {p} kW is not a power level {tuple(lv)}")
        out.append(int(hit[0]))
    return out


def rl_budget(fast: bool, episodes: int | None = None, eval_every: int | None = None) -> dict:
    """Overrides of an experiment config: tiny in fast mode (60 episodes, evaluation every 5), else the config's."""
    out = {"episodes": 60, "eval_every": 5} if fast else {}
    if episodes is not None:
        out["episodes"] = int(episodes)
    if eval_every is not None:
        out["eval_every"] = int(eval_every)
    return out


def runs_path(runs_dir=None, fast: bool = True) -> Path:
    """Where the notebooks' training runs go: ``runs_dir`` or runs/notebooks[_fast] (ignored by git)."""
    path = REPO_DIR / "runs" / ("notebooks_fast" if fast else "notebooks") if runs_dir in (None, "") \
        else Path(runs_dir)
    path.mkdir(parents=True, exist_ok=True)
    return path


def first_episode_at_least(history: dict, level: float) -> int | None:
    """First episode whose greedy evaluation reward reaches ``level`` (None if never)."""
    ev = np.asarray(history["eval_reward"], float)
    hit = np.flatnonzero(np.isfinite(ev) & (ev >= level))
    return int(np.asarray(history["episode"])[hit[0]]) if hit.size else None


def run_experiment(config: str, runs_dir, *, overrides: dict | None = None, seed: int = 0,
                   reference=None, figures_dir=None, prefix: str | None = None, reuse: bool = True,
                   env_overrides: dict | None = None) -> dict:
    """Train one experiment of ``configs/CONFIG.toml`` (thesis 3.6-3.10) and collect its key numbers.

    ``overrides`` change TrainConfig fields (e.g. :func:`rl_budget`; ``route`` and
    ``route_sigma_m`` train on another route), ``env_overrides`` EnvConfig fields
    (e.g. ``t_max_s``); ``reference`` is a
    previous :func:`run_experiment` result (or run folder) whose curves are overlaid.
    The run's loss/reward and trip figures are copied into ``figures_dir`` as
    ``PREFIX_loss_reward.png`` and ``PREFIX_trip.png``.  Returns the numbers (JSON-able),
    with ``run_dir``, ``history`` (arrays) and ``figures`` besides.

    With ``reuse`` a finished run folder written by the same configuration (its
    config.json equal to this one) is read instead of trained again: training is
    seeded, so the result would be identical (notebooks share the baseline runs).
    """
    import shutil

    from .training import CONFIG_DIR, load_config, read_history, train

    path = Path(config) if str(config).endswith(".toml") else CONFIG_DIR / f"{config}.toml"
    cfg = load_config(path)
    changes = dict(overrides or {})
    changes["seed"] = int(seed)
    if env_overrides:
        changes["env"] = cfg.env.replace(**env_overrides)
    changes.setdefault("checkpoint_every", max(int(changes.get("episodes", cfg.episodes)), 1))
    cfg = cfg.replace(**changes)
    tag = "" if cfg.route == "default" else "_" + Path(str(cfg.route)).stem
    out = Path(runs_dir) / f"{cfg.name}{tag}_s{cfg.seed}_{cfg.episodes}ep"
    ref_dir = reference["run_dir"] if isinstance(reference, dict) else reference
    summary = None
    if reuse and (out / "summary.json").exists() and (out / "config.json").exists() and \
            (out / "figures" / "loss_reward.png").exists():
        same = json.loads((out / "config.json").read_text()) == \
            json.loads(json.dumps(cfg.to_dict(), default=float))
        if same:
            summary = json.loads((out / "summary.json").read_text())
            if ref_dir is not None:      # redraw the curves against this reference
                from .plots.training import plot_learning_curves

                plot_learning_curves(read_history(out / "history.csv"), out / "figures" / "loss_reward.png",
                                     reference=read_history(Path(ref_dir) / "history.csv"), title=cfg.name)
    if summary is None:
        summary = train(cfg, out, progress=False, reference_dir=ref_dir)
    history = read_history(out / "history.csv")
    ev = summary["eval"]
    levels = [float(v) for v in ev["levels_kw"]]
    valid = len(levels) == summary["n_segments"] and all(
        any(math.isclose(v, p) for p in cfg.params.power_levels_kw) for v in levels)
    t_max = cfg.env.t_max_s
    numbers = {
        "config": cfg.name, "episodes": cfg.episodes, "seed": cfg.seed, "n_segments": summary["n_segments"],
        "obs_dim": summary["obs_dim"], "reward": cfg.env.reward, "state": cfg.env.state,
        "lookahead": cfg.env.lookahead, "segmentation": cfg.env.segmentation,
        "best_eval_reward": summary["best_eval_reward"], "selected_eval_reward": summary["selected_eval_reward"],
        "selected_episode": summary["selected_episode"], "final_eval_reward": summary["final_eval_reward"],
        "final_loss": float(np.nanmean(history["loss"][-max(1, len(history["loss"]) // 10):]))
        if np.isfinite(history["loss"]).any() else None,
        "first_on_time_episode": first_episode_at_least(history, 1.0),
        "eval_reward": ev["reward"], "arrival_s": ev["arrival_s"], "energy_kwh": ev["energy_kwh"],
        "in_window": bool(cfg.env.early_fraction * t_max <= ev["arrival_s"] <= t_max),
        "punishments": int(ev["not_on_schedule"] + ev["already_late"] + ev["speed_violated"]),
        "levels_kw": levels, "schedule_valid": bool(valid),
        "training_rewards_finite": bool(np.all(np.isfinite(history["reward"]))),
        "wall_s": summary["wall_s"],
    }
    figs = []
    prefix = prefix or cfg.name
    for name in ("loss_reward.png", "trip.png"):
        src = out / "figures" / name
        if src.exists():
            dst = figures_path(figures_dir) / f"{prefix}_{name}"
            shutil.copyfile(src, dst)
            figs.append(str(dst.name))
    return {**numbers, "figures": figs, "run_dir": str(out), "history": history}


def run_comparison(reference, experiments, runs_dir, *, overrides: dict | None = None, seed: int = 0,
                   figures_dir=None, prefix: str = "") -> tuple[dict, dict]:
    """Train a reference experiment and each experiment against it; print one table row each.

    ``reference`` and every entry of ``experiments`` are ``(config name, thesis figure, thesis best
    reward or None)``; figures are written as ``{prefix}_{config name}_*``.  Returns the reference
    result and a dict of results by config name (see :func:`run_experiment`).
    """
    def run(name, ref=None):
        return run_experiment(name, runs_dir, overrides=overrides, seed=seed, reference=ref,
                              figures_dir=figures_dir, prefix=f"{prefix}_{name}")

    ref = run(reference[0])
    results = {name: run(name, ref) for name, _, _ in experiments}
    print(f"{'experiment':26s} {'segments':>8s} {'best R':>7s} {'thesis':>7s} {'first on time':>13s} "
          f"{'arrival s':>9s} {'kWh':>7s}")
    for name, _, thesis in [reference] + list(experiments):
        r = ref if name == reference[0] else results[name]
        print(f"{name:26s} {r['n_segments']:8d} {r['best_eval_reward']:7.3f} {thesis if thesis else '-':>7} "
              f"{str(r['first_on_time_episode']):>13s} {r['arrival_s']:9.0f} {r['energy_kwh']:7.1f}")
    return ref, results


def load_numbers(name: str, figures_dir=None) -> dict | None:
    """The JSON numbers an earlier notebook wrote into ``figures_dir`` (None if it has not run)."""
    path = (DEFAULT_OUT_DIR if figures_dir in (None, "") else Path(figures_dir)) / f"{Path(name).stem}.json"
    return json.loads(path.read_text()) if path.exists() else None


def experiment_numbers(result: dict) -> dict:
    """The JSON-able part of a :func:`run_experiment` result (drops the history arrays)."""
    return {k: v for k, v in result.items() if k != "history"}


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
    import subprocess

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


LAB_POST_SAVE_HOOK = "trainlib.notebooks.lab_post_save"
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
    import subprocess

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
    if info.number >= "07":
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
