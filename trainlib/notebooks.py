"""Helpers the thesis notebooks share, so that no notebook carries logic the tests cannot reach.

Each notebook ``notebooks/NN_name.ipynb`` (paired with a jupytext percent script
``notebooks/NN_name.py``) has a ``parameters`` cell (``fast``, ``figures_dir`` and its own
sizes), writes its figures into ``figures_dir`` and its key numbers into
``figures_dir/NN_name.json`` with the helpers here (saving numbers and figures, running an
experiment, a rollout split into reward terms; the route maps live in ``trainlib.plots.route``,
the smoothing study in ``trainlib.route``).

A notebook run by hand in JupyterLab or by papermill with ``figures_dir=None`` writes into the
ignored ``notebooks/_executed/figures/`` (:data:`DEFAULT_OUT_DIR`), so trying a notebook never
overwrites the committed results; only a full run of the runner (``make notebooks``,
``python tools/notebooks.py --full``) writes the tracked ``figures/``.  The runner, the pair
check, the JupyterLab save hook and the README table are tools, in ``tools/notebooks.py``.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from .env import PUNISHMENTS, arrived_in_window
from .env import rollout as env_rollout
from .physics import simulate_trip
from .plots import save
from .plots.training import plot_learning_curves, plot_trip_profile

REPO_DIR = Path(__file__).resolve().parent.parent
NOTEBOOKS_DIR = REPO_DIR / "notebooks"
"""Folder holding the paired ``NN_name.py`` / ``NN_name.ipynb`` notebooks."""
EXECUTED_DIR = NOTEBOOKS_DIR / "_executed"
"""Ignored folder that receives executed notebooks (see .gitignore)."""
FIGURES_DIR = REPO_DIR / "figures"
"""The tracked figures and JSON numbers; only full runs (``make notebooks``) write here."""
DEFAULT_OUT_DIR = EXECUTED_DIR / "figures"
"""Where a notebook writes when ``figures_dir`` is None (JupyterLab, plain papermill): ignored by git."""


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
    _write_atomic(path, (json.dumps(_jsonable(numbers), indent=1, allow_nan=False) + "\n").encode())
    return path


def _write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename: a reader (another notebook
    writing the same ignored folder) never sees half a file."""
    from .fileio import atomic_write_bytes

    atomic_write_bytes(path, data)


def save_figure(fig, filename: str, figures_dir=None, dpi: int = 120) -> Path:
    """Write a figure as PNG (tight bounding box) into the figures folder and close it; return the path.

    The notebook shows the Figure itself afterwards (the cell's last expression ``fig``, or
    :func:`show`): a closed figure still displays, and is shown only once, from the PNG just written
    (:func:`save_rendered`), so it is drawn once, not twice.
    """
    return save_rendered(fig, figures_path(figures_dir) / filename, dpi=dpi, bbox_inches="tight")


_PNG_ATTR = "_trainlib_png"


def save_rendered(fig, path, dpi: int = 120, **savefig_kw) -> Path:
    """:func:`trainlib.plots.save`, drawing the figure once: the PNG bytes written to ``path`` stay on the
    figure, and in IPython the figure is displayed from them (same pixels, at the size the inline
    backend would show) instead of being drawn again.  Outside IPython it is just ``save``."""
    import io

    import matplotlib.pyplot as plt

    path = Path(path)
    if path.suffix.lower() != ".png":
        return save(fig, path, dpi=dpi, **savefig_kw)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, **savefig_kw)
    path.parent.mkdir(parents=True, exist_ok=True)
    _write_atomic(path, buf.getvalue())
    setattr(fig, _PNG_ATTR, (buf.getvalue(), dpi))
    plt.close(fig)
    _display_rendered_pngs()
    return path


