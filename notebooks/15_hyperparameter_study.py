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
# # 15 Hyper-parameter and seed studies (beyond the thesis: limitation 4)
#
# The thesis chose its hyper-parameters by pairwise comparisons, because training "already took an
# excessive amount of time"; this project's final configuration was found by hand-started runs, each
# judged on the seeds it ran on.  Seed-to-seed spread is larger than most effects being compared.  Here
# the choice is an **Optuna study** (`trainlib.study`): a study file names a base config, a search space,
# the seeds each trial averages over and the episode budget; the objective is the **mean gap in % to the
# exact optimum** (`trainlib.optimal`) over seeds x masses 0.9 / 1.0 / 1.1 x 1750 t; a late arrival is a
# failed trial; hopeless trials are pruned on their intermediate gaps.  The same commands outside the
# notebook:
#
# ```
# python -m trainlib study configs/studies/shielded.toml --workers 2     # or --storage postgresql://...
# python -m trainlib study-report shielded
# python -m trainlib study configs/studies/final_seeds.toml --workers 2  # the seed study below
# ```
#
# Fast mode (`make test`) runs `configs/studies/smoke.toml` (4 trials of 16 episodes on a 12 km toy
# route) and a 2-seed study of it: the machinery, not the numbers.

# %% tags=["parameters"]
fast = True              # True: smoke study (4 trials x 16 episodes, toy route) and a 2-seed study of it
figures_dir = None       # None: notebooks/_executed/figures/ (ignored); make notebooks writes figures/
runs_dir = None          # None: fast -> runs/notebooks_fast/studies, full -> runs/studies (the CLI's folder)
study_file = None        # None: configs/studies/smoke.toml (fast) or configs/studies/shielded.toml (full)
trials = None            # None: the study file's
workers = None           # None: 1 (fast) or 2 (full)
storage = None           # None: the journal file in the study folder; or postgresql://USER@HOST:PORT/DB
seed_study_file = None   # None: configs/studies/final_seeds.toml (full: configs/final.toml over seeds 0..7)
seeds = None             # fast mode's seed study: None -> [0, 1]

# %%
from pathlib import Path

import pandas as pd

from trainlib import notebooks as nb
from trainlib import study as st

configs = nb.REPO_DIR / "configs" / "studies"
root = (st.STUDIES_DIR if not fast else nb.runs_path(None, fast) / "studies") if runs_dir is None \
    else Path(runs_dir) / "studies"
spec = st.load_study_file(study_file or configs / ("smoke.toml" if fast else "shielded.toml"))
workers = workers or (1 if fast else 2)
print(f"study {spec.name}: base {spec.base.name}, {spec.episodes} episodes x seeds {list(spec.seeds)}, "
      f"masses {list(spec.masses)}, {trials or spec.trials} trials, pruner {spec.pruner['kind']}, "
      f"storage {storage or root / spec.name / 'journal.log'}")

# %% [markdown]
# ## The search space

# %%
pd.DataFrame([k.to_dict() for k in spec.knobs]).set_index("name")

# %% [markdown]
# ## Run (or continue) the study
# A study with this name continues where it stopped: the trials it already holds count, a dead
# worker's running trial is queued again.  With the full parameters and the study already run by the
# command line, nothing new is trained here.

# %%
summary = st.run_study(spec, trials=trials, workers=workers, storage=storage, root=root)
pd.Series({k: v for k, v in summary.items() if k not in ("numbers",)})

# %% [markdown]
# ## The trials
# `gap_pct` is the objective (COMPLETE trials only); `last_reported_gap_pct` the nominal-mass gap a
# pruned trial last reported; `late` names the seeds and masses of a failed trial.

# %%
study = st.open_study(spec, storage, root)
table = st.trials_table(study)
table.round(4)

# %% [markdown]
# ## Optimisation history, parameter importances, per-parameter slices
# Optuna's matplotlib figures (no browser needed).  Importances (Optuna's PED-ANOVA) need at least two
# completed trials and mean little with few.

# %%
drawn = {}
for name, fn, need in (("history", st.plot_history, 1), ("importances", st.plot_importances, 2),
                       ("slices", st.plot_slices, 1)):
    if summary["complete"] < need:
        print(f"{name}: needs {need} completed trial(s), the study has {summary['complete']}")
        continue
    fig = fn(study)
    drawn[name] = str(nb.save_figure(fig, f"15_{name}.png", figures_dir))
    nb.show(fig)

# %% [markdown]
# ## The best configuration, as a config `python -m trainlib train` accepts

# %%
best = None
if summary["complete"]:
    best = st.export_best(spec, study, root / spec.name / "best.toml", force=True)
    print(Path(best["path"]).read_text()[:1500])

# %% [markdown]
# ## Seed study of the thesis's final configuration
# `configs/final.toml` (thesis 3.10-3.11, 5000 episodes) over 8 seeds: how often does it reach the
# thesis's **4.7 %** saving against constant 800 kW, and how are its gaps to the exact optimum spread?
# (README: seeds 0-2 gave -1.9 / +2.5 / -2.8 % and 6.7-12.5 % above the optimum.)  Fast mode: the smoke
# study's base over two seeds.

# %%
if fast:
    seed_spec = st.seed_study_spec(spec.base, seeds or [0, 1], name=f"{spec.name}_seeds", masses=spec.masses)
else:
    seed_spec = st.load_study_file(seed_study_file or configs / "final_seeds.toml")
seed_summary = st.run_study(seed_spec, workers=workers, storage=storage, root=root)
seeds_table = st.seed_table(st.open_study(seed_spec, storage, root))
seeds_table.round(3)

# %%
reached = int(seeds_table["reaches_target"].sum())
gaps = seeds_table["gap_pct_x1"]
print(f"{seed_spec.base.name}: {reached} of {len(seeds_table)} seeds reach the thesis's 4.7 % saving against "
      f"800 kW (on time); gap to the optimum at 1750 t: median {gaps.median():.2f} %, "
      f"range {gaps.min():.2f} - {gaps.max():.2f} %")
fig = st.plot_seed_gaps(seeds_table)
nb.save_figure(fig, "15_seed_study.png", figures_dir)
nb.show(fig)

# %%
numbers = {
    "fast": fast, "study": spec.name, "study_summary": {k: v for k, v in summary.items() if k != "numbers"},
    "best": best, "figures": drawn, "seed_study": seed_spec.name, "seed_summary": seed_summary,
    "seeds": seeds_table.to_dict(orient="records"),
    "headline": [
        nb.headline(f"{seed_spec.base.name}: seeds reaching 4.7 % below 800 kW", "4.7 % (one run)",
                    f"{reached} of {len(seeds_table)}"),
        nb.headline(f"{seed_spec.base.name}: median gap to the optimum over seeds", None,
                    float(gaps.median()), "%"),
        nb.headline(f"study {spec.name}: best mean gap to the optimum ({summary['complete']} complete, "
                    f"{summary['pruned']} pruned)", None,
                    None if summary["best_value"] is None else float(summary["best_value"]), "%"),
    ],
}
nb.save_numbers("15_hyperparameter_study", numbers, figures_dir)
