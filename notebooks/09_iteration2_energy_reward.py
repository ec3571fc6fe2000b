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
# # 09 Iteration 2: the energy-efficiency reward (thesis 3.8, Figs. 28-29)
#
# The combined set-up of notebook 08 (`iter2_combined`) is the reference; the only change is the
# base reward: Eq. (37), ``1 - E_spent / E_max,segment`` with ``E_max = P_max t_max``, instead of
# the punctual Eq. (36) (`iter2_energy_reward`).  The thesis sees almost immediate convergence and
# a best reward of **1.451**; rewards of the two formulations are not comparable to each other.

# %% tags=["parameters"]
fast = True          # True: 6 episodes per experiment; False: the configs' budgets (3000)
figures_dir = None   # None: notebooks/_executed/figures/ (ignored); make notebooks writes figures/
runs_dir = None      # None: runs/notebooks[_fast]/ (ignored by git)
episodes = None      # override the number of episodes of every experiment
eval_every = None    # override the evaluation period
seed = 0             # seed of every random draw of the runs

# %%
import pandas as pd

from trainlib import notebooks as nb

runs = nb.runs_path(runs_dir, fast)
budget = nb.rl_budget(fast, episodes, eval_every)
ref = nb.run_experiment("iter2_combined", runs, overrides=budget, seed=seed, figures_dir=figures_dir,
                        prefix="09_iter2_combined")
energy = nb.run_experiment("iter2_energy_reward", runs, overrides=budget, seed=seed, reference=ref,
                           figures_dir=figures_dir, prefix="09_iter2_energy_reward")
nb.experiment_table({"punctual reward (reference)": ref, "energy reward": energy}, {"energy reward": 1.451})

# %% [markdown]
# ## Fig. 28: loss and reward with the energy reward (grey: the punctual reference)

# %%
energy["plots"]["loss_reward"]

# %% [markdown]
# ## Fig. 29: the best energy-efficient trip
# Lower power downhill, higher uphill.

# %%
energy["plots"]["trip"]

# %%
numbers = {
    "reference": nb.experiment_numbers(ref),
    "energy_reward": nb.experiment_numbers(energy),
    "thesis": {"iter2_energy_reward": 1.451},
    "headline": nb.headline("energy reward best", 1.451, energy["best_eval_reward"]),
}
nb.save_numbers("09_iteration2_energy_reward", numbers, figures_dir)
pd.Series({k: numbers["energy_reward"][k] for k in ("best_eval_reward", "arrival_s", "energy_kwh")})
