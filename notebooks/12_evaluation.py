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
# # 12 Evaluation of the final model (thesis 3.11)
#
# The thesis's final model (5000 episodes, three-stage segmentation, energy reward) scores
# **1.506**, arrives at **14 509 s** and uses **3290.2 kWh**: **4.7 %** less than the constant
# 800 kW trip (15 540 s, 3453.4 kWh), which is also 540 s late.  We put the model beside:
#
# * the constant 800 kW trip (the thesis's comparison);
# * the best **on-time** constant power (the fair constant baseline: 800 kW is late);
# * a punctual driver heuristic (expected-speed rule of `trainlib.baselines`);
# * the **exact optimum** of the same problem (one level per segment, arrival by t_max;
#   `trainlib.optimal`), which the thesis did not have;
#
# then trace the least-energy / arrival-time curve and try the model on other train masses.

# %% tags=["parameters"]
fast = True          # True: 10 training episodes, 2 curve points, optimum at the nominal mass only
figures_dir = None   # None: notebooks/_executed/figures/ (ignored); make notebooks writes figures/
runs_dir = None      # None: runs/notebooks[_fast]/ (ignored by git)
episodes = None      # override the final model's episodes (config: 5000)
eval_every = None    # override the evaluation period
seed = 0             # seed of the training run
curve_points = None  # energy-time curve points (None: 2 fast, 12 full)
mass_factors = None  # masses to try, as multiples of 1750 t (None: 0.95, 1, 1.05 fast; 0.9..1.1 full)

# %%
import numpy as np
import pandas as pd

from trainlib import baselines, optimal
from trainlib import notebooks as nb
from trainlib.main_job import compare, recommend_with_optimum
from trainlib.physics import simulate_trip
from trainlib.plots.optimal import plot_energy_time
from trainlib.plots.trip import plot_trips
from trainlib.training import evaluate_run, load_run

runs = nb.runs_path(runs_dir, fast)
budget = nb.rl_budget(fast, episodes, eval_every)
if "episodes" in budget and episodes is None:
    budget["episodes"] = int(budget["episodes"] * 5 / 3)          # the same budget as notebook 11's final run
final = nb.run_experiment("final", runs, overrides=budget, seed=seed, figures_dir=figures_dir,
                          prefix="12_final")
run = load_run(final["run_dir"])
route, params, t_max = run.route, run.config.params, run.config.env.t_max_s
rec = recommend_with_optimum(run)
cmp = compare(run, rec)
heur = baselines.punctual_heuristic(route, run.boundaries_m, params, t_max)
cmp["heuristic"] = {"energy_kwh": heur["energy_kwh"], "arrival_s": heur["arrival_s"],
                    "model_saving_pct": 100.0 * (1.0 - rec["energy_kwh"] / heur["energy_kwh"])}
print(f"final model: {final['episodes']} episodes, {run.boundaries_m.size - 1} segments, "
      f"best evaluation reward {final['best_eval_reward']:.3f} (thesis 1.506)")
pd.DataFrame({key: {k: cmp[key].get(k) for k in ("energy_kwh", "arrival_s", "model_saving_pct")}
              for key in ("model", "constant_800kw", "best_constant_on_time", "lowest_level_on_time", "heuristic",
                          "optimum") if "energy_kwh" in cmp.get(key, {})}).T.round(1)

# %% [markdown]
# ## The model's trip beside the optimum's

# %%
trips = {"DQN model": simulate_trip(route, np.asarray(rec["rows"] and [r["power_kw"] for r in rec["rows"]]) * 1e3,
                                    params, t_max_s=t_max, boundaries_m=run.boundaries_m)}
if rec.get("optimum"):
    trips["exact optimum"] = simulate_trip(route, np.array([r["optimal_power_kw"] for r in rec["rows"]]) * 1e3,
                                           params, t_max_s=t_max, boundaries_m=run.boundaries_m)
