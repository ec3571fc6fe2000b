"""Training figures: loss and reward curves with a reference run (thesis Figs. 20, 22-39) and trip profiles."""
from __future__ import annotations

import numpy as np

from . import pyplot
from .trip import plot_trip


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


def plot_learning_curves(history: dict, reference: dict | None = None, title: str = "", window: int = 50,
                         axes=None):
    """Loss (log scale, left) and reward per episode (right), smoothed over ``window`` episodes, with the
    greedy evaluation rewards and the episode Eq. (32) selected; a reference run in grey.

    ``history`` and ``reference``: columns as from :func:`trainlib.training.read_history`.  Returns the Figure.
    """
    if axes is None:
        fig, axes = pyplot().subplots(1, 2, figsize=(12, 4.2))
    else:
        fig = axes[0].figure
    ax_l, ax_r = axes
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
    return fig


def plot_trip_profile(trip, route=None, t_max_s: float = 15000.0, title: str = "", tolerance: float = 0.1):
    """Trip profile like thesis Figs. 21, 40: :func:`trainlib.plots.trip.plot_trip` (thesis Fig. 14 layout)
    with the schedule band +-``tolerance`` around the linear schedule on the time panel.  Returns the Figure."""
    fig = plot_trip(trip, route=route, title=title, t_max_s=t_max_s)
    ax = fig.axes[0]                                    # the time panel: add the schedule band
    xk = np.asarray(trip.x_m, float)
    sched = t_max_s * xk / xk[-1]
    ax.fill_between(xk / 1000.0, (1 - tolerance) * sched, (1 + tolerance) * sched, color="C0", alpha=0.12,
                    label=f"schedule band +-{100 * tolerance:.0f} %")
    ax.legend(fontsize=8, loc="upper left")
    return fig


COMPARISON_BARS = (("constant_800kw", "constant 800 kW", "0.6"), ("best_constant_on_time", "best constant on time", "0.75"),
                   ("model", "DQN (selected)", "C0"), ("optimum", "exact optimum", "C2"))
"""The bars of :func:`plot_comparison`: key of the comparison, label, colour."""


def plot_comparison(cmp: dict, ax=None):
    """Trip energy of the selected model beside constant 800 kW, the best on-time constant and the exact
    optimum (a :func:`trainlib.main_job.compare` result; entries without ``energy_kwh`` are left out),
    each bar labelled with its energy and arrival.  Returns the Figure."""
    if ax is None:
        fig, ax = pyplot().subplots(figsize=(8, 4))
    else:
        fig = ax.figure
    shown = [(name, color, cmp[key]) for key, name, color in COMPARISON_BARS if "energy_kwh" in cmp.get(key, {})]
    energy = [d["energy_kwh"] for _, _, d in shown]
    bars = ax.bar([n for n, _, _ in shown], energy, color=[c for _, c, _ in shown])
    for b, (_, _, d) in zip(bars, shown):
        ax.text(b.get_x() + b.get_width() / 2, d["energy_kwh"], f"{d['energy_kwh']:.0f} kWh\n{d['arrival_s']:.0f} s",
                ha="center", va="bottom", fontsize=8)
    ax.set_ylabel("trip energy (kWh)")
    ax.set_ylim(0, max(energy) * 1.2)
    ax.set_title("default route, nominal mass")
    fig.tight_layout()
    return fig
