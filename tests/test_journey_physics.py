"""Journeys (issue 30), physics side: trains, courses, the step model with braking, journeys.

Truths: the thesis's own energy terms (trainlib.physics.energy_residual_j), the TTOBench files read
as plain JSON, analytic kinematics, scipy (brentq, solve_ivp), a plain loop, the energy balance."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from trainlib import physics
from trainlib.journeys import (Course, TrainModel, course_from_route, freight_train, load_train,
                               read_ttobench_train, train_to_ttobench)
from trainlib.readers import default_route, read_ttobench_track

DATA = Path(__file__).resolve().parents[1] / "data" / "ttobench"
TRAINS = sorted((DATA / "trains").glob("*.json"))
NUMERIC = [f for f in TrainModel.__dataclass_fields__ if f not in ("name", "source")]


# ---------------------------------------------------------------------------------------------
# trains


def test_the_four_ttobench_trains_read_in_si_units():
    assert len(TRAINS) == 4
    doc = json.loads((DATA / "trains" / "NL_Intercity_VIRM6.json").read_text())
    t = read_ttobench_train(DATA / "trains" / "NL_Intercity_VIRM6.json")
    assert t.mass_kg == doc["mass"]["value"] and t.rho == pytest.approx(0.06)
    assert t.effective_mass_kg == pytest.approx(391000.0 * 1.06)
    assert t.max_traction_force_n == pytest.approx(213.9e3) and t.max_regen_power_w == pytest.approx(3616e3)
    assert t.max_speed_mps == pytest.approx(140 / 3.6) and t.max_accel_mps2 == math.inf
    # Davis in km/h and kN at 100 km/h equals the SI form at 100/3.6 m/s
    r_kn = 5.854 + 0.0206 * 100 + 0.001 * 100 ** 2
    assert t.resistance_n(100 / 3.6) == pytest.approx(r_kn * 1000, rel=1e-12)
    # traction limit: the force limit at low speed, P/v above the corner speed
    assert t.traction_limit_n(1.0) == pytest.approx(213.9e3)
    assert t.traction_limit_n(30.0) == pytest.approx(2157e3 / 30.0)
    assert t.regen_limit_n(0.0) == pytest.approx(142.5e3) and t.without_regen().regen_limit_n(5.0) == 0.0
    for f in TRAINS:
        assert read_ttobench_train(f).eta_traction < 1


def test_thesis_resistance_is_davis_with_mu_m_g_and_half_rho_cd_a():
    p = physics.TrainParams()
    t = freight_train(p)
    assert (t.r0_n, t.r1_n_per_mps) == (pytest.approx(p.mu * p.mass_kg * 9.81), 0.0)
    assert t.max_traction_power_w == 1.6e6 and t.max_traction_force_n == math.inf
    assert t.max_regen_power_w == 0 and t.max_speed_mps == pytest.approx(100 / 3.6)
    ds = 50.0
    for v0, v1 in [(0.5, 1.0), (5.0, 6.0), (12.0, 11.0), (20.0, 20.0), (27.0, 25.0)]:
        # the thesis's own terms on a flat step without engine power: residual = dE_kin + W_fric + W_air
        res = physics.energy_residual_j(v0, v1, 0.0, ds, 0.0, p.mass_kg, p.mu, p.cd, p.area_m2)
        w_res = res - 0.5 * p.mass_kg * (v1 * v1 - v0 * v0)
        assert t.resistance_n(0.5 * (v0 + v1)) * ds == pytest.approx(float(w_res), rel=1e-12)


def _same(a: TrainModel, b: TrainModel):
    for f in NUMERIC:
        x, y = getattr(a, f), getattr(b, f)
        assert x == pytest.approx(y, rel=1e-12, abs=0.0) or x == y, f
    assert a.name == b.name


@pytest.mark.parametrize("train", ["freight", "aux"] + [f.stem for f in TRAINS])
def test_train_round_trips_through_a_ttobench_file(train, tmp_path):
    t = freight_train() if train == "freight" else \
        read_ttobench_train(TRAINS[0]).replace(aux_power_w=45e3) if train == "aux" else load_train(train)
    path = tmp_path / "t.json"
    path.write_text(json.dumps(train_to_ttobench(t)))
    back = read_ttobench_train(path)
    _same(back, t)
    if train == "freight":
        doc = json.loads(path.read_text())
        assert doc["max traction force"]["value"] == 1e6 and doc["max reg braking power"]["value"] == 0
        assert doc["rolling resistance r2"]["value"] == pytest.approx(6.125 / 12.96 / 1000)


@pytest.mark.parametrize("edit, field", [
    (lambda d: d.pop("mass"), "mass"),
    (lambda d: d["mass"].update(unit="t"), "mass"),
    (lambda d: d["mass"].update(value=-3.0), "mass"),
    (lambda d: d["max traction force"].update(value="lots"), "max traction force"),
    (lambda d: d["rolling resistance r1"].update(unit="kN/(m/s)"), "rolling resistance r1"),
    (lambda d: d["efficiency traction"].update(value=120), "efficiency traction"),
    (lambda d: d["max speed"].update(value=float("nan")), "max speed"),
])
def test_bad_train_file_is_one_line_naming_file_and_field(edit, field, tmp_path):
    doc = json.loads(TRAINS[-1].read_text())
    edit(doc)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError) as err:
        read_ttobench_train(path)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(f"{path}: field '{field}'"), msg


# ---------------------------------------------------------------------------------------------
# courses


def _pieces(doc, key):
    vals = np.array(doc[key]["values"], float)
    return vals[:, 0], vals[:, 1]


@pytest.mark.parametrize("track", ["CH_StGallen_Wil", "00_reference", "CH_Stadelhofen_Altstetten"])
def test_ttobench_course_has_the_files_limits_and_grades_at_their_positions(track):
    path = DATA / "tracks" / f"{track}.json"
    doc = json.loads(path.read_text())
    raw = read_ttobench_track(path)
    c = course_from_route(raw, ds_m=40.0)
    assert c.ds_m.max() <= 40.0 + 1e-9 and c.position_m[0] == 0 and c.position_m[-1] == doc["stops"]["values"][-1]
    for key, got, scale in (("speed limits", c.limit_mps, 3.6), ("gradients", c.grade, 1000.0)):
        if key not in doc:
            continue
        pos, val = _pieces(doc, key)
        assert np.isin(pos, c.position_m).all()                    # a node at every change point
        for i, p in enumerate(pos):
            end = pos[i + 1] if i + 1 < len(pos) else c.position_m[-1]
            inside = (c.position_m[:-1] >= p) & (c.position_m[1:] <= end)
            assert inside.any() and np.allclose(got[inside] * scale, val[i], rtol=1e-12)
    assert np.isin(doc["stops"]["values"], c.position_m).all()
    # potential energy m g sum(grade ds) = m g (h_end - h_start) of the track
    assert np.sum(c.grade * c.ds_m) == pytest.approx(raw.elevation_m[-1] - raw.elevation_m[0], abs=1e-9)


def test_default_route_course_is_the_thesis_models_grid():
    route = default_route()
    c = course_from_route(route, extra_nodes_m=[1234.5])
    assert np.isin(route.stops_m[1:-1], c.position_m).all() and 1234.5 in c.position_m
    assert np.sum(c.grade * c.ds_m) == pytest.approx(route.elevation_m[-1] - route.elevation_m[0], abs=1e-9)
    # every course step that is a grid step has the grid's slope and limit, bit for bit in the limit
    k = np.flatnonzero(np.isin(c.position_m[:-1], route.x_m) & np.isin(c.position_m[1:], route.x_m))
    g = np.searchsorted(route.x_m, c.position_m[k])
    assert k.size > 3500
    assert np.array_equal(c.limit_mps[k], route.step_speed_limit_mps[g])
    assert np.allclose(c.grade[k], route.slope[g], rtol=1e-9, atol=1e-15)
    assert c.ds_m.min() >= 1.0


def test_course_sub_keeps_the_track_between_two_positions():
    c = course_from_route(read_ttobench_track(DATA / "tracks" / "CH_StGallen_Wil.json"))
    s = c.sub(1000.0, 15000.0)
    assert (s.position_m[0], s.position_m[-1]) == (1000.0, 15000.0)
    mid = 0.5 * (s.position_m[:-1] + s.position_m[1:])
    assert np.array_equal(s.grade, c.grade[c.step_at(mid)]) and np.array_equal(s.limit_mps, c.limit_mps[c.step_at(mid)])
    r = c.sub(1000.0, 15000.0, rebase=True)
    assert r.position_m[0] == 0 and r.length_m == pytest.approx(14000.0)
    assert r.height_m[-1] - r.height_m[0] == pytest.approx(np.sum(s.grade * s.ds_m))


# ---------------------------------------------------------------------------------------------
# the step model

from scipy.optimize import brentq  # noqa: E402

from trainlib.journeys import (minimum_running_time, simulate_controls, simulate_controls_reference,  # noqa: E402
                               simulate_speeds, step_exit_speed, trajectory_from_speeds)

G = 9.81


def _train(**kw) -> TrainModel:
    base = dict(name="test", mass_kg=300e3, rho=0.05, max_traction_power_w=1e12, max_traction_force_n=math.inf,
                max_regen_power_w=0.0, max_regen_force_n=0.0, max_pneumatic_force_n=1e6, max_accel_mps2=math.inf,
                max_decel_mps2=math.inf, max_speed_mps=100.0, r0_n=0.0, r1_n_per_mps=0.0, r2_n_per_mps2=0.0,
                eta_traction=1.0, eta_regen=1.0)
    return TrainModel(**{**base, **kw})


def _course(ds, grade=0.0, limit=100.0, stops=()):
    x = np.concatenate([[0.0], np.cumsum(ds)])
    n = len(ds)
    return Course("test", x, np.broadcast_to(grade, (n,)).astype(float), np.broadcast_to(limit, (n,)).astype(float),
                  stops)


def _random_course(rng, n=120):
    ds = rng.uniform(10.0, 60.0, n)
    return _course(ds, grade=rng.uniform(-0.015, 0.015, n), limit=38.0)


def test_constant_force_on_a_flat_track_without_resistance_is_kinematics():
    rng = np.random.default_rng(1)
    train = _train()
    c = _course(rng.uniform(5.0, 80.0, 60))
    force, v0 = 90e3, 2.0
    a = force / train.effective_mass_kg
    for run in (simulate_controls, simulate_controls_reference):
        tr = run(c, train, v0, np.full(c.n_steps, force), np.zeros(c.n_steps))
        s = c.position_m
        v = np.sqrt(v0 ** 2 + 2 * force * s / train.effective_mass_kg)
        assert np.allclose(tr.table.speed_mps, v, rtol=1e-12)
        assert np.allclose(tr.table.time_s, (v - v0) / a, rtol=1e-10)
        assert tr.feasible and tr.energy_wheel_kwh == pytest.approx(force * s[-1] / 3.6e6, rel=1e-12)


def test_braking_distance_at_constant_deceleration_is_v2_over_2a():
    decel, v = 0.7, 25.0
    train = _train(max_pneumatic_force_n=0.7 * 300e3 * 1.05, max_decel_mps2=0.7)
    dist = v * v / (2 * decel)
    c = _course(np.full(40, dist / 40))
    tr = simulate_controls(c, train, v, np.zeros(40), np.full(40, train.max_pneumatic_force_n))
    assert tr.table.speed_mps.iloc[-1] == pytest.approx(0.0, abs=1e-5) and tr.arrival_s == pytest.approx(v / decel)
    assert tr.braking_kwh == pytest.approx(0.5 * train.effective_mass_kg * v * v / 3.6e6, rel=1e-9)
    # the envelope's braking curve before a stop: v(x) = sqrt(2 a (L - x)) where the curve is below the cap
    c2 = _course(np.full(200, 10.0), limit=20.0)
    env = minimum_running_time(c2, train.replace(max_traction_force_n=50e3), 0.0, 0.0).table
    curve = np.sqrt(2 * decel * (c2.length_m - env.position_m))
    on = curve < 19.0
    assert on.sum() > 20 and np.allclose(env.speed_mps[on], curve[on], rtol=1e-9, atol=1e-9)
    assert env.speed_mps.max() == pytest.approx(20.0)


def test_full_power_on_a_flat_track_converges_to_the_davis_balance_speed():
    train = load_train("NL_Intercity_VIRM6").replace(max_speed_mps=60.0)
    v_star = brentq(lambda v: train.max_traction_power_w / v - float(train.resistance_n(v)), 1.0, 100.0, xtol=1e-13)
    c = _course(np.full(4000, 50.0), limit=60.0)
    tr = minimum_running_time(c, train, 1.0, 59.0)
    assert 40.0 < v_star < 59.0
    assert tr.table.speed_mps.iloc[-1] == pytest.approx(v_star, rel=1e-7)
    assert tr.table.traction_force_n.iloc[-2] == pytest.approx(train.max_traction_power_w / v_star, rel=1e-6)


def _random_controls(rng, c, train, n_trips):
    """Blocks of traction, coasting and braking, each force within its limit at any speed below the limit."""
    ft_max = min(train.max_traction_force_n, train.max_traction_power_w / 38.0)
    b_max = min(train.max_decel_mps2 * train.effective_mass_kg * 0.9, train.max_pneumatic_force_n)
    ft, b = np.zeros((n_trips, c.n_steps)), np.zeros((n_trips, c.n_steps))
    for i in range(n_trips):
        k = 0
        while k < c.n_steps:
            m = rng.integers(3, 25)
            kind = rng.choice(3, p=[0.5, 0.25, 0.25])
            if kind == 0:
                ft[i, k:k + m] = rng.uniform(0.2, 1.0) * ft_max
            elif kind == 2:
                b[i, k:k + m] = rng.uniform(0.05, 1.0) * b_max
            k += m
    return ft, b


def test_kernel_equals_the_plain_reference_on_random_controls():
    rng = np.random.default_rng(7)
    train = load_train("NL_Intercity_VIRM6")
    c = _random_course(rng)
    ft, b = _random_controls(rng, c, train, 40)
    fast = simulate_controls(c, train, rng.uniform(0.0, 15.0, 40), ft, b)
    slow = simulate_controls_reference(c, train, [t.table.speed_mps.iloc[0] for t in fast], ft, b)
    n_stop = 0
    for f, s in zip(fast, slow):
        assert f.violation == s.violation
        num = f.table.select_dtypes("number")
        assert np.allclose(num, s.table[num.columns], rtol=1e-9, atol=1e-9, equal_nan=True)
        n_stop += int(np.isnan(f.table.speed_mps).any())
    assert 0 < n_stop < 40 and sum(t.feasible for t in fast) >= 5
    v0 = np.array([t.table.speed_mps.iloc[0] for t in fast])
    first = step_exit_speed(v0, ft[:, 0] - b[:, 0], c.ds_m[0], c.grade[0], train)      # the vectorised quadratic
    assert np.allclose(first, [t.table.speed_mps.iloc[1] for t in slow], rtol=1e-9, equal_nan=True)
    assert np.allclose(simulate_speeds(c, train, v0, ft, b), [t.table.speed_mps for t in fast], equal_nan=True)


def _balance_from_table(tab, train):
    d = tab.select_dtypes("number").diff().iloc[1:]
    ds = d.position_m.to_numpy()
    v0, v1 = tab.speed_mps.to_numpy()[:-1], tab.speed_mps.to_numpy()[1:]
    grade = tab.grade.to_numpy()[:-1]
    w_t = tab.traction_force_n.to_numpy()[:-1] * ds
    w_r = tab.regen_force_n.to_numpy()[:-1] * ds
    w_p = tab.pneumatic_force_n.to_numpy()[:-1] * ds
    w_res = train.resistance_n(0.5 * (v0 + v1)) * ds
    pot = train.mass_kg * G * grade * ds
    kin = 0.5 * train.effective_mass_kg * (v1 ** 2 - v0 ** 2)
    terms = np.abs(np.stack([w_t, w_r, w_p, w_res, pot, kin]))
    resid = w_t - (pot + kin + w_res + w_r + w_p)
    assert np.allclose(d.wheel_kwh * 3.6e6, w_t, rtol=1e-9, atol=1e-3)
    assert np.allclose(d.supply_kwh * 3.6e6, w_t / train.eta_traction - train.eta_regen * w_r
                       + train.aux_power_w * d.time_s, rtol=1e-9, atol=1e-3)
    return np.max(np.abs(resid) / np.maximum(terms.max(axis=0), 1e-300))


def test_energy_balance_closes_and_speeds_give_back_their_controls():
    rng = np.random.default_rng(11)
    train = load_train("CH_Stadler_KISS_SBB").replace(aux_power_w=120e3)
    c = _random_course(rng, 150)
    ft, b = _random_controls(rng, c, train, 60)
    runs = simulate_controls(c, train, 5.0, ft, b)
    ok = [i for i, t in enumerate(runs) if t.feasible]
    assert len(ok) >= 10
    for i in ok:
        tab = runs[i].table
        assert _balance_from_table(tab, train) < 1e-6 and runs[i].balance_residual_rel < 1e-6
        back = trajectory_from_speeds(c, train, tab.speed_mps.to_numpy())
        assert np.allclose(back.table.traction_force_n[:-1], ft[i], rtol=1e-6, atol=1e-3)
        assert np.allclose((back.table.regen_force_n + back.table.pneumatic_force_n)[:-1], b[i], rtol=1e-6, atol=1e-3)
        assert back.energy_kwh == pytest.approx(runs[i].energy_kwh, rel=1e-9)
        assert (back.table.regen_force_n > 0).any() and back.regen_kwh > 0


ENVELOPE_CASES = [("CH_StGallen_Wil", "CH_Stadler_FLIRT_TPF"), ("00_reference", "NL_Intercity_VIRM6"),
                  ("CH_Stadelhofen_Altstetten", "CN_Beijing_Subway"), ("CH_Fribourg_Bern", "freight")]


@pytest.mark.parametrize("track, train_id", ENVELOPE_CASES)
def test_envelope_keeps_every_limit_and_stops_at_standstill(track, train_id):
    raw = read_ttobench_track(DATA / "tracks" / f"{track}.json")
    c = course_from_route(raw)
    train = load_train(train_id)
    tr = minimum_running_time(c, train, 0.0, 0.0, stops_m=c.stops_m)
    tab = tr.table
    v = tab.speed_mps.to_numpy()
    vhi = np.maximum(v[:-1], v[1:])
    ft, fr, fp = (tab[k].to_numpy()[:-1] for k in ("traction_force_n", "regen_force_n", "pneumatic_force_n"))
    assert np.all(ft <= np.minimum(train.max_traction_force_n, train.max_traction_power_w / vhi) * (1 + 1e-6) + 1e-6)
    assert np.all(fr <= np.minimum(train.max_regen_force_n, train.max_regen_power_w / vhi) * (1 + 1e-6) + 1e-6)
    assert np.all(fp <= train.max_pneumatic_force_n * (1 + 1e-6) + 1e-6)
    # the speed limit of every step from the file itself, at both ends of the step (braking curves included)
    doc = json.loads((DATA / "tracks" / f"{track}.json").read_text())
    pos, lim = _pieces(doc, "speed limits")
    mid = 0.5 * (c.position_m[:-1] + c.position_m[1:])
    step_lim = np.minimum(lim[np.searchsorted(pos, mid, side="right") - 1] / 3.6, train.max_speed_mps)
    assert np.all(vhi <= step_lim * (1 + 1e-9))
    at_stops = np.isin(tab.position_m, doc["stops"]["values"])
    assert at_stops.sum() == len(doc["stops"]["values"]) and np.all(v[at_stops] == 0) and np.all(v[~at_stops] > 0)
    assert (tab.regime == "brake").any() and tr.balance_residual_rel < 1e-9
    # the envelope is the fastest run: full traction or the cap wherever the train is not braking
    cap_or_full = np.isclose(ft, np.minimum(train.max_traction_force_n, train.max_traction_power_w / vhi), rtol=1e-6) | \
        np.isclose(v[1:], step_lim, rtol=1e-9) | (ft == 0)
    assert cap_or_full.mean() > 0.97


def _fine_envelope(x, grade, lim, train, v_start, v_end, stops):
    """An independent fine-step envelope: explicit steps in v^2 on a fine grid (forward: min(F, P/v) -
    R - m g g; backward from every stop, limit drop and the end: regen + pneumatic + R + m g g, decel cap)."""
    me, mg = train.effective_mass_kg, train.mass_kg * G
    r0, r1, r2 = train.r0_n, train.r1_n_per_mps, train.r2_n_per_mps2
    n = x.size
    stop = np.isin(np.round(x, 6), np.round(stops, 6)).tolist()
    h, gr, lm = np.diff(x).tolist(), grade.tolist(), lim.tolist()
    fwd, bwd = [v_start] * n, [v_end] * n
    for i in range(n - 1):
        v = fwd[i]
        f = min(train.max_traction_force_n, train.max_traction_power_w / max(v, 1e-9))
        acc = min((f - (r0 + r1 * v + r2 * v * v) - mg * gr[i]) / me, train.max_accel_mps2)
        fwd[i + 1] = 0.0 if stop[i + 1] else min(math.sqrt(max(v * v + 2 * acc * h[i], 0.0)), lm[i])
    for i in range(n - 2, -1, -1):
        v = bwd[i + 1]
        brake = train.max_pneumatic_force_n + min(train.max_regen_force_n, train.max_regen_power_w / max(v, 1e-9))
        dec = min((brake + r0 + r1 * v + r2 * v * v + mg * gr[i]) / me, train.max_decel_mps2)
        cap = lm[i] if i == 0 else min(lm[i], lm[i - 1])
        bwd[i] = 0.0 if stop[i] else min(math.sqrt(v * v + 2 * dec * h[i]), cap)
    v = np.minimum(fwd, bwd)
    return float(np.sum(2 * np.diff(x) / (v[:-1] + v[1:])))


def test_minimum_running_time_equals_an_independent_fine_step_simulation():
    ds = np.full(600, 10.0)
    grade = np.where(np.arange(600) < 250, 0.0, np.where(np.arange(600) < 400, 0.008, -0.01))
    limit = np.where((np.arange(600) >= 300) & (np.arange(600) < 380), 15.0, 30.0)
    c = _course(ds, grade, limit, stops=(3500.0,))
    train = load_train("NL_Intercity_VIRM6")
    tr = minimum_running_time(c, train, 0.0, 0.0, stops_m=(3500.0,))
    fine_x = np.linspace(0.0, 6000.0, 60001)
    k = np.minimum(np.searchsorted(c.position_m, fine_x[:-1], side="right") - 1, 599)
    t_fine = _fine_envelope(fine_x, grade[k], limit[k], train, 0.0, 0.0, (3500.0,))
    assert tr.arrival_s == pytest.approx(t_fine, rel=2e-3)
    coarse = minimum_running_time(_course(np.full(120, 50.0), grade[::5], limit[::5], (3500.0,)), train, 0.0, 0.0,
                                  stops_m=(3500.0,))
    assert abs(tr.arrival_s - t_fine) < abs(coarse.arrival_s - t_fine)       # converges as the steps shrink


def test_dwell_at_a_stop_is_a_stand_row_with_auxiliaries_only():
    c = _course(np.full(100, 20.0), limit=20.0, stops=(1000.0,))
    train = load_train("CH_Stadler_FLIRT_TPF").replace(aux_power_w=50e3)
    base = minimum_running_time(c, train, 0.0, 0.0, stops_m=(1000.0,))
    v = base.table.speed_mps.to_numpy()
    tr = trajectory_from_speeds(c, train, v, dwell_s={1000.0: 60.0})
    tab = tr.table
    rows = tab[tab.position_m == 1000.0]
    assert len(rows) == 2 and rows.regime.iloc[0] == "stand" and rows.time_s.diff().iloc[1] == pytest.approx(60.0)
    assert rows.traction_force_n.iloc[0] == 0 and rows.traction_force_n.iloc[1] > 0
    assert tr.arrival_s == pytest.approx(base.arrival_s + 60.0)
    assert tr.aux_kwh == pytest.approx(50e3 * tr.arrival_s / 3.6e6) and tr.aux_kwh - base.aux_kwh == pytest.approx(50e3 * 60 / 3.6e6)
    assert tr.energy_kwh - base.energy_kwh == pytest.approx(50e3 * 60 / 3.6e6)
    with pytest.raises(ValueError, match="only where the train stands"):
        trajectory_from_speeds(c, train, v, dwell_s={500.0: 10.0})


def test_speeds_that_break_a_limit_are_refused_naming_the_step_and_the_limit():
    c = _course(np.full(50, 20.0), limit=20.0)
    train = load_train("NL_Intercity_VIRM6")
    env = minimum_running_time(c, train, 0.0, 0.0).table.speed_mps.to_numpy()
    too_fast = env.copy()
    too_fast[10] *= 1.05                                      # more than the traction force can give
    with pytest.raises(ValueError, match=r"step 9 \(180.0-200.0 m\): traction force above"):
        trajectory_from_speeds(c, train, too_fast)
    over = np.full(51, 20.5)
    with pytest.raises(ValueError, match="speed above the limit"):
        trajectory_from_speeds(c, train, over)
    late = env.copy()
    late[-5] = env[-5] * 1.1                                  # on the braking curve: brakes harder afterwards
    with pytest.raises(ValueError, match=r"step 46 \(920.0-940.0 m\): pneumatic force above F_p_max"):
        trajectory_from_speeds(c, train, late)


# ---------------------------------------------------------------------------------------------
# journeys

from trainlib.journeys import journey_between_stops, read_ttobench_journey  # noqa: E402

JOURNEY = DATA / "journeys" / "CH_StGallen_Wil_Journey_01.json"


def test_st_gallen_wil_journey_reads_as_two_legs_around_the_stop_at_15_km():
    j = read_ttobench_journey(JOURNEY)
    assert j.track == "CH_StGallen_Wil" and len(j.points) == 6
    assert j.legs() == [(0, 2), (3, 5)] and j.stops_m == (0.0, 15000.0, 29556.1)
    arr, dep = j.points[2], j.points[3]
    assert arr.is_stop and dep.is_stop and (arr.earliest_s, arr.latest_s, dep.earliest_s, dep.latest_s) == (620, 680, 800, 840)
    passing = j.points[1]
    assert not passing.is_stop and passing.min_speed_mps == pytest.approx(10 / 3.6) and passing.max_speed_mps is None
    assert (j.points[-1].earliest_s, j.points[-1].latest_s) == (1400, 1450)
    # the track's course with the journey's points as extra nodes has a node at each
    c = course_from_route(read_ttobench_track(DATA / "tracks" / "CH_StGallen_Wil.json"),
                          extra_nodes_m=[p.position_m for p in j.points])
    assert all(c.node_index(p.position_m) >= 0 for p in j.points)


def test_journey_between_stops_passes_or_stops_at_the_stations_between():
    stops = (0.0, 8500.0, 13710.0, 48531.0)
    j = journey_between_stops(stops, 0, 3, 2000.0)
    assert j.legs() == [(0, 1)] and j.points[-1].latest_s == 2000.0 and j.points[0].latest_s == 0.0
    k = journey_between_stops(stops, 1, 3, 1500.0, stop_at_intermediate=True, dwell_s=30.0)
    assert k.stops_m == (8500.0, 13710.0, 48531.0) and k.legs() == [(0, 1), (2, 3)] and k.min_dwell_s == 30.0
    with pytest.raises(ValueError, match="need 0 <= i < j"):
        journey_between_stops(stops, 2, 1, 100.0)


@pytest.mark.parametrize("edit, where", [
    (lambda v: v.__setitem__(slice(None), v[:1]), "'timing points'"),
    (lambda v: v[4].__setitem__(0, 14000.0), "'timing points[4]'"),
    (lambda v: v[1].__setitem__(0, 15000.0), "'timing points[2]'"),
    (lambda v: v[5].__setitem__(4, 20), "'timing points[5]'"),
    (lambda v: v[0].__setitem__(3, None), "'timing points[0]'"),
    (lambda v: v[2].__setitem__(1, 700), "'timing points[2]'"),
    (lambda v: v[1].__setitem__(3, "fast"), "'timing points[1]'"),
    (lambda v: v[4].__setitem__(3, 50) or v[4].__setitem__(4, 40), "'timing points[4]'"),
    (lambda v: v[3].__setitem__(2, -5), "'timing points[3]'"),
])
def test_bad_journey_is_one_line_naming_file_and_timing_point(edit, where, tmp_path):
    doc = json.loads(JOURNEY.read_text())
    edit(doc["timing points"]["values"])
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError) as err:
        read_ttobench_journey(path)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(f"{path}: field {where}"), msg


def test_journey_units_are_checked(tmp_path):
    doc = json.loads(JOURNEY.read_text())
    doc["timing points"]["units"]["position"] = "km"
    path = tmp_path / "units.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=r"units.position': unit 'km', expected m"):
        read_ttobench_journey(path)
