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
# # 16 Real journeys: stops, braking, regeneration and timing points (beyond the thesis)
#
# The thesis's trip never stops, has no brake and no efficiencies, and meets a lower speed limit by
# cutting the speed at once (its limitation 1).  `trainlib.journeys` poses the problem real trains
# and the field pose (TTOBench; the reference solver ms-eetc of Kouzoupis et al. 2023), beside the
# thesis's model, which stays as it is.
#
# **What is modelled.**  Trains from TTOBench files: effective mass m (1 + rho), Davis resistance
# r0 + r1 v + r2 v^2, traction force <= min(F_max, P_max / v), regenerative braking within its power
# and force limits (first), pneumatic braking (the rest), acceleration and deceleration limits,
# traction and regeneration efficiencies, auxiliary power.  Trips from standstill to standstill (or
# given speeds) that brake along their braking curve before every lower limit and every stop; a
# journey's stops with dwell, and its timing points with time windows and speed bounds.  The energy
# drawn from the supply is traction / eta_t - eta_r x regeneration + auxiliaries (ms-eetc's
# definition), and the energy balance closes on every step.  `solve_journey` finds the least supply
# energy under the windows: a DP over distance and speed (one constant force per step) with
# Lagrangian time prices; every number below is of its re-simulated trajectory.
#
# **What is approximated.**  One constant force per step of at most 50 m and a speed grid (0.1 m/s
# in full mode; coarser in fast mode); resistance at the step's mean speed; constant efficiencies
# (no efficiency maps); the train is a point mass (its length does not spread grades or limits);
# no curvature resistance, no tunnels, no ETCS braking curves (the braking curve is the train's own
# deceleration within its braking forces); the time windows are met by a dual search whose
# remaining duality gap is reported (`gap_kwh`), so the optimum is exact only up to that gap.
#
# 1. St. Gallen-Wil, TTOBench journey 01: as published no TTOBench train can meet it (computed
#    below); we solve a relaxation of it, said so plainly.
# 2. The speed profile with its braking phases and the braking curve; the energy breakdown
#    (traction, regeneration, pneumatic braking, losses), with and without regeneration.
# 3. The advice a driver would follow.
# 4. The thesis model and the real model side by side on the default route: the thesis's optimum
#    (9 levels per segment, never stopping) against the freight train stopping at its stations, at
#    the same total time.

# %% tags=["parameters"]
fast = True          # True: St. Gallen-Wil on a 0.25 m/s grid, the default route's first three stations only
figures_dir = None   # None: notebooks/_executed/figures/ (ignored); make notebooks writes figures/
runs_dir = None      # not used (nothing is trained here); the runner passes it to every notebook from 07 on
train = "CH_Stadler_KISS_SBB"   # the TTOBench train for St. Gallen-Wil (a file or an id in data/ttobench/trains)
dv_mps = None        # speed grid of the journey DP (None: 0.25 m/s fast, 0.1 m/s full)
stations = None      # default route: the index of the trip's last station (None: 2 fast, the last one full)
dwell_s = 60.0       # default route: standing time at each intermediate station, s

# %%
import dataclasses
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

from trainlib import notebooks as nb
from trainlib import optimal, segmentation
from trainlib.journeys import TRAINS_DIR, course_from_route, freight_train, load_train
from trainlib.journeys.advice import driver_advice, energy_breakdown
from trainlib.journeys.export import route_to_ttobench, track_part, ttobench_json_text
from trainlib.journeys.journey import Journey, journey_between_stops, read_ttobench_journey
from trainlib.journeys.optimum import JourneyConfig, solve_journey
from trainlib.journeys.physics import minimum_running_time
from trainlib.physics import TrainParams
from trainlib.plots.journey import plot_energy_breakdown, plot_journey, plot_speed_profiles
from trainlib.readers import default_route, load_route, read_ttobench_track
from trainlib.route import DATA_DIR

TTO = DATA_DIR / "ttobench"
config = JourneyConfig(dv_mps=dv_mps or (0.25 if fast else 0.1))
tr = load_train(train)
journey = read_ttobench_journey(TTO / "journeys" / "CH_StGallen_Wil_Journey_01.json")
course = course_from_route(read_ttobench_track(TTO / "tracks" / "CH_StGallen_Wil.json"),
                           extra_nodes_m=[p.position_m for p in journey.points])   # timing points are nodes


def points_table(j: Journey) -> pd.DataFrame:
    return pd.DataFrame([{"position_m": p.position_m, "earliest_s": p.earliest_s, "latest_s": p.latest_s,
                          "min_kmh": None if p.min_speed_mps is None else p.min_speed_mps * 3.6,
                          "max_kmh": None if p.max_speed_mps is None else p.max_speed_mps * 3.6, "stop": p.is_stop}
                         for p in j.points])


