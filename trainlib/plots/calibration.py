"""Figures of the resistance-parameter estimation (thesis 3.3, Figs. 15-16).

* :func:`plot_error_surface` - the Eq. (18) error over the (mu, C_d) grid as heat maps,
  reset and accumulated mode, with the optima, the true pair of a synthetic
  recording and the thesis's published pair marked;
* :func:`plot_speed_comparison` - recorded vs simulated speed along the route, with the
  simulation reset at every segment (Fig. 15) or carrying its own speed (Fig. 16).

Both draw results computed by :mod:`trainlib.calibration` (:func:`~trainlib.calibration.grid_search`,
:func:`~trainlib.calibration.reset_end_speeds`, :func:`~trainlib.calibration.accumulated_speeds`).
"""
from __future__ import annotations

import numpy as np
from matplotlib.colors import LogNorm

from ..calibration import rmse_mps
from ..physics import TrainParams
from . import pyplot

THESIS_PUBLISHED = (0.0032, 0.8)
"""The (mu, C_d) the thesis publishes (close to, not equal to, its fitted values, thesis 3.3)."""


def plot_error_surface(result, truth=None, axes=None):
    """Heat maps of the reset- and accumulated-mode errors over the grid (log colour scale).

    Marks each mode's optimum, the true pair (``truth`` or the recording's metadata)
    and the thesis's published pair; a third panel shows both errors along C_d at
    each mode's optimal mu (how sharply each mode determines C_d).  ``result``: a
    :class:`trainlib.calibration.CalibrationResult`; ``axes``: three axes to draw into.  Returns the Figure.
    """
    truth = truth if truth is not None else result.truth()
    mu, cd = result.mu_grid, result.cd_grid
    if axes is None:
        fig, axes = pyplot().subplots(1, 3, figsize=(17, 4.8), constrained_layout=True, width_ratios=(1, 1, 0.8))
    else:
        fig = axes[0].figure
    def grid_min(surf):
        i, j = np.unravel_index(int(np.argmin(surf)), surf.shape)
        return float(mu[i]), float(cd[j])

    panels = (("reset", result.surface_reset_mps, grid_min(result.surface_reset_mps)),
              ("accumulated", result.surface_accumulated_mps, grid_min(result.surface_accumulated_mps)))
    for ax, (mode, surf, opt) in zip(axes[:2], panels):
        im = ax.pcolormesh(cd, mu * 1e3, surf, shading="nearest", cmap="viridis",
                           norm=LogNorm(vmin=float(surf.min()), vmax=float(surf.max())))
        fig.colorbar(im, ax=ax, label="Eq. (18) error (m/s)")
        ax.plot(opt[1], opt[0] * 1e3, marker="*", ms=16, color="white", mec="black", ls="none",
                label=f"grid optimum ({opt[0]:.5f}, {opt[1]:.2f}): {float(surf.min()):.3f} m/s")
        if truth is not None:
            ax.plot(truth[1], truth[0] * 1e3, marker="x", ms=12, mew=2.5, color="red", ls="none",
                    label=f"true ({truth[0]:.5f}, {truth[1]:.2f})")
        ax.plot(THESIS_PUBLISHED[1], THESIS_PUBLISHED[0] * 1e3, marker="+", ms=12, mew=2, color="0.8",
                ls="none", label="thesis published (0.0032, 0.80)")
        ax.set_xlabel("drag coefficient $C_d$")
        ax.set_ylabel(r"friction coefficient $\mu$ ($\times 10^{-3}$)")
        title = "reset at every segment (Eq. 18)" if mode == "reset" else "accumulated along chains"
        ax.set_title(f"{title}, {result.n_scored} segments")
        ax.legend(loc="upper right", fontsize=8, framealpha=0.85)
    # C_d profiles at each mode's optimal mu: how sharply each mode determines C_d
    axp = axes[2]
    for (mode, surf, opt), color in zip(panels, ("tab:blue", "tab:orange")):
        i = int(np.argmin(np.abs(mu - opt[0])))
        axp.plot(cd, surf[i] - surf[i].min(), marker=".", color=color,
                 label=f"{mode}, mu = {opt[0]:.5f}")
    if truth is not None:
        axp.axvline(truth[1], color="red", lw=1, ls="--", label=f"true C_d {truth[1]:.2f}")
    axp.set_xlabel("drag coefficient $C_d$")
    axp.set_ylabel("error above its minimum (m/s)")
    axp.set_yscale("symlog", linthresh=1e-3)
    axp.set_ylim(bottom=0.0)
    axp.set_title("C_d profile at the optimal mu")
    axp.legend(fontsize=8)
    fig.suptitle(f"Grid search, {mu.size} x {cd.size} = {mu.size * cd.size} pairs, {result.grid_seconds:.2f} s")
    return fig


