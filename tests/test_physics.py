"""Physics engine tests (thesis 2.2, Eqs. 10-17) against independent truths.

Truths used: the scipy reference (a Brent root solve per step, trainlib.reference),
the energy balance of Eq. (10) itself, the analytic flat-track balancing speed,
the analytic coasting solution of the continuous equation of motion, and invariants
(batch = one by one, determinism, zero-length padding, truncation, floor).
"""
from __future__ import annotations

import json
import os

import numpy as np
import pytest
from scipy.optimize import brentq

from trainlib import physics, reference
from trainlib.physics import (G_MPS2, RHO_AIR_KGM3, TrainParams, balancing_speed_flat_mps, energy_residual_j,
                              exit_speed, simulate_batch, simulate_steps, simulate_steps_final, simulate_trip)
from trainlib.route import RawRoute, SpeedZone, build_route

M, MU, CD, A = 1.75e6, 0.0032, 0.8, 12.5
V_FLOOR = 0.1
TOL_V = 1e-6          # the agreement tolerance, m/s


# ---------------------------------------------------------------------------
# helpers and fixtures
# ---------------------------------------------------------------------------

def terms_j(v0, v1, p, ds, dh, m, mu, cd, area):
    """The terms of Eq. (10) written out here from the thesis (Eqs. 11-17), independently of trainlib."""
    ds_diag = np.sqrt(ds ** 2 + dh ** 2)
    vbar = (v0 + v1) / 2.0
    return {
        "w_eng": p * ds_diag / vbar,
        "e_pot": m * G_MPS2 * dh,
        "e_kin": 0.5 * m * (v1 ** 2 - v0 ** 2),
        "w_fric": mu * m * G_MPS2 * ds_diag,
        "w_air": 0.5 * RHO_AIR_KGM3 * cd * area * vbar ** 2 * ds_diag,
    }


def balance_j(v0, v1, p, ds, dh, m, mu, cd, area):
    t = terms_j(v0, v1, p, ds, dh, m, mu, cd, area)
    res = t["e_pot"] + t["e_kin"] + t["w_fric"] + t["w_air"] - t["w_eng"]
    scale = sum(np.abs(x) for x in t.values())
    return res, scale


@pytest.fixture(scope="module")
def random_steps():
    """Thousands of single steps: uphill/downhill, stalls, truncation, tiny start speeds, mixed trains."""
    rng = np.random.default_rng(20260214)
    n = 3000
    v0 = np.exp(rng.uniform(np.log(1e-3), np.log(40.0), n))
    v0[:150] = rng.uniform(1e-6, 1e-3, 150)                              # tiny start speeds
    p = rng.uniform(0.0, 1.6e6, n)
    p[rng.random(n) < 0.2] = 0.0                                         # coasting
    ds = rng.uniform(5.0, 60.0, n)
    dh = ds * rng.uniform(-0.04, 0.04, n)                                # steep up- and downhill
    vmax = rng.uniform(0.5, 40.0, n)
    m = rng.uniform(0.8e6, 3.0e6, n)
    mu = rng.uniform(0.001, 0.006, n)
    cd = rng.uniform(0.4, 1.4, n)
    area = rng.uniform(8.0, 15.0, n)
    ref = np.array([reference.exit_speed_ref(*row, V_FLOOR) for row in zip(v0, p, ds, dh, vmax, m, mu, cd, area)])
    return dict(v0=v0, p=p, ds=ds, dh=dh, vmax=vmax, m=m, mu=mu, cd=cd, area=area, ref=ref)


def synthetic_raw(length_m=30_000.0, seed=3):
    """A hilly synthetic route built here: a 2.5 % climb, a 2 % descent, a flat, low zones and noise."""
    rng = np.random.default_rng(seed)
    x = np.linspace(0.0, length_m, 151)
    h = 100.0 + 8.0 * np.sin(x / 1700.0) + rng.normal(0.0, 0.4, x.size)
    h += np.interp(x, [0, 8000, 10000, 14000, 16000, length_m], [0, 0, 50, 50, 10, 10])   # 2.5 % up, 2 % down
    zones = (SpeedZone(0.0, 2000.0, 40.0), SpeedZone(18_000.0, 21_000.0, 30.0),
             SpeedZone(length_m - 1500.0, length_m, 50.0))
    return RawRoute("synthetic-test", "tests/test_physics.py", x, h, zones=zones, default_limit_kmh=90.0)


