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
# # 11 Iteration 4: three-stage segmentation, 3000 vs 5000 episodes (thesis 3.10, Figs. 35-40)
#
# * `iter4_combined` (Figs. 35-36): mass randomisation + slope segmentation + everything kept so far;
#   the new baseline;
# * `iter4_three_stage` (Figs. 37-38): the combined speed + slope + split segmentation (61 segments),
#   the metadata lookahead of two segments (v_max, h', dS), gamma 0.995, replay 2000 / batch 256;
#   thesis best **1.485**;
# * `final` (Figs. 39-40): the same trained for 5000 episodes; thesis best **1.506**, the model
#   evaluated in notebook 12.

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
long_budget = dict(budget, episodes=int(budget["episodes"] * 5 / 3)) if "episodes" in budget else budget
combined = nb.run_experiment("iter4_combined", runs, overrides=budget, seed=seed, figures_dir=figures_dir,
                             prefix="11_iter4_combined")
three = nb.run_experiment("iter4_three_stage", runs, overrides=budget, seed=seed, reference=combined,
                          figures_dir=figures_dir, prefix="11_iter4_three_stage")
final = nb.run_experiment("final", runs, overrides=long_budget, seed=seed, reference=three,
                          figures_dir=figures_dir, prefix="11_final")
nb.experiment_table({"iter4_combined": combined, "iter4_three_stage": three, "final": final},
                    {"iter4_three_stage": 1.485, "final": 1.506})

# %% [markdown]
# ## Figs. 35-36: the new baseline

# %%
nb.show(combined["plots"]["loss_reward"])
nb.show(combined["plots"]["trip"])

# %% [markdown]
# ## Figs. 37-38: three-stage segmentation

# %%
nb.show(three["plots"]["loss_reward"])
nb.show(three["plots"]["trip"])

# %% [markdown]
# ## Figs. 39-40: 5000 episodes (grey: 3000)

# %%
nb.show(final["plots"]["loss_reward"])
nb.show(final["plots"]["trip"])

# %%
numbers = {
    "iter4_combined": nb.experiment_numbers(combined),
    "iter4_three_stage": nb.experiment_numbers(three),
    "final": nb.experiment_numbers(final),
    "thesis": {"iter4_three_stage": 1.485, "final": 1.506, "three_stage_segments": 61},
    "headline": [nb.headline("three-stage best reward", 1.485, three["best_eval_reward"]),
                 nb.headline("final (5000 ep) best reward", 1.506, final["best_eval_reward"]),
                 nb.headline("three-stage segments", 61, three["n_segments"])],
}
nb.save_numbers("11_iteration4_segmentation", numbers, figures_dir)
pd.Series({k: numbers[k]["best_eval_reward"] for k in ("iter4_combined", "iter4_three_stage", "final")},
          name="best_eval_reward").round(3)