points_table(journey)

# %% [markdown]
# ## St. Gallen-Wil journey 01 as published cannot be met
#
# The journey's timing points above (times from the departure; a stopping point has both speed
# bounds 0, the station at 15 km is two of them: arrival window, then departure window).  The
# passing point at 20 km may be passed no earlier than 1200 s, and the end reached no later than
# 1450 s: that leaves 250 s for the last 9.6 km.  The fastest any train can run them is its minimum
# running time (full power, then the braking curve before every lower limit and the stop), computed
# here for each of the four TTOBench trains: each needs more than 250 s.

# %%
t_free = journey.points[-1].latest_s - journey.points[4].earliest_s     # 1450 - 1200
fastest = {}
for path in sorted(TRAINS_DIR.glob("*.json")):
    t = load_train(path)
    tab = minimum_running_time(course, t, stops_m=journey.stops_m).table
    x, ts = tab["position_m"].to_numpy(), tab["time_s"].to_numpy()
    t20 = float(ts[np.flatnonzero(x == journey.points[4].position_m)[0]])
    fastest[t.name] = {"max_speed_kmh": t.max_speed_mps * 3.6, "fastest_to_20km_s": t20,
                       "fastest_20km_to_end_s": float(ts[-1]) - t20, "minimum_running_time_s": float(ts[-1]),
                       "time_left_s": t_free}
fastest = pd.DataFrame(fastest).T
fastest["can_meet_journey_01"] = fastest["fastest_20km_to_end_s"] <= fastest["time_left_s"]
try:                                                            # the solver says the same, in one line
    solve_journey(course, tr, journey, config=config)
    published_error = None
except ValueError as exc:
    published_error = str(exc)
print(published_error)
fastest.round(1)

# %% [markdown]
# ## Our relaxation: journey 01 without the earliest time at 20 km
#
# Since no train can meet it, we drop **one** constraint, the earliest time (1200 s) at the passing
# point at 20 km, and keep every other one: the window and the 10 km/h minimum at 12.5 km, the
# arrival and departure windows of the stop at 15 km, the latest time (1250 s) at 20 km and the
# arrival window at the end.  This relaxation is ours, not TTOBench's.  The table lists each timing
# point with the time and speed of the optimum there.
#
# The figure: the speed (orange) under the limit, the braking phases shaded (green regenerative,
# red pneumatic), the minimum running time dashed (full power and the braking curves: the envelope
# no trajectory can pass), and below the time with each timing window as a black bar.

# %%
pts = list(journey.points)
pts[4] = dataclasses.replace(pts[4], earliest_s=None)
relaxed = Journey(f"{journey.name} without the earliest time at 20000 m (our relaxation)", tuple(pts),
                  journey.source, journey.track)
mrt = minimum_running_time(course, tr, stops_m=relaxed.stops_m)
res = solve_journey(course, tr, relaxed, config=config)
res_nr = solve_journey(course, tr, relaxed, regen=False, config=config)
tab = res.trajectory.table
x, t_s, v = (tab[c].to_numpy() for c in ("position_m", "time_s", "speed_mps"))
met = []
for i, p in enumerate(relaxed.points):
    rows = np.flatnonzero(np.abs(x - p.position_m) < 1e-9)     # two rows at a station: arrival, departure
    departure = i > 0 and relaxed.points[i - 1].position_m == p.position_m
    met.append({"position_m": p.position_m, "earliest_s": p.earliest_s, "latest_s": p.latest_s,
                "min_kmh": None if p.min_speed_mps is None else p.min_speed_mps * 3.6, "stop": p.is_stop,
                "event": "departure" if departure else "arrival" if p.is_stop and i > 0 else "pass" if i else "start",
                "time_s": float(t_s[rows[-1] if departure else rows[0]]), "speed_kmh": float(v[rows].min()) * 3.6})
met = pd.DataFrame(met)
met["met"] = [(p.earliest_s is None or r.time_s >= p.earliest_s - 1e-6)
              and (p.latest_s is None or r.time_s <= p.latest_s + 1e-6)
              and (p.min_speed_mps is None or r.speed_kmh >= p.min_speed_mps * 3.6 - 1e-9)
              for p, r in zip(relaxed.points, met.itertuples())]
fig = plot_journey(res, journey=relaxed, min_time=mrt,
                   title=f"St. Gallen-Wil journey 01 without the earliest time at 20 km, {tr.name}: "
                         f"{res.energy_kwh:.1f} kWh from the supply, arrival {res.arrival_s:.0f} s")
nb.save_figure(fig, "16_journey_speed.png", figures_dir)
nb.show(fig)
met.round(2)

# %% [markdown]
# The legs between the stops, with their windows and energies (their sum is the trip's):