@pytest.fixture(scope="module")
def route():
    return build_route(synthetic_raw(), sigma_m=300.0, ds_m=50.0)


# ---------------------------------------------------------------------------
# (a) three implementations agree
# ---------------------------------------------------------------------------

def test_random_steps_cover_all_regimes(random_steps):
    s = random_steps
    res_floor, _ = balance_j(s["v0"], V_FLOOR, s["p"], s["ds"], s["dh"], s["m"], s["mu"], s["cd"], s["area"])
    res_vmax, _ = balance_j(s["v0"], s["vmax"], s["p"], s["ds"], s["dh"], s["m"], s["mu"], s["cd"], s["area"])
    stalled = res_floor >= 0
    truncated = ~stalled & (res_vmax <= 0)
    assert stalled.sum() >= 100 and truncated.sum() >= 100 and (~stalled & ~truncated).sum() >= 1000
    assert (s["dh"] > 0.5).sum() > 500 and (s["dh"] < -0.5).sum() > 500
    assert np.all(s["ref"][stalled] == np.minimum(V_FLOOR, s["vmax"][stalled]))
    assert np.all(s["ref"][truncated] == s["vmax"][truncated])


def test_kernel_numpy_and_reference_agree_on_random_steps(random_steps):
    s = random_steps
    args = (s["p"], s["ds"], s["dh"], s["vmax"], s["m"], s["mu"], s["cd"], s["area"])
    v_np = exit_speed(s["v0"], *args, v_floor_mps=V_FLOOR)
    # the batch kernel: each random step is a one-step trip of a 3000-trip batch
    res = simulate_steps(s["v0"], *(a[:, None] for a in args[:4]), *args[4:], v_floor_mps=V_FLOOR)
    v_kernel = res.v_mps[:, 1]
    assert np.max(np.abs(v_np - s["ref"])) < TOL_V
    assert np.max(np.abs(v_kernel - s["ref"])) < TOL_V
    # the compiled kernel (FMA contraction allowed) stays within 1e-9 m/s of the plain numpy path
    assert np.max(np.abs(v_kernel - v_np)) < 1e-9
    # step time and energy of Eq. (17) from the reference exit speed
    dt_ref = 2.0 * np.hypot(s["ds"], s["dh"]) / (s["v0"] + s["ref"])
    np.testing.assert_allclose(res.t_s[:, 1], dt_ref, rtol=1e-6)
    np.testing.assert_allclose(res.energy_j[:, 1], s["p"] * dt_ref, rtol=1e-6)
    # the serial (small batch) path on a subset, one step at a time
    for i in range(0, 3000, 37):
        one = simulate_steps(s["v0"][i], *(a[i] for a in args), v_floor_mps=V_FLOOR)
        assert abs(one.v_mps[0, 1] - s["ref"][i]) < TOL_V