trips["constant 800 kW"] = simulate_trip(route, 800e3, params, t_max_s=t_max)
fig = plot_trips(trips)
nb.save_figure(fig, "12_model_vs_optimum.png", figures_dir)
fig

# %% [markdown]
# ## Energy against arrival time
# The least energy for each arrival target (exact optimum per target), the constant power levels,
# and where the model and the baselines sit.

# %%
n_curve = curve_points or (2 if fast else 12)
curve = optimal.tradeoff_curve(route, run.boundaries_m, params, t_max, n_points=n_curve, progress=False)
levels = baselines.constant_levels(route, params, t_max)
points = {label: cmp[key] for key, label in (("model", "DQN model"), ("best_constant_on_time", "best constant on time"))
          if "energy_kwh" in cmp.get(key, {})}
optimum = cmp["optimum"] if "energy_kwh" in cmp.get("optimum", {}) else None
fig = plot_energy_time(curve, levels, cmp["heuristic"], t_max, optimum, points=points)
nb.save_figure(fig, "12_energy_time_curve.png", figures_dir)
fig

# %% [markdown]
# ## Other train masses
# The final model saw m ~ 1750 t x N(1, 0.05) in training; here it drives fixed masses.

# %%
factors = mass_factors or ([0.95, 1.0, 1.05] if fast else [0.9, 0.95, 1.0, 1.05, 1.1])
masses = []
for f in factors:
    m = f * params.mass_kg
    ev = evaluate_run(run, m)
    row = {"mass_t": m / 1000, "model_kwh": ev["energy_kwh"], "model_arrival_s": ev["arrival_s"],
           "model_in_window": ev["in_window"], "model_reward": ev["reward"],
           "constant_800kw_kwh": baselines.constant_power(route, 800.0, params, t_max, mass_kg=m)["energy_kwh"]}
    if f == 1.0 and "energy_kwh" in cmp.get("optimum", {}):      # the nominal instance, solved above
        row.update(optimum_kwh=cmp["optimum"]["energy_kwh"], optimum_arrival_s=cmp["optimum"]["arrival_s"])
    elif not fast:
        try:
            opt = optimal.solve(route, run.boundaries_m, params, t_max, mass_kg=m, progress=False)
            row.update(optimum_kwh=opt.energy_kwh, optimum_arrival_s=opt.arrival_s)
        except ValueError as exc:
            row["optimum_error"] = str(exc)
    masses.append(row)
pd.DataFrame(masses).set_index("mass_t").round(1)

# %% [markdown]
# ## Beyond the thesis: the shielded final model
# `configs/final_shielded.toml` is the same experiment with the time target put into the dynamics
# (a level from which even full power could not arrive by t_max is replaced by the lowest level that
# still can; Shang et al.'s way of handling constraints, thesis 1.6) and Eq. (32) ranking the mean
# evaluation reward at m and m (1 -+ 10 %).  The reward is unchanged.  Same budget as above.

# %%
shielded = nb.run_experiment("final_shielded", runs, overrides=budget, seed=seed, figures_dir=figures_dir,
                             prefix="12_final_shielded")
srun = load_run(shielded["run_dir"])
beyond = []
for thesis_row in masses:                       # the thesis's final model at each mass, from the section above
    m = thesis_row["mass_t"] * 1000
    ev_s = evaluate_run(srun, m)
    row = {"mass_t": thesis_row["mass_t"], "thesis_final_kwh": thesis_row["model_kwh"],
           "thesis_final_in_window": thesis_row["model_in_window"],
           "shielded_kwh": ev_s["energy_kwh"], "shielded_arrival_s": ev_s["arrival_s"],
           "shielded_in_window": ev_s["in_window"], "shielded_punishments": ev_s["punishments"]}
    if "optimum_kwh" in thesis_row:
        row["shielded_gap_pct"] = optimal.gap_pct(ev_s["energy_kwh"], thesis_row["optimum_kwh"])
        row["thesis_final_gap_pct"] = optimal.gap_pct(thesis_row["model_kwh"], thesis_row["optimum_kwh"])
    beyond.append(row)
