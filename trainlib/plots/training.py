"""Training figures: loss and reward curves with a reference run (thesis Figs. 20, 22-39) and trip profiles."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from . import save_and_close


def _smooth(y: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average ignoring NaN (for readable curves)."""
    y = np.asarray(y, float)
    ok = np.isfinite(y)
    c = np.concatenate([[0.0], np.cumsum(np.where(ok, y, 0.0))])
    n = np.concatenate([[0], np.cumsum(ok)])
    idx = np.arange(y.size)
    lo = np.maximum(idx - window + 1, 0)
    cnt = n[idx + 1] - n[lo]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(cnt > 0, (c[idx + 1] - c[lo]) / cnt, np.nan)


def plot_learning_curves(history: dict, path, reference: dict | None = None, title: str = "",
                         window: int = 50) -> Path:
    """Loss (log scale) and reward per episode, smoothed, with evaluation rewards; a reference run in grey."""
    from . import use_agg_if_headless

    use_agg_if_headless()
    import matplotlib.pyplot as plt

    fig, (ax_l, ax_r) = plt.subplots(1, 2, figsize=(12, 4.2))
    runs = [(reference, "reference", "0.6")] if reference is not None else []
    runs.append((history, "this run", "C0"))
    for h, label, color in runs:
        ep = h["episode"]
        loss = h["loss"]
        ax_l.plot(ep, _smooth(loss, window), color=color, label=label)
        ax_r.plot(ep, _smooth(h["reward"], window), color=color, label=f"{label}: training (mean of {window})")
        ev = np.isfinite(h["eval_reward"])
        ax_r.plot(ep[ev], h["eval_reward"][ev], ".", ms=2.5, color=color, alpha=0.6,
                  label=f"{label}: greedy evaluation")
    sel = np.isfinite(history["selection_score"])
    if sel.any():
        i = int(np.nanargmax(np.where(sel, history["selection_score"], -np.inf)))
        ax_r.axvline(history["episode"][i], color="C3", lw=0.8, ls="--",
                     label=f"selected (Eq. 32): ep {int(history['episode'][i])}, R = {history['eval_reward'][i]:.3f}")
    ax_l.set_yscale("log")
    ax_l.set_xlabel("episode")
    ax_l.set_ylabel("Huber loss (mean per episode)")
    ax_r.set_xlabel("episode")
    ax_r.set_ylabel("episode reward")
    ax_l.legend(fontsize=8)
    ax_r.legend(fontsize=7, loc="lower right")
    fig.suptitle(title or "training")
    fig.tight_layout()
    return save_and_close(fig, path)


def plot_trip_profile(trip, path, boundaries_m=None, t_max_s: float = 15000.0, title: str = "",
                      tolerance: float = 0.1, route=None) -> Path:
    """Trip profile like thesis Figs. 21, 40: time with the +-10 % schedule band, power, speed, height.

    Uses :func:`trainlib.plots.trip.plot_trip` (thesis Fig. 14 layout) when that module exists;
    otherwise draws one panel with twin axes.
    """
    try:
        from .trip import plot_trip  # default-route helper's figure, if present
    except ImportError:
        plot_trip = None
    if plot_trip is not None:
        fig = plot_trip(trip, route=route, path=None, title=title, t_max_s=t_max_s)
        ax = fig.axes[0]                                    # the time panel: add the schedule band
        xk = np.asarray(trip.x_m, float)
        sched = t_max_s * xk / xk[-1]
        ax.fill_between(xk / 1000.0, (1 - tolerance) * sched, (1 + tolerance) * sched, color="C0", alpha=0.12,
                        label=f"schedule band +-{100 * tolerance:.0f} %")
        ax.legend(fontsize=8, loc="upper left")
        return save_and_close(fig, path)
    from . import use_agg_if_headless

    use_agg_if_headless()
    import matplotlib.pyplot as plt

    x_km = trip.x_m / 1000.0
    L = trip.x_m[-1]
    fig, ax_t = plt.subplots(figsize=(12, 5))
    sched = t_max_s * trip.x_m / L
    ax_t.fill_between(x_km, (1 - tolerance) * sched, (1 + tolerance) * sched, color="C0", alpha=0.15,
                      label="schedule band +-10 %")
    ax_t.plot(x_km, trip.t_s, color="C0", label="time")
    ax_t.plot([x_km[-1]], [t_max_s], "o", color="C0")
    ax_t.set_xlabel("distance (km)")
    ax_t.set_ylabel("time (s)")
    ax_p = ax_t.twinx()
    ax_p.step(x_km[:-1], trip.power_w / 1000.0, where="post", color="C2", label="power (kW)")
    ax_p.plot(x_km, trip.v_mps * 3.6 * 10, color="C1", lw=0.8, label="speed (km/h x10)")
    ax_p.fill_between(x_km[:-1], 0, trip.speed_limit_mps * 3.6 * 10, color="C1", alpha=0.08, step="post",
                      label="speed limit (km/h x10)")
    h = trip.elevation_m
    ax_p.plot(x_km, (h - h.min()) / max(np.ptp(h), 1e-9) * 400.0, color="C3", lw=0.8, label="height (scaled)")
    ax_p.set_ylabel("power kW / speed km/h x10")
    if boundaries_m is not None:
        for b in np.asarray(boundaries_m)[1:-1]:
            ax_t.axvline(b / 1000.0, color="0.85", lw=0.5, zorder=0)
    lines = ax_t.get_legend_handles_labels()
    lines2 = ax_p.get_legend_handles_labels()
    ax_t.legend(lines[0] + lines2[0], lines[1] + lines2[1], fontsize=8, loc="upper left")
    ax_t.set_title(title or f"arrival {trip.arrival_s:.0f} s, energy {trip.energy_kwh:.1f} kWh")
    fig.tight_layout()
    return save_and_close(fig, path)
