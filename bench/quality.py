"""Quality of the final model over seeds: arrival window, punishments, energy vs 800 kW and vs the optimum.

    python bench/quality.py [--seeds 0 1 2] [--episodes 5000] [--config configs/final_shielded.toml] [--runs DIR ...]

For each seed: train ``configs/final_shielded.toml`` (the project's final model; ``--config
configs/final.toml`` for the thesis's own final experiment) on the default route (or reuse finished run
directories given with ``--runs``), then for the selected model at the nominal mass m and at
m (1 - 10 %), m (1 + 10 %):

* arrival inside [0.9 t_max, t_max] and no punishment (thesis 3.11);
* energy saving vs the constant-800 kW trip (target >= 4.7 %, the thesis's result);
* gap to the exact optimum (trainlib.optimal) for the same segmentation and mass
  (target <= 2 % at m, <= 3 % at m (1 +- 10 %));
* punishments no schedule can avoid (``trainlib.env.unavoidable_schedule_punishments``: where
  even full power from the standing start misses the schedule band; on the default route the
  first segment), so "no punishment" is read as "no avoidable punishment" and both are printed;
* the exact optimum's levels replayed through the same environment (``optimum_reward``,
  ``optimum_punishments``): the reward the learner could reach, and whether the
  energy-optimal trip itself is punished.

The last line is JSON.  Full budget: 3 x 5000 episodes, about 15 min each on this machine.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from trainlib import baselines, optimal  # noqa: E402
from trainlib.env import rollout, unavoidable_schedule_punishments  # noqa: E402
from trainlib.training import evaluate_run, load_config, load_run, train  # noqa: E402

MASS_FACTORS = (0.9, 1.0, 1.1)


def optimum_replay(run, levels_kw, mass_kg: float) -> dict:
    """The exact optimum's levels driven through the run's environment: its reward and punishments."""
    trip = rollout(run.env(), levels_to_actions(run.config.params, levels_kw), mass_kg)
    return {"optimum_reward": trip.reward, "optimum_punishments": trip.punishments}


def levels_to_actions(params, levels_kw) -> list[int]:
    levels = [float(x) for x in params.power_levels_kw]
    return [levels.index(float(p)) for p in levels_kw]


def assess(run_dir) -> dict:
    run = load_run(run_dir)
    cfg = run.config
    t_max = cfg.env.t_max_s
    m0 = cfg.params.mass_kg
    c800 = baselines.constant_power(run.route, 800.0, cfg.params, t_max)
    out = {"run_dir": str(run_dir), "seed": cfg.seed, "episodes": cfg.episodes,
           "constant_800kw_kwh": float(c800["energy_kwh"]), "masses": []}
    for f in MASS_FACTORS:
        ev = evaluate_run(run, m0 * f)
        must = len(unavoidable_schedule_punishments(run.env(), m0 * f))
        row = {"mass_factor": f, "arrival_s": ev["arrival_s"], "energy_kwh": ev["energy_kwh"],
               "in_window": ev["in_window"], "punishments": ev["punishments"], "unavoidable_punishments": must,
               "avoidable_punishments": ev["punishments"] - must, "reward": ev["reward"]}
        try:
            opt = optimal.solve(run.route, run.boundaries_m, cfg.params, t_max_s=t_max, mass_kg=m0 * f, progress=False)
            row["optimum_kwh"] = float(opt.energy_kwh)
            row["gap_to_optimum_pct"] = 100.0 * (ev["energy_kwh"] / opt.energy_kwh - 1.0)
            row.update(optimum_replay(run, opt.levels_kw, m0 * f))
        except ValueError as exc:
            row["optimum_error"] = str(exc)
        if f == 1.0:
            row["saving_vs_800kw_pct"] = 100.0 * (1.0 - ev["energy_kwh"] / out["constant_800kw_kwh"])
        out["masses"].append(row)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="*", default=[0, 1, 2])
    ap.add_argument("--config", default=str(ROOT / "configs" / "final_shielded.toml"), help="experiment to train")
    ap.add_argument("--episodes", type=int, default=None, help="override the final config's 5000 episodes")
    ap.add_argument("--runs", nargs="*", default=None, help="assess finished run directories instead of training")
    ap.add_argument("--out", default=str(ROOT / "runs" / "quality"))
    args = ap.parse_args()
    if args.runs:
        dirs = [Path(d) for d in args.runs]
    else:
        cfg = load_config(args.config)
        if args.episodes:
            cfg = cfg.replace(episodes=args.episodes)
        dirs = []
        for s in args.seeds:
            d = Path(args.out) / f"seed{s}"
            train(cfg.replace(seed=s, name=f"quality_seed{s}"), d)
            dirs.append(d)
    results = [assess(d) for d in dirs]
    nominal = [next(m for m in r["masses"] if m["mass_factor"] == 1.0) for r in results]
    others = [m for r in results for m in r["masses"] if m["mass_factor"] != 1.0]
    gaps = [m.get("gap_to_optimum_pct") for m in nominal]
    summary = {
        "runs": len(results), "episodes": [r["episodes"] for r in results], "seeds": [r["seed"] for r in results],
        "nominal_in_window_no_punishment": [bool(m["in_window"] and m["punishments"] == 0) for m in nominal],
        "nominal_in_window_no_avoidable_punishment": [bool(m["in_window"] and m["avoidable_punishments"] == 0)
                                                      for m in nominal],
        "nominal_arrival_s": [round(m["arrival_s"], 1) for m in nominal],
        "nominal_energy_kwh": [round(m["energy_kwh"], 2) for m in nominal],
        "saving_vs_800kw_pct": [round(m["saving_vs_800kw_pct"], 2) for m in nominal],
        "gap_to_optimum_pct": [None if g is None else round(g, 2) for g in gaps],
        "nominal_reward": [round(m["reward"], 4) for m in nominal],
        "nominal_punishments": [m["punishments"] for m in nominal],
        "unavoidable_punishments": [m["unavoidable_punishments"] for m in nominal],
        "optimum_reward": [None if "optimum_reward" not in m else round(m["optimum_reward"], 4) for m in nominal],
        "optimum_punishments": [m.get("optimum_punishments") for m in nominal],
        "mass_pm10_on_time": [bool(m["in_window"]) for m in others],
        "mass_pm10_gap_pct": [None if m.get("gap_to_optimum_pct") is None else round(m["gap_to_optimum_pct"], 2)
                              for m in others],
        "targets": {"saving_vs_800kw_pct": ">= 4.7", "gap_to_optimum_pct": "<= 2", "mass_pm10_gap_pct": "<= 3"},
        "details": results,
    }
    ok = (all(summary["nominal_in_window_no_avoidable_punishment"])
          and all(s >= 4.7 for s in summary["saving_vs_800kw_pct"])
          and all(g is not None and g <= 2.0 for g in summary["gap_to_optimum_pct"])
          and all(summary["mass_pm10_on_time"])
          and all(g is not None and g <= 3.0 for g in summary["mass_pm10_gap_pct"]))
    summary["meets_targets"] = ok
    for k, v in summary.items():
        if k != "details":
            print(f"{k:>32}: {v}")
    print(json.dumps(summary, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
