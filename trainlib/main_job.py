"""The main job (``make run``): train the final model on the default route and compare it (thesis 3.10-3.11).

``python -m trainlib main [--episodes N] [--config FILE]`` trains ``configs/final_shielded.toml``
(the project's final model: the thesis's final experiment with the time target in the dynamics and
model selection over three masses; 5000 episodes, N for a short demonstration; ``--config
configs/final.toml`` trains the thesis's own final experiment) into ``runs/main/`` and writes

* ``runs/main/recommendation.csv``: the driver's advice per segment beside the exact optimum;
* ``runs/main/comparison.json`` and ``figures/main_comparison.png``: the selected model against the
  constant-800 kW trip (thesis 3.11), the lowest constant power that is on time, and the exact
  optimum (:mod:`trainlib.optimal`) for the same segmentation and mass;
* ``figures/main_trip.png`` and ``figures/main_loss_reward.png`` (copies of the run's figures).

A folder that already holds a run is refused unless ``--resume`` (continue its checkpoint, e.g.
after ``make run`` was killed; a folder without a checkpoint starts fresh) or ``--overwrite``.
``--from-run RUN`` trains nothing and leaves RUN untouched: the comparison goes to ``--out``
(default ``runs/main_from_<RUN name>``) and the figures to its ``figures/`` unless ``--figures`` is
given, so the tracked ``figures/main_*.png`` are only rewritten by a training run or when asked.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from . import baselines
from .fileio import atomic_copy, atomic_write_text
from .plots import FIGURES_DIR, save
from .plots.training import plot_comparison
from .training import CONFIG_DIR, RUNS_DIR, format_recommendation, load_config, load_run, \
    recommend, train, write_recommendation_csv, write_run_figures

FINAL_CONFIG = CONFIG_DIR / "final_shielded.toml"


def compare(run, rec: dict) -> dict:
    """Energy and arrival of the model vs constant 800 kW, the best on-time constant and the optimum."""
    cfg = run.config
    t_max = cfg.env.t_max_s
    out = {"model": {"energy_kwh": rec["energy_kwh"], "arrival_s": rec["arrival_s"],
                     "punishments": rec["punishments"],
                     "in_window": bool(cfg.env.early_fraction * t_max <= rec["arrival_s"] <= t_max)}}
    c800 = baselines.constant_power(run.route, 800.0, cfg.params, t_max)
    out["constant_800kw"] = {"energy_kwh": float(c800["energy_kwh"]), "arrival_s": float(c800["arrival_s"])}
    try:
        best = baselines.best_constant_on_time(run.route, cfg.params, t_max)
        pick = best.get("crossing") or best.get("lowest_fine")
        if pick is not None:
            out["best_constant_on_time"] = {"power_kw": float(pick["power_kw"]), "energy_kwh": float(pick["energy_kwh"]),
                                            "arrival_s": float(pick["arrival_s"])}
        if best.get("lowest_level") is not None:
            lv = best["lowest_level"]
            out["lowest_level_on_time"] = {"power_kw": float(lv["power_kw"]), "energy_kwh": float(lv["energy_kwh"]),
                                           "arrival_s": float(lv["arrival_s"])}
    except ValueError as exc:
        out["best_constant_on_time"] = {"error": str(exc)}
    if rec.get("optimum"):
        out["optimum"] = {k: rec["optimum"][k] for k in ("energy_kwh", "arrival_s")}
    elif rec.get("optimum_error"):
        out["optimum"] = {"error": rec["optimum_error"]}
    e = rec["energy_kwh"]
    for key in ("constant_800kw", "best_constant_on_time", "lowest_level_on_time", "optimum"):
        ref = out.get(key, {}).get("energy_kwh")
        if ref:
            out[key]["model_saving_pct"] = 100.0 * (1.0 - e / ref)
    return out


def recommend_with_optimum(run, mass_kg=None) -> dict:
    """:func:`trainlib.training.recommend`; if the optimum cannot be computed, say why and go on."""
    try:
        return recommend(run, mass_kg, with_optimum=True)
    except ValueError as exc:
        rec = recommend(run, mass_kg, with_optimum=False)
        rec["optimum_error"] = str(exc)
        return rec


def main_job(episodes: int | None = None, out_dir=None, figures_dir=None, seed: int | None = None,
             from_run=None, config=None, resume: bool = False, overwrite: bool = False) -> dict:
    """Train (or, with ``from_run``, reuse a finished run directory of the final config) and compare.

    ``resume``: continue the checkpoint in the run folder (start fresh if it holds no run);
    ``overwrite``: replace the run it holds.  Without either, a folder holding a run is refused.
    """
    if resume and overwrite:
        raise ValueError("--resume and --overwrite exclude each other")
    config_path = Path(config) if config is not None else FINAL_CONFIG
    cfg = load_config(config_path)
    changes = {k: v for k, v in (("episodes", episodes), ("seed", seed)) if v is not None}
    cfg = cfg.replace(name="main", **changes)
    t0 = time.perf_counter()
    if from_run is not None:
        run_dir = Path(from_run)
        if not run_dir.is_dir():
            raise ValueError(f"--from-run {run_dir}: not a run folder")
        summary = json.loads((run_dir / "summary.json").read_text()) if (run_dir / "summary.json").exists() else None
        if summary is None:
            raise ValueError(f"{run_dir}: missing summary.json (not a finished run directory)")
        out = Path(out_dir) if out_dir else RUNS_DIR / f"main_from_{run_dir.resolve().name}"
        if out.resolve() == run_dir.resolve():
            raise ValueError(f"--out {out}: is the reused run itself; --from-run never writes into the run")
        if out.exists() and not out.is_dir():
            raise ValueError(f"--out {out}: exists and is not a folder")
        old = [n for n in ("comparison.json", "recommendation.csv") if (out / n).exists()]
        if old and not overwrite:
            raise ValueError(f"--out {out}: already holds {', '.join(old)}; pass --overwrite to replace them")
        out.mkdir(parents=True, exist_ok=True)
        figs = Path(figures_dir) if figures_dir else out / "figures"
        print(f"main: reusing the finished run {run_dir}; writing into {out}", file=sys.stderr)
        run = load_run(run_dir)
    else:
        out = Path(out_dir) if out_dir else RUNS_DIR / "main"
        figs = Path(figures_dir) if figures_dir else FIGURES_DIR
        go_on = resume and (out / "checkpoint.pt").exists()
        print(f"main: {'resuming' if go_on else 'training'} {cfg.episodes} episodes of {config_path.name} "
              f"into {out}", file=sys.stderr)
        # the run's figures are drawn once, below, from the recommendation (the same greedy trip)
        summary = train(cfg, out, resume=go_on, overwrite=overwrite, figures=False)
        run = load_run(out)
    print("main: exact optimum and baselines ...", file=sys.stderr)
    rec = recommend_with_optimum(run)
    write_recommendation_csv(rec, out / "recommendation.csv")
    cmp = compare(run, rec)
    cmp["training"] = {k: summary[k] for k in ("episodes", "selected_episode", "selected_eval_reward", "wall_s",
                                               "episodes_per_s", "n_segments")}
    cmp["wall_s"] = round(time.perf_counter() - t0, 1)
    atomic_write_text(out / "comparison.json", json.dumps(cmp, indent=2, default=float))
    figs.mkdir(parents=True, exist_ok=True)
    if from_run is not None and (run.path / "history.csv").exists():   # the learning curves of the reused run
        atomic_copy(run.path / "history.csv", out / "history.csv")
    write_run_figures(out, run.route, run.config, run.boundaries_m, {"levels_kw": [r["power_kw"] for r in rec["rows"]]})
    atomic_copy(out / "figures" / "trip.png", figs / "main_trip.png")
    atomic_copy(out / "figures" / "loss_reward.png", figs / "main_loss_reward.png")
    save(plot_comparison(cmp), figs / "main_comparison.png")
    print(format_recommendation(rec))
    return cmp
