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
# # 03 Train simulation (thesis 3.2, Fig. 14)
#
# The point-mass energy balance (thesis Eq. 10) is solved for the exit speed of every 50 m
# step over the smoothed height profile; speeds are truncated at the limit and floored at
# 0.1 m/s.  The thesis's reference trip runs the whole route at a **constant 800 kW** from a
# standing start with mu = 0.0032, C_d = 0.8, A = 12.5 m^2, m = 1750 t and reports
# **15 540 s** (540 s late against t_max = 15 000 s) and **3453.4 kWh**.

# %% tags=["parameters"]
fast = True          # the simulation is fast either way; kept for a uniform interface
figures_dir = None   # None: notebooks/_executed/figures/ (ignored); make notebooks writes figures/
route_path = None    # None: the default route
power_kw = 800.0     # the reference trip's constant power
t_max_s = 15000.0    # time target

# %%
import pandas as pd

import trainlib
from trainlib import baselines
from trainlib import notebooks as nb
from trainlib.physics import TrainParams, simulate_trip
from trainlib.plots.trip import plot_trip

THESIS = {"arrival_s": 15540.0, "energy_kwh": 3453.4, "late_s": 540.0}
params = TrainParams()
route = trainlib.load_route(route_path)
trip = simulate_trip(route, power_kw * 1000.0, params, t_max_s=t_max_s)
summary = trip.summary()
pd.DataFrame({"thesis": THESIS, "ours": {"arrival_s": trip.arrival_s, "energy_kwh": trip.energy_kwh,
                                         "late_s": trip.late_s}}).round(1)

# %% [markdown]
# ## Fig. 14: time, power, height and speed
# Blue: time travelled and the target at the end; green: power; red: smoothed height;
# orange: speed under the limits.  Uphill the train slows, downhill it speeds up, and it is
# trimmed to the limit where the zones bite.

# %%
fig = plot_trip(trip, route, title=f"Constant {power_kw:.0f} kW (thesis Fig. 14)")
nb.save_figure(fig, "03_train_simulation.png", figures_dir)
fig

# %% [markdown]
# ## Every power level
# At constant power, energy is exactly P times the trip time; the lowest level that arrives
# by t_max is the cheapest constant strategy on time (used again in notebook 12).

# %%
levels = baselines.constant_levels(route, params, t_max_s)
pd.DataFrame(levels).set_index("power_kw")[["arrival_s", "energy_kwh", "on_time"]].round(1)

# %% [markdown]
# ## Try it: a slider for the power level
# The figure below shows 800 kW.  Run the cell to get the slider (it needs a live kernel);
# moving it redraws the trip in place.

# %%
import ipywidgets as widgets


def _draw(power_kw):
    t = simulate_trip(route, power_kw * 1000.0, params, t_max_s=t_max_s)
    return plot_trip(t, route, title=f"Constant {power_kw:.0f} kW: {t.arrival_s:.0f} s, {t.energy_kwh:.1f} kWh")


power_slider = widgets.SelectionSlider(options=[(f"{p:.0f} kW", float(p)) for p in params.power_levels_kw],
                                       value=800.0, description="power", style={"description_width": "initial"},
                                       layout=widgets.Layout(width="480px"))
nb.slider_figure(_draw, power_slider);

# %%
numbers = {
    "power_kw": power_kw,
    "arrival_s": trip.arrival_s,
    "energy_kwh": trip.energy_kwh,
    "late_s": trip.late_s,
    "min_speed_mps": trip.v_min_mps,
    "max_speed_mps": float(trip.v_mps.max()),
    "max_speed_limit_mps": float(trip.speed_limit_mps.max()),
    "levels": levels,
    "thesis": THESIS,
    "headline": [nb.headline("800 kW arrival", THESIS["arrival_s"], trip.arrival_s, "s"),
                 nb.headline("800 kW energy", THESIS["energy_kwh"], trip.energy_kwh, "kWh")],
}
nb.save_numbers("03_train_simulation", numbers, figures_dir)
pd.Series(summary)
