# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     notebook_metadata_filter: -jupytext.text_representation.jupytext_version
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 04 Resistance parameter estimation (thesis 3.3, Figs. 15-16)
#
# The thesis fits the friction coefficient mu and the drag coefficient C_d to a recorded trip
# by a grid search (mu 0.001..0.005 step 0.00025, C_d 0.1..1.5 step 0.05; mass and area fixed),
# scoring each pair by the error of the simulated terminal speeds of the recorded segments,
# braking segments excluded (Eq. 18).  It reports 0.244 m/s when the simulation is **reset** to
# the recorded speed at every segment (Fig. 15) and 3.34 m/s when the errors **accumulate**
# (Fig. 16).
#
# The company's recording is private, so ours is *synthetic*: a seeded driver simulated with
# known parameters plus 0.2 m/s sensor noise (`data/kybartai_paneriai/recorded_trip.*`).  That
# lets us check what the thesis could not: does the grid search **recover the true parameters**?

# %% tags=["parameters"]
fast = True          # True: every other C_d value, no continuous refinement
figures_dir = None   # None: notebooks/_executed/figures/ (ignored); make notebooks writes figures/
mu_grid = None       # None: the thesis grid 0.001..0.005 step 0.00025
cd_grid = None       # None: the thesis grid 0.1..1.5 step 0.05 (step 0.1 when fast)

# %%
import numpy as np
import pandas as pd

from trainlib import calibration
from trainlib import notebooks as nb
from trainlib.plots.calibration import plot_error_surface, plot_speed_comparison
from trainlib.readers import default_route

THESIS = {"rmse_reset_mps": 0.244, "rmse_accumulated_mps": 3.34}
route = default_route()
recording = calibration.load_recording(None, route=route)
# mu and C_d trade off strongly (correlation about -0.99): a grid that misses the true mu
# compensates with a wrong C_d, so even the fast run keeps the thesis's mu step
mu_grid = calibration.thesis_mu_grid() if mu_grid is None else np.asarray(mu_grid, float)
cd_grid = calibration.thesis_cd_grid()[::2 if fast else 1] if cd_grid is None else np.asarray(cd_grid, float)
result = calibration.grid_search(route, recording, mu_grid=mu_grid, cd_grid=cd_grid, progress=False)
true_mu, true_cd = result.truth()
s = result.summary()
print(f"{s['n_pairs']} pairs in {s['grid_seconds']:.1f} s over {s['n_scored']} scored segments "
      f"({result.n_braking} braking segments excluded)")
pd.DataFrame({"mu": [result.mu, result.mu_accumulated, true_mu], "C_d": [result.cd, result.cd_accumulated, true_cd],
              "error_mps": [result.rmse_reset_mps, result.rmse_accumulated_min_mps, None],
              "thesis_error_mps": [THESIS["rmse_reset_mps"], THESIS["rmse_accumulated_mps"], None]},
             index=["reset-mode optimum", "accumulated-mode optimum", "true"]).round(5)

# %% [markdown]
# ## The error surface
# Friction dominates the resistance of a 1750 t freight train (about 47 kN against about 2 kN of
# drag), so the reset-mode surface is a narrow valley along C_d: mu is pinned, C_d much less so.
# Carrying the speed along (accumulated mode) lets a parameter error build up and pins both.

# %%
fig = plot_error_surface(result)
nb.save_figure(fig, "04_error_surface.png", figures_dir)
fig

# %% [markdown]
# ## Fig. 15: reset at every segment

# %%
every_segment = np.arange(recording.n_segments)
v_reset = calibration.reset_end_speeds(route, recording, result.mu, result.cd, result.params, segments=every_segment,
                                     progress=False)[0]
fig = plot_speed_comparison(route, recording, v_reset, result.mu, result.cd, "reset", result.params)
nb.save_figure(fig, "04_speed_reset.png", figures_dir)
fig

# %% [markdown]
# ## Fig. 16: errors accumulate
# After a braking segment (shaded) the simulation restarts from the recorded speed, since the
# braking force is not recorded.

# %%
v_accumulated = calibration.accumulated_speeds(route, recording, result.mu, result.cd, result.params,
                                              progress=False)[0][1:]
fig = plot_speed_comparison(route, recording, v_accumulated, result.mu, result.cd, "accumulated", result.params)
nb.save_figure(fig, "04_speed_accumulated.png", figures_dir)
fig

# %% [markdown]
# ## How well is each parameter determined?
# Gauss-Newton standard errors at the optimum, and (full run) a continuous refinement.

# %%
se = {mode: calibration.standard_errors(route, recording, result.mu, result.cd, mode=mode)
      for mode in ("reset", "accumulated")}
refined = None
if not fast:
    refined = {mode: calibration.refine(route, recording, result, mode=mode).summary()
               for mode in ("reset", "accumulated")}
table = pd.DataFrame({mode: {"se(mu)": e["se_mu"], "se(C_d)": e["se_cd"], "corr(mu, C_d)": e["corr"]}
                      for mode, e in se.items()}).T
if refined:
    for mode, r in refined.items():
        table.loc[mode, ["refined mu", "refined C_d", "refined error_mps"]] = [r["mu"], r["cd"], r["rmse_mps"]]
table

# %%
mu_step = float(np.min(np.diff(mu_grid))) if mu_grid.size > 1 else 0.0
cd_step = float(np.min(np.diff(cd_grid))) if cd_grid.size > 1 else 0.0
numbers = {
    **s,
    "mu_step": mu_step, "cd_step": cd_step,
    "standard_errors": se, "refined": refined, "thesis": THESIS,
    "headline": [nb.headline("reset-mode error", THESIS["rmse_reset_mps"], result.rmse_reset_mps, "m/s"),
                 nb.headline("accumulated-mode error", THESIS["rmse_accumulated_mps"],
                             result.rmse_accumulated_mps, "m/s"),
                 nb.headline("recovered (mu, C_d) reset / accumulated; true (%.5f, %.2f)" % (true_mu, true_cd),
                             "private", f"({result.mu:.5f}, {result.cd:.2f}) / "
                                        f"({result.mu_accumulated:.5f}, {result.cd_accumulated:.2f})")],
}
nb.save_numbers("04_resistance_estimation", numbers, figures_dir)
pd.Series({k: numbers[k] for k in ("mu", "cd", "true_mu", "true_cd", "rmse_reset_mps", "rmse_accumulated_mps")})
