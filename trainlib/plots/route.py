"""Route figures: the smoothing comparison (thesis Fig. 12), a static route map and folium maps (Figs. 11, 13).

The folium maps work offline: Leaflet (the only script they need) is inlined into
the HTML from ``trainlib/plots/assets/leaflet`` (Leaflet 1.9.4, the version folium
targets, shipped with its BSD-2-Clause licence), so the route, the stations and the
legend render with no network; only the background map tiles need one.
"""
from __future__ import annotations

import base64
import html as _html
import itertools
import re
from functools import lru_cache
from pathlib import Path

import numpy as np

from . import pyplot

LEAFLET_DIR = Path(__file__).resolve().parent / "assets" / "leaflet"
"""Leaflet's dist files (leaflet.js, leaflet.css, images/) and its LICENSE, shipped with trainlib."""


def plot_smoothing(raw, routes, ax=None, highlight_sigma_m: float | None = 1000.0):
    """Thesis Fig. 12: raw elevation points and the smoothed profiles for several sigmas."""
    plt = pyplot()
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


def plot_smoothing_tradeoff(study: dict, chosen_sigma_m: float | None = 1000.0, ax=None):
    """Roughness (left axis) and RMS deviation from the points (right axis) against sigma, from
    :func:`trainlib.route.smoothing_study`; a vertical line at the chosen sigma.  Returns the Figure."""
    if ax is None:
        fig, ax = pyplot().subplots(figsize=(7, 3.5))
    else:
        fig = ax.figure
    ax.plot(study["sigma_m"], study["roughness_m"], "o-", color="tab:blue", label="roughness")
    ax.set_xlabel("sigma, m")
    ax.set_ylabel("roughness (RMS 2nd difference), m", color="tab:blue")
    ax2 = ax.twinx()
    ax2.plot(study["sigma_m"], study["deviation_m"], "s--", color="tab:red", label="deviation")
    ax2.set_ylabel("RMS deviation from the points, m", color="tab:red")
    if chosen_sigma_m is not None:
        ax.axvline(chosen_sigma_m, color="0.5", lw=0.8)
    ax.set_title("Smoothing trade-off")
    return fig


def _raw_of(route):
    raw = getattr(route, "raw", None)
    return route if raw is None else raw


def _checked_points(raw, values):
    if raw.lat_deg is None or raw.lon_deg is None:
        raise ValueError(f"{raw.source}: a route map needs lat/lon for every point; this route has none")
    vals = np.asarray(raw.elevation_m if values is None else values, float)
    if vals.shape != np.shape(raw.distance_m):
        raise ValueError(f"{raw.source}: values for the map must have one entry per point "
                         f"({np.size(raw.distance_m)}), got shape {vals.shape}")
    return np.asarray(raw.lat_deg, float), np.asarray(raw.lon_deg, float), vals


def _stations(raw, lat, lon):
    """(name, distance_m, lat, lon) of each stop, placed by interpolating the points' coordinates."""
    names = list((raw.meta or {}).get("station_names", [])) if getattr(raw, "meta", None) else []
    out = []
    for i, s in enumerate(raw.stops_m):
        name = names[i] if i < len(names) else f"stop {i + 1}"
        out.append((name, float(s), float(np.interp(s, raw.distance_m, lat)), float(np.interp(s, raw.distance_m, lon))))
    return out


def plot_route_map(route, ax=None, values=None, label: str = "raw elevation, m", cmap: str = "viridis"):
    """A static map of the route (thesis Fig. 11 without tiles): points coloured by ``values``, stations named.

    ``route`` is a :class:`trainlib.route.Route` or its raw points; ``values`` has one
    entry per raw point (default: the raw elevation).  Longitude is scaled by
    cos(latitude) so distances look right.  Needs no network, unlike the folium maps.
    """
    raw = _raw_of(route)
    lat, lon, vals = _checked_points(raw, values)
    if ax is None:
        fig, ax = pyplot().subplots(figsize=(11, 4.2))
    else:
        fig = ax.figure
    ax.plot(lon, lat, color="0.75", lw=1.0, zorder=1)
    sc = ax.scatter(lon, lat, c=vals, cmap=cmap, s=9, zorder=2)
    fig.colorbar(sc, ax=ax, label=label, shrink=0.8)
    for name, _, la, lo in _stations(raw, lat, lon):
        ax.plot(lo, la, "o", ms=6, mfc="white", mec="k", zorder=3)
        ax.annotate(name, (lo, la), xytext=(4, 5), textcoords="offset points", fontsize=8)
    ax.set_aspect(1.0 / np.cos(np.deg2rad(float(np.mean(lat)))))
    ax.set_xlabel("longitude, deg E")
    ax.set_ylabel("latitude, deg N")
    ax.set_title(f"{raw.name}: {raw.length_m / 1000:.2f} km, {len(raw.stops_m)} stations")
    return fig


# ---------------------------------------------------------------------------
# Folium maps that work offline
# ---------------------------------------------------------------------------

@lru_cache(maxsize=1)
def _leaflet_inline() -> str:
    """<style> and <script> elements holding Leaflet itself (images as data: URIs)."""
    css = (LEAFLET_DIR / "leaflet.css").read_text()

    def data_uri(m):
        png = LEAFLET_DIR / m.group(1)
        return f"url(data:image/png;base64,{base64.b64encode(png.read_bytes()).decode()})"

    css = re.sub(r"url\((images/[\w.-]+\.png)\)", data_uri, css)
    js = (LEAFLET_DIR / "leaflet.js").read_text()
    return f"<style>{css}</style>\n<script>{js}</script>"


