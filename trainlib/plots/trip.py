"""The trip figure of thesis Fig. 14: time against the target, power, height, speed and limits.

:func:`plot_trip` draws any :class:`trainlib.physics.Trip` (a constant-power reference,
the exact optimum, a DQN policy) as four panels over the distance in km:

1. cumulative time (blue) with the target ``t_max`` as a dot at the route end and a
   dashed line for the linear schedule (uniform pace that arrives exactly at ``t_max``);
2. engine power in kW (green);
3. the smoothed height profile (red), with the raw points in grey when a route is given;
4. speed in km/h (orange line) under the speed limit (orange region).

:func:`plot_trips` draws several trips' power and speed over each other (a model beside the
exact optimum and a constant power).
"""
from __future__ import annotations

import numpy as np

from . import pyplot

BLUE, GREEN, RED, ORANGE = "tab:blue", "tab:green", "tab:red", "tab:orange"


def _step_xy(x_edges: np.ndarray, per_step: np.ndarray):
    """Edges (K+1,) and per-step values (K,) as a post-step curve (K+1,)."""
    return x_edges, np.append(per_step, per_step[-1])


def plot_trip(trip, route=None, title: str | None = None, t_max_s: float | None = None, axes=None):
    """Thesis Fig. 14 for ``trip`` (a :class:`trainlib.physics.Trip`): four panels, returns the Figure.

    ``route`` (a :class:`trainlib.route.Route`) adds the raw elevation points and the stops.
    ``t_max_s`` defaults to ``trip.t_max_s``; without a target no marker is drawn.  ``axes``:
    four axes sharing x to draw into (time, power, height, speed); default a new figure.
    """
    x_km = np.asarray(trip.x_m, float) / 1000.0
    t_max = trip.t_max_s if t_max_s is None else float(t_max_s)
    if axes is None:
        fig, axes = pyplot().subplots(4, 1, figsize=(11, 9), sharex=True,
                                      gridspec_kw={"height_ratios": [1.2, 0.8, 1.0, 1.3]})
    else:
        fig = axes[0].figure
    ax_t, ax_p, ax_h, ax_v = axes

    # 1. time against the target
    ax_t.plot(x_km, trip.t_s, color=BLUE, lw=1.6, label="time travelled")
    if t_max is not None:
        ax_t.plot([x_km[0], x_km[-1]], [0.0, t_max], color=BLUE, ls="--", lw=0.9, alpha=0.6,
                  label=f"linear schedule to t_max = {t_max:.0f} s")
        ax_t.plot([x_km[-1]], [t_max], "o", color=BLUE, ms=7, label="time target", clip_on=False)
        late = trip.arrival_s - t_max
        ax_t.text(0.99, 0.05, f"arrival {trip.arrival_s:.0f} s ({late:+.0f} s against t_max {t_max:.0f} s)",
                  transform=ax_t.transAxes, ha="right", va="bottom", fontsize=9, color=BLUE)
    ax_t.set_ylabel("time [s]")
    ax_t.legend(loc="upper left", fontsize=8, frameon=False)

    # 2. power
    xs, p_kw = _step_xy(trip.x_m, np.asarray(trip.power_w, float) / 1000.0)
    ax_p.plot(xs / 1000.0, p_kw, color=GREEN, lw=1.4, drawstyle="steps-post")
    top = max(float(np.max(p_kw)), 1.0)
    ax_p.set_ylim(-0.05 * top, 1.15 * top)
    ax_p.set_ylabel("power [kW]")

    # 3. height
    if route is not None and getattr(route, "raw", None) is not None:
        ax_h.plot(route.raw.distance_m / 1000.0, route.raw.elevation_m, ".", color="0.6", ms=2.5,
                  label="raw points")
    sig = getattr(route, "sigma_m", None) if route is not None else None
    ax_h.plot(x_km, trip.elevation_m, color=RED, lw=1.6,
              label="smoothed height" + (f" (sigma = {sig:.0f} m)" if sig else ""))
    if route is not None:
        for s in getattr(route, "stops_m", ()):
            ax_h.axvline(s / 1000.0, color="0.85", lw=0.8, zorder=0)
    ax_h.set_ylabel("height [m]")
    ax_h.legend(loc="upper left", fontsize=8, frameon=False)

    # 4. speed and limits
    xs, lim_kmh = _step_xy(trip.x_m, np.asarray(trip.speed_limit_mps, float) * 3.6)
    ax_v.fill_between(xs / 1000.0, 0.0, lim_kmh, step="post", color=ORANGE, alpha=0.18, lw=0,
                      label="speed limit")
    ax_v.plot(xs / 1000.0, lim_kmh, color=ORANGE, lw=0.6, alpha=0.6, drawstyle="steps-post")
    ax_v.plot(x_km, np.asarray(trip.v_mps) * 3.6, color=ORANGE, lw=1.6, label="speed")
    ax_v.set_ylim(0.0, 1.08 * float(np.max(lim_kmh)))
    ax_v.set_ylabel("speed [km/h]")
    ax_v.set_xlabel("distance [km]")
    ax_v.legend(loc="lower right", fontsize=8, frameon=False)
    ax_v.set_xlim(x_km[0], x_km[-1])

    if title is None:
        mean_kw = float(np.asarray(trip.energy_j)[-1] / trip.arrival_s / 1000.0) if trip.arrival_s > 0 else 0.0
        title = f"Trip: {trip.energy_kwh:.1f} kWh, arrival {trip.arrival_s:.0f} s, mean power {mean_kw:.0f} kW"
    fig.suptitle(title)
    for ax in axes:
        ax.grid(alpha=0.25)
    fig.tight_layout()
    return fig


def plot_trips(trips: dict, axes=None):
    """Power (top) and speed (bottom) along the route of several trips, the speed limit shaded.

    ``trips`` maps a label to a :class:`trainlib.physics.Trip` (e.g. "DQN model", "exact optimum",
    "constant 800 kW"); each label in the legend carries the trip's energy and arrival.  The limit
    shaded is the last trip's (every trip of one route has the same).  Returns the Figure.
    """
    if not trips:
        raise ValueError("plot_trips: no trips to draw")
    if axes is None:
        fig, axes = pyplot().subplots(2, 1, figsize=(12, 6), sharex=True)
    else:
        fig = axes[0].figure
    ax_p, ax_v = axes
    colors = ("tab:blue", "tab:green", "0.5", "tab:purple", "tab:brown")
    for (name, trip), color in zip(trips.items(), colors):
        ax_p.step(trip.x_m[:-1] / 1000, trip.power_w / 1000, where="post", color=color, lw=1.2,
                  label=f"{name}: {trip.energy_kwh:.0f} kWh, {trip.arrival_s:.0f} s")
        ax_v.plot(trip.x_m / 1000, trip.v_mps * 3.6, color=color, lw=1.0)
    ax_v.fill_between(trip.x_m[:-1] / 1000, 0, trip.speed_limit_mps * 3.6, step="post", color=ORANGE, alpha=0.15)
    ax_p.set_ylabel("power, kW")
    ax_v.set_ylabel("speed, km/h")
    ax_v.set_xlabel("distance, km")
    ax_p.legend(fontsize=8)
    fig.tight_layout()
    return fig
