"""The journey optimum (trainlib.journeys.optimum) against brute force, analytic bounds and its own re-simulation."""
from __future__ import annotations

import csv
import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from trainlib.journeys import (Course, Journey, TimingPoint, TrainModel, journey_between_stops, minimum_running_time,
                               trajectory_from_speeds)
from trainlib.journeys.optimum import JourneyConfig, solve_journey

ROOT = Path(__file__).resolve().parents[1]


def tiny_train(**kw):
    base = dict(name="tiny", mass_kg=1.0e5, rho=0.05, max_traction_power_w=4.0e5, max_traction_force_n=6.0e4,
                max_regen_power_w=3.0e5, max_regen_force_n=4.0e4, max_pneumatic_force_n=6.0e4, max_accel_mps2=math.inf,
                max_decel_mps2=0.8, max_speed_mps=20.0, r0_n=800.0, r1_n_per_mps=20.0, r2_n_per_mps2=3.0,
                eta_traction=0.85, eta_regen=0.7)
    base.update(kw)
    return TrainModel(**base)


def tiny_course(n=4, ds=100.0, grades=None, limit=12.0, stops=()):
    x = np.arange(n + 1) * ds
    g = np.zeros(n) if grades is None else np.asarray(grades, float)
    return Course("tiny", x, g, np.full(n, limit), (0.0, *stops, float(x[-1])))


def enumerate_all(course, train, dv, v0=0.0, v1=0.0, stop_nodes=(), regen=True):
    """Node times and supply energy of every speed sequence on the grid dv, 2 dv, ..., limit (v = 0 at the
    stop nodes) that JA's trajectory_from_speeds accepts: every control sequence of the step model."""
    grid = dv * np.arange(1, int(round(course.limit_mps.min() / dv)) + 1)
    free = [k for k in range(1, course.n_steps) if k not in stop_nodes]
    out = []
    for inner in itertools.product(grid, repeat=len(free)):
        v = np.zeros(course.n_steps + 1)
        v[0], v[-1] = v0, v1
        v[free] = inner
        try:
            tr = trajectory_from_speeds(course, train, v, regen=regen)
        except ValueError:
            continue
        out.append((tr.table["time_s"].to_numpy(), tr.energy_kwh))
    return [t for t, _ in out], np.array([e for _, e in out])


def lower_hull(t, e):
    """Vertices (t, e) of the lower-left convex hull of the points (T, E), by increasing t and decreasing e
    (Andrew's monotone chain, the part a non-negative price of time can reach)."""
    hull = []
    for p in sorted(set(zip(t.tolist(), e.tolist()))):
        while len(hull) >= 2 and ((hull[-1][0] - hull[-2][0]) * (p[1] - hull[-2][1])
                                  - (hull[-1][1] - hull[-2][1]) * (p[0] - hull[-2][0])) <= 0:
            hull.pop()
        hull.append(p)
    k = int(np.argmin([h[1] for h in hull]))
    return np.array(hull[:k + 1])


