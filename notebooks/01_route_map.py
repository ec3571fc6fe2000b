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
# # 01 Route map (thesis 3.1, Figs. 11 and 13)
#
# The Kybartai -> Paneriai freight route (180.45 km in the thesis) drawn on a map twice:
# the points coloured by their **raw elevation** (thesis Fig. 11) and by the **speed limit**
# in force there (thesis Fig. 13; 90 km/h wherever no zone lowers it).
# The maps are also written as HTML into `figures_dir` (by default the ignored
# `notebooks/_executed/figures/`; `make notebooks` refreshes `figures/`); open them in a browser.
#
# The maps work offline: Leaflet, the one script they need, is inlined into the HTML from
# the copy trainlib ships, so the route, the stations (white dots) and the legend appear with
# no network.  Only the background map tiles come from OpenStreetMap and need a network;
# without one the map is grey behind the route.  A static matplotlib map comes first, for
# batch outputs and the README.

# %% tags=["parameters"]
fast = True          # True: a lighter map (fewer markers); False: every point
figures_dir = None   # None: notebooks/_executed/figures/ (ignored); make notebooks writes figures/
route_path = None    # None: the default route folder data/kybartai_paneriai

# %%
import numpy as np
import pandas as pd

import trainlib
from trainlib import notebooks as nb
from trainlib.physics import KMH
from trainlib.plots.route import plot_route_map, route_map
from trainlib.route import speed_limit_at

route = trainlib.load_route(route_path)
raw = route.raw
max_points = 800 if fast else 100_000
print(f"{raw.name}: {raw.distance_m.size} points, {raw.length_m / 1000:.2f} km, "
      f"{len(raw.zones)} speed zones, {len(raw.stops_m)} stations")

# %% [markdown]
# ## The route at a glance (static, no tiles)

# %%
fig = plot_route_map(route, label="raw elevation, m")
nb.save_figure(fig, "01_route_map.png", figures_dir)
fig

# %% [markdown]
# ## Raw elevation (Fig. 11)
# Each point is coloured by its elevation above sea level as read from the route folder
# (the thesis queried the Google Elevation API; our provenance is in `data/README.md`).

# %%
elevation_map = route_map(raw, raw.elevation_m, "raw elevation, m", max_points=max_points)
elevation_html = nb.figures_path(figures_dir) / "01_route_elevation.html"
elevation_map.save(str(elevation_html))
elevation_map

# %% [markdown]
# ## Speed limits (Fig. 13)
# The zones are intervals along the track; outside them the limit is 90 km/h.

# %%
limit_kmh = speed_limit_at(raw.distance_m, raw.zones, raw.default_limit_kmh) / KMH
limit_map = route_map(raw, limit_kmh, "speed limit, km/h", colors=("red", "orange", "yellow", "green"),
                         max_points=max_points)
limit_html = nb.figures_path(figures_dir) / "01_route_speed_limits.html"
limit_map.save(str(limit_html))
limit_map

# %%
numbers = {
    "n_points": int(raw.distance_m.size),
    "length_km": raw.length_m / 1000.0,
    "elevation_min_m": float(np.min(raw.elevation_m)),
    "elevation_max_m": float(np.max(raw.elevation_m)),
    "n_speed_zones": len(raw.zones),
    "speed_limit_min_kmh": float(limit_kmh.min()),
    "speed_limit_max_kmh": float(limit_kmh.max()),
    "n_stations": len(raw.stops_m),
    "maps": [elevation_html.name, limit_html.name],
    "static_map": "01_route_map.png",
    "headline": nb.headline("route length", 180.45, raw.length_m / 1000.0, "km"),
}
nb.save_numbers("01_route_map", numbers, figures_dir)
pd.Series({k: v for k, v in numbers.items() if k not in ("maps", "headline")})
