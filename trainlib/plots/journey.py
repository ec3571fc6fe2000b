"""Figures of real journeys (issue 30): the speed profile with its braking phases, and the energy breakdown.

:func:`plot_journey` draws a :class:`trainlib.journeys.optimum.JourneyResult` (or any object with a
``trajectory``, or a Trajectory itself) over the distance in km:

1. speed in km/h (orange) under the speed limit (orange region, the train's maximum included);
   braking phases shaded under the speed curve, regenerative (green) and pneumatic (red: steps
   where the pneumatic brake works, with or without regeneration), braking as the advice table sees it
   (:func:`trainlib.journeys.advice.step_regimes`: braking power at least
   :data:`~trainlib.journeys.advice.COAST_FRACTION` = 2 % of the train's maximum traction power, or
   braking into a stop; the exact optimum's ~0 W slivers are coasting); the braking curve of the
   minimum running time (:func:`trainlib.journeys.physics.minimum_running_time`, its full-power-then-
   maximum-braking envelope) dashed when ``min_time`` is given; stops as grey lines;
2. time in s (blue) with each timing point's window [earliest, latest] as a vertical bar and the
   stops' arrival/departure.

:func:`plot_energy_breakdown` draws, per result, the energy balance as two stacked bars
(:func:`trainlib.journeys.advice.energy_breakdown`): what comes in (traction drawn, auxiliaries,
height and speed given up) and where it goes (traction losses, resistance, pneumatic braking,
regeneration losses, regeneration returned to the supply, auxiliaries, height and speed gained),
with the net energy drawn from the supply written above.

:func:`plot_speed_profiles` draws several runs of one route over each other (the thesis model's
optimum beside the journey optimum).
"""
from __future__ import annotations

import numpy as np

from ..journeys.advice import COAST_FRACTION, step_regimes
from . import pyplot

BLUE, GREEN, RED, ORANGE, GREY = "tab:blue", "tab:green", "tab:red", "tab:orange", "0.55"


def _trajectory(result):
    return getattr(result, "trajectory", result)