@pytest.mark.parametrize("power_kw", [0.0, 400.0, 800.0, 1600.0])
def test_whole_trips_agree_with_reference(route, power_kw):
    params = TrainParams()
    ours = simulate_trip(route, power_kw * 1e3, params)
    ref = reference.simulate_trip_ref(route, power_kw * 1e3, params)
    assert np.max(np.abs(ours.v_mps - ref.v_mps)) < TOL_V
    np.testing.assert_allclose(ours.t_s, ref.t_s, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(ours.energy_j, ref.energy_j, rtol=1e-9, atol=1e-6)


def test_trip_from_speed_with_varying_schedule_agrees_with_reference(route):
    rng = np.random.default_rng(7)
    params = TrainParams(mass_kg=2.2e6, mu=0.004)
    n = route.steps().n_steps
    sched = np.repeat(rng.choice(params.power_levels_w, size=n // 40 + 1), 40)[:n]
    ours = simulate_trip(route, sched, params, v0_mps=12.0)
    ref = reference.simulate_trip_ref(route, sched, params, v0_mps=12.0)
    assert np.max(np.abs(ours.v_mps - ref.v_mps)) < TOL_V
    np.testing.assert_allclose(ours.energy_j[-1], ref.energy_j[-1], rtol=1e-9)


def test_batch_trips_agree_with_reference(route):
    params = TrainParams()
    powers = np.array([0.0, 300e3, 900e3, 1600e3, 600e3])
    steps = route.steps()
    res = simulate_batch(route, np.repeat(powers[:, None], steps.n_steps, axis=1), params, v0_mps=[0.1, 20, 5, 0.1, 1e-4])
    for b, (p, v0) in enumerate(zip(powers, [0.1, 20, 5, 0.1, 1e-4])):
        ref = reference.simulate_trip_ref(route, p, params, v0_mps=v0)
        assert np.max(np.abs(res.v_mps[b] - ref.v_mps)) < TOL_V


def test_reference_bracket_is_valid(random_steps):
    s = random_steps
    for i in range(0, 3000, 11):
        args = (s["v0"][i], s["p"][i], s["ds"][i], s["dh"][i], s["m"][i], s["mu"][i], s["cd"][i], s["area"][i])
        hi = reference.upper_bracket_mps(s["v0"][i], s["p"][i], s["ds"][i], s["dh"][i], s["m"][i], s["mu"][i])
        assert reference.residual_j(hi, *args) > 0
    assert reference.exit_speed_ref(3.0, 8e5, 0.0, 0.0, 20.0, M, MU, CD, A) == 3.0


# ---------------------------------------------------------------------------
# (b) energy balance of every untruncated, unstalled step
# ---------------------------------------------------------------------------

def test_energy_residual_is_zero_on_free_steps(random_steps, route):
    s = random_steps
    res = simulate_steps(s["v0"], s["p"][:, None], s["ds"][:, None], s["dh"][:, None], s["vmax"][:, None],
                         s["m"], s["mu"], s["cd"], s["area"])
    v1 = res.v_mps[:, 1]
    free = (v1 > V_FLOOR * (1 + 1e-9)) & (v1 < s["vmax"] * (1 - 1e-9))
    assert free.sum() > 1000
    r, scale = balance_j(s["v0"], v1, s["p"], s["ds"], s["dh"], s["m"], s["mu"], s["cd"], s["area"])
    assert np.max(np.abs(r[free]) / scale[free]) < 1e-9
    # trainlib's residual function is the same balance
    r_lib = energy_residual_j(s["v0"], v1, s["p"], s["ds"], s["dh"], s["m"], s["mu"], s["cd"], s["area"])
    np.testing.assert_allclose(r_lib, r, rtol=1e-9, atol=1e-9 * scale.max())
    # along a whole trip
    params = TrainParams()
    trip = simulate_trip(route, 1.2e6, params)
    st = route.steps()
    v0, v1 = trip.v_mps[:-1], trip.v_mps[1:]
    free = (v1 < trip.speed_limit_mps * (1 - 1e-9)) & (v1 > V_FLOOR * (1 + 1e-9))
    assert free.sum() > 100
    r, scale = balance_j(v0, v1, 1.2e6, st.ds_m, st.dh_m, M, MU, CD, A)
    assert np.max(np.abs(r[free]) / scale[free]) < 1e-9


# ---------------------------------------------------------------------------
# (c) flat-track balancing speed
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("power_w", [0.0, 200e3, 800e3, 1600e3, 5e6])
def test_balancing_speed_formula(power_w):
    v = float(balancing_speed_flat_mps(power_w, M, MU, CD, A))
    force = MU * M * G_MPS2 + 0.5 * RHO_AIR_KGM3 * CD * A * v * v
    assert force * v == pytest.approx(power_w, rel=1e-12, abs=1e-6)
    if power_w > 0:
        root = brentq(lambda x: (MU * M * G_MPS2 + 0.5 * RHO_AIR_KGM3 * CD * A * x * x) * x - power_w, 1e-9, 1e3,
                      xtol=1e-14)
        assert v == pytest.approx(root, rel=1e-12)


@pytest.mark.parametrize("power_w", [200e3, 800e3, 1600e3])
def test_long_flat_trip_converges_to_balancing_speed(power_w):
    k = 8000                                                             # 400 km of level track
    v_bal = float(balancing_speed_flat_mps(power_w, M, MU, CD, A))
    res = simulate_steps([V_FLOOR, 40.0], np.full(k, power_w), np.full(k, 50.0), np.zeros(k), 1e3, M, MU, CD, A)
    assert np.all(np.abs(res.v_mps[:, -1] - v_bal) < 1e-6)
    assert np.all(np.diff(res.v_mps[0]) >= 0) and np.all(np.diff(res.v_mps[1]) <= 0)   # from below and above


# ---------------------------------------------------------------------------
# (d) coasting and downhill
# ---------------------------------------------------------------------------

def test_coasting_on_flat_decelerates_like_the_equation_of_motion():
    k = 2000
    res = simulate_steps(25.0, np.zeros(k), np.full(k, 50.0), np.zeros(k), 1e3, M, MU, CD, A)
    v = res.v_mps[0]
    moving = v[1:] > V_FLOOR
    assert moving.sum() > 100 and not moving.all()
    assert np.all(np.diff(v)[moving] < 0)                                 # strictly slower every step
    first_floor = np.argmin(moving) + 1
    assert np.all(v[first_floor:] == V_FLOOR)                             # then stalled at the floor
    assert np.all(res.energy_j == 0.0)
    # continuous coasting: d(v^2)/ds = -2 (mu g + b v^2), b = rho Cd A / (2 m)
    a, b = MU * G_MPS2, RHO_AIR_KGM3 * CD * A / (2 * M)
    s = 50.0 * np.arange(k + 1)
    v2 = (25.0 ** 2 + a / b) * np.exp(-2 * b * s) - a / b
    ok = v2 > 4.0                                                         # well above the floor
    np.testing.assert_allclose(v[ok], np.sqrt(v2[ok]), rtol=1e-4)


def test_steep_downhill_coasting_accelerates_to_the_limit():
    k = 600
    vmax = 25.0
    res = simulate_steps(5.0, 0.0, np.full(k, 50.0), np.full(k, -1.0), vmax, M, MU, CD, A)  # -2 % grade
    v = res.v_mps[0]
    below = v[1:] < vmax
    assert below.sum() > 10 and not below.all()
    assert np.all(np.diff(v)[below] > 0)
    assert np.all(v[1:][~below] == vmax)
    # early on, air drag is negligible: v^2 grows by 2 g (sin - mu cos) per metre of track
    s_diag = np.hypot(50.0, 1.0)
    gain = 2 * G_MPS2 * (1.0 - MU * s_diag) / 1.0                        # per step, without air
    assert v[1] ** 2 - v[0] ** 2 == pytest.approx(gain, rel=2e-3)


# ---------------------------------------------------------------------------
# (e) batch equals one by one, (f) determinism, (g) padding
# ---------------------------------------------------------------------------

def _mixed_batch(rng, b, k, per_row_track=False):
    ds = rng.uniform(30.0, 50.0, (b, k) if per_row_track else k)
    dh = ds * rng.uniform(-0.02, 0.025, ds.shape)
    return dict(
        v0=rng.uniform(0.1, 25.0, b),
        power=np.repeat(rng.choice(TrainParams().power_levels_w, (b, k // 25 + 1)), 25, axis=1)[:, :k],
        ds=ds, dh=dh,
        vmax=rng.uniform(10.0, 28.0, (b, k)),
        mass=rng.uniform(1e6, 3e6, b), mu=rng.uniform(0.002, 0.005, b),
        cd=rng.uniform(0.5, 1.2, b), area=rng.uniform(9.0, 14.0, b))


@pytest.mark.parametrize("threaded", [False, True])
@pytest.mark.parametrize("b,per_row_track", [(2, False), (7, False), (37, True), (130, False)])
def test_batch_equals_one_by_one(b, per_row_track, threaded, monkeypatch):
    if threaded:                                                         # force the multi-threaded lane kernel
        monkeypatch.setattr(physics, "_PARALLEL_MIN_WORK", 0)
    rng = np.random.default_rng(100 + b)
    k = 400
    d = _mixed_batch(rng, b, k, per_row_track)
    res = simulate_steps(d["v0"], d["power"], d["ds"], d["dh"], d["vmax"], d["mass"], d["mu"], d["cd"], d["area"])
    fin = simulate_steps_final(d["v0"], d["power"], d["ds"], d["dh"], d["vmax"], d["mass"], d["mu"], d["cd"],
                               d["area"])
    for i in range(b):
        track = (d["ds"][i], d["dh"][i]) if per_row_track else (d["ds"], d["dh"])
        one = simulate_steps(d["v0"][i], d["power"][i], *track, d["vmax"][i], d["mass"][i], d["mu"][i],
                             d["cd"][i], d["area"][i])
        np.testing.assert_allclose(res.v_mps[i], one.v_mps[0], rtol=0, atol=1e-10)
        np.testing.assert_allclose(res.t_s[i], one.t_s[0], rtol=1e-9)
        np.testing.assert_allclose(res.energy_j[i], one.energy_j[0], rtol=1e-9)
    np.testing.assert_array_equal(fin.v_mps, res.v_mps[:, -1])
    np.testing.assert_array_equal(fin.t_s, res.t_s[:, -1])
    np.testing.assert_array_equal(fin.energy_j, res.energy_j[:, -1])
    np.testing.assert_array_equal(fin.v_min_mps, res.v_mps.min(axis=1))


def test_determinism_and_order_independence():
    rng = np.random.default_rng(5)
    d = _mixed_batch(rng, 40, 300)
    args = (d["v0"], d["power"], d["ds"], d["dh"], d["vmax"], d["mass"], d["mu"], d["cd"], d["area"])
    r1, r2 = simulate_steps(*args), simulate_steps(*args)
    for x, y in ((r1.v_mps, r2.v_mps), (r1.t_s, r2.t_s), (r1.energy_j, r2.energy_j)):
        np.testing.assert_array_equal(x, y)
    perm = rng.permutation(40)
    rp = simulate_steps(d["v0"][perm], d["power"][perm], d["ds"], d["dh"], d["vmax"][perm], d["mass"][perm],
                        d["mu"][perm], d["cd"][perm], d["area"][perm])
    np.testing.assert_allclose(rp.v_mps, r1.v_mps[perm], rtol=0, atol=1e-12)
    np.testing.assert_allclose(rp.t_s, r1.t_s[perm], rtol=1e-13)


def _threaded_end_times(queue=None):
    d = _mixed_batch(np.random.default_rng(9), 64, 200)
    fin = simulate_steps_final(d["v0"], d["power"], d["ds"], d["dh"], d["vmax"], d["mass"], d["mu"], d["cd"],
                               d["area"])
    if queue is not None:
        queue.put(fin.t_s.tolist())
    return fin.t_s.tolist()


@pytest.mark.skipif(not hasattr(os, "fork") or physics._num_threads() < 2, reason="needs fork and 2 threads")
def test_threaded_path_runs_in_a_forked_child(monkeypatch):
    """The lane path's thread pool is per process: a child forked after the parent used it (it inherits
    the pool object but none of its threads) must start its own instead of waiting forever."""
    import multiprocessing as mp
    monkeypatch.setattr(physics, "_PARALLEL_MIN_WORK", 0)
    expected = _threaded_end_times()
    assert physics._POOL                                                 # the parent's pool is running
    ctx = mp.get_context("fork")
    queue = ctx.Queue()
    child = ctx.Process(target=_threaded_end_times, args=(queue,))
    child.start()
    child.join(60)
    if child.is_alive():
        child.kill()
        pytest.fail("the forked child hung in the threaded lane path")
    assert child.exitcode == 0
    assert queue.get(timeout=5) == expected


def test_zero_length_padding_changes_nothing():
    rng = np.random.default_rng(11)
    k1, k2 = 300, 180
    ds = rng.uniform(40, 50, k1)
    dh = ds * rng.uniform(-0.02, 0.02, k1)
    vmax = np.full(k1, 22.0)
    power = rng.choice(TrainParams().power_levels_w, k1)
    long = simulate_steps(0.1, power, ds, dh, vmax, M, MU, CD, A)
    short = simulate_steps(3.0, power[:k2], ds[:k2], dh[:k2], vmax[:k2], M, MU, CD, A)
    # ragged batch: the short trip padded with zero-length steps (any power and limit)
    pad = k1 - k2
    ds_b = np.vstack([ds, np.r_[ds[:k2], np.zeros(pad)]])
    dh_b = np.vstack([dh, np.r_[dh[:k2], np.zeros(pad)]])
    p_b = np.vstack([power, np.r_[power[:k2], np.full(pad, 1.6e6)]])
    vm_b = np.vstack([vmax, np.r_[vmax[:k2], np.full(pad, 5.0)]])
    for v0 in ([0.1, 3.0], [0.1, 3.0, 0.1, 3.0, 0.1]):                    # serial and lane kernels
        nb = len(v0)
        idx = np.arange(nb) % 2
        res = simulate_steps(v0, p_b[idx], ds_b[idx], dh_b[idx], vm_b[idx], M, MU, CD, A)
        np.testing.assert_allclose(res.v_mps[0], long.v_mps[0], rtol=0, atol=1e-10)
        np.testing.assert_allclose(res.v_mps[1, :k2 + 1], short.v_mps[0], rtol=0, atol=1e-10)
        assert np.all(res.v_mps[1, k2:] == res.v_mps[1, k2])
        assert np.all(res.t_s[1, k2:] == res.t_s[1, k2]) and np.all(res.energy_j[1, k2:] == res.energy_j[1, k2])
    # zero-length steps inside a trip, even below the floor speed
    ins = np.sort(rng.choice(k2, 20, replace=False))
    ds_z, dh_z, p_z, vm_z = (np.insert(a[:k2], ins, val) for a, val in
                             ((ds, 0.0), (dh, 0.0), (power, 1e6), (vmax, 1.0)))
    z = simulate_steps(3.0, p_z, ds_z, dh_z, vm_z, M, MU, CD, A)
    keep = np.r_[0, np.flatnonzero(ds_z > 0) + 1]
    np.testing.assert_allclose(z.v_mps[0, keep], short.v_mps[0], rtol=0, atol=1e-10)
    tiny = simulate_steps(1e-3, 5e5, [0.0, 0.0], [0.0, 0.0], 10.0, M, MU, CD, A)
    assert np.all(tiny.v_mps == 1e-3) and np.all(tiny.t_s == 0)


# ---------------------------------------------------------------------------
# (h) truncation and the floor
# ---------------------------------------------------------------------------

def test_truncation_keeps_speed_under_limit_and_energy_is_power_times_time(route):
    params = TrainParams()
    trip = simulate_trip(route, 1.6e6, params)
    st = route.steps()
    v0, v1 = trip.v_mps[:-1], trip.v_mps[1:]
    assert np.all(v1 <= trip.speed_limit_mps)
    at_limit = v1 == trip.speed_limit_mps
    assert at_limit.sum() > 50                                            # truncation happened
    # the balance there has a root above the limit: the residual at the limit is negative
    r, _ = balance_j(v0[at_limit], v1[at_limit], 1.6e6, st.ds_m[at_limit], st.dh_m[at_limit], M, MU, CD, A)
    assert np.all(r <= 0)
    dt = 2.0 * np.hypot(st.ds_m, st.dh_m) / (v0 + v1)                     # Eq. (17)
    np.testing.assert_allclose(trip.t_s[1:], np.cumsum(dt), rtol=1e-12)
    np.testing.assert_allclose(trip.energy_j[1:], np.cumsum(1.6e6 * dt), rtol=1e-12)
    assert trip.energy_kwh == pytest.approx(1.6e6 * dt.sum() / 3.6e6, rel=1e-12)


def test_stalled_train_stays_at_floor_on_steep_climb():
    k = 200
    ds, dh = np.full(k, 50.0), np.full(k, 1.5)                           # 3 % climb
    for v0 in ([V_FLOOR], [V_FLOOR] * 5):                               # serial and lane kernels
        res = simulate_steps(v0, 0.0, ds, dh, 25.0, M, MU, CD, A)
        assert np.all(res.v_mps == V_FLOOR)
        assert np.all(res.energy_j == 0.0)
        np.testing.assert_allclose(np.diff(res.t_s[0]), 2 * np.hypot(50, 1.5) / (2 * V_FLOOR), rtol=1e-12)
    # a train entering the climb at speed without power slows to the floor and stays there
    res = simulate_steps(8.0, 0.0, ds, dh, 25.0, M, MU, CD, A)
    v = res.v_mps[0]
    assert v[-1] == V_FLOOR and np.all(np.diff(v) <= 0)
    first = np.argmax(v == V_FLOOR)
    assert 0 < first < k and np.all(v[first:] == V_FLOOR)
    ref = reference.simulate_steps_ref(8.0, 0.0, ds, dh, 25.0, M, MU, CD, A)
    np.testing.assert_allclose(res.v_mps, ref.v_mps, rtol=0, atol=TOL_V)


# ---------------------------------------------------------------------------
# (i) TrainParams
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("field,value", [("mass_kg", 0.0), ("mass_kg", -1.0), ("mass_kg", float("nan")),
                                         ("mu", -0.001), ("mu", 0.0), ("cd", 0.0), ("area_m2", -3.0),
                                         ("v_floor_mps", 0.0), ("step_m", float("inf")), ("max_speed_kmh", -10.0),
                                         ("mass_kg", "1750000")])
def test_train_params_rejects_bad_fields(field, value):
    with pytest.raises(ValueError, match=field):
        TrainParams(**{field: value})


@pytest.mark.parametrize("levels", [(0.0, 200.0, 200.0), (0.0, 400.0, 200.0), (-200.0, 0.0, 200.0), (800.0,),
                                    (0.0, float("nan"))])
def test_train_params_rejects_bad_levels(levels):
    with pytest.raises(ValueError, match="power_levels_kw"):
        TrainParams(power_levels_kw=levels)


def test_train_params_defaults_and_round_trip():
    p = TrainParams()
    assert p.n_levels == 9 and p.power_levels_kw[0] == 0.0 and p.power_levels_kw[-1] == 1600.0
    assert np.allclose(np.diff(p.power_levels_w), 200e3)
    assert p.max_speed_mps == pytest.approx(100 / 3.6)
    q = p.replace(mass_kg=2.0e6, power_levels_kw=[0, 500, 1000])
    assert TrainParams.from_dict(q.to_dict()) == q
    assert TrainParams.from_dict(json.loads(json.dumps(q.to_dict()))) == q
    assert q.power_levels_kw == (0.0, 500.0, 1000.0)
    with pytest.raises(ValueError, match="unknown"):
        TrainParams.from_dict({**p.to_dict(), "colour": "red"})


def test_simulate_steps_rejects_bad_input():
    with pytest.raises(ValueError, match="v0_mps"):
        simulate_steps(0.0, 1e5, 50.0, 0.0, 20.0, M, MU, CD, A)
    with pytest.raises(ValueError, match="power_w"):
        simulate_steps(1.0, -1.0, 50.0, 0.0, 20.0, M, MU, CD, A)
    with pytest.raises(ValueError, match="NaN"):
        simulate_steps(1.0, [1e5, np.nan], 50.0, 0.0, 20.0, M, MU, CD, A)
    with pytest.raises(ValueError, match="broadcast"):
        simulate_steps([1.0, 2.0, 3.0], np.ones((2, 5)), 50.0, 0.0, 20.0, M, MU, CD, A)


# ---------------------------------------------------------------------------
# (j) per-segment schedules
# ---------------------------------------------------------------------------

def test_per_segment_schedule_equals_per_step_expansion(route):
    params = TrainParams()
    bounds = np.array([0.0, 4321.0, 9000.0, 15555.5, 22000.0, route.length_m])
    levels = np.array([1600e3, 800e3, 1200e3, 0.0, 600e3])
    seg = simulate_trip(route, levels, params, boundaries_m=bounds)
    steps = route.steps(bounds)
    assert np.all(np.isin(bounds, steps.x_m))                             # boundaries are step edges
    per_step = np.empty(steps.n_steps)
    for i in range(levels.size):
        per_step[steps.segment(i)] = levels[i]
    exp = simulate_trip(route, per_step, params, boundaries_m=bounds)
    for x, y in ((seg.v_mps, exp.v_mps), (seg.t_s, exp.t_s), (seg.energy_j, exp.energy_j), (seg.power_w, exp.power_w)):
        np.testing.assert_array_equal(x, y)
    ref = reference.simulate_trip_ref(route, levels, params, boundaries_m=bounds)
    assert np.max(np.abs(seg.v_mps - ref.v_mps)) < TOL_V
    batch = simulate_batch(route, np.vstack([levels, levels[::-1]]), params, boundaries_m=bounds)
    np.testing.assert_allclose(batch.v_mps[0], seg.v_mps, rtol=0, atol=1e-10)
