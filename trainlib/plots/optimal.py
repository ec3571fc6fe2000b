"""The optimal trip profile (Fig. 14 style) and the energy-time trade-off curve."""
from __future__ import annotations

import numpy as np

from . import pyplot
from .trip import plot_trip


def plot_optimal_trip(result, route=None, title: str | None = None):
    """Fig.-14-style profile of an :class:`trainlib.optimal.OptimalResult`, its segment boundaries
    marked on the power panel; returns the Figure (see :func:`trainlib.plots.trip.plot_trip`)."""
    title = title or (f"least-energy schedule: {result.energy_kwh:.1f} kWh, arrival {result.arrival_s:.0f} s, "
                      f"{len(result.levels_kw)} segments")
    fig = plot_trip(result.trip, route=route, title=title, t_max_s=result.trip.t_max_s)
    for ax in fig.axes[1:2]:
        for b in result.boundaries_m[1:-1]:
            ax.axvline(b / 1000.0, color="0.8", lw=0.5, zorder=0)
    return fig


def plot_energy_time(curve: dict, constant: list[dict] | None = None, heuristic: dict | None = None,
                     t_max_s: float | None = None, optimum: dict | None = None, title: str | None = None,
                     points: dict | None = None, ax=None):
    """Least energy against the arrival target (a :func:`trainlib.optimal.tradeoff_curve`), with
    constant-power trips, the heuristic, the optimum at t_max and any other ``points``
    (label -> dict with ``arrival_s`` and ``energy_kwh``, e.g. a trained model) as markers.
    Returns the Figure."""
    if ax is None:
        fig, ax = pyplot().subplots(figsize=(8.5, 5))
    else:
        fig = ax.figure
    T = np.asarray(curve["target_s"])
    E = np.asarray(curve["energy_kwh"])
    ax.plot(T, E, "-", color="tab:blue", lw=1.8, label="least energy, arrival <= target")
    if "lower_bound_kwh" in curve and not curve.get("searched", False):
        ax.plot(T, curve["lower_bound_kwh"], ":", color="tab:blue", lw=1, label="Lagrangian lower bound")
    lim = (0.8 * T.min(), 1.05 * T.max())
    if constant:
        for s in constant:
            if lim[0] <= s["arrival_s"] <= lim[1]:
                ax.scatter(s["arrival_s"], s["energy_kwh"], color="tab:orange", marker="s", zorder=3)
                ax.annotate(f"{s['power_kw']:.0f} kW", (s["arrival_s"], s["energy_kwh"]), fontsize=8,
                            xytext=(4, 4), textcoords="offset points")
        ax.scatter([], [], color="tab:orange", marker="s", label="constant power")
    if heuristic:
        ax.scatter(heuristic["arrival_s"], heuristic["energy_kwh"], color="tab:green", marker="^", s=50,
                   zorder=3, label="punctual heuristic")
    if optimum:
        ax.scatter(optimum["arrival_s"], optimum["energy_kwh"], color="tab:red", marker="*", s=120, zorder=4,
                   label="optimum at t_max")
    for (label, d), marker, color in zip((points or {}).items(), "PXhpd", ("tab:purple", "0.3", "tab:brown",
                                                                              "tab:pink", "tab:olive")):
        ax.scatter(d["arrival_s"], d["energy_kwh"], color=color, marker=marker, s=80, zorder=4, label=label)
    if t_max_s:
        ax.axvline(t_max_s, color="k", ls="--", lw=0.8, label="t_max")
    ax.set_xlim(*lim)
    ax.set_xlabel("arrival time (s)")
    ax.set_ylabel("energy (kWh)")
    ax.set_title(title or "energy-time trade-off (one power level per segment)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def plot_energy_ratios(results: dict, keys, ax=None):
    """Grouped bars: the energy of each strategy in ``keys`` relative to the exact optimum, one group
    of bars per entry of ``results`` (name -> dict holding ``optimum`` and each key, each a dict with
    ``energy_kwh``, or None for a strategy that has no result there).  Returns the Figure."""
    if ax is None:
        fig, ax = pyplot().subplots(figsize=(9, 4))
    else:
        fig = ax.figure
    keys = list(keys)
    width = 0.8 / max(len(results), 1)
    for k, (name, r) in enumerate(results.items()):
        e_opt = r["optimum"]["energy_kwh"]
        vals = [(r[key]["energy_kwh"] / e_opt if r.get(key) else np.nan) for key in keys]
        ax.bar(np.arange(len(keys)) + k * width, vals, width, label=name)
    ax.set_xticks(np.arange(len(keys)) + 0.4 - width / 2, keys, rotation=15)
    ax.axhline(1.0, color="0.3", lw=0.8)
    ax.set_ylabel("energy / optimum")
    ax.set_ylim(0.8, None)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig
