"""Figures of the thesis and beyond; one submodule per topic, each writing PNGs into figures/.

Import matplotlib lazily with the Agg backend when no display is present.
"""
from __future__ import annotations

from pathlib import Path

FIGURES_DIR = Path(__file__).resolve().parents[2] / "figures"


def use_agg_if_headless() -> None:
    import os

    import matplotlib

    if not os.environ.get("DISPLAY") and "ipykernel" not in str(matplotlib.get_backend()).lower() \
            and "inline" not in str(matplotlib.get_backend()).lower():
        matplotlib.use("Agg")