pd.DataFrame(beyond).set_index("mass_t").round(1)

# %% [markdown]
# ## The thesis's numbers next to ours
# Rewards come from the notebooks 07-11 run with the same parameters (if run before this one).

# %%
earlier = {n: nb.load_numbers(n, figures_dir) for n in ("07_rl_baseline", "08_iteration1_state",
                                                          "09_iteration2_energy_reward",
                                                          "10_iteration3_mass_dropout",
                                                          "11_iteration4_segmentation")}


def _ours(nbname, *keys):
    d = earlier.get(nbname)
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


c800 = cmp["constant_800kw"]
table = [
    ("baseline best reward (3.6)", 1.285, _ours("07_rl_baseline", "baseline", "best_eval_reward")),
    ("no regularisation (3.7)", 1.352, _ours("08_iteration1_state", "experiments", "iter1_no_regularisation",
                                            "best_eval_reward")),
    ("simple lookahead (3.7)", 1.394, _ours("08_iteration1_state", "experiments", "iter1_simple_lookahead",
                                           "best_eval_reward")),
    ("iteration-1 combined (3.8)", 1.374, _ours("08_iteration1_state", "experiments", "iter2_combined",
                                               "best_eval_reward")),
    ("energy reward (3.8)", 1.451, _ours("09_iteration2_energy_reward", "energy_reward", "best_eval_reward")),
    ("mass randomisation (3.9)", 1.474, _ours("10_iteration3_mass_dropout", "experiments",
                                             "iter3_mass_randomisation", "best_eval_reward")),
    ("three-stage segmentation (3.10)", 1.485, _ours("11_iteration4_segmentation", "iter4_three_stage",
                                                    "best_eval_reward")),
    ("final model reward (3.10)", 1.506, final["best_eval_reward"]),
    ("final model arrival, s", 14509.0, rec["arrival_s"]),
    ("final model energy, kWh", 3290.2, rec["energy_kwh"]),
    ("saving vs constant 800 kW, %", 4.7, c800.get("model_saving_pct")),
    ("constant 800 kW arrival, s", 15540.0, c800["arrival_s"]),
    ("constant 800 kW energy, kWh", 3453.4, c800["energy_kwh"]),
    ("exact optimum energy, kWh", None, (cmp.get("optimum") or {}).get("energy_kwh")),
    ("model above the optimum, %", None, (rec.get("optimum") or {}).get("gap_pct")),
]
pd.DataFrame(table, columns=["quantity", "thesis", "ours"]).set_index("quantity")

# %%
numbers = {
    "final": nb.experiment_numbers(final),
    "comparison": cmp,
    "model_levels_kw": [r["power_kw"] for r in rec["rows"]],
    "optimum_levels_kw": [r.get("optimal_power_kw") for r in rec["rows"]],
    "curve": {k: curve[k] for k in ("target_s", "arrival_s", "energy_kwh", "lower_bound_kwh", "fastest_s")},
    "masses": masses,
    "shielded": nb.experiment_numbers(shielded),
    "shielded_masses": beyond,
    "table": [{"quantity": q, "thesis": t, "ours": o} for q, t, o in table],
    "headline": [nb.headline("final model energy", 3290.2, rec["energy_kwh"], "kWh"),
                 nb.headline("saving vs constant 800 kW", 4.7, c800.get("model_saving_pct"), "%"),
                 nb.headline("exact optimum energy", "-", (cmp.get("optimum") or {}).get("energy_kwh"), "kWh"),
                 nb.headline("shielded final model energy (beyond the thesis)", "-",
                             next(r["shielded_kwh"] for r in beyond if r["mass_t"] == params.mass_kg / 1000), "kWh")],
}
nb.save_numbers("12_evaluation", numbers, figures_dir)
pd.Series({k: cmp[k].get("energy_kwh") for k in cmp if isinstance(cmp[k], dict) and "energy_kwh" in cmp[k]},
          name="energy_kwh").round(1)