@pytest.mark.parametrize("grades,t_frac", [([0, 0.01, -0.02, 0.0], 0.3), ([0.02, 0, -0.01, 0.01], 0.6)])
def test_brute_force_agreement(grades, t_frac):
    """Exact mode = the best enumerated profile; the pure-grid Lagrangian DP = the best hull vertex meeting the
    deadline (or a splice of two vertices between it and the optimum), with a lower bound that is one
    (<= the brute-force optimum, = the brute-force dual)."""
    course, train = tiny_course(grades=grades), tiny_train()
    dv = 2.0
    times, e = enumerate_all(course, train, dv)
    t = np.array([tt[-1] for tt in times])
    t_max = t.min() + t_frac * (np.percentile(t, 90) - t.min())
    ok = t <= t_max + 1e-6
    best = e[ok].min()
    r = solve_journey(course, train, t_max_s=t_max, config=JourneyConfig(dv_mps=dv, ds_m=100.0, exact=True))
    assert r.energy_kwh == pytest.approx(best, rel=1e-12) and r.arrival_s <= t_max + 1e-6
    g = solve_journey(course, train, t_max_s=t_max, config=JourneyConfig(dv_mps=dv, ds_m=100.0, interpolate=False))
    hull = lower_hull(t, e)
    hull_best = hull[hull[:, 0] <= t_max + 1e-6, 1].min()
    # the best hull vertex meeting the deadline, or better by splicing it with a late vertex (a grid profile)
    assert best * (1 - 1e-12) <= g.energy_kwh <= hull_best * (1 + 1e-12) and g.arrival_s <= t_max + 1e-6
    if "spliced_at_node" not in g.meta:
        assert g.energy_kwh == pytest.approx(hull_best, rel=1e-12)
    dual = np.interp(t_max, hull[:, 0], hull[:, 1])      # max over lam >= 0 of min E + lam (T - t_max)
    assert g.lower_bound_kwh <= dual * (1 + 1e-12) and g.lower_bound_kwh == pytest.approx(dual, rel=1e-4)
    assert math.isnan(solve_journey(course, train, t_max_s=t_max).lower_bound_kwh)   # interpolated V: no bound


def test_windows_and_a_stop_against_brute_force():
    """A journey with a stop (node 3) and a passing point with a window (node 5): exact mode = the best
    enumerated profile meeting both windows; the default (Lagrangian) mode meets them on its re-simulation."""
    course, train = tiny_course(n=6, grades=[0, 0.01, -0.01, 0, 0.01, 0], stops=(300.0,)), tiny_train()
    dv = 2.0
    times, e = enumerate_all(course, train, dv, stop_nodes=(3,))
    t5, t_end = np.array([tt[5] for tt in times]), np.array([tt[-1] for tt in times])
    w_pass = (np.percentile(t5, 20), np.percentile(t5, 45))
    late = np.percentile(t_end, 40)
    ok = (t5 >= w_pass[0] - 1e-6) & (t5 <= w_pass[1] + 1e-6) & (t_end <= late + 1e-6)
    assert 0 < ok.sum() < ok.size
    j = Journey("gen", (TimingPoint(0.0, 0.0, 0.0, 0.0, 0.0), TimingPoint(300.0, None, None, 0.0, 0.0),
                        TimingPoint(500.0, *w_pass, None, None), TimingPoint(600.0, None, late, 0.0, 0.0)))
    r = solve_journey(course, train, j, config=JourneyConfig(dv_mps=dv, ds_m=100.0, exact=True))
    assert r.energy_kwh == pytest.approx(e[ok].min(), rel=1e-12) and r.on_time
    d = solve_journey(course, train, j, config=JourneyConfig(dv_mps=0.5, ds_m=50.0))
    tab = d.trajectory.table
    t500 = float(tab.loc[np.isclose(tab["position_m"], 500.0), "time_s"].iloc[0])
    assert d.on_time and w_pass[0] - 1e-6 <= t500 <= w_pass[1] + 1e-6 and d.arrival_s <= late + 1e-6
    assert tab.loc[np.isclose(tab["position_m"], 300.0), "speed_mps"].eq(0.0).all()
    assert [(leg["from_m"], leg["to_m"]) for leg in d.legs] == [(0.0, 300.0), (300.0, 600.0)]
    assert sum(leg["energy_kwh"] for leg in d.legs) == pytest.approx(d.energy_kwh, rel=1e-9)