def plot_speed_comparison(route, recording, v_sim_mps, mu: float, cd: float, mode: str = "reset", params=None,
                          axes=None):
    """Recorded vs simulated speed along the route (thesis Fig. 15 for "reset", Fig. 16 for "accumulated").

    ``v_sim_mps``: the simulated speed at the end of every segment of ``recording`` (n_segments,):
    ``reset_end_speeds(route, recording, mu, cd, params, segments=np.arange(recording.n_segments))[0]``
    (reset: each segment from its recorded start) or ``accumulated_speeds(route, recording, mu, cd,
    params)[0][1:]`` (the simulation's own speed, restarted after braking segments).  ``mu``, ``cd``
    label the figure; ``params`` gives the train's top speed.  Braking segments (excluded from the
    Eq. (18) error) are shaded.  ``axes``: the speed and residual axes.  Returns the Figure.
    """
    if mode not in ("reset", "accumulated"):
        raise ValueError(f"mode must be 'reset' or 'accumulated', got {mode!r}")
    params = params or TrainParams()
    v_sim = np.asarray(v_sim_mps, float)
    if v_sim.shape != (recording.n_segments,):
        raise ValueError(f"v_sim_mps: one speed per segment ({recording.n_segments}) expected, got shape {v_sim.shape}")
    x_km = recording.distance_m / 1000.0
    scored = recording.scored_segments
    v_rec = recording.speed_mps[1:]
    err = rmse_mps(v_rec[scored], v_sim[scored])
    if axes is None:
        fig, axes = pyplot().subplots(2, 1, figsize=(13, 6.5), sharex=True, height_ratios=(3, 1),
                                      constrained_layout=True)
    else:
        fig = axes[0].figure
    ax, axr = axes
    for i in np.flatnonzero(~scored):
        for a in (ax, axr):
            a.axvspan(x_km[i], x_km[i + 1], color="tab:red", alpha=0.18, lw=0)
    ax.plot(x_km, recording.speed_mps, color="black", lw=1.0, label="recorded speed")
    ax.plot(x_km[1:], v_sim, color="tab:orange", lw=1.0, alpha=0.9,
            label=f"simulated, {'reset to the record at each segment' if mode == 'reset' else 'own speed carried'}")
    ax.step(route.x_m[:-1] / 1000.0, np.minimum(route.step_speed_limit_mps, params.max_speed_mps), where="post",
            color="tab:green", lw=0.8, alpha=0.6, label="speed limit")
    ax.plot([], [], color="tab:red", alpha=0.3, lw=8, label="braking segment (excluded)")
    ax.set_ylabel("speed (m/s)")
    ax.legend(loc="lower right", fontsize=8, ncol=2)
    ax.set_title(f"{'Reset' if mode == 'reset' else 'Accumulated'} mode, mu = {mu:.5f}, C_d = {cd:.2f}: "
                 f"Eq. (18) error {err:.3f} m/s over {int(scored.sum())} segments")
    res = v_rec - v_sim
    axr.plot(x_km[1:][scored], res[scored], ".", ms=3, color="tab:blue")
    axr.axhline(0, color="0.5", lw=0.8)
    axr.set_ylabel("recorded - simulated\n(m/s)")
    axr.set_xlabel("distance along the route (km)")
    lim = max(1.0, float(np.percentile(np.abs(res[scored]), 99.5)) * 1.2) if scored.any() else 1.0
    axr.set_ylim(-lim, lim)
    return fig
