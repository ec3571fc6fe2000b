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
# # 07 Reinforcement-learning baseline (thesis 3.6, Figs. 20-21)
#
# A DQN agent picks one of 9 power levels (0..1600 kW) per segment.  Baseline set-up
# (`configs/baseline.toml`): the **punctual** reward (Eqs. 33-36), the regularised state
# (S/L, v/v_max, t/t_max, m/m_nominal), fixed 6000 m segments (31, the last 450 m),
# gamma = 0.99, replay 1000 / batch 128, target copy every 20 episodes, epsilon from 1.0 with
# 8 half-lives, learning rate 1e-4 with 2 half-lives, 3000 episodes, a greedy evaluation every
# 10 episodes and model selection by Eq. (32).
#
# The thesis reports convergence around episode 750 and a best trip with reward **1.285**.
# In fast mode the budget is tiny (a smoke run of the same pipeline); `fast = False` trains
# the full 3000 episodes.

# %% tags=["parameters"]
fast = True          # True: 6 episodes; False: the config's 3000
figures_dir = None   # None: notebooks/_executed/figures/ (ignored); make notebooks writes figures/
runs_dir = None      # None: runs/notebooks[_fast]/ (ignored by git)
episodes = None      # override the number of episodes
eval_every = None    # override the evaluation period
seed = 0             # seed of every random draw of the run

# %%
import pandas as pd

from trainlib import notebooks as nb

runs = nb.runs_path(runs_dir, fast)
budget = nb.rl_budget(fast, episodes, eval_every)
base = nb.run_experiment("baseline", runs, overrides=budget, seed=seed, figures_dir=figures_dir,
                         prefix="07_baseline")
print(f"{base['episodes']} episodes, {base['n_segments']} segments, {base['wall_s']:.0f} s; thesis best reward 1.285")
nb.experiment_table({"baseline": base}, {"baseline": 1.285})

# %% [markdown]
# ## Fig. 20: loss and reward during training

# %%
base["plots"]["loss_reward"]

# %% [markdown]
# ## Fig. 21: the selected model's trip
# Blue dashes: the constant-speed on-time schedule; the reward punishes leaving its +-10 % band.

# %%
base["plots"]["trip"]

# %%
numbers = {
    "baseline": nb.experiment_numbers(base),
    "thesis": {"best_reward": 1.285, "convergence_episode": 750},
    "headline": nb.headline("baseline best reward", 1.285, base["best_eval_reward"]),
}
nb.save_numbers("07_rl_baseline", numbers, figures_dir)
pd.Series({k: base[k] for k in ("best_eval_reward", "arrival_s", "energy_kwh", "first_on_time_episode")})