def test_deadline_monotone_limits_and_stops():
    train = tiny_train()
    course = Course("stops", np.arange(13) * 100.0, np.tile([0.01, -0.01, 0.0], 4),
                    np.where(np.arange(12) >= 6, 10.0, 15.0), (0.0, 600.0, 1200.0))
    t_min = minimum_running_time(course, train, 0.0, 0.0, (600.0,)).arrival_s
    energies = []
    cfg = JourneyConfig(dv_mps=0.25, ds_m=100.0)
    for scale in (1.1, 1.3, 1.6):
        j = journey_between_stops(course.stops_m, 0, 2, scale * t_min, stop_at_intermediate=True)
        r = solve_journey(course, train, j, config=cfg)
        tab = r.trajectory.table
        assert r.arrival_s <= scale * t_min + 1e-6 and r.on_time
        assert np.all(tab["speed_mps"] <= tab["limit_mps"] * (1 + 1e-9))
        assert np.all(tab.loc[np.isclose(tab["position_m"], 600.0), "speed_mps"] == 0.0)
        assert r.trajectory.balance_residual_rel < 1e-6
        energies.append(r.energy_kwh)
    assert energies[0] >= energies[1] >= energies[2] and energies[0] > energies[2]
    with pytest.raises(ValueError, match="below the minimum running time"):
        solve_journey(course, train, journey_between_stops(course.stops_m, 0, 2, 0.99 * t_min,
                                                           stop_at_intermediate=True), config=cfg)


def test_no_regen_never_regenerates():
    course = tiny_course(n=10, grades=[0, 0, -0.02, -0.02, 0, 0, 0.01, 0, 0, 0], limit=15.0)
    train, cfg = tiny_train(), JourneyConfig(dv_mps=0.25)
    r = solve_journey(course, train, t_max_s=150.0, regen=False, config=cfg)
    assert r.regen_kwh == 0.0 and (r.trajectory.table["regen_force_n"] == 0).all() and r.braking_kwh > 0
    r2 = solve_journey(course, train, t_max_s=150.0, config=cfg)
    assert r2.regen_kwh > 0 and r2.energy_kwh < r.energy_kwh


def test_flat_track_kinetic_energy_bound():
    """Level track, no resistance, no regen: the continuous optimum is 0.5 m_e v_c^2 / eta_t with the least
    cruise speed v_c that meets the time at the acceleration / deceleration limits; every result is a real
    run (so >=), and the discretisation costs little (<= 2 %)."""
    a, d, length, t_max = 0.5, 0.5, 1000.0, 130.0
    train = tiny_train(r0_n=0.0, r1_n_per_mps=0.0, r2_n_per_mps2=0.0, max_regen_power_w=0.0, max_regen_force_n=0.0,
                       max_traction_power_w=1e9, max_traction_force_n=1e7, max_pneumatic_force_n=1e7,
                       max_accel_mps2=a, max_decel_mps2=d, max_speed_mps=30.0)
    course = Course("flat", np.linspace(0, length, 21), np.zeros(20), np.full(20, 30.0), (0.0, length))
    # T = L / v + v / (2a) + v / (2d)  ->  v (1/(2a) + 1/(2d)) - T v + L = 0, the smaller root
    k = 1 / (2 * a) + 1 / (2 * d)
    v_c = (t_max - math.sqrt(t_max ** 2 - 4 * k * length)) / (2 * k)
    e_exact = 0.5 * train.effective_mass_kg * v_c ** 2 / train.eta_traction / 3.6e6
    r = solve_journey(course, train, t_max_s=t_max, config=JourneyConfig(dv_mps=0.1, grid_candidates=-1))
    assert e_exact * (1 - 1e-9) <= r.energy_kwh <= e_exact * 1.02 and r.arrival_s <= t_max + 1e-6
    assert r.braking_kwh == pytest.approx(r.energy_wheel_kwh, rel=1e-6)


