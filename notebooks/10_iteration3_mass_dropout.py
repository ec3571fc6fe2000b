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
# # 10 Iteration 3: mass randomisation, slope segments, dropout, soft updates (thesis 3.9, Figs. 30-34)
#
# Reference: the energy-reward set-up of notebook 09 (`iter2_energy_reward`).  Four changes, each alone:
#
# | experiment | config | thesis figure | thesis finding |
# |---|---|---|---|
# | train mass m N(1, sigma_m) per episode, m/m_nominal in the state | `iter3_mass_randomisation` | Fig. 30 | same convergence, best 1.474 |
# | segments at slope changes only (21) | `iter3_slope_segmentation` | Fig. 31 | slower loss convergence, no gain |
# | dropout p = 0.5 in the policy network | `iter3_dropout` | Figs. 32-33 | worse; one level everywhere |
# | soft target updates tau = 0.0016 | `iter3_soft_update` | Fig. 34 | smoother loss, rejected |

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
EXPERIMENTS = [("iter3_mass_randomisation", "Fig. 30", 1.474), ("iter3_slope_segmentation", "Fig. 31", None),
               ("iter3_dropout", "Figs. 32-33", None), ("iter3_soft_update", "Fig. 34", None)]
REFERENCE = ("iter2_energy_reward", "Fig. 28", 1.451)
ref, results = nb.run_comparison(REFERENCE, EXPERIMENTS, runs, overrides=budget,
                                 seed=seed, figures_dir=figures_dir, prefix="10")
nb.experiment_table({REFERENCE[0]: ref, **results}, {name: thesis for name, _, thesis in [REFERENCE] + EXPERIMENTS})

# %% [markdown]
# ## Fig. 30: randomised mass

# %%
results["iter3_mass_randomisation"]["plots"]["loss_reward"]

# %% [markdown]
# ## Fig. 31: segmentation on slope changes

# %%
results["iter3_slope_segmentation"]["plots"]["loss_reward"]

# %% [markdown]
# ## Figs. 32-33: dropout, and the selected trip

# %%
nb.show(results["iter3_dropout"]["plots"]["loss_reward"])
nb.show(results["iter3_dropout"]["plots"]["trip"])

# %% [markdown]
# ## Fig. 34: soft target updates

# %%
results["iter3_soft_update"]["plots"]["loss_reward"]

# %%
numbers = {
    "reference": nb.experiment_numbers(ref),
    "experiments": {k: nb.experiment_numbers(v) for k, v in results.items()},
    "thesis": {"iter3_mass_randomisation": 1.474, "iter3_slope_segmentation_segments": 21},
    "headline": [nb.headline("mass randomisation best reward", 1.474,
                             results["iter3_mass_randomisation"]["best_eval_reward"]),
                 nb.headline("slope segmentation segments", 21, results["iter3_slope_segmentation"]["n_segments"])],
}
nb.save_numbers("10_iteration3_mass_dropout", numbers, figures_dir)
pd.Series({k: v["best_eval_reward"] for k, v in results.items()}, name="best_eval_reward").round(3)
