"""The exact optimum against brute-force enumeration of every schedule, plus its invariants."""
from __future__ import annotations

import json

import numpy as np
import pytest

from trainlib.optimal import (Problem, SolverConfig, _pareto_keep, brute_force, schedule_outcomes, monotone_speed_mps, solve,
                              tradeoff_curve)
from trainlib.physics import TrainParams, exit_speed, simulate_trip
from trainlib.route import RawRoute, SpeedZone, build_route

EXACT = SolverConfig(bucket_speed_mps=0.0, bucket_time_s=0.0, prune_slack_rel=1e-3)
"""No label merging: only dominance and (loose) bound pruning."""


@pytest.fixture(scope="module")
def hill():
    """12 km with a 2 % hill (stalls at low power) and a 50 km/h zone."""
    x = np.arange(0, 12001, 100.0)
    h = 100 + 25 * np.sin(2 * np.pi * x / 8000) + 5 * np.sin(2 * np.pi * x / 3000)
    return build_route(RawRoute("hill", "test", x, h, zones=(SpeedZone(5000, 7000, 50.0),)), sigma_m=300)


def _targets(route, b, params, n=5, v0=None):
    fast = simulate_trip(route, params.power_levels_w[-1], params, v0).arrival_s
    slow = simulate_trip(route, params.power_levels_w[len(params.power_levels_w) // 3 + 1], params, v0).arrival_s
    return np.linspace(fast + 3.0, 1.1 * slow, n)


def test_matches_brute_force_9_levels(hill):
    params = TrainParams()
    b = np.linspace(0, hill.length_m, 6)                     # 5 segments x 9 levels = 59049 schedules
    problem = Problem(hill, b, params, config=EXACT)
    table = schedule_outcomes(hill, b, params)                 # every schedule simulated once
    for t_max in _targets(hill, b, params):
        levels, e_bf, t_bf = brute_force(hill, b, params, t_max, outcomes=table)
        res = solve(hill, b, params, t_max, problem=problem, progress=False, allow_stall=True)  # as brute_force
        assert res.arrival_s <= t_max
        assert res.energy_kwh == pytest.approx(e_bf, rel=1e-9, abs=1e-9)
        # the default (merging) settings find the same optimum on these instances
        dflt = solve(hill, b, params, t_max, progress=False, allow_stall=True)
        assert dflt.energy_kwh == pytest.approx(e_bf, rel=1e-6)
        assert dflt.arrival_s <= t_max
        # the reported numbers are a full re-simulation of the returned schedule
        trip = simulate_trip(hill, res.levels_kw * 1000.0, params, boundaries_m=b)
        assert trip.energy_kwh == pytest.approx(res.energy_kwh, rel=1e-12)
        assert trip.arrival_s == pytest.approx(res.arrival_s, rel=1e-12)
        # Lagrangian lower bound below the optimum
        assert res.lower_bound_kwh <= e_bf + 1e-6 * e_bf


def test_matches_brute_force_moving_start_and_window():
    x = np.arange(0, 15001, 100.0)
    h = 50 + 12 * np.sin(2 * np.pi * x / 6000 + 0.5)
    r = build_route(RawRoute("wave", "test", x, h, zones=(SpeedZone(0, 3000, 60.0),)), sigma_m=500)
    params = TrainParams(power_levels_kw=(0.0, 400.0, 800.0, 1200.0, 1600.0))
    b = np.array([0, 1500, 4000, 6000, 8500, 11000, 13000, 15000.0])     # 7 segments x 5 levels
    v0 = 12.0
    problem = Problem(r, b, params, v0_mps=v0, config=EXACT)
    table = schedule_outcomes(r, b, params, v0_mps=v0)
    for t_max in _targets(r, b, params, 4, v0):
        _, e_bf, _ = brute_force(r, b, params, t_max, v0_mps=v0, outcomes=table)
        res = solve(r, b, params, t_max, v0_mps=v0, problem=problem, progress=False, allow_stall=True)
        assert res.energy_kwh == pytest.approx(e_bf, rel=1e-9)
        # the goal window [0.9 t_max, t_max] of the thesis
        _, e_w, t_w = brute_force(r, b, params, t_max, v0_mps=v0, t_min_s=0.97 * t_max, outcomes=table)
        rw = solve(r, b, params, t_max, v0_mps=v0, t_min_s=0.97 * t_max, config=EXACT, progress=False,
                   allow_stall=True)
        assert 0.97 * t_max <= rw.arrival_s <= t_max
        assert rw.energy_kwh == pytest.approx(e_w, rel=1e-9)


def test_tradeoff_curve_exact_on_small_instance(hill):
    params = TrainParams()
    b = np.linspace(0, hill.length_m, 5)
    curve = tradeoff_curve(hill, b, params, t_max_s=2500.0, n_points=6, config=EXACT, search=True,
                           progress=False, allow_stall=True)            # brute_force counts stalls too
    e = np.array(curve["energy_kwh"])
    assert np.all(np.diff(e) <= 1e-9 * e[1:])               # later targets never cost more
    assert curve["target_s"][-1] == pytest.approx(1.2 * 2500.0)
    table = schedule_outcomes(hill, b, params)
    for T, E, A in zip(curve["target_s"], e, curve["arrival_s"]):
        _, e_bf, _ = brute_force(hill, b, params, T, outcomes=table)
        assert E == pytest.approx(e_bf, rel=1e-9) and A <= T


def test_pareto_kernel_vs_quadratic():
    rng = np.random.default_rng(5)
    n = 400
    v = np.round(rng.random(n) * 20, 1)                      # ties on purpose
    t = np.round(rng.random(n) * 10, 1)
    e = np.round(rng.random(n) * 10, 1)
    keep = _pareto_keep(v, t, e, 5.0, 0.0)
    above = v >= 5.0
    assert keep[~above].all()                                # slow labels are never dropped
    for j in np.flatnonzero(above):
        weak = above & (v >= v[j]) & (t <= t[j]) & (e <= e[j])
        weak[j] = False
        strict = weak & ((v > v[j]) | (t < t[j]) | (e < e[j]))
        if keep[j]:
            assert not strict.any()                          # kept: nobody strictly better
        else:
            assert (weak & keep).any()                       # dropped: a kept label at least as good
    for key in {(a, b, c) for a, b, c, k in zip(v, t, e, above) if k}:
        same = (v == key[0]) & (t == key[1]) & (e == key[2])
        assert keep[same].sum() <= 1


def test_monotone_speed_threshold():
    params = TrainParams()
    vm = monotone_speed_mps(params, 50.0)
    v0 = np.linspace(vm, 27.0, 200)
    for p in params.power_levels_w:
        for dh in (-1.0, 0.0, 1.0):
            v1 = exit_speed(v0, p, 50.0, dh, 30.0, params.mass_kg, params.mu, params.cd, params.area_m2)
            assert np.all(np.diff(v1) >= -1e-12)
    # below the threshold the step map can run backwards at full power (why dominance stops there)
    v_low = np.linspace(0.1, 2.0, 50)
    v1 = exit_speed(v_low, 1.6e6, 50.0, 0.0, 30.0, params.mass_kg, params.mu, params.cd, params.area_m2)
    assert np.any(np.diff(v1) < 0)


def test_infeasible_and_bad_input(hill):
    b = np.linspace(0, hill.length_m, 4)
    with pytest.raises(ValueError, match="full power"):
        solve(hill, b, TrainParams(), t_max_s=100.0, progress=False)
    with pytest.raises(ValueError, match="t_max_s"):
        solve(hill, b, TrainParams(), t_max_s=-1.0, progress=False)
    with pytest.raises(ValueError, match="boundar"):
        solve(hill, np.array([0.0, 5000.0, 4000.0, hill.length_m]), TrainParams(), 3000.0, progress=False)


def test_cli_optimum_json(capsys, monkeypatch):
    from trainlib import optimal, segmentation
    from trainlib.cli import main

    x = np.arange(0, 20001, 100.0)
    r = build_route(RawRoute("cli", "test", x, 80 + 10 * np.sin(x / 2500.0),
                             zones=(SpeedZone(8000, 9000, 50.0),)), sigma_m=500)
    monkeypatch.setattr(segmentation, "route_or_synthetic", lambda: r)
    assert main(["optimum", "--segmentation", "fixed", "--t-max", "2000", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(out) >= {"energy_kwh", "arrival_s", "levels_kw", "boundaries_m", "seconds"}
    assert len(out["levels_kw"]) == len(out["boundaries_m"]) - 1 == 4
    assert out["arrival_s"] <= 2000.0
    trip = simulate_trip(r, np.array(out["levels_kw"]) * 1000.0, TrainParams(), boundaries_m=out["boundaries_m"])
    assert trip.energy_kwh == pytest.approx(out["energy_kwh"], rel=1e-12)
    assert optimal.solve is not None


def test_refinement_and_bounds_on_medium_instance():
    """40 km, 12 segments x 9 levels: finer grids and buckets change the energy by < 0.1 %."""
    from trainlib.segmentation import segment, synthetic_route

    r = synthetic_route(length_m=40_000.0, seed=2)
    params = TrainParams()
    b = segment(r, "equal", count=12).boundaries_m
    t_max = 1.05 * simulate_trip(r, 1.0e6, params).arrival_s
    coarse = solve(r, b, params, t_max, config=SolverConfig(n_speed=241), progress=False)
    fine = solve(r, b, params, t_max, config=SolverConfig(n_speed=961, bucket_speed_mps=0.02,
                                                          bucket_time_s=0.25), progress=False)
    assert coarse.arrival_s <= t_max and fine.arrival_s <= t_max
    assert abs(coarse.energy_kwh - fine.energy_kwh) / fine.energy_kwh < 1e-3
    # the Lagrangian bound sits below (up to its interpolation error) and close to the optimum
    assert fine.lower_bound_kwh <= fine.energy_kwh * (1 + 1e-5)
    assert fine.energy_kwh - fine.lower_bound_kwh < 0.01 * fine.energy_kwh
    # the optimum beats every constant power that arrives in time
    for p in params.power_levels_w:
        trip = simulate_trip(r, p, params)
        if trip.arrival_s <= t_max:
            assert fine.energy_kwh <= trip.energy_kwh


def test_energy_time_plot_draws_the_curve_and_the_points_given(hill):
    import matplotlib.pyplot as plt

    from trainlib.baselines import constant_levels
    from trainlib.plots.optimal import plot_energy_time, plot_optimal_trip

    params = TrainParams()
    b = np.linspace(0, hill.length_m, 5)
    curve = tradeoff_curve(hill, b, params, t_max_s=2500.0, n_points=4, progress=False)
    levels = constant_levels(hill, params, 2500.0)
    res = solve(hill, b, params, 2500.0, progress=False)
    model = {"arrival_s": 2400.0, "energy_kwh": 1.1 * res.energy_kwh}
    fig = plot_energy_time(curve, levels, None, 2500.0, {"arrival_s": res.arrival_s, "energy_kwh": res.energy_kwh},
                           points={"model": model})
    ax = fig.axes[0]
    line = next(ln for ln in ax.lines if ln.get_label() == "least energy, arrival <= target")
    np.testing.assert_allclose(line.get_xydata(), np.column_stack([curve["target_s"], curve["energy_kwh"]]))
    lo, hi = ax.get_xlim()
    shown = [s for s in levels if lo <= s["arrival_s"] <= hi]
    assert sorted(t.get_text() for t in ax.texts) == sorted(f"{s['power_kw']:.0f} kW" for s in shown)
    by_label = {c.get_label(): c for c in ax.collections}
    assert tuple(by_label["optimum at t_max"].get_offsets()[0]) == pytest.approx((res.arrival_s, res.energy_kwh))
    assert tuple(by_label["model"].get_offsets()[0]) == pytest.approx((model["arrival_s"], model["energy_kwh"]))
    assert [ln.get_xdata()[0] for ln in ax.lines if ln.get_label() == "t_max"] == [2500.0]
    plt.close(fig)
    fig = plot_optimal_trip(res, hill)
    power = fig.axes[1]
    marks = [ln.get_xdata()[0] for ln in power.lines if ln.get_linestyle() == "-" and ln.get_color() == "0.8"]
    np.testing.assert_allclose(sorted(marks), b[1:-1] / 1000)             # one line per inner boundary
    speed = next(ln for ln in fig.axes[3].lines if ln.get_label() == "speed")
    np.testing.assert_allclose(speed.get_ydata(), res.trip.v_mps * 3.6)
    assert f"{res.energy_kwh:.1f} kWh" in fig._suptitle.get_text()
    plt.close(fig)


def test_energy_ratio_figure_has_one_bar_per_track_and_strategy():
    import matplotlib.pyplot as plt

    from trainlib.plots.optimal import plot_energy_ratios

    results = {"A": {"optimum": {"energy_kwh": 100.0}, "constant": {"energy_kwh": 120.0}, "agent": None},
               "B": {"optimum": {"energy_kwh": 50.0}, "constant": {"energy_kwh": 55.0}, "agent": {"energy_kwh": 60.0}}}
    fig = plot_energy_ratios(results, ["constant", "agent", "optimum"])
    ax = fig.axes[0]
    heights = [b.get_height() for b in ax.patches]
    assert heights[:3] == pytest.approx([1.2, np.nan, 1.0], nan_ok=True)          # track A; no agent there
    assert heights[3:] == pytest.approx([1.1, 1.2, 1.0])
    assert [t.get_text() for t in ax.get_xticklabels()] == ["constant", "agent", "optimum"]
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["A", "B"]
    plt.close(fig)


def test_schedule_outcomes_are_each_schedules_own_trip(hill):
    """The brute-force table: schedule k's energy and arrival equal a plain simulation of its levels;
    brute_force from the table is brute_force enumerating again."""
    params = TrainParams(power_levels_kw=(0.0, 800.0, 1600.0))
    b = np.linspace(0, hill.length_m, 5)                     # 4 segments x 3 levels = 81 schedules
    e_j, t_s = schedule_outcomes(hill, b, params)
    assert e_j.shape == t_s.shape == (81,)
    for k in (0, 7, 40, 80):
        levels = [(k // 3 ** (3 - j)) % 3 for j in range(4)]
        trip = simulate_trip(hill, np.asarray(params.power_levels_w)[levels], params, boundaries_m=b)
        assert e_j[k] / 3.6e6 == pytest.approx(trip.energy_kwh, rel=1e-12)
        assert t_s[k] == pytest.approx(trip.arrival_s, rel=1e-12)
    t_max = float(np.median(t_s))
    a, b_ = brute_force(hill, b, params, t_max), brute_force(hill, b, params, t_max, outcomes=(e_j, t_s))
    assert a[1:] == b_[1:] and np.array_equal(a[0], b_[0])
    assert brute_force(hill, b, params, float(t_s.min()) - 1.0, outcomes=(e_j, t_s))[0] is None
