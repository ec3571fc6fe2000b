"""The reward terms of thesis Eq. (33) for a few trips, side by side for two reward formulations."""
from __future__ import annotations

import numpy as np

from . import pyplot

TERM_COLOURS = {"base": "tab:blue", "punish": "tab:red", "goal": "tab:green"}


def plot_reward_terms(rows: dict, rewards=("punctual", "energy"), axes=None):
    """Horizontal stacked bars of the terms base, punish and goal (Eq. 33) and the total (black diamond)
    of each trip, one panel per reward.

    ``rows`` maps a trip's name to ``{reward: rollout}``, each rollout a dict with ``base``,
    ``punish``, ``goal`` and ``total`` (as :func:`trainlib.notebooks.rollout` returns).  Negative
    terms start at zero, positive ones stack.  Returns the Figure.
    """
    if axes is None:
        fig, axes = pyplot().subplots(1, len(rewards), figsize=(13, 4.5), sharey=True)
        axes = np.atleast_1d(axes)
    else:
        fig = axes[0].figure
    names = list(rows)
    y = np.arange(len(names))
    for ax, reward in zip(axes, rewards):
        left = np.zeros(len(names))
        for term, color in TERM_COLOURS.items():
            vals = np.array([rows[k][reward][term] for k in names])
            ax.barh(y, vals, left=np.where(vals >= 0, left, 0), color=color, label=term)
            left = left + np.maximum(vals, 0)
        ax.plot([rows[k][reward]["total"] for k in names], y, "kD", label="total")
        ax.set_yticks(y, names)
        ax.axvline(0, color="0.4", lw=0.8)
        ax.set_title(f"{reward} reward (Eq. 33)")
        ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    return fig
