# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     notebook_metadata_filter: -jupytext.text_representation.jupytext_version
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 13 Real tracks: the same pipeline on TTOBench (beyond the thesis)
#
# The thesis over-fits one route (its limitation 3).  Nothing in `trainlib` is tied to it: any
# route file goes through `trainlib.load_route`.  Here the Swiss tracks of the open TTOBench
# library (`data/ttobench/tracks/`, exact gradient profiles, so no smoothing) get the whole
# pipeline with our 1750 t freight train: combined segmentation, constant-power baselines,
# the punctual heuristic, the exact optimum and a DQN agent trained with `configs/final.toml`.
#
# The time target of each track mimics the thesis route, where constant 800 kW is 3.6 % late:
# ``t_max = T(800 kW) / 1.036``.

# %% tags=["parameters"]
fast = True          # True: one track, 100 training episodes; False: three tracks, the config's 5000
figures_dir = None   # None: notebooks/_executed/figures/ (ignored); make notebooks writes figures/
runs_dir = None      # None: runs/notebooks[_fast]/ (ignored by git)
tracks = None        # None: CH_StGallen_Wil (fast) or CH_StGallen_Wil, CH_Fribourg_Bern, 00_reference
episodes = None      # override the agent's episodes
eval_every = None    # override the evaluation period
seed = 0             # seed of the training runs

# %%
import matplotlib.pyplot as plt
import numpy as np

import trainlib
from trainlib import baselines, optimal, segmentation
from trainlib import notebooks as nb
from trainlib.physics import TrainParams
from trainlib.route import DATA_DIR

TRACK_DIR = DATA_DIR / "ttobench" / "tracks"
tracks = tracks or (["CH_StGallen_Wil"] if fast else ["CH_StGallen_Wil", "CH_Fribourg_Bern", "00_reference"])
runs = nb.runs_path(runs_dir, fast)
budget = nb.rl_budget(fast, episodes, eval_every)
if "episodes" in budget and episodes is None:
    budget["episodes"] = int(budget["episodes"] * 5 / 3)
params = TrainParams()
results = {}
for name in tracks:
    path = TRACK_DIR / f"{name}.json"
    route = trainlib.load_route(path)                    # exact profile: not smoothed
    seg = segmentation.segment(route, "combined")
    c800 = baselines.constant_power(route, 800.0, params, t_max_s=1e9)
    t_max = round(c800["arrival_s"] / 1.036, 1)
    best = baselines.best_constant_on_time(route, params, t_max)
    pick = best.get("crossing") or best.get("lowest_fine")
    heur = baselines.punctual_heuristic(route, seg.boundaries_m, params, t_max)
    opt = optimal.solve(route, seg.boundaries_m, params, t_max, progress=False)
    agent = nb.run_experiment("final", runs, overrides=dict(budget, route=str(path), route_sigma_m=None),
                              env_overrides={"t_max_s": t_max}, seed=seed, figures_dir=figures_dir,
                              prefix=f"13_{name}")
    results[name] = {
        "length_km": route.length_m / 1000, "n_segments": seg.n_segments, "counts": seg.counts(),
        "height_range_m": float(np.ptp(route.elevation_m)), "max_abs_slope": float(np.abs(route.slope).max()),
        "t_max_s": t_max,
        "constant_800kw": {"energy_kwh": c800["energy_kwh"], "arrival_s": c800["arrival_s"]},
        "best_constant_on_time": {"power_kw": pick["power_kw"], "energy_kwh": pick["energy_kwh"],
                                  "arrival_s": pick["arrival_s"]} if pick else None,
        "heuristic": {"energy_kwh": heur["energy_kwh"], "arrival_s": heur["arrival_s"]},
        "optimum": {"energy_kwh": opt.energy_kwh, "arrival_s": opt.arrival_s,
                    "levels_kw": opt.levels_kw.tolist(), "seconds": opt.seconds},
        "agent": nb.experiment_numbers(agent),
    }
    r = results[name]
    print(f"{name}: {r['length_km']:.1f} km, {seg.n_segments} segments, t_max {t_max:.0f} s")
    for key in ("constant_800kw", "best_constant_on_time", "heuristic", "optimum"):
        if r[key]:
            print(f"  {key:22s}: {r[key]['energy_kwh']:7.1f} kWh, arrival {r[key]['arrival_s']:6.0f} s")
    print(f"  {'DQN agent':22s}: {agent['energy_kwh']:7.1f} kWh, arrival {agent['arrival_s']:6.0f} s "
          f"(best reward {agent['best_eval_reward']:.3f}, {agent['episodes']} episodes)")

# %% [markdown]
# ## Energy of each strategy, relative to the exact optimum

# %%
fig, ax = plt.subplots(figsize=(9, 4))
keys = ["constant_800kw", "best_constant_on_time", "heuristic", "agent", "optimum"]
width = 0.8 / len(tracks)
for k, name in enumerate(tracks):
    r = results[name]
    e_opt = r["optimum"]["energy_kwh"]
    vals = [(r[key]["energy_kwh"] / e_opt if r[key] else np.nan) for key in keys]
    ax.bar(np.arange(len(keys)) + k * width, vals, width, label=name)
ax.set_xticks(np.arange(len(keys)) + 0.4 - width / 2, keys, rotation=15)
ax.axhline(1.0, color="0.3", lw=0.8)
ax.set_ylabel("energy / optimum")
ax.set_ylim(0.8, None)
ax.legend(fontsize=8)
fig.tight_layout()
nb.save_figure(fig, "13_real_tracks.png", figures_dir)
for name in tracks:
    nb.show_image(nb.figures_path(figures_dir) / f"13_{name}_trip.png")

# %%
first = results[tracks[0]]
numbers = {
    "tracks": results,
    "headline": nb.headline(f"{tracks[0]}: best on-time constant above optimum", "-",
                            100.0 * (first["best_constant_on_time"]["energy_kwh"] / first["optimum"]["energy_kwh"] - 1)
                            if first["best_constant_on_time"] else None, "%"),
}
nb.save_numbers("13_real_tracks", numbers, figures_dir)
{name: {k: (r[k] or {}).get("energy_kwh") for k in ("best_constant_on_time", "heuristic", "optimum")}
 for name, r in results.items()}
