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
import matplotlib.pyplot as plt
import numpy as np

from trainlib import baselines
from trainlib import notebooks as nb
from trainlib.env import EnvConfig, TrainPowerEnv
from trainlib.physics import TrainParams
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
print(f"{'trip':30s} {'arrival s':>9s} {'kWh':>7s} | {'punctual':>8s} {'base':>6s} {'punish':>7s} {'goal':>4s} |"
      f" {'energy':>7s} {'base':>6s}")
for trip_name, r in rows.items():
    p, e = r["punctual"], r["energy"]
    print(f"{trip_name:30s} {p['arrival_s']:9.0f} {p['energy_kwh']:7.1f} | {p['total']:8.3f} {p['base']:6.3f} "
          f"{p['punish']:7.3f} {p['goal']:4.0f} | {e['total']:7.3f} {e['base']:6.3f}")

# %% [markdown]
# ## The terms side by side
# Late or too early trips lose the goal; the stalling trip is punished for the speed floor and for
# lateness; the energy base is the same fraction of E_max that the trip saves.

# %%
fig, axes = plt.subplots(1, 2, figsize=(13, 4.5), sharey=True)
names = list(rows)
y = np.arange(len(names))
for ax, reward in zip(axes, ("punctual", "energy")):
    left = np.zeros(len(names))
    for term, color in (("base", "tab:blue"), ("punish", "tab:red"), ("goal", "tab:green")):
        vals = np.array([rows[k][reward][term] for k in names])
        ax.barh(y, vals, left=np.where(vals >= 0, left, 0), color=color, label=term)
        left = left + np.maximum(vals, 0)
    ax.plot([rows[k][reward]["total"] for k in names], y, "kD", label="total")
    ax.set_yticks(y, names)
    ax.axvline(0, color="0.4", lw=0.8)
    ax.set_title(f"{reward} reward (Eq. 33)")
    ax.legend(fontsize=8, loc="lower right")
fig.tight_layout()
nb.save_figure(fig, "06_reward_terms.png", figures_dir);

# %%
numbers = {
    "n_segments": n, "t_max_s": t_max_s, "e_max_kwh": 1600 * t_max_s / 3600,
    "trips": rows,
    "heuristic_levels_kw": heuristic["levels_kw"],
    "headline": nb.headline("punctual reward of the punctual heuristic (at most 1.5)", "-",
                            rows["punctual heuristic"]["punctual"]["total"]),
}
nb.save_numbers("06_reward_functions", numbers, figures_dir)
{k: round(v["punctual"]["total"], 3) for k, v in rows.items()}
