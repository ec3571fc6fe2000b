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
fast = True          # True: one track, 10 training episodes; False: three tracks, the config's 5000
figures_dir = None   # None: notebooks/_executed/figures/ (ignored); make notebooks writes figures/
runs_dir = None      # None: runs/notebooks[_fast]/ (ignored by git)
tracks = None        # None: CH_StGallen_Wil (fast) or CH_StGallen_Wil, CH_Fribourg_Bern, 00_reference
episodes = None      # override the agent's episodes
eval_every = None    # override the evaluation period
seed = 0             # seed of the training runs

# %%
import numpy as np
import pandas as pd

import trainlib
from trainlib import baselines, optimal, segmentation
from trainlib import notebooks as nb
from trainlib.physics import TrainParams
from trainlib.plots.optimal import plot_energy_ratios
from trainlib.route import DATA_DIR

TRACK_DIR = DATA_DIR / "ttobench" / "tracks"
tracks = tracks or (["CH_StGallen_Wil"] if fast else ["CH_StGallen_Wil", "CH_Fribourg_Bern", "00_reference"])
runs = nb.runs_path(runs_dir, fast)
budget = nb.rl_budget(fast, episodes, eval_every)
if "episodes" in budget and episodes is None:
    budget["episodes"] = int(budget["episodes"] * 5 / 3)
params = TrainParams()
results, agents = {}, {}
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
    agents[name] = agent
pd.DataFrame({name: {"length_km": r["length_km"], "n_segments": r["n_segments"], "t_max_s": r["t_max_s"]}
              for name, r in results.items()}).T.round(1)

# %% [markdown]
# Energy (kWh) and arrival (s) of each strategy on each track; the DQN agent's best evaluation reward
# and episodes in the last columns.

# %%
STRATEGIES = ["constant_800kw", "best_constant_on_time", "heuristic", "agent", "optimum"]
pd.DataFrame([{"track": name, "strategy": key, "energy_kwh": r[key]["energy_kwh"], "arrival_s": r[key]["arrival_s"],
               **({"best_reward": r[key]["best_eval_reward"], "episodes": r[key]["episodes"]} if key == "agent" else {})}
              for name, r in results.items() for key in STRATEGIES if r[key]]).set_index(["track", "strategy"]).round(1)

# %% [markdown]
# ## Energy of each strategy, relative to the exact optimum

# %%
fig = plot_energy_ratios(results, STRATEGIES)
nb.save_figure(fig, "13_real_tracks.png", figures_dir)
nb.show(fig)
for name in tracks:
    nb.show(agents[name]["plots"]["trip"])

# %%
first = results[tracks[0]]
numbers = {
    "tracks": results,
    "headline": nb.headline(f"{tracks[0]}: best on-time constant above optimum", "-",
                            100.0 * (first["best_constant_on_time"]["energy_kwh"] / first["optimum"]["energy_kwh"] - 1)
                            if first["best_constant_on_time"] else None, "%"),
}
nb.save_numbers("13_real_tracks", numbers, figures_dir)
pd.DataFrame({name: {k: (r[k] or {}).get("energy_kwh") for k in ("best_constant_on_time", "heuristic", "optimum")}
              for name, r in results.items()}).T.round(1)
