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
# # 14 One policy for every route (beyond the thesis: its limitation 3)
#
# The thesis's agent, and this project's per-route `final_shielded` model, learn one route.  The
# thesis names this as its limitation 3: retraining for every route and every set of constraints
# is wasteful.  Here one network drives *any* route: it sees only what a driver could know at a
# segment boundary (speed, remaining distance and time, the slack against the fastest trip, the
# mass, the next segments' lengths, slopes and limits, a preview of each power level's outcome),
# never a route index or an absolute position.  The time target stays in the dynamics (the
# shield), so every trip is on time whenever the fastest trip is.
#
# It is trained on generated freight lines (`trainlib.generator`) by imitating the exact optimum
# (`trainlib.optimal`) with DAgger, and measured on routes it never saw against that optimum.
# Before departure it drives the line once for each of 199 *views*: the observation is told 0.25-4
# times the real slack, 0.7-1.4 times the real mass and 0.5-2 times the real grades (the physics and
# the shield keep the real ones).  The trips of the three cheapest views are then improved by
# rollout with the policy as base: every one-segment change of a trip, the policy driving on from
# there, is tried, and a cheaper on-time one replaces it, until none is cheaper.  Last, the three
# cheapest results are polished by local search over their levels (one level up or down, or one down
# and another up, each move simulated exactly), the policy no longer asked.  The cheapest trip is
# driven (`trainlib.general.drive_searched`, as `python -m trainlib drive` does); each decision of
# the policy is one observation and one network pass.  `policy_gap_pct` below is the policy as
# trained (all scales 1), `views_gap_pct` the views' pick before the rollout, `rollout_gap_pct` the
# rollout's trip before the polish.

# %% tags=["parameters"]
fast = True           # True: train a tiny policy on a few short routes; False: the shipped models/general
figures_dir = None    # None: notebooks/_executed/figures/ (ignored); make notebooks writes figures/
policy_dir = None     # None: fast -> a tiny policy trained here; full -> models/general
n_generated = None    # generated test routes in the suite (None: 3 fast, 50 full)
n_routes_shown = 12   # generated routes drawn beside the default route and the TTOBench tracks
n_routes_stats = None # generated routes in the distributions (None: 40 fast, 300 full)
seed = 0              # seed of the tiny policy's training (fast mode)

# %%
import json
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

import trainlib
from trainlib import generator
from trainlib import general_training as gt
from trainlib import notebooks as nb
from trainlib.general import Course, drive, drive_searched
from trainlib.plots import general as gplots
from trainlib.readers import default_route
from trainlib.route import DATA_DIR

n_generated = n_generated or (3 if fast else 50)
n_routes_stats = n_routes_stats or (40 if fast else 300)
tracks = {p.stem: trainlib.load_route(p) for p in sorted((DATA_DIR / "ttobench" / "tracks").glob("CH_*.json"))}
reference = [("default route (stand-in)", default_route())] + list(tracks.items())

# %% [markdown]
# ## The generated routes
# Stretches of level track, climbs and dips (1-12 km, |slope| up to 1.7 %, the steepest TTOBench
# track in data/), smoothed; 0-8 speed-limit zones of 40-80 km/h below the 90 km/h line limit;
# 20-200 km long.  Training draws from `TRAIN_SEEDS`, model selection from `VALIDATION_SEEDS`, the
# benchmark from `TEST_SEEDS`; the three never overlap.  These are the generator's defaults and the
# ranges of the test routes; half of the training and validation routes of `configs/general.toml`
# come from wider ranges (5-80 km, slopes up to 3.5 %, line limits 90-140 km/h, up to 14 zones of
# 50 m - 6 km that may touch; `data/README.md`).

# %%
shown = [generator.generate_route(s) for s in generator.TEST_SEEDS[:n_routes_shown]]
fig = gplots.route_profiles(shown, reference)
nb.save_figure(fig, "14_generated_routes.png", figures_dir)
fig

# %%
stats = [generator.route_statistics(generator.generate_route(s)) for s in generator.TRAIN_SEEDS[:n_routes_stats]]
ref_stats = [generator.route_statistics(r) for _, r in reference]
fig = gplots.route_distributions(stats, ref_stats)
nb.save_figure(fig, "14_route_distributions.png", figures_dir)
nb.show(fig)
pd.DataFrame(ref_stats).round(4)

# %% [markdown]
# ## The policy
# Full mode loads the shipped policy (`models/general`, an ensemble of 4 networks trained by
# `python -m trainlib train-general configs/general_hilly_more.toml --out models/general`); fast mode
# trains a tiny one here on a few short routes, so that the notebook runs in seconds.

# %%
if policy_dir is None and fast:
    tiny = gt.GeneralTrainConfig(name="notebook14", seed=seed, rounds=1, first_instances=4, instances_per_round=3,
                                 validation_instances=2, epochs=5, workers=1,
                                 distribution=generator.InstanceDistribution(
                                     generator=generator.GeneratorConfig(length_km=(20.0, 40.0))))
    trained = gt.train_general(tiny, None, progress=False)
    policy, training = trained["policy"], {k: v for k, v in trained.items() if k != "policy"}
else:
    policy = gt.load_policy(policy_dir)
    training = json.loads((Path(policy_dir or gt.SHIPPED_POLICY_DIR) / "training.json").read_text())
pd.DataFrame(training["history"])