def _display_rendered_pngs() -> None:
    """Make IPython's PNG formatter show a figure from its :func:`save_rendered` bytes when it has them
    (any other figure as before).  Installed at the first save, after the inline backend has registered
    its own formatter, which it wraps."""
    try:
        from IPython import get_ipython
    except ImportError:  # pragma: no cover - IPython ships with the notebooks extra
        return
    ip = get_ipython()
    if ip is None:
        return
    from matplotlib.figure import Figure

    fmt = ip.display_formatter.formatters["image/png"]
    try:
        drawn = fmt.lookup_by_type(Figure)
    except KeyError:
        drawn = None
    if getattr(drawn, "rendered_png", False):
        return

    def png(fig):
        cached = getattr(fig, _PNG_ATTR, None)
        if cached is None:
            return drawn(fig) if drawn is not None else None
        data, dpi = cached
        width_px = int.from_bytes(data[16:20], "big")                    # the PNG header's IHDR width
        return data, {"width": max(1, round(width_px * fig.dpi / dpi))}

    png.rendered_png = True
    fmt.for_type(Figure, png)


def headline(label: str, thesis, ours, unit: str = "") -> dict:
    """One row of the README table: what the thesis reports next to what we get."""
    return {"label": label, "thesis": thesis, "ours": ours, "unit": unit}


def show(widget) -> None:
    """Display a widget or a matplotlib Figure in a notebook; a no-op outside IPython (headless-safe, never blocks)."""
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