def test_committed_table_rows_resolve():
    """A few rows of docs/ttobench-results.csv re-solved: the same energies (fails if the table is stale)."""
    path = ROOT / "docs" / "ttobench-results.csv"
    if not path.exists():
        pytest.skip("docs/ttobench-results.csv not written yet (bench/journeys.py --table)")
    table = list(csv.DictReader(open(path)))
    rows = [r for r in table if r["energy_kwh"] and r["track"].startswith("00_")][:40:13]
    rows += [r for r in table if r["track"] == "CH_StGallen_Wil" and r["case"] == "1.2 x t_min"][:1]   # one leg
    from trainlib.journeys import course_from_route, load_train
    from trainlib.readers import read_ttobench_track
    checked = 0
    for row in rows:
        raw = read_ttobench_track(ROOT / "data" / "ttobench" / "tracks" / f"{row['track']}.json")
        course = course_from_route(raw)
        stops = course.stops_m
        course = course.sub(stops[0], stops[-1])
        train = load_train(ROOT / "data" / "ttobench" / "trains" / f"{row['train']}.json")
        j = journey_between_stops(stops, 0, len(stops) - 1, float(row["t_max_s"]), stop_at_intermediate=True)
        r = solve_journey(course, train, j)
        assert r.energy_kwh == pytest.approx(float(row["energy_kwh"]), rel=1e-6)
        assert r.braking_kwh == pytest.approx(float(row["braking_kwh"]), rel=1e-6, abs=1e-9)
        assert r.regen_kwh == pytest.approx(float(row["regen_kwh"]), rel=1e-6, abs=1e-9)
        checked += 1
    assert checked == 5
    published = [r for r in table if r["case"] == "CH_StGallen_Wil_Journey_01"]
    assert len(published) == 4 and all("cannot be met" in r["note"] and not r["energy_kwh"] for r in published)


def test_time_split_across_legs_is_exact():
    """Two legs of different hilliness under one deadline.  With the pure grid DP (every pass an exact minimum
    of E + lam T, so each leg's trade-off hull is complete) the split equals the best split of brute force:
    every leg solved alone at every deadline it can use, every pairing.  It beats splitting the time in
    proportion to the legs' minimum running times (a leg-by-leg greedy); the default (interpolating) mode
    comes within 2 % of its own brute force (its trade-offs are far from convex on so small a case: 1.7 %
    here) and beats its proportional split too."""
    train = tiny_train()
    course = Course("two legs", np.arange(17) * 100.0, np.r_[np.zeros(8), np.tile([0.02, 0.02, -0.02, -0.02], 2)],
                    np.full(16, 15.0), (0.0, 800.0, 1600.0))
    legs = [course.sub(0.0, 800.0), course.sub(800.0, 1600.0)]
    t_min = [minimum_running_time(c, train).arrival_s for c in legs]
    t_total = 1.25 * sum(t_min)
    share = [t_total * t / sum(t_min) for t in t_min]
    for cfg, rel in ((JourneyConfig(dv_mps=0.5, interpolate=False), 1e-9), (JourneyConfig(dv_mps=0.25), 2e-2)):
        j = journey_between_stops(course.stops_m, 0, 2, t_total, stop_at_intermediate=True)
        r = solve_journey(course, train, j, config=cfg)
        assert r.on_time and r.meta["mode"] == "legs" and r.arrival_s <= t_total + 1e-6

        def alone(i, t):
            return solve_journey(legs[i], train, t_max_s=t, config=cfg)

        first = {}
        for t1 in np.linspace(t_min[0], t_total - t_min[1], 40)[1:]:
            s = alone(0, t1)
            first[round(s.arrival_s, 9)] = s.energy_kwh
        brute = min(e1 + alone(1, t_total - a1).energy_kwh for a1, e1 in first.items() if t_total - a1 > t_min[1])
        if rel > 1e-9:              # interpolating: nearly convex trade-offs, the split within rel of brute force
            assert r.energy_kwh <= brute * (1 + rel)
        else:                       # pure grid: exact
            assert r.energy_kwh == pytest.approx(brute, rel=1e-9)
        assert alone(0, share[0]).energy_kwh + alone(1, share[1]).energy_kwh > r.energy_kwh * (1 + 1e-3)
        assert sum(leg["energy_kwh"] for leg in r.legs) == pytest.approx(r.energy_kwh, rel=1e-9)