# %%
pd.DataFrame(res.legs).round(2)

# %% [markdown]
# ## Where the energy goes
#
# What comes in (traction drawn from the supply, auxiliaries) and where it goes: traction losses
# (W_t (1/eta_t - 1)), running resistance, pneumatic braking (wasted), regeneration losses
# ((1 - eta_r) W_r), the regenerated energy returned to the supply, auxiliaries.  The trip runs from
# standstill to standstill, so the kinetic energy nets to zero, and St. Gallen lies higher than Wil:
# the height given up comes in as well (grey).  The two bars of a pair are equal by the energy balance.
# Without regeneration the same trip brakes pneumatically, and the optimum brakes less and coasts
# more.

# %%
breakdowns = {"regeneration": energy_breakdown(res.trajectory), "no regeneration": energy_breakdown(res_nr.trajectory)}
fig = plot_energy_breakdown({"regeneration": res, "no regeneration": res_nr}, breakdowns=dict(breakdowns))
nb.save_figure(fig, "16_energy_breakdown.png", figures_dir)
nb.show(fig)
pd.DataFrame(breakdowns).T.round(2)

# %% [markdown]
# ## The driver's advice
#
# One row per section: a power level held (split where the power moves by more than 10 % of the
# train's maximum), a speed held (`hold`), coasting, braking (regenerative and pneumatic power),
# standing; the speed and time expected at its end, and the energy drawn over it (`python -m
# trainlib journey ... --csv` writes the same table).  The optimum is a DP over a speed grid: where
# the continuous optimum coasts, its steps chatter between slivers of traction and braking (~0 W);
# the table reads a step under 2 % of the maximum power as coasting and merges sections under 200 m
# into a neighbour (the energies are the trajectory's own, summed over each row; the speeds and
# times at each row's end are its node values).  Printed first: the number of rows with these
# rules and without them (one row per regime change of the raw steps).

# %%
advice = driver_advice(res.trajectory, tr.max_traction_power_w)
raw_rows = len(driver_advice(res.trajectory, tr.max_traction_power_w, coast_fraction=1e-300, min_length_m=0,
                             hold_kmh=1e-300))
print(f"{len(advice)} rows; {raw_rows} without the coasting threshold, the hold band and the merging")
advice[["start_km", "end_km", "advice", "speed_end_kmh", "time_end_s", "energy_kwh"]].round(2)

# %% [markdown]
# ## The thesis model and the real model on the default route
#
# The thesis's freight train (1750 t, 1600 kW, the thesis's resistance, no force limit, no
# regeneration, efficiencies 1; for braking our choice of a 0.3 m/s^2 pneumatic service brake, since
# the thesis has none) from Kybartai to a station at the thesis's pace (15 000 s
# for the whole 180.45 km; a part of the route gets its share of it).  Both models see the same
# track: the thesis model's 50 m grid with its smoothed slopes and per-step limits (in fast mode the
# part is written as a TTOBench track, `track_part`, and read back).
#
# * *thesis model*: `trainlib.optimal`'s exact optimum of 9 levels per segment (combined
#   segmentation), from the 0.1 m/s floor, never stopping, no brake (a lower limit truncates the speed);
# * *journey, passing the stations*: `solve_journey`, standstill to standstill, braking curves;
# * *journey, stopping at every station*: the same with a stop and `dwell_s` standing at each
#   intermediate station, in the same total time.

# %%
route = default_route()
doc = route_to_ttobench(route)
n_all = len(doc["stops"]["values"])
last = (2 if fast else n_all - 1) if stations is None else int(stations)
end_m = doc["stops"]["values"][last]
if last == n_all - 1:
    part = route
else:
    with tempfile.TemporaryDirectory() as tmp:                 # the part as a TTOBench file, read back
        part_path = Path(tmp) / "default_route_part.json"
        part_path.write_text(ttobench_json_text(track_part(doc, 0.0, end_m)))
        part = load_route(part_path)                            # exact profile: the thesis model's grid
t_max = round(15000.0 * part.length_m / route.length_m, 1)
params = TrainParams()
seg = segmentation.segment(part, "combined")
thesis = optimal.solve(part, seg.boundaries_m, params, t_max, progress=False)
freight = freight_train(params)
pcourse = course_from_route(part)
n_st = len(pcourse.stops_m)
passing = solve_journey(pcourse, freight, journey_between_stops(pcourse.stops_m, 0, n_st - 1, t_max), config=config)
stopping = solve_journey(pcourse, freight, journey_between_stops(pcourse.stops_m, 0, n_st - 1, t_max,
                                                                 stop_at_intermediate=True, dwell_s=dwell_s),
                         config=config)
