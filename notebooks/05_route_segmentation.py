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

from trainlib import notebooks as nb
from trainlib import segmentation as sg
from trainlib.readers import default_route

THESIS = {"speed": 29, "slope": 20, "union": 49, "split": 11, "boundaries": 60, "segments": 61}
route = default_route()
speed = sg.segment(route, "speed")
slope = sg.segment(route, "slope", slope_thresh=slope_thresh)
combined = sg.segment(route, "combined", slope_thresh=slope_thresh, max_length_m=max_length_m)
counts = combined.counts()
print(f"speed-limit boundaries: {speed.n_segments - 1} (thesis {THESIS['speed']})")
print(f"slope boundaries:       {slope.n_segments - 1} (thesis {THESIS['slope']})")
print(f"combined: {counts.get('speed', 0)} speed + {counts.get('slope', 0)} slope = "
      f"{counts.get('speed', 0) + counts.get('slope', 0)} (thesis {THESIS['union']}), + {counts.get('split', 0)} "
      f"split (thesis {THESIS['split']}) -> {counts['boundaries']} boundaries, {counts['segments']} segments "
      f"(thesis {THESIS['segments']})")
print(f"longest combined segment {combined.lengths_m.max():.0f} m, shortest {combined.lengths_m.min():.0f} m")


# %%
def _profile(ax, title):
    ax.plot(route.x_m / 1000, route.elevation_m, color="tab:red", lw=1.2, label="smoothed height")
    ax.set_ylabel("height, m")
    ax.set_title(title)


STAGE_COLORS = {"speed": "tab:blue", "slope": "tab:green", "split": "tab:red"}


def _dots(ax, seg, label=None):
    x = seg.interior_m
    colors = [STAGE_COLORS.get(s, "k") for s in seg.stage]
    ax.scatter(x / 1000, route.height_at(x), c=colors, s=22, zorder=3, edgecolor="k", lw=0.4)
    for stage, color in STAGE_COLORS.items():
        n = sum(1 for s in seg.stage if s == stage)
        if n:
            ax.scatter([], [], c=color, s=22, edgecolor="k", lw=0.4, label=f"{stage}: {n}")
    ax.legend(fontsize=8, loc="upper left")


fig17, ax = plt.subplots(figsize=(11, 3.5))
_profile(ax, f"Segmentation on speed-limit changes (thesis Fig. 17): {speed.n_segments - 1} boundaries")
_dots(ax, speed)
ax2 = ax.twinx()
ax2.step(route.x_m[:-1] / 1000, route.step_speed_limit_mps * 3.6, where="post", color="tab:orange", lw=0.8)
ax2.set_ylabel("speed limit, km/h", color="tab:orange")
ax.set_xlabel("distance, km")
nb.save_figure(fig17, "05_fig17_speed_boundaries.png", figures_dir);

# %%
fig18, (ax, axs) = plt.subplots(2, 1, figsize=(11, 5.5), sharex=True)
_profile(ax, f"Segmentation on slope threshold crossings (thesis Fig. 18): {slope.n_segments - 1} boundaries")
_dots(ax, slope)
axs.plot(route.x_m[1:] / 1000, route.slope, color="0.3", lw=0.8, label="slope h' (Eq. 19)")
for s in (slope_thresh, -slope_thresh):
    axs.axhline(s, color="tab:green", ls="--", lw=0.8)
x_c, d_c = sg.slope_crossings(route, slope_thresh)
axs.plot(x_c[d_c > 0] / 1000, np.full((d_c > 0).sum(), slope_thresh), "^", color="tab:green", ms=4,
         label="crossing, dir +1")
axs.plot(x_c[d_c < 0] / 1000, np.full((d_c < 0).sum(), -slope_thresh), "v", color="tab:purple", ms=4,
         label="crossing, dir -1")
axs.set_ylabel("slope")
axs.set_xlabel("distance, km")
axs.legend(fontsize=8, ncol=3)
nb.save_figure(fig18, "05_fig18_slope_boundaries.png", figures_dir);

# %%
fig19, ax = plt.subplots(figsize=(11, 3.5))
_profile(ax, f"Combined segmentation with length refinement (thesis Fig. 19): {combined.n_segments} segments")
_dots(ax, combined)
ax.set_xlabel("distance, km")
nb.save_figure(fig19, "05_fig19_combined.png", figures_dir);

# %% [markdown]
# ## How the slope threshold sets the count

# %%
thresholds = thresholds or [0.0005, 0.001, 0.0015, 0.002, 0.0025, 0.003, 0.004]
curve = {"slope_thresh": thresholds,
         "slope_boundaries": [sg.segment(route, "slope", slope_thresh=h).n_segments - 1 for h in thresholds],
         "combined_segments": [sg.segment(route, "combined", slope_thresh=h, max_length_m=max_length_m).n_segments
                               for h in thresholds]}
for h, a, b in zip(*curve.values()):
    print(f"h'_thresh {h:.4f}: {a:3d} slope boundaries, {b:3d} combined segments")

# %% [markdown]
# ## Try it: a slider for h'_thresh
# The figure below shows h'_thresh = 0.002.  Run the cell to get the slider (it needs a live
# kernel); moving it redraws the combined segmentation in place.

# %%
import ipywidgets as widgets


def _draw(slope_thresh):
    seg = sg.segment(route, "combined", slope_thresh=slope_thresh, max_length_m=max_length_m)
    f, a = plt.subplots(figsize=(11, 3.5))
    _profile(a, f"h'_thresh = {slope_thresh:.4f}: {seg.n_segments} segments {seg.counts()}")
    _dots(a, seg)
    a.set_xlabel("distance, km")
    return f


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
counts
