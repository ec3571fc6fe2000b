"""Tests of trainlib.route (thesis 2.1, 3.1) against independent truths.

Haversine against exact arcs (R * angle) and the spherical law of cosines,
Nadaraya-Watson against a plain double loop and its limiting behaviour, slopes,
speed limits against brute-force sampling, step splitting and raw-route validation.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from trainlib.route import (
    EARTH_RADIUS_M,
    RawRoute,
    SpeedZone,
    along_track_m,
    build_route,
    haversine_m,
    nadaraya_watson,
    slope,
    speed_limit_at,
    step_speed_limit,
    uniform_grid,
)

R = 6_371_000.0  # thesis Eq. (5): R ~ 6371 km


def chord_m(lat1, lon1, lat2, lon2):
    """Great-circle distance from the 3-D chord between unit vectors: c = 2 asin(|p1 - p2| / 2).

    Independent of the haversine form and well conditioned for short distances (where the
    law of cosines loses ~1e-5 m to rounding).
    """
    def unit(lat, lon):
        p, l = math.radians(lat), math.radians(lon)
        return np.array([math.cos(p) * math.cos(l), math.cos(p) * math.sin(l), math.sin(p)])

    chord = float(np.linalg.norm(unit(lat1, lon1) - unit(lat2, lon2)))
    return R * 2.0 * math.asin(min(1.0, chord / 2.0))


def law_of_cosines_m(lat1, lon1, lat2, lon2):
    """Great-circle distance by the spherical law of cosines (independent of the haversine form)."""
    p1, p2 = math.radians(lat1), math.radians(lat2)
    dl = math.radians(lon2 - lon1)
    c = math.sin(p1) * math.sin(p2) + math.cos(p1) * math.cos(p2) * math.cos(dl)
    return R * math.acos(max(-1.0, min(1.0, c)))


# ---------------------------------------------------------------------------------------------
# haversine, Eqs. (5)-(7)


def test_earth_radius_is_the_thesis_value():
    assert EARTH_RADIUS_M == R


@pytest.mark.parametrize("lat0", [0.0, 54.0, -33.5, 88.0])
def test_one_degree_of_latitude_is_r_pi_over_180(lat0):
    # along a meridian the great circle is the meridian itself: arc = R * dphi
    d = haversine_m(lat0, 23.9, lat0 + 1.0, 23.9)
    assert d == pytest.approx(R * math.pi / 180.0, rel=1e-12)


def test_quarter_meridian_and_quarter_equator():
    assert haversine_m(0.0, 10.0, 90.0, 10.0) == pytest.approx(R * math.pi / 2, rel=1e-12)
    assert haversine_m(0.0, 0.0, 0.0, 90.0) == pytest.approx(R * math.pi / 2, rel=1e-12)
    # antipodes: half a circumference (the haversine form is ill-conditioned there: ~1e-8 relative)
    assert haversine_m(10.0, 20.0, -10.0, -160.0) == pytest.approx(R * math.pi, rel=1e-7)
    assert haversine_m(54.0, 24.0, 54.0, 24.0) == 0.0


def test_haversine_symmetric_and_vectorised():
    rng = np.random.default_rng(3)
    lat1, lat2 = rng.uniform(-80, 80, 200), rng.uniform(-80, 80, 200)
    lon1, lon2 = rng.uniform(-180, 180, 200), rng.uniform(-180, 180, 200)
    d12 = haversine_m(lat1, lon1, lat2, lon2)
    d21 = haversine_m(lat2, lon2, lat1, lon1)
    np.testing.assert_allclose(d12, d21, rtol=1e-13)
    ref = np.array([law_of_cosines_m(*p) for p in zip(lat1, lon1, lat2, lon2)])
    np.testing.assert_allclose(d12, ref, rtol=1e-9)


def test_kaunas_vilnius_against_law_of_cosines():
    # Kaunas and Vilnius railway stations (approximate coordinates); ~92 km apart
    kaunas, vilnius = (54.8849, 23.9105), (54.6700, 25.2838)
    d = haversine_m(*kaunas, *vilnius)
    assert d == pytest.approx(law_of_cosines_m(*kaunas, *vilnius), rel=1e-9)
    assert d == pytest.approx(chord_m(*kaunas, *vilnius), rel=1e-12)
    assert 85_000 < d < 100_000


def test_along_track_is_cumulative_and_additive():
    rng = np.random.default_rng(5)
    lat = 54.5 + np.cumsum(rng.uniform(0.001, 0.01, 50))
    lon = 23.5 + np.cumsum(rng.uniform(-0.01, 0.01, 50))
    x = along_track_m(lat, lon)
    assert x[0] == 0.0 and x.shape == lat.shape
    pair = [chord_m(lat[i], lon[i], lat[i + 1], lon[i + 1]) for i in range(49)]
    np.testing.assert_allclose(np.diff(x), pair, rtol=1e-10)
    # splitting the track at any point and adding the two parts gives the whole
    k = 20
    a, b = along_track_m(lat[:k + 1], lon[:k + 1]), along_track_m(lat[k:], lon[k:])
    assert a[-1] + b[-1] == pytest.approx(x[-1], rel=1e-13)
    # a meridian walk: exact arc lengths
    m = along_track_m([54.0, 54.01, 54.05, 54.2], [24.0] * 4)
    np.testing.assert_allclose(m, R * np.radians([0.0, 0.01, 0.05, 0.2]), rtol=1e-10)


# ---------------------------------------------------------------------------------------------
# Nadaraya-Watson, Eqs. (8)-(9)


def nw_loop(x_eval, x_obs, h_obs, sigma):
    """Eqs. (8)-(9) literally: a plain double loop."""
    out = []
    for x in x_eval:
        num = den = 0.0
        for xi, hi in zip(x_obs, h_obs):
            w = math.exp(-((x - xi) ** 2) / (2.0 * sigma * sigma))
            num += w * hi
            den += w
        out.append(num / den)
    return np.array(out)


def test_nw_agrees_with_double_loop():
    rng = np.random.default_rng(11)
    x_obs = np.sort(rng.uniform(0, 5000, 40))
    h_obs = rng.normal(100, 10, 40)
    x_eval = np.linspace(-200, 5200, 57)
    for sigma in (80.0, 400.0, 2500.0):
        ref = nw_loop(x_eval, x_obs, h_obs, sigma)
        got = nadaraya_watson(x_eval, x_obs, h_obs, sigma)
        np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-10)
        # chunking does not change the result
        np.testing.assert_allclose(nadaraya_watson(x_eval, x_obs, h_obs, sigma, chunk=5), got, rtol=1e-14)


def test_nw_constant_stays_constant():
    x_obs = np.sort(np.random.default_rng(1).uniform(0, 10_000, 300))
    got = nadaraya_watson(np.linspace(0, 10_000, 201), x_obs, np.full(300, 123.25), 1000.0)
    np.testing.assert_allclose(got, 123.25, rtol=0, atol=1e-10)


def test_nw_linear_interior_stays_linear():
    x_obs = np.arange(0.0, 20_000.0 + 1, 10.0)
    h_obs = 0.004 * x_obs + 50.0
    sigma = 300.0
    x_eval = np.linspace(6 * sigma, 20_000 - 6 * sigma, 101)  # far from the ends: symmetric weights
    got = nadaraya_watson(x_eval, x_obs, h_obs, sigma)
    np.testing.assert_allclose(got, 0.004 * x_eval + 50.0, atol=1e-8)


def test_nw_small_sigma_reproduces_observations():
    rng = np.random.default_rng(2)
    x_obs = np.cumsum(rng.uniform(20, 80, 60))
    h_obs = rng.normal(0, 5, 60)
    got = nadaraya_watson(x_obs, x_obs, h_obs, sigma_m=1.0)  # spacing >= 20 sigma
    np.testing.assert_allclose(got, h_obs, rtol=0, atol=1e-12)


def test_nw_far_points_do_not_underflow():
    # exp(-(1e6)^2 / 2) underflows to 0 for every weight; the limit is the nearest observation
    got = nadaraya_watson([-1e6, 1e6 + 500.0], [0.0, 100.0, 500.0], [1.0, 2.0, 3.0], sigma_m=1.0)
    np.testing.assert_allclose(got, [1.0, 3.0])


def test_nw_roughness_falls_as_sigma_grows():
    rng = np.random.default_rng(7)
    x_obs = np.sort(rng.uniform(0, 50_000, 400))
    h_obs = 100 + 20 * np.sin(x_obs / 7000.0) + rng.normal(0, 3.0, x_obs.size)  # DEM-like noise
    grid = np.arange(0.0, 50_000.0, 50.0)
    rough = [np.std(np.diff(nadaraya_watson(grid, x_obs, h_obs, s), 2)) for s in (50, 200, 1000, 3000)]
    assert all(a > b for a, b in zip(rough, rough[1:])), rough


def test_nw_rejects_bad_sigma():
    for s in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="sigma_m"):
            nadaraya_watson([0.0], [0.0, 1.0], [0.0, 1.0], s)


# ---------------------------------------------------------------------------------------------
# slope Eq. (19) and the grid


def test_slope_eq19():
    h = np.array([10.0, 11.0, 13.0, 12.0, 12.0])
    np.testing.assert_allclose(slope(h, 50.0), [1 / 50, 2 / 50, -1 / 50, 0.0])
    np.testing.assert_allclose(slope(h, np.array([50.0, 25.0, 50.0, 10.0])), [1 / 50, 2 / 25, -1 / 50, 0.0])


def test_uniform_grid():
    x = uniform_grid(1234.5, 50.0)
    assert x[0] == 0.0 and x[-1] == 1234.5
    np.testing.assert_allclose(np.diff(x)[:-1], 50.0)
    assert np.diff(x)[-1] == pytest.approx(34.5)
    x = uniform_grid(1000.0, 50.0)
    assert x.size == 21 and x[-1] == 1000.0
    with pytest.raises(ValueError):
        uniform_grid(100.0, 0.0)


def raw_linear(length=1234.5, grade=0.003, **kw):
    x = np.linspace(0.0, length, 30)
    return RawRoute(name="lin", source="test-linear", distance_m=x, elevation_m=7.0 + grade * x, **kw)


def test_build_route_exact_profile_and_slope():
    raw = raw_linear(needs_smoothing=False)
    r = build_route(raw, sigma_m="auto")
    assert r.sigma_m is None and r.length_m == 1234.5
    np.testing.assert_allclose(r.elevation_m, 7.0 + 0.003 * r.x_m, atol=1e-12)
    np.testing.assert_allclose(r.slope, 0.003, atol=1e-12)
    np.testing.assert_allclose(r.height_at([100.0, 333.3]), 7.0 + 0.003 * np.array([100.0, 333.3]))
    assert r.slope_between(100.0, 900.0) == pytest.approx(0.003)
    # "auto" smooths point samples with the thesis's 1000 m
    assert build_route(raw_linear(), sigma_m="auto").sigma_m == 1000.0


def test_build_route_smoothing_matches_nw():
    rng = np.random.default_rng(4)
    x = np.sort(np.concatenate([[0.0, 8000.0], rng.uniform(0, 8000, 100)]))
    h = rng.normal(50, 5, x.size)
    raw = RawRoute(name="n", source="test-noise", distance_m=x, elevation_m=h)
    r = build_route(raw, sigma_m=500.0, ds_m=50.0)
    np.testing.assert_allclose(r.elevation_m[::10], nw_loop(r.x_m[::10], x, h, 500.0), rtol=1e-12)


# ---------------------------------------------------------------------------------------------
# speed limits


ZONES = (SpeedZone(100.0, 300.0, 60.0), SpeedZone(200.0, 400.0, 40.0), SpeedZone(650.0, 700.0, 80.0))


def test_speed_limit_at_overlapping_zones():
    x = np.array([0, 99.9, 100, 150, 199.9, 200, 250, 300, 350, 399.9, 400, 450, 660, 700, 999])
    want_kmh = [90, 90, 60, 60, 60, 40, 40, 40, 40, 40, 90, 90, 80, 90, 90]
    np.testing.assert_allclose(speed_limit_at(x, ZONES, 90.0), np.array(want_kmh) / 3.6, rtol=1e-15)


def test_step_speed_limit_is_min_over_the_step():
    edges = np.array([0, 100, 200, 300, 400, 500, 640, 660, 1000.0])
    want_kmh = [90, 60, 40, 40, 90, 90, 80, 80]
    np.testing.assert_allclose(step_speed_limit(edges, ZONES, 90.0), np.array(want_kmh) / 3.6, rtol=1e-15)
    # brute force on random zones: the lowest limit found on a fine sampling of each open step
    rng = np.random.default_rng(9)
    starts = rng.uniform(0, 900, 12)
    zones = tuple(SpeedZone(float(s), float(s + rng.uniform(5, 200)), float(rng.integers(20, 90)))
                  for s in starts)
    e = np.sort(np.concatenate([[0.0, 1000.0], rng.uniform(0, 1000, 40)]))
    got = step_speed_limit(e, zones, 90.0)
    for k in range(e.size - 1):
        xs = np.linspace(e[k], e[k + 1], 2001)[1:-1]
        assert got[k] == pytest.approx(speed_limit_at(xs, zones, 90.0).min(), rel=1e-15), k


def test_route_speed_limits_on_grid():
    r = build_route(raw_linear(zones=ZONES, needs_smoothing=False), sigma_m=None)
    np.testing.assert_allclose(r.speed_limit_mps, speed_limit_at(r.x_m, ZONES, 90.0))
    np.testing.assert_allclose(r.step_speed_limit_mps, step_speed_limit(r.x_m, ZONES, 90.0))
    assert r.speed_limit_mps.shape == r.x_m.shape and r.step_speed_limit_mps.shape == (r.x_m.size - 1,)


# ---------------------------------------------------------------------------------------------
# steps and segment boundaries


def test_steps_split_at_boundaries():
    rng = np.random.default_rng(8)
    x = np.linspace(0.0, 1234.5, 40)
    raw = RawRoute(name="s", source="test-steps", distance_m=x, elevation_m=rng.normal(0, 3, 40), zones=ZONES)
    r = build_route(raw, sigma_m=200.0)
    b = np.array([0.0, 333.3, 700.0, 700.0 + 1e-7 + 50.0, 1234.5])
    st = r.steps(b)
    assert st.n_segments == 4
    np.testing.assert_allclose(st.x_m[st.segment_edges], b, atol=1e-12)
    assert np.all(st.ds_m > 1e-3)                          # no sliver steps next to a boundary on the grid
    assert st.ds_m.sum() == pytest.approx(r.length_m, abs=1e-9)
    np.testing.assert_allclose(st.elevation_m, r.height_at(st.x_m))
    np.testing.assert_allclose(st.dh_m, np.diff(st.elevation_m))
    assert st.dh_m.sum() == pytest.approx(r.elevation_m[-1] - r.elevation_m[0], abs=1e-9)
    np.testing.assert_allclose(st.vmax_mps, step_speed_limit(st.x_m, ZONES, 90.0))
    # every grid point that is not a boundary is kept
    kept = np.isin(r.x_m, st.x_m)
    off = np.abs(r.x_m[:, None] - b[None, :]).min(axis=1) > 1e-6
    assert np.all(kept[off])
    for i in range(st.n_segments):
        sl = st.segment(i)
        assert np.all(st.segment_index[sl] == i)
        assert st.x_m[sl.start] == pytest.approx(b[i]) and st.x_m[sl.stop] == pytest.approx(b[i + 1])
        assert st.ds_m[sl].sum() == pytest.approx(b[i + 1] - b[i], abs=1e-9)
    g = r.steps()
    assert g.n_segments == 1 and g.n_steps == r.x_m.size - 1


def test_steps_rejects_bad_boundaries():
    r = build_route(raw_linear(), sigma_m=None)
    for b, msg in (([0.0, 10.0], "from 0"), ([5.0, r.length_m], "from 0"), ([0.0, 500.0, 400.0, r.length_m],
                                                                           "does not exceed"),
                   ([0.0, float("nan"), r.length_m], "non-finite"), ([0.0], "at least two")):
        with pytest.raises(ValueError, match=msg):
            r.steps(np.array(b))


# ---------------------------------------------------------------------------------------------
# validate_raw


def make_raw(x, h, **kw):
    return RawRoute(name="v", source="SRC.csv", distance_m=np.asarray(x, float), elevation_m=np.asarray(h, float),
                    **kw)


@pytest.mark.parametrize("x, h, kw, pattern", [
    ([0, 1, 2], [0, np.nan, 1], {}, r"SRC\.csv: point 1 \(0-based\): elevation_m"),
    ([0, np.inf, 2], [0, 1, 1], {}, r"SRC\.csv: point 1 \(0-based\): distance_m"),
    ([0, 2, 2, 3], [0, 0, 0, 0], {}, r"SRC\.csv: point 2 \(0-based\): positions must increase"),
    ([0, 2, 1], [0, 0, 0], {}, r"SRC\.csv: point 2 \(0-based\): positions must increase"),
    ([0], [0], {}, r"SRC\.csv: a route needs at least two points"),
    ([1, 2], [0, 0], {}, r"SRC\.csv: point 0: the first position must be 0"),
    ([0, 1, 2], [0, 1], {}, r"SRC\.csv: distance and elevation"),
    ([0, 100], [0, 0], {"zones": (SpeedZone(50, 150, 40),)}, r"SRC\.csv: speed zone 0: .* outside the route"),
    ([0, 100], [0, 0], {"zones": (SpeedZone(-5, 50, 40),)}, r"SRC\.csv: speed zone 0: .* outside the route"),
    ([0, 100], [0, 0], {"zones": (SpeedZone(10, 50, 120),)}, r"SRC\.csv: speed zone 0: .*zones may only lower"),
    ([0, 100], [0, 0], {"zones": (SpeedZone(10, 50, 40), SpeedZone(10, 50, 0))},
     r"SRC\.csv: speed zone 1: limit_kmh must be positive"),
    ([0, 100], [0, 0], {"zones": (SpeedZone(10, 50, -3),)}, r"speed zone 0: limit_kmh must be positive"),
    ([0, 100], [0, 0], {"zones": (SpeedZone(50, 50, 40),)}, r"speed zone 0: end_m"),
    ([0, 100], [0, 0], {"default_limit_kmh": 0.0}, r"SRC\.csv: default_limit_kmh must be positive"),
    ([0, 100], [0, 0], {"stops_m": (0.0, 101.0)}, r"SRC\.csv: stop 1 at 101.0 m lies outside"),
])
def test_validate_raw_errors(x, h, kw, pattern):
    with pytest.raises(ValueError, match=pattern):
        make_raw(x, h, **kw)


def test_validate_raw_accepts_zone_to_the_end():
    raw = make_raw([0, 100], [0, 1], zones=(SpeedZone(0, 100, 40),), stops_m=(0.0, 100.0))
    assert raw.length_m == 100.0