side = pd.DataFrame({
    "thesis model (9 levels per segment, no stops)": {
        "energy_kwh": thesis.energy_kwh, "arrival_s": thesis.arrival_s, "stops": 0, "pneumatic_kwh": 0.0,
        "standing_s": 0.0, "solve_s": thesis.seconds},
    "journey, passing the stations": {
        "energy_kwh": passing.energy_kwh, "arrival_s": passing.arrival_s, "stops": 0,
        "pneumatic_kwh": passing.braking_kwh, "standing_s": 0.0, "solve_s": passing.seconds},
    "journey, stopping at every station": {
        "energy_kwh": stopping.energy_kwh, "arrival_s": stopping.arrival_s, "stops": n_st - 2,
        "pneumatic_kwh": stopping.braking_kwh, "standing_s": dwell_s * (n_st - 2), "solve_s": stopping.seconds}}).T
side["vs thesis model, %"] = 100.0 * (side["energy_kwh"] / thesis.energy_kwh - 1.0)
fig = plot_speed_profiles({"thesis model": thesis.trip, "journey, passing": passing, "journey, stopping": stopping},
                          title=f"default route 0-{end_m / 1000:.1f} km, {n_st - 2} intermediate station(s), "
                                f"t_max {t_max:.0f} s")
nb.save_figure(fig, "16_thesis_vs_journey.png", figures_dir)
nb.show(fig)
side.round(2)

# %% [markdown]
# The thesis model and the journey passing the stations differ in what they pose: the thesis's
# trip starts at 0.1 m/s, ends at whatever speed it has and meets a lower limit by truncating the
# speed; the journey starts and ends at standstill and brakes (a braking force, a braking distance)
# before every lower limit.  Stopping at the stations costs the energy of each stop (the kinetic
# energy braked away, pneumatically for this train, and the restart) and the dwell taken out of the
# running time.

# %%
numbers = {
    "config": config.to_dict(), "train": tr.name,
    "journey_01": {"time_left_s": t_free, "error": published_error,
                   "fastest_20km_to_end_s": fastest["fastest_20km_to_end_s"].to_dict()},
    "relaxed": {"energy_kwh": res.energy_kwh, "energy_wheel_kwh": res.energy_wheel_kwh, "arrival_s": res.arrival_s,
                "on_time": res.on_time, "regen_kwh": res.regen_kwh, "braking_kwh": res.braking_kwh,
                "aux_kwh": res.aux_kwh, "min_running_time_s": mrt.arrival_s, "lower_bound_kwh": res.lower_bound_kwh,
                "gap_kwh": res.meta.get("gap_kwh"), "balance_residual_rel": res.trajectory.balance_residual_rel,
                "legs": res.legs, "points": met.to_dict("records"), "breakdown": breakdowns["regeneration"],
                "no_regen": {"energy_kwh": res_nr.energy_kwh, "on_time": res_nr.on_time,
                             "energy_wheel_kwh": res_nr.energy_wheel_kwh, "aux_kwh": res_nr.aux_kwh,
                             "braking_kwh": res_nr.braking_kwh, "regen_kwh": res_nr.regen_kwh,
                             "breakdown": breakdowns["no regeneration"]}},
    "advice": {"rows": len(advice), "raw_rows": raw_rows, "energy_kwh": float(advice["energy_kwh"].sum()),
               "end_km": float(advice["end_km"].iloc[-1]), "time_end_s": float(advice["time_end_s"].iloc[-1])},
    "default_route": {"end_m": end_m, "t_max_s": t_max, "stations": n_st, "dwell_s": dwell_s,
                      "thesis": {"energy_kwh": thesis.energy_kwh, "arrival_s": thesis.arrival_s,
                                 "n_segments": int(seg.n_segments)},
                      "passing": {"energy_kwh": passing.energy_kwh, "arrival_s": passing.arrival_s,
                                  "on_time": passing.on_time, "braking_kwh": passing.braking_kwh},
                      "stopping": {"energy_kwh": stopping.energy_kwh, "arrival_s": stopping.arrival_s,
                                   "on_time": stopping.on_time, "braking_kwh": stopping.braking_kwh,
                                   "legs": stopping.legs}},
    "headline": nb.headline("St. Gallen-Wil journey 01 (relaxed): energy from the supply", "-", res.energy_kwh, "kWh"),
}
nb.save_numbers("16_real_journeys", numbers, figures_dir)
pd.Series({"journey 01 as published: fastest last 9.6 km (any train), s": fastest["fastest_20km_to_end_s"].min(),
           "journey 01 as published: time left for them, s": t_free,
           f"relaxed journey 01, {tr.name}, kWh": res.energy_kwh, "the same without regeneration, kWh": res_nr.energy_kwh,
           f"default route, stopping at {n_st - 2} stations vs the thesis model, %":
               side.loc["journey, stopping at every station", "vs thesis model, %"]}).round(2)
