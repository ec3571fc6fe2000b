"""Segmentation on the height profile (thesis Figs. 17-19): boundaries coloured by stage."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from . import FIGURES_DIR, save_and_close, use_agg_if_headless

STAGE_COLOURS = {"speed": "tab:blue", "slope": "tab:green", "split": "tab:red",
                 "fixed": "tab:purple", "equal": "tab:orange"}
"""Thesis colours: speed-limit changes blue, slope changes green, added splits red."""


def plot_segmentation(seg, path=None, title: str | None = None, show_limits: bool = True):
    """Draw the smoothed height profile with the boundaries of ``seg`` as dots on it; save a PNG.

    ``path`` defaults to ``figures/segmentation_<strategy>.png``.  Returns the path written.
    """
    use_agg_if_headless()
    import matplotlib.pyplot as plt

    route = seg.route
    fig, ax = plt.subplots(figsize=(11, 4.2))
    km = route.x_m / 1000.0
    ax.plot(km, route.elevation_m, color="tab:red" if seg.strategy.startswith("combined") else "tab:red",
            lw=1.2, label="smoothed height")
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
    return save_and_close(fig, path if path else FIGURES_DIR / f"segmentation_{seg.strategy.replace('+', '_')}.png")


def plot_all(route, path_dir=None) -> list[Path]:
    """Figs. 17-19 analogues: speed, slope and combined segmentations (plus fixed)."""
    from ..segmentation import segment

    d = Path(path_dir) if path_dir else FIGURES_DIR
    return [plot_segmentation(segment(route, s), d / f"segmentation_{s}.png")
            for s in ("speed", "slope", "combined", "fixed")]
