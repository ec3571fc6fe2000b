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
# # 05 Route segmentation (thesis 3.4, Figs. 17-19)
#
# The agent switches power only at segment boundaries.  The thesis's three-stage procedure:
#
# 1. **speed limits** (Fig. 17): a boundary wherever the limit changes; thesis: 29 points;
# 2. **slope changes** (Fig. 18): where the slope h' (Eq. 19), after being beyond the threshold
#    h'_thresh = 0.002 in one direction, first crosses it in the other; thesis: 20 points;
# 3. **combined and refined** (Fig. 19): the union (thesis: 49), then every segment longer than
#    Delta S_max = 6000 m split into the fewest equal parts (thesis: +11 -> 60 points, 61 segments);
#
# and in training each boundary moves by N(0, 5 m) per episode (Eq. 20).
# Our route is a public stand-in for the thesis's private data (see `data/README.md`): the speed
# zones were designed with the thesis's 29 limit changes, the terrain is synthetic, so the slope
# count differs.

# %% tags=["parameters"]
fast = True            # segmentation is fast either way; kept for a uniform interface
figures_dir = None     # None: notebooks/_executed/figures/ (ignored); make notebooks writes figures/
slope_thresh = 0.002   # h'_thresh
max_length_m = 6000.0  # Delta S_max
thresholds = None      # h'_thresh values for the count curve (None: 0.0005 .. 0.004)

# %%
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from trainlib import notebooks as nb
from trainlib import segmentation as sg
from trainlib.plots.segmentation import plot_segmentation, plot_slope_crossings
from trainlib.readers import default_route

THESIS = {"speed": 29, "slope": 20, "union": 49, "split": 11, "boundaries": 60, "segments": 61}
route = default_route()
speed = sg.segment(route, "speed")
slope = sg.segment(route, "slope", slope_thresh=slope_thresh)
combined = sg.segment(route, "combined", slope_thresh=slope_thresh, max_length_m=max_length_m)
counts = combined.counts()
pd.DataFrame({"thesis": THESIS,
              "ours": {"speed": speed.n_segments - 1, "slope": slope.n_segments - 1,
                       "union": counts.get("speed", 0) + counts.get("slope", 0), "split": counts.get("split", 0),
                       "boundaries": counts["boundaries"], "segments": counts["segments"]}}).rename_axis("boundaries")

# %% [markdown]
# Longest and shortest combined segment:

# %%
pd.Series({"longest_m": combined.lengths_m.max(), "shortest_m": combined.lengths_m.min()}).round(0)

# %%
fig17 = plot_segmentation(speed, f"Segmentation on speed-limit changes (thesis Fig. 17): {speed.n_segments - 1} boundaries")
nb.save_figure(fig17, "05_fig17_speed_boundaries.png", figures_dir)
fig17

# %%
fig18, (ax, axs) = plt.subplots(2, 1, figsize=(11, 5.5), sharex=True)
plot_segmentation(slope, f"Segmentation on slope threshold crossings (thesis Fig. 18): {slope.n_segments - 1} boundaries",
                  show_limits=False, ax=ax)
plot_slope_crossings(route, slope_thresh, sg.slope_crossings(route, slope_thresh), ax=axs)
nb.save_figure(fig18, "05_fig18_slope_boundaries.png", figures_dir)
fig18

# %%
fig19 = plot_segmentation(combined, f"Combined segmentation with length refinement (thesis Fig. 19): "
                                    f"{combined.n_segments} segments", show_limits=False)
nb.save_figure(fig19, "05_fig19_combined.png", figures_dir)
fig19

# %% [markdown]
# ## How the slope threshold sets the count

# %%
thresholds = thresholds or [0.0005, 0.001, 0.0015, 0.002, 0.0025, 0.003, 0.004]
curve = {"slope_thresh": thresholds,
         "slope_boundaries": [sg.segment(route, "slope", slope_thresh=h).n_segments - 1 for h in thresholds],
         "combined_segments": [sg.segment(route, "combined", slope_thresh=h, max_length_m=max_length_m).n_segments
                               for h in thresholds]}
pd.DataFrame(curve).set_index("slope_thresh")

# %% [markdown]
# ## Try it: a slider for h'_thresh
# The figure below shows h'_thresh = 0.002.  Run the cell to get the slider (it needs a live
# kernel); moving it redraws the combined segmentation in place.

# %%
import ipywidgets as widgets


def _draw(slope_thresh):
    seg = sg.segment(route, "combined", slope_thresh=slope_thresh, max_length_m=max_length_m)
    return plot_segmentation(seg, f"h'_thresh = {slope_thresh:.4f}: {seg.n_segments} segments {seg.counts()}",
                             show_limits=False)


thresh_slider = widgets.FloatSlider(value=0.002, min=0.0005, max=0.006, step=0.0005, readout_format=".4f",
                                    description="slope threshold h'_thresh", style={"description_width": "initial"},
                                    layout=widgets.Layout(width="640px"))
nb.slider_figure(_draw, thresh_slider);

# %%
noisy = combined.with_noise(np.random.default_rng(0), 5.0)
numbers = {
    "speed_boundaries": speed.n_segments - 1,
    "slope_boundaries": slope.n_segments - 1,
    "combined_counts": counts,
    "combined_lengths_max_m": float(combined.lengths_m.max()),
    "combined_lengths_min_m": float(combined.lengths_m.min()),
    "noise_shift_rms_m": float(np.sqrt(np.mean((noisy.interior_m - combined.interior_m) ** 2))),
    "slope_thresh": slope_thresh, "max_length_m": max_length_m,
    "threshold_curve": curve,
    "fixed_segments": sg.segment(route, "fixed").n_segments,
    "equal_segments": sg.segment(route, "equal").n_segments,
    "thesis": THESIS,
    "headline": [nb.headline("speed-limit boundaries", THESIS["speed"], speed.n_segments - 1),
                 nb.headline("slope boundaries", THESIS["slope"], slope.n_segments - 1),
                 nb.headline("combined segments", THESIS["segments"], combined.n_segments)],
}
nb.save_numbers("05_route_segmentation", numbers, figures_dir)
pd.Series(counts)
