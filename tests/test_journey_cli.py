"""Journeys' interface (issue 30, items 5-6): TTOBench export and its round trip, the driver advice
table, the energy breakdown, the figures, and the ``journey`` / ``route --ttobench`` commands end to end."""
from __future__ import annotations

import glob
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from trainlib.cli import main as cli
from trainlib.journeys import course_from_route, freight_train, load_train, read_ttobench_train
from trainlib.journeys.advice import COLUMNS, driver_advice, energy_breakdown
from trainlib.journeys.export import exact_permil, route_to_ttobench, ttobench_json_text
from trainlib.journeys.physics import trajectory_from_speeds
from trainlib.readers import default_route, read_ttobench_track

from test_inputs import one_line_error  # tests/ is on sys.path (pytest rootdir-prepend import mode)

REPO = Path(__file__).resolve().parents[1]
TRACKS = sorted(glob.glob(str(REPO / "data" / "ttobench" / "tracks" / "*.json")))
STGALLEN = REPO / "data" / "ttobench" / "tracks" / "CH_StGallen_Wil.json"
JOURNEY_01 = REPO / "data" / "ttobench" / "journeys" / "CH_StGallen_Wil_Journey_01.json"
FLIRT = REPO / "data" / "ttobench" / "trains" / "CH_Stadler_FLIRT_TPF.json"
KISS = REPO / "data" / "ttobench" / "trains" / "CH_Stadler_KISS_SBB.json"


def write_doc(doc: dict, path: Path) -> Path:
    path.write_text(ttobench_json_text(doc))
    return path


@pytest.fixture(scope="module")
def route():
    return default_route()


# ---------------------------------------------------------------------------------------------
# export: route -> TTOBench track -> the same course


def test_default_route_written_as_ttobench_gives_the_thesis_models_course(route, tmp_path):
    doc = route_to_ttobench(route)
    assert doc["metadata"]["created by"] == "trainlib" and "trainlib" in doc["metadata"]["description"]
    assert doc["stops"]["values"][0] == 0.0 and doc["stops"]["values"][-1] == route.length_m
    inner = [s for s in route.stops_m if 1e-3 < s < route.length_m - 1e-3]
    assert doc["stops"]["values"][1:-1] == inner                      # the stations, unchanged
    raw = read_ttobench_track(write_doc(doc, tmp_path / "default.json"))
    assert raw.length_m == route.length_m
    a, b = course_from_route(route), course_from_route(raw)
    # same nodes and per-step limits to the bit; grades: the file's are the grid's slopes exactly, the
    # route's course takes a step that a station splits as (h(b) - h(a)) / (b - a) of interpolated heights,
    # which loses ~1e-15 to cancellation over a 10 m step; to the bit on every other step
    assert np.array_equal(a.position_m, b.position_m)
    assert np.array_equal(a.limit_mps, b.limit_mps)
    np.testing.assert_allclose(b.grade, a.grade, rtol=0, atol=1e-14)
    whole = np.isin(a.position_m[:-1], route.x_m) & np.isin(a.position_m[1:], route.x_m)
    assert np.array_equal(b.grade[whole], a.grade[whole])
    np.testing.assert_allclose(b.height_m, a.height_m, rtol=0, atol=1e-9)
    assert b.stops_m == a.stops_m
    # the file's gradients are the route's 50 m slopes exactly (permil / 1000 gives the float back)
    g = np.array(doc["gradients"]["values"])
    assert np.array_equal(g[:, 0], route.x_m[:-1]) and np.array_equal(g[:, 1] / 1000.0, route.slope)
    # the speed limits: the lowest limit overlapping each grid step, changes only
    lim = np.array(doc["speed limits"]["values"])
    per_step = lim[np.searchsorted(lim[:, 0], route.x_m[:-1], side="right") - 1, 1]
    assert np.array_equal(per_step / 3.6, route.step_speed_limit_mps) or \
        np.allclose(per_step / 3.6, route.step_speed_limit_mps, rtol=1e-15)
    assert np.all(np.diff(lim[:, 1]) != 0)


