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
# # 02 Height smoothing (thesis 3.1, Fig. 12)
#
# The raw elevations are noisy, so the height profile is the Nadaraya-Watson Gaussian-kernel
# regression of the points (thesis Eqs. 8-9) on the 50 m simulation grid.  The kernel width
# sigma trades noise for fidelity: small sigma follows every bump of the data, large sigma
# flattens real hills.  The thesis settles on **sigma = 1000 m**.
#
# Two numbers per sigma make the compromise visible:
# * **roughness**: RMS of the profile's second difference on the grid (m), falls as sigma grows;
# * **deviation**: RMS distance between the raw points and the smoothed curve (m), rises as sigma grows.

# %% tags=["parameters"]
fast = True          # True: fewer sigmas; False: 200..1500 m in 100 m steps
figures_dir = None   # None: notebooks/_executed/figures/ (ignored); make notebooks writes figures/
route_path = None    # None: the default route
sigmas_m = None      # None: the thesis's range 200..1500 m

# %%
import numpy as np
import pandas as pd

import trainlib
from trainlib import notebooks as nb
from trainlib.plots.route import plot_smoothing, plot_smoothing_tradeoff
from trainlib.route import profile_roughness_m, smoothing_study

if sigmas_m is None:
    sigmas_m = [200, 500, 1000, 1500] if fast else list(range(200, 1501, 100))
raw = trainlib.load_route(route_path).raw
study = smoothing_study(raw, sigmas_m)
pd.DataFrame({"roughness_m": study["roughness_m"], "deviation_from_the_points_m": study["deviation_m"]},
             index=pd.Index(study["sigma_m"], name="sigma_m")).round(4)

# %% [markdown]
# ## Fig. 12: the profile for several sigmas

# %%
shown = [r for r in study["routes"] if r.sigma_m in (200, 500, 1000, 1500)] or study["routes"]
fig = plot_smoothing(raw, shown)
nb.save_figure(fig, "02_height_smoothing.png", figures_dir)
fig

# %% [markdown]
# ## Roughness against fidelity

# %%
fig = plot_smoothing_tradeoff(study, chosen_sigma_m=1000.0)
nb.save_figure(fig, "02_smoothing_tradeoff.png", figures_dir)
fig

# %% [markdown]
# ## Try it: a slider for sigma
# The figure below shows sigma = 1000 m.  Run the cell to get the slider (it needs a live
# kernel); moving it redraws the profile in place.

# %%
import ipywidgets as widgets


def _draw(sigma_m):
    one = smoothing_study(raw, [sigma_m])
    f = plot_smoothing(raw, one["routes"])
    f.axes[0].set_title(f"sigma = {sigma_m} m: roughness {one['roughness_m'][0]:.4f} m, "
                        f"deviation {one['deviation_m'][0]:.2f} m")
    return f


sigma_slider = widgets.IntSlider(value=1000, min=100, max=3000, step=100, description="sigma, m",
                                 style={"description_width": "initial"}, layout=widgets.Layout(width="640px"))
nb.slider_figure(_draw, sigma_slider);

# %%
i1000 = study["sigma_m"].index(1000.0) if 1000.0 in study["sigma_m"] else None
numbers = {
    "sigma_m": study["sigma_m"],
    "roughness_m": study["roughness_m"],
    "deviation_m": study["deviation_m"],
    "n_points": int(raw.distance_m.size),
    "roughness_raw_points_m": profile_roughness_m(np.interp(study["routes"][0].x_m, raw.distance_m,
                                                               raw.elevation_m)),
    "headline": nb.headline("RMS deviation from the points at the chosen sigma = 1000 m", "-",
                            study["deviation_m"][i1000] if i1000 is not None else None, "m"),
}
nb.save_numbers("02_height_smoothing", numbers, figures_dir)
pd.Series({k: numbers[k] for k in ("n_points", "roughness_raw_points_m")})
