"""Figures of the route-general policy (beyond the thesis): generated routes, gaps, one trip.

Pure functions ``(results, ax=None) -> Figure``; saving is the caller's choice.
"""
from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np


def _axes(ax, figsize):
    if ax is None:
        fig, ax = plt.subplots(figsize=figsize)
        return fig, ax
    return ax.figure, ax


def route_profiles(routes, reference=(), ax=None):
    """Height profiles (relative to the start) of generated routes, beside reference routes.

    ``routes``: generated :class:`trainlib.route.Route` s (thin grey-blue lines); ``reference``:
    (label, route) pairs drawn bold (the default route, TTOBench tracks).
    """
    fig, ax = _axes(ax, (10, 4.5))
    for r in routes:
        ax.plot(r.x_m / 1000.0, r.elevation_m - r.elevation_m[0], lw=0.8, color="tab:blue", alpha=0.55)
    colors = plt.cm.tab10(np.linspace(0.1, 0.9, max(len(reference), 1)))
    for (label, r), c in zip(reference, colors):
        ax.plot(r.x_m / 1000.0, r.elevation_m - r.elevation_m[0], lw=1.8, color=c, label=label)
    ax.plot([], [], color="tab:blue", alpha=0.55, label=f"{len(routes)} generated routes")
    ax.set_xlabel("distance, km")
    ax.set_ylabel("height above the start, m")
    ax.set_title("Generated freight lines and the routes they are tested beside")
    ax.legend(fontsize=8, loc="best")
    ax.grid(alpha=0.3)
    return fig


def route_distributions(stats, reference_stats=(), axes=None):
    """Histograms of length, largest |slope| and zone count of generated routes (``route_statistics``
    dicts), reference routes marked as vertical lines."""
    if axes is None:
        fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    else:
        fig = axes[0].figure
    keys = [("length_km", "length, km"), ("max_abs_slope", "largest |slope|, %"), ("zones", "speed-limit zones")]
    for ax, (k, label) in zip(axes, keys):
        scale = 100.0 if k == "max_abs_slope" else 1.0
        vals = np.array([s[k] for s in stats], float) * scale
        bins = np.arange(-0.5, vals.max() + 1.5) if k == "zones" else 15
        ax.hist(vals, bins=bins, color="tab:blue", alpha=0.7)
        for s in reference_stats:
            ax.axvline(s[k] * scale, color="tab:red", lw=1, alpha=0.7)
        ax.set_xlabel(label)
        ax.set_ylabel("routes")
    axes[0].set_title(f"{len(stats)} generated routes (red: default route and TTOBench tracks)", loc="left", fontsize=9)
    fig.tight_layout()
    return fig


def gap_histogram(table, ax=None):
    """Histogram of the gap to the exact optimum (%) per group of a benchmark table (pandas)."""
    fig, ax = _axes(ax, (8, 3.8))
    groups = list(dict.fromkeys(table["group"]))
    data = [table.loc[table["group"] == g, "gap_pct"].to_numpy() for g in groups]
    hi = max(float(np.nanmax(np.concatenate(data))), 1.0)
    ax.hist(data, bins=np.linspace(0, hi * 1.02, 30), stacked=True, label=[f"{g} ({len(d)})" for g, d in zip(groups, data)])
    med = float(np.median(table["gap_pct"]))
    p95 = float(np.quantile(table["gap_pct"], 0.95))
    ax.axvline(med, color="k", lw=1, label=f"median {med:.2f} %")
    ax.axvline(p95, color="k", lw=1, ls="--", label=f"95th percentile {p95:.2f} %")
    ax.set_xlabel("energy above the exact optimum, %")
    ax.set_ylabel("instances")
    ax.set_title("The route-general policy on instances it never saw")
    ax.legend(fontsize=8)
    return fig


def trip_against_optimum(course, trips, axes=None):
    """Speed and power along a course for several trips: ``trips`` maps a label to a result of
    :func:`trainlib.general.drive` (its ``segments``), e.g. the policy's and the optimum's."""
    if axes is None:
        fig, axes = plt.subplots(3, 1, figsize=(10, 7), sharex=True, gridspec_kw={"height_ratios": [1, 2, 1.3]})
    else:
        fig = axes[0].figure
    st = course.steps
    km = st.x_m / 1000.0
    axes[0].plot(km, st.elevation_m, color="0.4")
    axes[0].set_ylabel("height, m")
    axes[1].step(km[:-1], course.vmax * 3.6, where="post", color="0.6", lw=0.8, label="speed limit")
    for label, res in trips.items():
        seg = res["segments"]
        b = np.array([seg[0]["start_m"]] + [s["end_m"] for s in seg]) / 1000.0
        v = [s["speed_mps"] * 3.6 for s in seg]
        axes[1].plot(b[1:], v, "o-", ms=3, label=f"{label}: {res['energy_kwh']:.0f} kWh, {res['arrival_s']:.0f} s")
        axes[2].stairs([s["power_kw"] for s in seg], b, label=label)
    for bb in course.boundaries_m / 1000.0:
        axes[2].axvline(bb, color="0.85", lw=0.5, zorder=0)
    axes[1].set_ylabel("speed at segment ends, km/h")
    axes[1].legend(fontsize=8)
    axes[2].set_ylabel("power, kW")
    axes[2].set_xlabel("distance, km")
    axes[2].legend(fontsize=8)
    axes[0].set_title(f"{course.route.name}: t_max {course.t_max_s:.0f} s, mass {course.mass_kg / 1000:.0f} t")
    fig.tight_layout()
    return fig
