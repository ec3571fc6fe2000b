"""Segmentation on the height profile (thesis Figs. 17-19): boundaries coloured by stage, and the slope
with its threshold crossings (the lower panel of Fig. 18)."""
from __future__ import annotations

import numpy as np

from . import pyplot

STAGE_COLOURS = {"speed": "tab:blue", "slope": "tab:green", "split": "tab:red",
                 "fixed": "tab:purple", "equal": "tab:orange"}
"""Thesis colours: speed-limit changes blue, slope changes green, added splits red."""


def plot_segmentation(seg, title: str | None = None, show_limits: bool = True, ax=None):
    """The smoothed height profile with the boundaries of ``seg`` (a :class:`trainlib.segmentation.Segmentation`)
    as dots on it, one colour per stage (:data:`STAGE_COLOURS`), the count of each in the legend.

    ``show_limits`` adds the speed limit on a twin axis.  Returns the Figure.
    """
    route = seg.route
    if ax is None:
        fig, ax = pyplot().subplots(figsize=(11, 4.2))
    else:
        fig = ax.figure
    km = route.x_m / 1000.0
    ax.plot(km, route.elevation_m, color="tab:red", lw=1.2, label="smoothed height")
    x = seg.interior_m
    st = np.array(seg.stage)
    for s, c in STAGE_COLOURS.items():
        m = st == s
        if m.any():
            ax.scatter(x[m] / 1000.0, route.height_at(x[m]), s=22, color=c, zorder=3,
                       label=f"{s} ({int(m.sum())})", edgecolor="k", linewidth=0.4)
    ax.set_xlabel("distance (km)")
    ax.set_ylabel("height (m)")
    if show_limits:
        ax2 = ax.twinx()
        ax2.step(km, route.speed_limit_mps * 3.6, where="post", color="0.6", lw=0.8, alpha=0.8)
        ax2.set_ylabel("speed limit (km/h)", color="0.5")
        ax2.set_ylim(0, 1.6 * max(1.0, float(np.max(route.speed_limit_mps * 3.6))))
    ax.set_title(title or f"{route.name}: {seg.strategy} segmentation, {seg.n_segments} segments")
    ax.legend(loc="upper left", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def plot_slope_crossings(route, slope_thresh: float, crossings, ax=None):
    """The slope h' (thesis Eq. 19) along ``route``, the thresholds +-``slope_thresh`` dashed, and
    ``crossings`` = (x_m, direction) as from :func:`trainlib.segmentation.slope_crossings`
    (direction +1: up through +thresh, -1: down through -thresh).  Returns the Figure."""
    if ax is None:
        fig, ax = pyplot().subplots(figsize=(11, 2.8))
    else:
        fig = ax.figure
    x_c, d_c = (np.asarray(a) for a in crossings)
    ax.plot(route.x_m[1:] / 1000, route.slope, color="0.3", lw=0.8, label="slope h' (Eq. 19)")
    for s in (slope_thresh, -slope_thresh):
        ax.axhline(s, color="tab:green", ls="--", lw=0.8)
    ax.plot(x_c[d_c > 0] / 1000, np.full(int((d_c > 0).sum()), slope_thresh), "^", color="tab:green", ms=4,
            label="crossing, dir +1")
    ax.plot(x_c[d_c < 0] / 1000, np.full(int((d_c < 0).sum()), -slope_thresh), "v", color="tab:purple", ms=4,
            label="crossing, dir -1")
    ax.set_ylabel("slope")
    ax.set_xlabel("distance, km")
    ax.legend(fontsize=8, ncol=3)
    return fig