@pytest.mark.parametrize("path", TRACKS, ids=[Path(p).stem for p in TRACKS])
def test_ttobench_tracks_written_back_equal_their_source(path, tmp_path):
    src = json.loads(Path(path).read_text())
    doc = route_to_ttobench(read_ttobench_track(path))
    for key in ("stops", "speed limits", "gradients"):
        assert doc[key]["values"] == src[key]["values"], key
        assert doc[key].get("units", doc[key].get("unit")) == src[key].get("units", src[key].get("unit"))
    assert doc["altitude"]["value"] == src["altitude"]["value"]
    for key in ("curvatures", "tunnels", "ETCS braking data"):
        assert doc.get(key) == src.get(key)
    assert doc["metadata"]["id"] == src["metadata"]["id"] and doc["metadata"]["license"] == src["metadata"]["license"]
    again = route_to_ttobench(read_ttobench_track(write_doc(doc, tmp_path / "t.json")))
    assert {k: again[k] for k in ("stops", "speed limits", "gradients")} == \
        {k: doc[k] for k in ("stops", "speed limits", "gradients")}


def test_exact_permil_gives_the_slope_back_where_a_float_can():
    g = np.random.default_rng(7).normal(0.0, 0.01, 20_000)
    p = exact_permil(g)
    exact = p / 1000.0 == g
    assert np.all(np.abs(p - 1000.0 * g) <= 4 * np.spacing(np.abs(1000.0 * g)))
    # where it cannot, no float within 4 ulps of 1000 g divides back to g (checked by brute force)
    for k in np.flatnonzero(~exact)[:50]:
        q = 1000.0 * g[k]
        cands = [q]
        for d in (-np.inf, np.inf):
            c = q
            for _ in range(4):
                c = np.nextafter(c, d)
                cands.append(c)
        assert not any(c / 1000.0 == g[k] for c in cands)
    assert exact.mean() > 0.95


def test_ttobench_json_refuses_non_finite_numbers():
    with pytest.raises(ValueError, match=r"gradients.values\[0\]\[1\]"):
        ttobench_json_text({"gradients": {"values": [[0.0, math.nan]]}})


# ---------------------------------------------------------------------------------------------
# the driver advice table and the energy breakdown, on a trajectory with traction, coasting,
# regenerative and pneumatic braking and a stop with dwell


def _profile(course, a_mps2, v_cruise, b_mps2, stop_m=None):
    """Node speeds: accelerate at a, cruise, brake at b to each stop (and to the end)."""
    s = course.position_m
    ends = [s[0]] + ([stop_m] if stop_m is not None else []) + [s[-1]]
    v = np.full(s.shape, float(v_cruise))
    for lo, hi in zip(ends[:-1], ends[1:]):
        inside = (s >= lo) & (s <= hi)
        v[inside] = np.minimum.reduce([v[inside], np.sqrt(2 * a_mps2 * (s[inside] - lo)),
                                       np.sqrt(2 * b_mps2 * (hi - s[inside]))])
    return v


@pytest.fixture(scope="module")
def flirt_run():
    """FLIRT on St. Gallen-Wil's first 12 km, stopping 60 s at 6 km; the braking hard enough at the end
    (0.9 m/s^2) that the pneumatic brake helps the regenerative one at speed."""
    course = course_from_route(read_ttobench_track(STGALLEN)).sub(0.0, 12_000.0)
    train = read_ttobench_train(FLIRT)
    stop = float(course.position_m[np.argmin(np.abs(course.position_m - 6000.0))])
    v = np.minimum(_profile(course, 0.5, 25.0, 0.9, stop), np.minimum(course.limit_mps.min(), 30.0))
    v[0] = v[-1] = 0.0
    traj = trajectory_from_speeds(course, train, v, dwell_s={stop: 60.0})
    return course, train, traj, stop


def _check_advice_is_the_trajectory(adv, traj):
    """The table covers the trip without gaps, its energies add up to the trip's, and its speeds and
    times at each row's end are the trajectory's node values."""
    tab = traj.table
    assert list(adv.columns) == list(COLUMNS)
    # no gaps: each section starts where the last ended, from the first node to the last
    assert adv["start_km"].iloc[0] == tab["position_m"].iloc[0] / 1000
    assert adv["end_km"].iloc[-1] == tab["position_m"].iloc[-1] / 1000
    assert np.array_equal(adv["start_km"].to_numpy()[1:], adv["end_km"].to_numpy()[:-1])
    assert np.array_equal(adv["time_start_s"].to_numpy()[1:], adv["time_end_s"].to_numpy()[:-1])
    # energies sum to the trip's
    for col, total in (("energy_kwh", traj.energy_kwh), ("wheel_kwh", traj.energy_wheel_kwh),
                       ("regen_kwh", traj.regen_kwh), ("pneumatic_kwh", traj.braking_kwh)):
        assert adv[col].sum() == pytest.approx(total, rel=1e-12, abs=1e-12), col
    # end speeds and times are the trajectory's at the section ends
    assert adv["time_end_s"].iloc[-1] == traj.arrival_s and adv["speed_end_kmh"].iloc[-1] == 0.0
    for _, row in adv.iterrows():
        hit = tab[(tab["position_m"] / 1000 == row["end_km"]) & (tab["time_s"] == row["time_end_s"])]
        assert len(hit) == 1 and hit["speed_mps"].iloc[0] * 3.6 == pytest.approx(row["speed_end_kmh"], rel=1e-15)


