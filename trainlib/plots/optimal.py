"""The optimal trip profile (Fig. 14 style) and the energy-time trade-off curve."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from . import FIGURES_DIR, save_and_close, use_agg_if_headless


def plot_optimal_trip(result, route=None, path=None, title: str | None = None):
    """Fig.-14-style profile of an :class:`trainlib.optimal.OptimalResult`; returns the PNG path.

    Uses :func:`trainlib.plots.trip.plot_trip` (speed, limit, power and height along the route).
    """
    use_agg_if_headless()
    import matplotlib.pyplot as plt

    from .trip import plot_trip

    path = Path(path) if path else FIGURES_DIR / "optimal_trip.png"
    path.parent.mkdir(parents=True, exist_ok=True)
    title = title or (f"least-energy schedule: {result.energy_kwh:.1f} kWh, arrival {result.arrival_s:.0f} s, "
                      f"{len(result.levels_kw)} segments")
    fig = plot_trip(result.trip, route=route, path=None, title=title, t_max_s=result.trip.t_max_s)
    for ax in fig.axes[1:2]:
        for b in result.boundaries_m[1:-1]:
            ax.axvline(b / 1000.0, color="0.8", lw=0.5, zorder=0)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_energy_time(curve: dict, constant: list[dict] | None = None, heuristic: dict | None = None,
                     t_max_s: float | None = None, optimum: dict | None = None, path=None,
                     title: str | None = None):
    """Least energy against the arrival target, with constant-power trips and the heuristic as points."""
    use_agg_if_headless()
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8.5, 5))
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
    if t_max_s:
        ax.axvline(t_max_s, color="k", ls="--", lw=0.8, label="t_max")
    ax.set_xlim(*lim)
    ax.set_xlabel("arrival time (s)")
    ax.set_ylabel("energy (kWh)")
    ax.set_title(title or "energy-time trade-off (one power level per segment)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_and_close(fig, path if path else FIGURES_DIR / "energy_time_curve.png")