def _runs(mask: np.ndarray):
    """(start, end) index pairs of the True runs of a boolean array (end exclusive)."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]]).astype(np.int8)
    d = np.diff(m)
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def _windows(journey, table):
    """Timing points as (position_m, earliest_s, latest_s, is_stop) of a journey, else of the stops in the table."""
    if journey is not None:
        return [(p.position_m, p.earliest_s, p.latest_s, p.is_stop) for p in journey.points]
    x, v = table["position_m"].to_numpy(float), table["speed_mps"].to_numpy(float)
    return [(float(s), None, None, True) for s in np.unique(x[v == 0])]


def plot_journey(result, ax=None, *, journey=None, min_time=None, title: str | None = None,
                 max_power_w: float | None = None):
    """The speed profile of a journey's optimum with its braking phases, the braking curve and the
    timing windows (see the module docstring); returns the Figure.

    ``journey``: the :class:`trainlib.journeys.journey.Journey` (its timing points and stops are
    marked; default: the stops where the trajectory stands). ``min_time``: the minimum-running-time
    Trajectory of the same trip (its speed drawn dashed: the envelope the train cannot pass, its
    braking parts the braking curves). ``ax``: one axes to draw the speed panel into (the windows
    are then written as text); default a new figure with the speed and the time panel.
    ``max_power_w``: the train's maximum traction power, which braking's 2 % threshold is a fraction of
    (default as in :func:`trainlib.journeys.advice.driver_advice`: the trajectory's highest step power).
    """
    tab = _trajectory(result).table
    x_km = tab["position_m"].to_numpy(float) / 1000.0
    v_kmh = tab["speed_mps"].to_numpy(float) * 3.6
    t_s = tab["time_s"].to_numpy(float)
    if ax is None:
        fig, (ax_v, ax_t) = pyplot().subplots(2, 1, figsize=(11, 7), sharex=True,
                                              gridspec_kw={"height_ratios": [1.6, 1.0]})
    else:
        fig, ax_v, ax_t = ax.figure, ax, None

    lim = tab["limit_mps"].to_numpy(float)[:-1] * 3.6
    ok = np.isfinite(lim)
    ax_v.fill_between(x_km[:-1][ok], 0.0, lim[ok], step="post", color=ORANGE, alpha=0.15, lw=0, label="speed limit")
    ax_v.step(x_km[:-1][ok], lim[ok], where="post", color=ORANGE, lw=0.6, alpha=0.6)
    # braking as the advice table sees it: braking power at least COAST_FRACTION of the maximum traction
    # power (or braking into a stop), not the optimum's ~0 W slivers
    braking = step_regimes(tab, max_power_w, coast_fraction=COAST_FRACTION) == "brake"
    pn = tab["pneumatic_force_n"].to_numpy(float)[:-1] > 0
    rg = tab["regen_force_n"].to_numpy(float)[:-1] > 0
    moving = np.diff(x_km) > 0
    for mask, color, label in ((moving & braking & rg & ~pn, GREEN, "regenerative braking"),
                               (moving & braking & pn, RED, "pneumatic braking")):
        first = True
        for a, b in _runs(mask):
            ax_v.fill_between(x_km[a:b + 1], 0.0, v_kmh[a:b + 1], color=color, alpha=0.35, lw=0,
                              label=label if first else None)
            first = False
    if min_time is not None:
        mt = _trajectory(min_time).table
        ax_v.plot(mt["position_m"].to_numpy(float) / 1000.0, mt["speed_mps"].to_numpy(float) * 3.6, color="0.25",
                  ls="--", lw=1.0, label=f"minimum running time {float(mt['time_s'].iloc[-1]):.0f} s "
                                         "(full power, braking curves)")
    ax_v.plot(x_km, v_kmh, color=ORANGE, lw=1.6, label="speed")
    points = _windows(journey, tab)
    for pos, lo, hi, stop in points:
        if stop:
            ax_v.axvline(pos / 1000.0, color=GREY, lw=0.8, zorder=0)
            if ax_t is not None:
                ax_t.axvline(pos / 1000.0, color=GREY, lw=0.8, zorder=0)
    top = float(np.nanmax(np.concatenate([lim[ok], v_kmh]))) if ok.any() else float(v_kmh.max())
    ax_v.set_ylim(0.0, 1.12 * max(top, 1.0))
    ax_v.set_ylabel("speed [km/h]")
    ax_v.legend(loc="lower center", fontsize=8, frameon=False, ncol=3)

    shown = [(pos, lo, hi) for pos, lo, hi, _ in points if lo is not None or hi is not None]
    if ax_t is not None:
        ax_t.plot(x_km, t_s, color=BLUE, lw=1.5, label="time")
        first = True
        for pos, lo, hi in shown:
            a = lo if lo is not None else 0.0
            b = hi if hi is not None else float(t_s.max())
            ax_t.plot([pos / 1000.0] * 2, [a, b], color="k", lw=3.0, alpha=0.6, solid_capstyle="butt",
                      label="timing window" if first else None)
            first = False
        ax_t.set_ylabel("time [s]")
        ax_t.set_xlabel("distance [km]")
        ax_t.legend(loc="upper left", fontsize=8, frameon=False)
        ax_t.grid(alpha=0.25)
    else:
        ax_v.set_xlabel("distance [km]")
        for pos, lo, hi in shown:
            ax_v.annotate(f"{'' if lo is None else f'{lo:g}'}-{'' if hi is None else f'{hi:g}'} s", (pos / 1000.0, top),
                          fontsize=7, ha="center", va="bottom", color="k")
    ax_v.set_xlim(x_km[0], x_km[-1])
    ax_v.grid(alpha=0.25)
    if title is None:
        r = result if hasattr(result, "energy_kwh") else _trajectory(result)
        title = (f"journey optimum: {r.energy_kwh:.1f} kWh from the supply, arrival {r.arrival_s:.0f} s"
                 + ("" if getattr(r, "on_time", True) else " (NOT on time)"))
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def _profile(obj):
    """(x_m, v_mps, limit per step or None, energy_kwh, arrival_s) of a JourneyResult, Trajectory or physics.Trip."""
    if hasattr(obj, "v_mps"):                                             # trainlib.physics.Trip (thesis model)
        return (np.asarray(obj.x_m, float), np.asarray(obj.v_mps, float), np.asarray(obj.speed_limit_mps, float),
                obj.energy_kwh, obj.arrival_s)
    tab = _trajectory(obj).table
    return (tab["position_m"].to_numpy(float), tab["speed_mps"].to_numpy(float),
            tab["limit_mps"].to_numpy(float)[:-1], obj.energy_kwh, obj.arrival_s)


def plot_speed_profiles(results: dict, ax=None, title: str | None = None):
    """Speed over distance of several runs of one route (name -> JourneyResult, Trajectory or the thesis
    model's :class:`trainlib.physics.Trip`), each labelled with its energy and arrival, under the first
    run's speed limit. Returns the Figure."""
    if not results:
        raise ValueError("plot_speed_profiles: no results to draw")
    if ax is None:
        fig, ax = pyplot().subplots(figsize=(12, 4.5))
    else:
        fig = ax.figure
    colors = (BLUE, "tab:green", RED, "tab:purple", "tab:brown", "0.4")
    for i, ((name, obj), color) in enumerate(zip(results.items(), colors)):
        x, v, lim, e, t = _profile(obj)
        if i == 0 and lim is not None:
            ok = np.isfinite(lim)
            ax.fill_between(x[:-1][ok] / 1000.0, 0.0, lim[ok] * 3.6, step="post", color=ORANGE, alpha=0.15, lw=0,
                            label="speed limit")
        ax.plot(x / 1000.0, v * 3.6, color=color, lw=1.1, label=f"{name}: {e:.1f} kWh, arrival {t:.0f} s")
    ax.set_xlabel("distance [km]")
    ax.set_ylabel("speed [km/h]")
    ax.set_ylim(0.0, None)
    ax.legend(fontsize=8, frameon=False, loc="lower center", ncol=2)
    ax.grid(alpha=0.25)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return fig


_IN = (("traction_supply_kwh", "traction drawn", BLUE, None),
       ("aux_kwh", "auxiliaries", "tab:cyan", None),
       ("height_speed_released_kwh", "height and speed released", "0.75", None))
_OUT = (("traction_losses_kwh", "traction losses", "tab:purple", None),
        ("resistance_kwh", "resistance", "tab:brown", None),
        ("pneumatic_kwh", "pneumatic braking", RED, None),
        ("regen_losses_kwh", "regeneration losses", "tab:olive", None),
        ("regen_returned_kwh", "regenerated, returned to the supply", GREEN, "//"),
        ("aux_kwh", "auxiliaries", "tab:cyan", None),
        ("height_speed_gained_kwh", "height and speed gained", "0.45", None))
"""The stacked parts of :func:`plot_energy_breakdown` (key, label, colour, hatch): what comes in, where it goes."""


def plot_energy_breakdown(results: dict, ax=None, breakdowns: dict | None = None):
    """Two stacked bars per result (name -> JourneyResult or Trajectory), of equal height by the energy
    balance: what comes in (traction drawn from the supply, auxiliaries, height and speed given up on a
    trip that ends lower) and where it goes (traction losses, resistance, pneumatic braking,
    regeneration losses, regeneration returned to the supply, auxiliaries, height and speed gained);
    the net energy drawn from the supply (traction - returned + auxiliaries) written above each pair.

    ``breakdowns``: name -> :func:`trainlib.journeys.advice.energy_breakdown` dicts, if already computed
    (default: computed from each result's trajectory). Returns the Figure.
    """
    from ..journeys.advice import energy_breakdown

    if not results:
        raise ValueError("plot_energy_breakdown: no results to draw")
    if ax is None:
        fig, ax = pyplot().subplots(figsize=(max(6.0, 2.2 * len(results) + 3.5), 5))
    else:
        fig = ax.figure
    parts = breakdowns or {name: energy_breakdown(_trajectory(r)) for name, r in results.items()}
    names = list(results)
    for n in names:
        hs = parts[n]["height_speed_kwh"]
        parts[n] = dict(parts[n], height_speed_released_kwh=max(-hs, 0.0), height_speed_gained_kwh=max(hs, 0.0))
    xs = np.arange(len(names), dtype=float)
    seen = set()
    for offset, stack in ((-0.21, _IN), (0.21, _OUT)):
        bottom = np.zeros(len(names))
        for key, label, color, hatch in stack:
            val = np.array([parts[n][key] for n in names])
            ax.bar(xs + offset, val, 0.38, bottom=bottom, color=color, hatch=hatch,
                   edgecolor="white" if hatch is None else "k", lw=0.5, label=None if label in seen else label)
            seen.add(label)
            bottom = bottom + val
    tops = [max(sum(parts[n][k] for k, *_ in _IN), sum(parts[n][k] for k, *_ in _OUT)) for n in names]
    for x, n, top in zip(xs, names, tops):
        ax.annotate(f"net {parts[n]['supply_kwh']:.1f} kWh\nfrom the supply", (x, top), xytext=(0, 4),
                    textcoords="offset points", ha="center", va="bottom", fontsize=8)
    ax.set_ylim(0.0, 1.18 * max(max(tops), 1e-9))
    ax.set_xticks(xs, [f"{n}\nin | out" for n in names], fontsize=9)
    ax.set_ylabel("energy [kWh]")
    ax.set_title("energy breakdown: what comes in, where it goes")
    ax.legend(fontsize=8, frameon=False, loc="center left", bbox_to_anchor=(1.0, 0.5))
    ax.grid(axis="y", alpha=0.25)
    fig.tight_layout()
    return fig


__all__ = ["plot_journey", "plot_energy_breakdown", "plot_speed_profiles"]
