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
# # 08 Iteration 1: state and simulation adjustments (thesis 3.7, Figs. 22-27)
#
# Four changes to the baseline of notebook 07, each tried on its own (grey curves: the baseline):
#
# | experiment | config | thesis figure | thesis finding |
# |---|---|---|---|
# | no state regularisation | `iter1_no_regularisation` | Fig. 22 | loss explodes, best reward 1.352 by accident |
# | boundary noise N(0, 5 m) | `iter1_boundary_noise` | Fig. 23 | no significant change, more realistic |
# | equal segment lengths (31 x ~5821 m) | `iter1_equal_lengths` | Fig. 24 | faster convergence |
# | simple slope lookahead (M = 4, l = 2000 m) | `iter1_simple_lookahead` | Fig. 25 | converges within 200 episodes, best 1.394 |
#
# Then the kept changes together (regularised state, equal lengths, boundary noise, fractional
# lookahead; `iter2_combined`, Figs. 26-27, best 1.374), the baseline of notebook 09.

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
EXPERIMENTS = [("iter1_no_regularisation", "Fig. 22", 1.352), ("iter1_boundary_noise", "Fig. 23", None),
               ("iter1_equal_lengths", "Fig. 24", None), ("iter1_simple_lookahead", "Fig. 25", 1.394),
               ("iter2_combined", "Figs. 26-27", 1.374)]
REFERENCE = ("baseline", "Fig. 20", 1.285)
base, results = nb.run_comparison(REFERENCE, EXPERIMENTS, runs, overrides=budget,
                                  seed=seed, figures_dir=figures_dir, prefix="08")
nb.experiment_table({"baseline": base, **results}, {name: thesis for name, _, thesis in [REFERENCE] + EXPERIMENTS})

# %% [markdown]
# ## Fig. 22: no state regularisation

# %%
results["iter1_no_regularisation"]["plots"]["loss_reward"]

# %% [markdown]
# ## Fig. 23: randomised segment boundaries

# %%
results["iter1_boundary_noise"]["plots"]["loss_reward"]

# %% [markdown]
# ## Fig. 24: equal segment lengths

# %%
results["iter1_equal_lengths"]["plots"]["loss_reward"]

# %% [markdown]
# ## Fig. 25: simple slope lookahead

# %%
results["iter1_simple_lookahead"]["plots"]["loss_reward"]

# %% [markdown]
# ## Figs. 26-27: the kept changes combined, and its best trip

# %%
nb.show(results["iter2_combined"]["plots"]["loss_reward"])
nb.show(results["iter2_combined"]["plots"]["trip"])

# %%
numbers = {
    "baseline": nb.experiment_numbers(base),
    "experiments": {k: nb.experiment_numbers(v) for k, v in results.items()},
    "thesis": {name: thesis for name, _, thesis in EXPERIMENTS if thesis is not None},
    "headline": [nb.headline("simple lookahead best reward", 1.394,
                             results["iter1_simple_lookahead"]["best_eval_reward"]),
                 nb.headline("combined best reward", 1.374, results["iter2_combined"]["best_eval_reward"])],
}
nb.save_numbers("08_iteration1_state", numbers, figures_dir)
pd.Series({k: v["best_eval_reward"] for k, v in results.items()}, name="best_eval_reward").round(3)
