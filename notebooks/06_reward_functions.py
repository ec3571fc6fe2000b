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
# # 06 Reward functions (thesis 3.5, Eqs. 33-37)
#
# Both rewards share one structure, Eq. (33): ``r = c_frac r_base + c_frac r_punish + r_goal`` per
# segment, with ``c_frac = S_segment / S_total``:
#
# * **punishments** (Eq. 34): -0.2 when the elapsed time at the segment end leaves the +-10 % band
#   around the constant-speed on-time schedule, -0.4 when already later than t_max, -0.4 when the
#   speed drops below v_min = 1 m/s;
# * **goal** (Eq. 35): +1 once, for arriving within [0.9 t_max, t_max];
# * **punctual base** (Eq. 36): ``0.5 (1 - |1 - t_spent / t_expected|)``, at most 0.5 per route,
#   rewards driving each segment at the speed that would arrive exactly on time;
# * **energy base** (Eq. 37): ``1 - E_spent / E_max,segment`` with ``E_max = P_max t_max``; summed over
#   the route it is exactly ``1 - E_total / E_max``, so it rewards every kWh saved.
#
# A perfect punctual trip scores at most 0.5 + 1 = 1.5; an energy-efficient one 1 - E/E_max + 1.
# Below, a few hand-made trips on the baseline's fixed 6000 m segments, scored by both.

# %% tags=["parameters"]
fast = True          # the rollouts are fast either way; kept for a uniform interface
figures_dir = None   # None: notebooks/_executed/figures/ (ignored); make notebooks writes figures/
t_max_s = 15000.0    # time target

# %%
import pandas as pd

from trainlib import baselines
from trainlib import notebooks as nb
from trainlib.env import EnvConfig, TrainPowerEnv
from trainlib.physics import TrainParams
from trainlib.plots.rewards import plot_reward_terms
from trainlib.readers import default_route

params = TrainParams()
route = default_route()
envs = {reward: TrainPowerEnv(route, EnvConfig(t_max_s=t_max_s, reward=reward, segmentation="fixed"), params)
        for reward in ("punctual", "energy")}
n = envs["punctual"].n_segments
boundaries = envs["punctual"].nominal_boundaries_m
heuristic = baselines.punctual_heuristic(route, boundaries, params, t_max_s)
TRIPS = {
    "constant 800 kW (late)": [800.0] * n,
    "constant 1000 kW (early)": [1000.0] * n,
    "constant 1600 kW (far too early)": [1600.0] * n,
    "punctual heuristic": heuristic["levels_kw"],
    "1600 kW then coast (stalls)": [1600.0] * (n // 3) + [0.0] * (n - n // 3),
}
rows = {}
for trip_name, levels in TRIPS.items():
    acts = nb.levels_to_actions(params, levels)
    rows[trip_name] = {reward: {k: v for k, v in nb.rollout(env, acts).items() if k != "infos"}
                       for reward, env in envs.items()}
print(f"{n} segments, t_max {t_max_s:.0f} s; E_max = P_max t_max = {1600 * t_max_s / 3600:.0f} kWh")
pd.DataFrame({trip_name: {"arrival_s": r["punctual"]["arrival_s"], "energy_kwh": r["punctual"]["energy_kwh"],
                          **{(reward, term): r[reward][term] for reward in ("punctual", "energy")
                             for term in ("total", "base", "punish", "goal")}}
              for trip_name, r in rows.items()}).T.round(3)

# %% [markdown]
# ## The terms side by side
# Late or too early trips lose the goal; the stalling trip is punished for the speed floor and for
# lateness; the energy base is the same fraction of E_max that the trip saves.

# %%
fig = plot_reward_terms(rows, ("punctual", "energy"))
nb.save_figure(fig, "06_reward_terms.png", figures_dir)
fig

# %%
numbers = {
    "n_segments": n, "t_max_s": t_max_s, "e_max_kwh": 1600 * t_max_s / 3600,
    "trips": rows,
    "heuristic_levels_kw": heuristic["levels_kw"],
    "headline": nb.headline("punctual reward of the punctual heuristic (at most 1.5)", "-",
                            rows["punctual heuristic"]["punctual"]["total"]),
}
nb.save_numbers("06_reward_functions", numbers, figures_dir)
pd.Series({k: v["punctual"]["total"] for k, v in rows.items()}, name="punctual reward").round(3)
