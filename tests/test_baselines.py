"""Baselines: constant power, the cheapest constant power on time, the punctual driver rule."""
from __future__ import annotations

import json

import numpy as np
import pytest

from trainlib.baselines import best_constant_on_time, constant_levels, constant_power, punctual_heuristic
from trainlib.physics import TrainParams, simulate_steps, simulate_trip
from trainlib.route import RawRoute, SpeedZone, build_route


@pytest.fixture(scope="module")
def route():
    x = np.arange(0, 40_001, 100.0)
    h = 100 + 20 * np.sin(2 * np.pi * x / 15_000) + 6 * np.sin(2 * np.pi * x / 4000)
    zones = (SpeedZone(0, 2000, 60.0), SpeedZone(18_000, 21_000, 50.0), SpeedZone(38_000, 40_000, 60.0))
    return build_route(RawRoute("baseline", "test", x, h, zones=zones), sigma_m=500)


def test_constant_levels_match_single_trips(route):
    params = TrainParams()
    levels = constant_levels(route, params, t_max_s=3500.0)
    assert [s["power_kw"] for s in levels] == list(params.power_levels_kw)
    for s in levels[1:]:
        trip = simulate_trip(route, s["power_kw"] * 1000.0, params)
        assert s["arrival_s"] == pytest.approx(trip.arrival_s, rel=1e-12)
        assert s["energy_kwh"] == pytest.approx(trip.energy_kwh, rel=1e-12)
        assert s["on_time"] == (trip.arrival_s <= 3500.0)
        assert constant_power(route, s["power_kw"], params, 3500.0)["energy_kwh"] == pytest.approx(s["energy_kwh"])
    # energy balance at 0 kW: no engine energy
    assert levels[0]["energy_kwh"] == 0.0
    arrivals = [s["arrival_s"] for s in levels]
    assert all(a > b for a, b in zip(arrivals, arrivals[1:]))


def test_best_constant_threshold(route):
    params = TrainParams()
    t600 = simulate_trip(route, 6e5, params).arrival_s
    t800 = simulate_trip(route, 8e5, params).arrival_s
    t_max = 0.5 * (t600 + t800)
    best = best_constant_on_time(route, params, t_max, fine_kw=5.0)
    assert best["monotone"]
    assert best["lowest_level"]["power_kw"] == 800.0
    p = best["lowest_fine"]["power_kw"]
    assert 600.0 < p < 800.0 and p % 5.0 == 0.0
    assert simulate_trip(route, p * 1e3, params).arrival_s <= t_max
    assert simulate_trip(route, (p - 5.0) * 1e3, params).arrival_s > t_max
    c = best["crossing_kw"]
    assert p - 5.0 <= c <= p
    assert simulate_trip(route, c * 1e3, params).arrival_s <= t_max
    assert simulate_trip(route, (c - 0.02) * 1e3, params).arrival_s > t_max
    none = best_constant_on_time(route, params, 10.0, fine_kw=50.0)
    assert none["lowest_level"] is None and none["lowest_fine"] is None


def test_punctual_heuristic_follows_its_rule(route):
    params = TrainParams()
    b = np.linspace(0, route.length_m, 11)
    t_max = 1.02 * simulate_trip(route, 8e5, params).arrival_s
    h = punctual_heuristic(route, b, params, t_max)
    assert h["on_time"] and h["arrival_s"] <= t_max
    trip = simulate_trip(route, np.array(h["levels_kw"]) * 1e3, params, boundaries_m=b)
    assert trip.energy_kwh == pytest.approx(h["energy_kwh"], rel=1e-12)
    # replay the rule: at each boundary the chosen level is the lowest keeping the expected pace
    steps = route.steps(b)
    vmax = np.minimum(steps.vmax_mps, params.max_speed_mps)
    for i in range(10):
        sl = steps.segment(i)
        x0, t0, v0 = b[i], trip.t_s[sl.start], trip.v_mps[sl.start]
        v_exp = np.clip((route.length_m - x0) / (t_max - t0), 1.0, params.max_speed_mps)
        assert h["expected_speed_mps"][i] == pytest.approx(v_exp)
        limit = (b[i + 1] - x0) / v_exp
        times = [simulate_steps(v0, p, steps.ds_m[sl], steps.dh_m[sl], vmax[sl], params.mass_kg, params.mu,
                                params.cd, params.area_m2).t_s[0, -1] for p in params.power_levels_w]
        k = params.power_levels_kw.index(h["levels_kw"][i])
        assert times[k] <= limit or k == params.n_levels - 1
        assert all(tk > limit for tk in times[:k])


def test_cli_baselines_json(capsys, monkeypatch, route):
    from trainlib import segmentation
    from trainlib.cli import main

    monkeypatch.setattr(segmentation, "route_or_synthetic", lambda: route)
    assert main(["baselines", "--json", "--t-max", "3000", "--fine-kw", "20"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert len(out["constant_levels"]) == 9
    assert out["heuristic"]["arrival_s"] > 0 and len(out["heuristic"]["levels_kw"]) >= 1