def _node_rows(adv, traj):
    """Per advice row, the trajectory's node rows (first, last) where it starts and ends."""
    tab = traj.table
    x_km, t_s = tab["position_m"].to_numpy() / 1000, tab["time_s"].to_numpy()
    at = lambda km, s: int(np.flatnonzero((x_km == km) & (t_s == s))[0])   # noqa: E731
    return [(at(r.start_km, r.time_start_s), at(r.end_km, r.time_end_s)) for r in adv.itertuples()]


def _check_neighbours_differ(adv, traj, train, step_fraction=0.1, hold_kmh=2.0):
    """Consecutive rows differ in regime, or are traction whose mean powers are more than the step
    (10 % of P_max) apart and which together do not hold one speed (node speeds within 2 km/h)."""
    v_kmh = traj.table["speed_mps"].to_numpy() * 3.6
    nodes = _node_rows(adv, traj)
    for i in range(len(adv) - 1):
        a, b = adv.iloc[i], adv.iloc[i + 1]
        if a["regime"] != b["regime"]:
            continue
        assert a["regime"] == "traction", (i, a["regime"])
        assert abs(a["power_kw"] - b["power_kw"]) > step_fraction * train.max_traction_power_w / 1000, i
        assert np.ptp(v_kmh[nodes[i][0]:nodes[i + 1][1] + 1]) > hold_kmh, i


def test_advice_covers_the_trip_and_adds_up(flirt_run):
    course, train, traj, stop = flirt_run
    tab = traj.table
    adv = driver_advice(traj, train.max_traction_power_w)
    assert {"traction", "brake", "stand"} <= set(adv["regime"])
    assert 3 < len(adv) < len(tab) / 4                                # sections, not steps
    _check_advice_is_the_trajectory(adv, traj)
    # the stop: one 'stand' row of the dwell, at the stop, at standstill
    st = adv[adv["regime"] == "stand"]
    assert len(st) == 1 and st["start_km"].iloc[0] == st["end_km"].iloc[0] == stop / 1000
    assert st["time_end_s"].iloc[0] - st["time_start_s"].iloc[0] == pytest.approx(60.0)
    assert st["speed_start_kmh"].iloc[0] == 0.0 and st["energy_kwh"].iloc[0] == pytest.approx(60.0 * train.aux_power_w / 3.6e6)
    _check_neighbours_differ(adv, traj, train)
    # braking rows: regen + pneumatic power, each its work over the section's time
    br = adv[adv["regime"] == "brake"]
    assert np.allclose(br["power_kw"], -(br["regen_kw"] + br["pneumatic_kw"]))
    span_h = (br["time_end_s"] - br["time_start_s"]) / 3600
    assert np.allclose(br["regen_kw"] * span_h, br["regen_kwh"], rtol=1e-12)
    assert (br["pneumatic_kwh"] > 0).any() and (br["regen_kwh"] > 0).all()


def test_advice_step_sets_the_number_of_traction_rows(flirt_run):
    _, train, traj, _ = flirt_run
    # (without merging short sections, which may join the pieces of a finer split differently)
    n = [int((driver_advice(traj, train.max_traction_power_w, step_fraction=f, min_length_m=0)["regime"]
              == "traction").sum()) for f in (0.02, 0.1, 0.5)]
    assert n[0] >= n[1] >= n[2] >= 2
    with pytest.raises(ValueError, match="step_fraction"):
        driver_advice(traj, step_fraction=0.0)


@pytest.fixture(scope="module")
def kiss_optimum(tmp_path_factory):
    """The exact optimum of the relaxed St. Gallen-Wil journey 01 with KISS (the notebook's case)."""
    from trainlib.journeys.journey import read_ttobench_journey
    from trainlib.journeys.optimum import solve_journey

    journey = read_ttobench_journey(relaxed_journey_01(tmp_path_factory.mktemp("kiss") / "j.json"))
    course = course_from_route(read_ttobench_track(STGALLEN), extra_nodes_m=[p.position_m for p in journey.points])
    train = read_ttobench_train(KISS)
    return train, solve_journey(course, train, journey).trajectory


