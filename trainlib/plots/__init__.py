"""Figures of the thesis and beyond; one submodule per topic, each writing PNGs into figures/.

Import matplotlib lazily with the Agg backend when no display is present.
"""
from __future__ import annotations

from pathlib import Path

FIGURES_DIR = Path(__file__).resolve().parents[2] / "figures"


def save_and_close(fig, path) -> Path:
    """Write ``fig`` as a PNG at 120 dpi to ``path`` (parent folders created), close it, return the path."""
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def use_agg_if_headless() -> None:
    import os

    import matplotlib

    if not os.environ.get("DISPLAY") and "ipykernel" not in str(matplotlib.get_backend()).lower() \
            and "inline" not in str(matplotlib.get_backend()).lower():
        matplotlib.use("Agg")