# %% [markdown]
# ## The test suite: routes it never saw
# Generated routes from `TEST_SEEDS`, the default route at 15 000 s, and every TTOBench track at
# slacks 0.1 / 0.3 / 0.6 and masses 0.9 / 1.0 / 1.1 x 1750 t (fast mode: three generated routes
# and the Swiss tracks at nominal mass and slack 0.3, no default route).  Each trip beside the exact optimum, the best on-time constant power and the
# punctual heuristic.  `python bench/generalisation.py` runs the same suite.

# %%
from tqdm.auto import tqdm

suite = gt.benchmark_suite(n_generated)
if fast:
    suite = [(g, s) for g, s in suite if g == "generated" or (g == "ttobench" and s[3] == 1.0 and "CH_" in s[1]
                                                                and s[2] == 0.3)]
rows = [gt.evaluate_instance((g, spec, policy)) for g, spec in tqdm(suite, desc="suite")]
table = pd.DataFrame(rows)
table[["group", "instance", "length_km", "slack", "mass_t", "energy_kwh", "optimum_kwh", "gap_pct", "slack_scale",
       "views_gap_pct", "rollout_gap_pct", "policy_gap_pct", "best_constant_kwh", "heuristic_kwh", "on_time"]].round(2)

# %%
summary = {"instances": len(table), "on_time_share": float(table["on_time"].mean()),
           "median_gap_pct": float(table["gap_pct"].median()),
           "p95_gap_pct": float(table["gap_pct"].quantile(0.95)), "max_gap_pct": float(table["gap_pct"].max()),
           "median_gap_vs_best_constant_pct": float(table["gap_vs_best_constant_pct"].median()),
           "share_below_best_constant": float((table["gap_vs_best_constant_pct"] < 0).mean()),
           "policy_as_trained_median_gap_pct": float(table["policy_gap_pct"].median()),
           "policy_as_trained_p95_gap_pct": float(table["policy_gap_pct"].quantile(0.95)),
           "views_only_median_gap_pct": float(table["views_gap_pct"].median()),
           "views_only_p95_gap_pct": float(table["views_gap_pct"].quantile(0.95)),
           "rollout_only_median_gap_pct": float(table["rollout_gap_pct"].median()),
           "rollout_only_p95_gap_pct": float(table["rollout_gap_pct"].quantile(0.95)),
           "search_median_ms": float(table["search_ms"].median()),
           "optimum_median_ms": float(1e3 * table["optimum_s"].median())}
pd.Series(summary)

# %%
fig = gplots.gap_histogram(table)
nb.save_figure(fig, "14_gap_histogram.png", figures_dir)
fig

# %% [markdown]
# ## The worst instance, against its optimum

# %%
def both_trips(inst):
    course = Course.from_instance(inst, policy.config.params)
    mine = drive_searched(policy, course)
    plan = gt.optimum_from(course, gt.DriveState(0, course.params.v_floor_mps, 0.0, 0.0))
    idx = np.searchsorted(np.asarray(course.params.power_levels_kw), plan.levels_kw)
    opt = drive(policy, course, shield=False, levels=idx)
    return course, {"general policy": mine, "exact optimum": opt}


worst = table.loc[table["gap_pct"].idxmax()]
worst_spec = suite[int(table["gap_pct"].idxmax())][1]
course, trips = both_trips(gt.build_instance(worst_spec, policy.config.params))
fig = gplots.trip_against_optimum(course, trips)
nb.save_figure(fig, "14_worst_instance.png", figures_dir)
fig

# %% [markdown]
# ## Try it: pick a route, a mass and a slack
# The figure below is the first test route at nominal mass and slack 0.3.  Run the cell to get the
# sliders (they need a live kernel); each change drives the policy and solves the optimum anew.

# %%
import ipywidgets as widgets

wide = dict(style={"description_width": "initial"}, layout=widgets.Layout(width="520px"))
route_k = widgets.IntSlider(value=0, min=0, max=49, description="test route (TEST_SEEDS + k)", **wide)
mass_factor = widgets.FloatSlider(value=1.0, min=0.8, max=1.2, step=0.05, description="mass x 1750 t", **wide)
slack = widgets.FloatSlider(value=0.3, min=0.05, max=0.8, step=0.05, description="slack over the fastest trip", **wide)


def _draw(k):
    route = generator.generate_route(generator.TEST_SEEDS.start + int(k))
    c, t = both_trips(generator.make_instance(route, slack.value, mass_factor.value, policy.config.params))
    fig = gplots.trip_against_optimum(c, t)
    plt.close(fig)
    return fig


picker = nb.slider_figure(_draw, route_k)
for w in (mass_factor, slack):                        # the other two controls redraw the same figure
    w.observe(lambda change: picker._changed({"new": route_k.value}), names="value")
nb.show(widgets.VBox([mass_factor, slack]))

# %%
numbers = {"summary": summary, "worst": {"instance": worst["instance"], "gap_pct": float(worst["gap_pct"])},
           "training": {k: training.get(k) for k in ("wall_s", "labels", "selected_round", "selected_val_mean_gap_pct")},
           "headline": [nb.headline("median gap to the exact optimum on unseen instances", "-",
                                    round(summary["median_gap_pct"], 3), "%"),
                        nb.headline("95th-percentile gap on unseen instances", "-", round(summary["p95_gap_pct"], 3), "%")]}
nb.save_numbers("14_general_policy", numbers, figures_dir);