def test_advice_of_the_exact_optimum_is_a_few_dozen_sections(kiss_optimum):
    # the DP's speed grid leaves slivers of traction and braking (numerically ~0 W) where the continuous
    # optimum coasts: one row per regime change would be hundreds of rows; the driver's table has a few dozen
    train, traj = kiss_optimum
    tab = traj.table
    p_max_kw = train.max_traction_power_w / 1000
    raw = driver_advice(traj, train.max_traction_power_w, coast_fraction=1e-300, min_length_m=0, hold_kmh=1e-300)
    assert len(raw) > 150                                             # the chatter, without the thresholds
    adv = driver_advice(traj, train.max_traction_power_w)
    assert 8 <= len(adv) <= 40
    _check_advice_is_the_trajectory(adv, traj)
    _check_neighbours_differ(adv, traj, train)
    # no traction or braking row below the coasting threshold (2 % of P_max); both stops kept as stands
    assert (adv.loc[adv["regime"] == "traction", "power_kw"] >= 0.02 * p_max_kw).all()
    assert (adv.loc[adv["regime"] == "brake", "power_kw"] <= -0.02 * p_max_kw).all()
    assert (adv["regime"] == "stand").sum() == 1 and {"traction", "coast", "brake"} <= set(adv["regime"])
    # each row shorter than 200 m is a stand or starts or ends at standstill (a departure, a stop's braking);
    # the braking into each stop is a brake row
    length_m = (adv["end_km"] - adv["start_km"]) * 1000
    short = adv[length_m < 200 - 1e-9]
    assert ((short["regime"] == "stand") | (short["speed_start_kmh"] == 0) | (short["speed_end_kmh"] == 0)).all()
    assert (adv.loc[(adv["speed_end_kmh"] == 0) & (adv["regime"] != "stand"), "regime"] == "brake").all()
    # a row's regime is the one covering most of its distance, each step classified from its own forces:
    # coasting where traction and braking power (F ds / dt) are both below the threshold
    x, t = tab["position_m"].to_numpy(), tab["time_s"].to_numpy()
    ds, dt = np.diff(x), np.diff(t)
    with np.errstate(divide="ignore", invalid="ignore"):
        p_t = np.where(dt > 0, tab["traction_force_n"].to_numpy()[:-1] * ds / dt, 0) / 1000
        p_b = np.where(dt > 0, (tab["regen_force_n"] + tab["pneumatic_force_n"]).to_numpy()[:-1] * ds / dt, 0) / 1000
    step = np.where(p_t >= 0.02 * p_max_kw, "traction", np.where(p_b >= 0.02 * p_max_kw, "brake", "coast"))
    for (a, b), reg in zip(_node_rows(adv, traj), adv["regime"]):
        if reg != "stand":
            share = {r: ds[a:b][step[a:b] == r].sum() for r in ("traction", "coast", "brake")}
            assert share[reg] == max(share.values()), (a, b, reg, share)
    # 'hold' rows hold the speed: their node speeds within 2 km/h
    v_kmh = tab["speed_mps"].to_numpy() * 3.6
    held = [np.ptp(v_kmh[a:b + 1]) for (a, b), txt in zip(_node_rows(adv, traj), adv["advice"]) if txt.startswith("hold")]
    assert held and max(held) <= 2.0
    # the thresholds are parameters: no merging gives more rows, a coarser power step fewer
    assert len(driver_advice(traj, train.max_traction_power_w, min_length_m=0)) > len(adv)
    assert len(driver_advice(traj, train.max_traction_power_w, step_fraction=0.5)) <= len(adv)
    for bad in ({"coast_fraction": 0.0}, {"min_length_m": -1.0}, {"hold_kmh": math.nan}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            driver_advice(traj, train.max_traction_power_w, **bad)


def test_advice_brakes_into_a_stop_however_gently():
    # the freight train's optimum to its first station coasts nearly to the stop and brakes only its last
    # step, gently: with a coasting threshold above that step's braking power the table still says brake
    from trainlib.journeys.journey import journey_between_stops
    from trainlib.journeys.optimum import solve_journey

    full = course_from_route(default_route())
    course, train = full.sub(0.0, full.stops_m[1]), freight_train()
    traj = solve_journey(course, train, journey_between_stops(course.stops_m, 0, 1, 1500.0)).trajectory
    tab = traj.table
    last = len(tab) - 2                                                  # the step into the stop
    brake_kw = (tab["regen_force_n"] + tab["pneumatic_force_n"]).iloc[last] * course.ds_m[-1] / \
        (tab["time_s"].iloc[-1] - tab["time_s"].iloc[last]) / 1000
    assert 0 < brake_kw < 0.1 * train.max_traction_power_w / 1000
    coast = 2 * brake_kw * 1000 / train.max_traction_power_w
    adv = driver_advice(traj, train.max_traction_power_w, coast_fraction=coast)
    _check_advice_is_the_trajectory(adv, traj)
    assert adv["regime"].iloc[-1] == "brake" and adv["speed_end_kmh"].iloc[-1] == 0
    assert adv["pneumatic_kwh"].iloc[-1] == pytest.approx(tab["pneumatic_kwh"].iloc[-1] - tab["pneumatic_kwh"].iloc[last])
    assert len(adv) < 25


def test_energy_breakdown_balances_and_matches_the_efficiencies(flirt_run):
    _, train, traj, _ = flirt_run
    e = energy_breakdown(traj)
    assert e["supply_kwh"] == pytest.approx(traj.energy_kwh, rel=1e-12)
    assert e["traction_losses_kwh"] == pytest.approx(traj.energy_wheel_kwh * (1 / train.eta_traction - 1), rel=1e-9)
    assert e["regen_losses_kwh"] == pytest.approx(traj.regen_kwh * (1 - train.eta_regen), rel=1e-9)
    assert e["regen_returned_kwh"] == pytest.approx(traj.regen_kwh * train.eta_regen, rel=1e-9)
    # the wheel balance (S5): traction = potential + kinetic (0: stop to stop) + resistance + braking
    assert e["height_speed_kwh"] == pytest.approx(e["potential_kwh"], rel=1e-6, abs=1e-9)
    into = e["traction_supply_kwh"] + e["aux_kwh"] + max(-e["height_speed_kwh"], 0)
    out = (e["traction_losses_kwh"] + e["resistance_kwh"] + e["pneumatic_kwh"] + e["regen_losses_kwh"]
           + e["regen_returned_kwh"] + e["aux_kwh"] + max(e["height_speed_kwh"], 0))
    assert into == pytest.approx(out, rel=1e-12)


def test_figures_draw(flirt_run):
    from trainlib.plots import pyplot
    from trainlib.plots.journey import plot_energy_breakdown, plot_journey

    course, train, traj, stop = flirt_run
    fig = plot_journey(traj, min_time=traj)
    labels = {t.get_text() for t in fig.axes[0].get_legend().get_texts()}
    assert {"regenerative braking", "pneumatic braking", "speed", "speed limit"} <= labels
    assert len(fig.axes) == 2
    fig2 = plot_energy_breakdown({"FLIRT": traj, "no regen": traj})
    assert len(fig2.axes[0].patches) == 2 * (3 + 7)
    pyplot().close("all")


# ---------------------------------------------------------------------------------------------
# route --ttobench


def test_route_ttobench_writes_the_route_and_the_train(tmp_path, capsys, route):
    track, train = tmp_path / "route.json", tmp_path / "freight.json"
    assert cli(["route", "--ttobench", str(track)]) == 0
    assert "wrote track" in capsys.readouterr().out
    doc = json.loads(track.read_text())
    assert doc == json.loads(ttobench_json_text(route_to_ttobench(route)))
    assert cli(["route", "--train", "freight", "--ttobench", str(train)]) == 0
    back = read_ttobench_train(train)
    ref = freight_train()
    for f in ("mass_kg", "rho", "max_traction_power_w", "max_traction_force_n", "max_regen_power_w",
              "max_pneumatic_force_n", "max_decel_mps2", "max_speed_mps", "r0_n", "r1_n_per_mps", "r2_n_per_mps2",
              "eta_traction", "eta_regen"):
        assert getattr(back, f) == pytest.approx(getattr(ref, f), rel=1e-12), f
    # never overwritten unless asked; --force replaces
    one_line_error(capsys, ["route", "--ttobench", str(track)], track, "--force")
    one_line_error(capsys, ["route", "--train", "freight", "--ttobench", str(train)], train, "--force")
    assert cli(["route", "--route", str(STGALLEN), "--ttobench", str(track), "--force"]) == 0
    assert json.loads(track.read_text())["gradients"] == json.loads(STGALLEN.read_text())["gradients"]
    one_line_error(capsys, ["route", "--train", "freight"], "--ttobench")
    one_line_error(capsys, ["route", "--train", str(tmp_path / "nope.json"), "--ttobench", str(tmp_path / "x.json")],
                   "nope.json")


# ---------------------------------------------------------------------------------------------
# the journey optimum is the same on the written files as on the objects they came from


def test_journey_optimum_same_after_ttobench_round_trip(route, tmp_path):
    from trainlib.journeys.journey import journey_between_stops
    from trainlib.journeys.optimum import JourneyConfig, solve_journey

    assert cli(["route", "--ttobench", str(tmp_path / "route.json")]) == 0
    assert cli(["route", "--train", "freight", "--ttobench", str(tmp_path / "freight.json")]) == 0
    train0, train1 = freight_train(), read_ttobench_train(tmp_path / "freight.json")
    c0 = course_from_route(route).sub(0.0, 20_000.0)
    c1 = course_from_route(read_ttobench_track(tmp_path / "route.json")).sub(0.0, 20_000.0)
    cfg = JourneyConfig(dv_mps=0.5)
    t_min = None
    for scale in (1.1, 1.4):
        if t_min is None:
            from trainlib.journeys.physics import minimum_running_time

            t_min = minimum_running_time(c0, train0).arrival_s
        j = journey_between_stops((0.0, 20_000.0), 0, 1, scale * t_min)
        r0, r1 = solve_journey(c0, train0, j, config=cfg), solve_journey(c1, train1, j, config=cfg)
        assert r0.on_time and r1.on_time
        # the train file's numbers come back to ~1e-16 (unit conversions), the grades to 1e-15 on the
        # steps a station splits: the optimum agrees far inside 1e-9
        assert r1.energy_kwh == pytest.approx(r0.energy_kwh, rel=1e-9)
        assert r1.arrival_s == pytest.approx(r0.arrival_s, rel=1e-9)
        assert np.allclose(r1.trajectory.table["speed_mps"], r0.trajectory.table["speed_mps"], rtol=0, atol=1e-9)


# ---------------------------------------------------------------------------------------------
# journey: the command end to end


KEYS = ("energy_kwh", "energy_wheel_kwh", "regen_kwh", "braking_kwh", "aux_kwh", "arrival_s", "on_time", "seconds",
        "lower_bound_kwh", "legs", "min_running_time_s", "train", "track")


def _resimulated_energy_kwh(traj, train) -> float:
    """The trajectory's controls run again through the compiled kernel (simulate_controls), from its
    first speed, on the course its rows describe (stand rows dropped: only auxiliaries while standing)."""
    from trainlib.journeys import Course, simulate_controls

    tab = traj.table
    moving = tab["position_m"].diff(-1).fillna(0.0).to_numpy() < 0           # rows whose step moves
    nodes = np.append(np.flatnonzero(moving), len(tab) - 1)
    t = tab.iloc[nodes]
    course = Course("resim", t["position_m"].to_numpy(), t["grade"].to_numpy()[:-1], t["limit_mps"].to_numpy()[:-1])
    ft = t["traction_force_n"].to_numpy()[:-1]
    brake = (t["regen_force_n"] + t["pneumatic_force_n"]).to_numpy()[:-1]
    run = simulate_controls(course, train, float(t["speed_mps"].iloc[0]), ft, brake, regen=traj.regen)
    assert run.feasible, run.violation
    np.testing.assert_allclose(run.table["speed_mps"], t["speed_mps"], rtol=0, atol=1e-6)
    stand = float(tab["time_s"].iloc[-1] - run.table["time_s"].iloc[-1])
    return run.energy_kwh + train.aux_power_w * stand / 3.6e6


def _fastest_s(journey, train, a_m, b_m) -> float:
    """The fastest run's time from a_m to b_m on the journey's St. Gallen-Wil course (stopping at its stops)."""
    from trainlib.journeys.physics import minimum_running_time

    course = course_from_route(read_ttobench_track(STGALLEN), extra_nodes_m=[p.position_m for p in journey.points])
    tab = minimum_running_time(course, train, stops_m=journey.stops_m).table
    x, t = tab["position_m"].to_numpy(), tab["time_s"].to_numpy()
    return float(t[np.flatnonzero(np.abs(x - b_m) < 1e-9)[0]] - t[np.flatnonzero(np.abs(x - a_m) < 1e-9)[-1]])


def relaxed_journey_01(path: Path) -> Path:
    """St. Gallen-Wil journey 01 without the earliest time at 20000 m (our relaxation: as published no
    TTOBench train meets it, see the next test), written as a TTOBench journey file."""
    doc = json.loads(JOURNEY_01.read_text())
    row = doc["timing points"]["values"][4]
    assert row[0] == 20000 and row[1] == 1200
    row[1] = None
    doc["metadata"]["id"] += "_without_earliest_at_20km"
    path.write_text(json.dumps(doc, indent=1))
    return path


@pytest.mark.parametrize("train_file", [FLIRT, KISS])
def test_journey_command_stgallen_wil_journey_01_as_published_is_infeasible(capsys, train_file):
    # at least 1200 s at 20 km and at most 1450 s at the end leave 250 s for the last 9.6 km; the
    # fastest run (full power, braking curves) needs more: the command says so in one line
    from trainlib.journeys.journey import read_ttobench_journey

    journey = read_ttobench_journey(JOURNEY_01)
    need = _fastest_s(journey, read_ttobench_train(train_file), 20000.0, 29556.1)
    assert need > 1450 - 1200
    one_line_error(capsys, ["journey", "--journey", str(JOURNEY_01), "--train", str(train_file)],
                   "cannot be met", "20000.0 m", "1200 s", "1450 s", f"{need:.1f} s")


def test_journey_command_stgallen_wil_journey_01_relaxed(tmp_path, capsys):
    csv, png = tmp_path / "advice.csv", tmp_path / "journey.png"
    relaxed = relaxed_journey_01(tmp_path / "journey_01_relaxed.json")
    argv = ["journey", "--journey", str(relaxed), "--train", str(FLIRT), "--json", "--csv", str(csv),
            "--plot", str(png)]
    assert cli(argv) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(KEYS) <= set(out)
    assert out["track"] == "CH_StGallen_Wil" and out["train"] == "CH_Stadler_FLIRT_TPF" and out["on_time"]
    # the energies: supply = traction / eta_t - eta_r regeneration + auxiliaries (the train's efficiencies)
    train = read_ttobench_train(FLIRT)
    assert out["energy_kwh"] == pytest.approx(out["energy_wheel_kwh"] / train.eta_traction
                                              - train.eta_regen * out["regen_kwh"] + out["aux_kwh"], rel=1e-9)
    # the default (interpolating) DP gives no lower bound: null in the JSON, and the note says why
    assert out["lower_bound_kwh"] is None and "no bound" in out["lower_bound_note"]
    # the legs: 0 -> 15 km -> the end, each inside its window, their energies the trip's
    legs = out["legs"]
    assert [(leg["from_m"], leg["to_m"]) for leg in legs] == [(0.0, 15000.0), (15000.0, 29556.1)]
    for leg in legs:
        assert (leg["earliest_s"] is None or leg["arrival_s"] >= leg["earliest_s"] - 1e-6)
        assert (leg["latest_s"] is None or leg["arrival_s"] <= leg["latest_s"] + 1e-6)
    assert 800 - 1e-6 <= legs[1]["departure_s"] <= 840 + 1e-6                # the departure window at 15 km
    assert sum(leg["energy_kwh"] for leg in legs) == pytest.approx(out["energy_kwh"], rel=1e-9)
    assert out["min_running_time_s"] < out["arrival_s"] <= 1450 + 1e-6
    # the advice table covers the trip and adds up to it; the figure is an image
    adv = pd.read_csv(csv)
    assert adv["energy_kwh"].sum() == pytest.approx(out["energy_kwh"], rel=1e-9)
    assert adv["start_km"].iloc[0] == 0.0 and adv["end_km"].iloc[-1] == pytest.approx(29.5561)
    assert adv["time_end_s"].iloc[-1] == pytest.approx(out["arrival_s"], rel=1e-12)
    assert (adv["regime"] == "stand").sum() == 1
    import matplotlib.image as mpimg

    img = mpimg.imread(png)
    assert img.shape[0] > 300 and img.shape[1] > 500 and float(img[..., :3].std()) > 0.05
    # energy_kwh is the optimum's trajectory's, re-simulated through the compiled kernel
    from trainlib.journeys.journey import read_ttobench_journey
    from trainlib.journeys.optimum import solve_journey

    journey = read_ttobench_journey(relaxed)
    course = course_from_route(read_ttobench_track(STGALLEN), extra_nodes_m=[p.position_m for p in journey.points])
    res = solve_journey(course, train, journey)
    assert res.energy_kwh == pytest.approx(out["energy_kwh"], rel=1e-12)
    assert _resimulated_energy_kwh(res.trajectory, train) == pytest.approx(out["energy_kwh"], rel=1e-9)
    # every timing point of the relaxed journey holds on the trajectory (its passing points too)
    tab = res.trajectory.table
    x, t, v = (tab[c].to_numpy() for c in ("position_m", "time_s", "speed_mps"))
    for p in journey.points:
        rows = np.flatnonzero(np.abs(x - p.position_m) < 1e-9)
        assert rows.size, p
        assert p.earliest_s is None or t[rows[-1]] >= p.earliest_s - 1e-6
        assert p.latest_s is None or t[rows[0]] <= p.latest_s + 1e-6
        assert p.min_speed_mps is None or v[rows].min() >= p.min_speed_mps - 1e-9
    assert t[np.flatnonzero(x == 20000.0)[0]] <= 1250 + 1e-6 and v[np.flatnonzero(x == 12500.0)[0]] >= 10 / 3.6
    # outputs are never overwritten unless asked; --force replaces them
    before = csv.read_bytes(), png.read_bytes()
    one_line_error(capsys, argv, csv, "--force")
    assert (csv.read_bytes(), png.read_bytes()) == before
    csv.write_text("old")
    assert cli(argv[:-4] + ["--csv", str(csv), "--force"]) == 0
    assert pd.read_csv(csv)["energy_kwh"].sum() == pytest.approx(out["energy_kwh"], rel=1e-9)


def test_journey_command_default_route_table_and_no_regen(capsys):
    # the freight train between the first two stations of the default route, in human form
    assert cli(["journey", "--to-stop", "1", "--t-max", "1500"]) == 0
    text = capsys.readouterr().out
    assert "driver advice" in text and "legs" in text and "on time" in text
    # a train with regeneration: --no-regen brakes pneumatically only and draws no less
    base = ["journey", "--track", str(STGALLEN), "--train", str(FLIRT), "--t-max", "1500", "--json"]
    assert cli(base) == 0
    on = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert cli(base + ["--no-regen"]) == 0
    off = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert on["regen_kwh"] > 0 and off["regen_kwh"] == 0 and off["regen"] is False
    assert off["energy_kwh"] >= on["energy_kwh"] - 1e-9
    assert off["energy_kwh"] == pytest.approx(off["energy_wheel_kwh"] / 0.9 + off["aux_kwh"], rel=1e-9)


@pytest.mark.parametrize("args, parts", [
    (["--to-stop", "12", "--t-max", "15000"], ["--to-stop 12", "stops 0..9"]),
    (["--from-stop", "3", "--to-stop", "2", "--t-max", "15000"], ["--to-stop 2", "--from-stop 3"]),
    (["--to-stop", "1", "--t-max", "100"], ["--t-max 100", "minimum running time"]),
    (["--journey", str(JOURNEY_01), "--track", str(REPO / "data/ttobench/tracks/CH_Fribourg_Bern.json")],
     ["associated track", "CH_StGallen_Wil", "CH_Fribourg_Bern"]),
    (["--journey", str(JOURNEY_01), "--t-max", "3"], ["--t-max", "--journey"]),
    (["--to-stop", "1", "--t-max", "2000", "--start-speed-mps", "-1"], ["--start-speed-mps"]),
    (["--to-stop", "1", "--t-max", "2000", "--start-speed-mps", "30"], ["--start-speed-mps 30", "limit"]),
    (["--to-stop", "1", "--t-max", "2000", "--end-speed-mps", "nan"], ["--end-speed-mps"]),
    (["--to-stop", "1", "--t-max", "2000", "--dwell-s", "5"], ["--dwell-s", "--stop-at-stations"]),
    (["--to-stop", "1"], ["--t-max", "--journey"]),
    (["--to-stop", "1", "--t-max", "2000", "--train", "nosuch.json"], ["nosuch.json"]),
])
def test_journey_command_bad_input_is_one_line(capsys, args, parts):
    one_line_error(capsys, ["journey", *args], *parts)


def test_journey_command_refuses_an_existing_output_before_solving(tmp_path, capsys):
    csv = tmp_path / "a.csv"
    csv.write_text("keep")
    one_line_error(capsys, ["journey", "--to-stop", "1", "--t-max", "1500", "--csv", str(csv)], csv, "--force")
    assert csv.read_text() == "keep"