def _offline_map_class():
    import folium
    from branca.element import Element

    class OfflineMap(folium.Map):
        """A folium Map whose HTML carries Leaflet inline instead of loading it from CDNs."""

        default_js: list = []
        default_css: list = []

        def render(self, **kwargs):
            self.get_root().header.add_child(Element(_leaflet_inline()), name="leaflet_inline")
            super().render(**kwargs)

        def _repr_html_(self, **kwargs) -> str:
            # folium's version adds "Make this Notebook Trusted to load map", misleading here
            doc = _html.escape(self.get_root().render(**kwargs), quote=True)
            return ('<div style="width:100%;"><div style="position:relative;width:100%;height:0;'
                    'padding-bottom:60%;"><iframe class="trainlib-map" srcdoc="' + doc + '" '
                    'style="position:absolute;width:100%;height:100%;left:0;top:0;border:none !important;" '
                    'allowfullscreen></iframe></div></div>')

    return OfflineMap


def _legend(caption: str, colors, lo: float, hi: float):
    """A Leaflet control with a colour bar (plain HTML and CSS: no d3, unlike branca's legend)."""
    from branca.element import MacroElement
    from jinja2 import Template

    ticks = "".join(f'<span style="position:absolute;left:{100 * f:.0f}%;transform:translateX(-{100 * f:.0f}%)">'
                    f"{lo + f * (hi - lo):.4g}</span>" for f in (0.0, 0.5, 1.0))
    body = (f'<div class="trainlib-legend" style="background:rgba(255,255,255,0.85);padding:6px 10px;'
            f'font:12px sans-serif;border-radius:4px;width:220px">'
            f'<div style="margin-bottom:3px">{_html.escape(caption)}</div>'
            f'<div style="height:10px;background:linear-gradient(to right,{",".join(colors)})"></div>'
            f'<div style="position:relative;height:14px">{ticks}</div></div>')

    class Legend(MacroElement):
        _template = Template("""
{% macro script(this, kwargs) %}
    var {{ this.get_name() }} = L.control({position: "topright"});
    {{ this.get_name() }}.onAdd = function (map) {
        var div = L.DomUtil.create("div", "trainlib-legend-control");
        div.innerHTML = {{ this.body|tojson }};
        return div;
    };
    {{ this.get_name() }}.addTo({{ this._parent.get_name() }});
{% endmacro %}
""")

        def __init__(self):
            super().__init__()
            self._name = "Legend"
            self.body = body

    return Legend()


def _stable_ids(element, counter=None) -> None:
    """Replace folium's random element ids by a sequence, so a map's HTML is the same on every run."""
    counter = itertools.count() if counter is None else counter
    element._id = f"{next(counter):04d}"
    for child in list(element._children.values()):
        _stable_ids(child, counter)


def route_map(raw, values, caption: str, colors=("blue", "green", "yellow", "orange", "red"),
              max_points: int = 4000, zoom_start: int = 8):
    """A folium map of the route's points coloured by ``values`` with a legend (thesis Figs. 11, 13).

    ``values`` has one entry per raw point (e.g. ``raw.elevation_m`` or the speed
    limit there in km/h).  At most ``max_points`` evenly spaced points are drawn, in
    the layer "route" over a grey line through every point; the stations are white
    dots.  The HTML (``.save(path)`` or the notebook output) loads no script from the
    internet; the OpenStreetMap tiles behind it need a network.
    """
    import branca.colormap as cm
    import folium

    raw = _raw_of(raw)
    lat, lon, vals = _checked_points(raw, values)
    idx = np.unique(np.linspace(0, lat.size - 1, min(lat.size, max_points)).round().astype(int))
    lo, hi = float(np.min(vals)), float(np.max(vals))
    if hi <= lo:
        hi = lo + 1.0
    cmap = cm.LinearColormap(list(colors), vmin=lo, vmax=hi, caption=caption)
    fmap = _offline_map_class()(location=[float(lat.mean()), float(lon.mean())], zoom_start=zoom_start,
                                tiles="OpenStreetMap")
    layer = folium.FeatureGroup(name="route").add_to(fmap)
    folium.PolyLine(np.column_stack([lat, lon]).tolist(), color="#555555", weight=2, opacity=0.6).add_to(layer)
    for i in idx:
        folium.CircleMarker([float(lat[i]), float(lon[i])], radius=3, weight=0, fill=True,
                            fill_opacity=0.9, fill_color=cmap(float(vals[i])),
                            tooltip=f"{raw.distance_m[i] / 1000:.2f} km: {vals[i]:.1f}").add_to(layer)
    stations = folium.FeatureGroup(name="stations").add_to(fmap)
    for name, s, la, lo_ in _stations(raw, lat, lon):
        folium.CircleMarker([la, lo_], radius=6, color="black", weight=2, fill=True, fill_color="white",
                            fill_opacity=1.0, tooltip=f"{name} ({s / 1000:.1f} km)").add_to(stations)
    _legend(caption, [cmap(lo + f * (hi - lo))[:7] for f in np.linspace(0, 1, 5)], lo, hi).add_to(fmap)
    fmap.fit_bounds([[float(lat.min()), float(lon.min())], [float(lat.max()), float(lon.max())]])
    _stable_ids(fmap.get_root())
    return fmap
