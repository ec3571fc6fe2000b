"""Figures of the thesis and beyond; one submodule per topic.

Every figure is a pure function ``(results, ax=None) -> Figure`` (``axes=None`` for several
panels): it draws what it is given, computes no science, and neither saves nor closes the
figure.  Writing a file is the caller's choice, through :func:`save`.

:func:`use_agg_if_headless` picks matplotlib's Agg backend when no display is present.
"""
from __future__ import annotations

from pathlib import Path

FIGURES_DIR = Path(__file__).resolve().parents[2] / "figures"
"""The repository's tracked figures folder (the CLI's default for ``--plot``/``--figures``)."""


def save(fig, path, dpi: int = 120, **savefig_kw) -> Path:
    """Write ``fig`` to ``path`` (PNG unless the suffix says otherwise; parent folders created; atomically,
    :func:`trainlib.fileio.atomic_writer`), close it.

    ``savefig_kw`` go to :meth:`matplotlib.figure.Figure.savefig` (e.g. ``bbox_inches="tight"``).
    Returns the path written.
    """
    import matplotlib.pyplot as plt

    from ..fileio import atomic_writer

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    savefig_kw.setdefault("format", path.suffix[1:].lower() or None)
    try:
        with atomic_writer(path, "wb") as fh:      # a failure mid-write keeps the old figure
            fig.savefig(fh, dpi=dpi, **savefig_kw)
    finally:
        plt.close(fig)
    return path


def use_agg_if_headless() -> None:
    import os

    import matplotlib

    if not os.environ.get("DISPLAY") and "ipykernel" not in str(matplotlib.get_backend()).lower() \
            and "inline" not in str(matplotlib.get_backend()).lower():
        matplotlib.use("Agg")


def pyplot():
    """matplotlib.pyplot, with the Agg backend when headless."""
    use_agg_if_headless()
    import matplotlib.pyplot as plt

    return plt
