"""Route figures: the smoothing comparison (thesis Fig. 12) and folium maps of the points (Figs. 11, 13)."""
from __future__ import annotations

import numpy as np


def plot_smoothing(raw, routes, ax=None, highlight_sigma_m: float | None = 1000.0):
    """Thesis Fig. 12: raw elevation points and the smoothed profiles for several sigmas."""
    from . import use_agg_if_headless

    use_agg_if_headless()
    import matplotlib.pyplot as plt

    if ax is None:
        fig, ax = plt.subplots(figsize=(11, 4))
    else:
        fig = ax.figure
    ax.scatter(raw.distance_m / 1000.0, raw.elevation_m, s=3, c="0.6", label="raw points", zorder=1)
    cmap = plt.get_cmap("viridis")
    for i, r in enumerate(routes):
        lw = 2.2 if highlight_sigma_m is not None and r.sigma_m == highlight_sigma_m else 1.0
        ax.plot(r.x_m / 1000.0, r.elevation_m, lw=lw, color=cmap(i / max(len(routes) - 1, 1)),
                label=f"sigma = {r.sigma_m:g} m", zorder=2)
    ax.set_xlabel("distance along the route, km")
    ax.set_ylabel("height, m")
    ax.legend(loc="best", fontsize=8, ncol=2)
    ax.set_title("Height profile smoothing (thesis Fig. 12)")
    return fig


def route_map(raw, values, caption: str, colors=("blue", "green", "yellow", "orange", "red"),
              max_points: int = 4000, zoom_start: int = 8):
    """A folium map of the route's points coloured by ``values`` with a legend (thesis Figs. 11, 13).

    ``values`` has one entry per raw point (e.g. ``raw.elevation_m`` or the speed
    limit there in km/h).  At most ``max_points`` evenly spaced points are drawn.
    """
    import branca.colormap as cm
    import folium

    if raw.lat_deg is None or raw.lon_deg is None:
        raise ValueError(f"{raw.source}: route_map needs lat/lon for every point; this route has none")
    vals = np.asarray(values, float)
    if vals.shape != np.shape(raw.distance_m):
        raise ValueError(f"{raw.source}: values for the map must have one entry per point "
                         f"({np.size(raw.distance_m)}), got shape {vals.shape}")
    lat, lon = np.asarray(raw.lat_deg, float), np.asarray(raw.lon_deg, float)
    idx = np.unique(np.linspace(0, lat.size - 1, min(lat.size, max_points)).round().astype(int))
    lo, hi = float(np.min(vals)), float(np.max(vals))
    if hi <= lo:
        hi = lo + 1.0
    cmap = cm.LinearColormap(list(colors), vmin=lo, vmax=hi, caption=caption)
    fmap = folium.Map(location=[float(lat.mean()), float(lon.mean())], zoom_start=zoom_start,
                      tiles="OpenStreetMap")
    for i in idx:
        folium.CircleMarker([float(lat[i]), float(lon[i])], radius=3, weight=0, fill=True,
                            fill_opacity=0.9, fill_color=cmap(float(vals[i])),
                            tooltip=f"{raw.distance_m[i] / 1000:.2f} km: {vals[i]:.1f}").add_to(fmap)
    cmap.add_to(fmap)
    fmap.fit_bounds([[float(lat.min()), float(lon.min())], [float(lat.max()), float(lon.max())]])
    return fmap