def rollout(env, actions, mass_kg: float | None = None) -> dict:
    """:func:`trainlib.env.rollout` of a fixed list of actions, one per segment, as the reward terms of Eq. (33).

    ``base`` = sum of c_frac r_base, ``punish`` = sum of c_frac r_punish, ``goal`` = r_goal, ``total``;
    the counts of each punishment, arrival, energy and the per-segment infos (:meth:`trainlib.env.Rollout.reward_terms`).
    Boundary noise is off and the mass nominal unless ``mass_kg`` is given.
    """
    return env_rollout(env, actions, mass_kg).reward_terms()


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
    """Overrides of an experiment config: tiny in fast mode (6 episodes, evaluation every 3), else the config's."""
    out = {"episodes": 6, "eval_every": 3} if fast else {}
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
    The run's loss/reward curves and its selected model's trip are drawn and written into ``figures_dir`` as
    ``PREFIX_loss_reward.png`` and ``PREFIX_trip.png``.  Returns the numbers (JSON-able),
    with ``run_dir``, ``history`` (arrays), ``figures`` (the file names) and ``plots`` (the two
    matplotlib Figures, closed, for the notebook to show) besides.

    With ``reuse`` a finished run folder written by the same configuration (its
    config.json equal to this one) is read instead of trained again: training is
    seeded, so the result would be identical (notebooks share the baseline runs).  A lock file beside
    the run folder makes a second notebook (or process) that needs the same run wait for the first
    and then read it.
    """
    from filelock import FileLock

    from .training import CONFIG_DIR, load_config, load_run, read_history, train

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
    out.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(str(out.parent / f".{out.name}.lock")):   # notebooks run side by side train a shared run once
        if reuse and (out / "summary.json").exists() and (out / "config.json").exists():
            same = json.loads((out / "config.json").read_text()) == \
                json.loads(json.dumps(cfg.to_dict(), default=float))
            if same:
                summary = json.loads((out / "summary.json").read_text())
        if summary is None:                  # the figures are drawn below, for the notebook
            summary = train(cfg, out, progress=False, reference_dir=ref_dir, figures=False)
    history = read_history(out / "history.csv")
    ev = summary["eval"]
    levels = [float(v) for v in ev["levels_kw"]]
    valid = len(levels) == summary["n_segments"] and all(
        any(math.isclose(v, p) for p in cfg.params.power_levels_kw) for v in levels)
    t_max = cfg.env.t_max_s
    numbers = {
        "config": cfg.name, "episodes": cfg.episodes, "seed": cfg.seed, "n_segments": summary["n_segments"],
        "obs_dim": summary["obs_dim"], "reward": cfg.env.reward, "state": cfg.env.state,
        "lookahead": cfg.env.lookahead, "segmentation": cfg.env.segmentation.strategy,
        "best_eval_reward": summary["best_eval_reward"], "selected_eval_reward": summary["selected_eval_reward"],
        "selected_episode": summary["selected_episode"], "final_eval_reward": summary["final_eval_reward"],
        "final_loss": float(np.nanmean(history["loss"][-max(1, len(history["loss"]) // 10):]))
        if np.isfinite(history["loss"]).any() else None,
        "first_on_time_episode": first_episode_at_least(history, 1.0),
        "eval_reward": ev["reward"], "arrival_s": ev["arrival_s"], "energy_kwh": ev["energy_kwh"],
        "in_window": arrived_in_window(ev["arrival_s"], cfg.env),
        "punishments": int(sum(ev[k] for k in PUNISHMENTS)),
        "levels_kw": levels, "schedule_valid": bool(valid),
        "training_rewards_finite": bool(np.all(np.isfinite(history["reward"]))),
        "wall_s": summary["wall_s"],
    }
    ref_path = Path(ref_dir) / "history.csv" if ref_dir is not None else None
    run = load_run(out)
    trip = simulate_trip(run.route, np.asarray(levels) * 1000.0, cfg.params, t_max_s=t_max,
                         boundaries_m=run.boundaries_m)
    plots = {"loss_reward": plot_learning_curves(history, title=cfg.name,
                                                 reference=read_history(ref_path) if ref_path and ref_path.exists()
                                                 else None),
             "trip": plot_trip_profile(trip, route=run.route, t_max_s=t_max, title=f"{cfg.name}: selected model")}
    prefix = prefix or cfg.name
    figs = [save_rendered(fig, figures_path(figures_dir) / f"{prefix}_{name}.png").name for name, fig in plots.items()]
    return {**numbers, "figures": figs, "run_dir": str(out), "history": history, "plots": plots}


def run_comparison(reference, experiments, runs_dir, *, overrides: dict | None = None, seed: int = 0,
                   figures_dir=None, prefix: str = "") -> tuple[dict, dict]:
    """Train a reference experiment and each experiment against it (its curves overlaid in grey).

    ``reference`` and every entry of ``experiments`` are ``(config name, thesis figure, thesis best
    reward or None)``; figures are written as ``{prefix}_{config name}_*``.  Returns the reference
    result and a dict of results by config name (see :func:`run_experiment`, and
    :func:`experiment_table` for the table).
    """
    def run(name, ref=None):
        return run_experiment(name, runs_dir, overrides=overrides, seed=seed, reference=ref,
                              figures_dir=figures_dir, prefix=f"{prefix}_{name}")

    ref = run(reference[0])
    results = {name: run(name, ref) for name, _, _ in experiments}
    return ref, results


def experiment_table(results: dict, thesis: dict | None = None):
    """A pandas DataFrame with one row per :func:`run_experiment` result (``results``: name -> result):
    segments, episodes, best evaluation reward beside the thesis's (``thesis``: name -> value or None),
    first episode on time, and the selected model's arrival, energy and punished segments."""
    import pandas as pd

    thesis = thesis or {}
    rows = {name: {"segments": r["n_segments"], "episodes": r["episodes"], "best_reward": r["best_eval_reward"],
                   "thesis_best_reward": thesis.get(name), "first_on_time_episode": r["first_on_time_episode"],
                   "arrival_s": r["arrival_s"], "energy_kwh": r["energy_kwh"], "punishments": r["punishments"]}
            for name, r in results.items()}
    return pd.DataFrame.from_dict(rows, orient="index").rename_axis("experiment").round(3)


def load_numbers(name: str, figures_dir=None) -> dict | None:
    """The JSON numbers an earlier notebook wrote into ``figures_dir`` (None if it has not run)."""
    path = (DEFAULT_OUT_DIR if figures_dir in (None, "") else Path(figures_dir)) / f"{Path(name).stem}.json"
    return json.loads(path.read_text()) if path.exists() else None


def experiment_numbers(result: dict) -> dict:
    """The JSON-able part of a :func:`run_experiment` result (drops the history arrays and the Figures)."""
    return {k: v for k, v in result.items() if k not in ("history", "plots")}
