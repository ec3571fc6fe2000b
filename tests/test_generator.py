"""Generated routes and instances: deterministic per seed, inside their documented ranges."""
from __future__ import annotations

import numpy as np
import pytest

from trainlib import baselines, generator, segmentation
from trainlib.physics import TrainParams
from trainlib.route import Route

SEEDS = [0, 1, 2, 3, 7, 42, 123, 999, 2_000_000, 2_000_017]


def test_same_seed_same_route_other_seed_other_route():
    a, b, c = generator.generate_route(5), generator.generate_route(5), generator.generate_route(6)
    assert isinstance(a, Route)
    np.testing.assert_array_equal(a.x_m, b.x_m)
    np.testing.assert_array_equal(a.elevation_m, b.elevation_m)
    assert a.zones == b.zones
    assert a.length_m != c.length_m or not np.array_equal(a.elevation_m, c.elevation_m)


@pytest.mark.parametrize("seed", SEEDS)
def test_documented_ranges(seed):
    cfg = generator.GeneratorConfig()
    r = generator.generate_route(seed)
    assert cfg.length_km[0] * 1000 - 50 <= r.length_m <= cfg.length_km[1] * 1000 + 50
    assert np.all(np.diff(r.x_m) > 0) and abs(np.diff(r.x_m).max() - 50.0) < 1e-9
    assert np.abs(r.slope).max() <= cfg.max_slope + 1e-12
    assert cfg.zones[0] <= len(r.zones) <= cfg.zones[1]
    for z, nxt in zip(r.zones, r.zones[1:] + (None,)):
        assert z.limit_kmh in cfg.zone_limits_kmh and z.limit_kmh < cfg.line_limit_kmh
        assert cfg.zone_km[0] * 1000 - 1 <= z.end_m - z.start_m <= cfg.zone_km[1] * 1000 + 1
        assert 0 < z.start_m < z.end_m < r.length_m
        if nxt is not None:
            assert z.end_m < nxt.start_m                      # zones never overlap
    lim = r.step_speed_limit_mps * 3.6
    assert set(np.round(np.unique(lim))) <= {40.0, 50.0, 60.0, 70.0, 80.0, 90.0}


def test_routes_have_climbs_dips_and_level_stretches():
    slopes = np.concatenate([generator.generate_route(s).slope for s in range(12)])
    assert (slopes > 0.005).mean() > 0.02 and (slopes < -0.005).mean() > 0.02
    assert (np.abs(slopes) < 0.001).mean() > 0.1
    stats = [generator.route_statistics(generator.generate_route(s)) for s in range(30)]
    lengths = [s["length_km"] for s in stats]
    assert min(lengths) < 60 and max(lengths) > 150           # the whole length range is used
    assert len({s["zones"] for s in stats}) >= 5


def test_every_library_function_takes_a_generated_route():
    r = generator.generate_route(3)
    seg = segmentation.segment(r, "combined")
    assert seg.boundaries_m[0] == 0 and seg.boundaries_m[-1] == r.length_m
    best = baselines.best_constant_on_time(r, TrainParams(), 1e9)
    assert best["lowest_level"] is not None


def test_instance_time_target_is_the_slack_over_the_full_power_trip():
    p = TrainParams()
    r = generator.generate_route(11)
    inst = generator.make_instance(r, 0.3, 1.1, p)
    full = baselines.constant_power(r, p.power_levels_kw[-1], p, t_max_s=1e9, mass_kg=1.1 * p.mass_kg)
    assert inst.mass_kg == pytest.approx(1.1 * p.mass_kg)
    assert inst.t_max_s == pytest.approx(full["arrival_s"] * 1.3, abs=0.06)
    with pytest.raises(ValueError, match="slack"):
        generator.make_instance(r, -0.1)
    with pytest.raises(ValueError, match="mass_factor"):
        generator.make_instance(r, 0.2, 5.0)


def test_seed_ranges_are_disjoint_and_draws_respect_them():
    sets = [generator.TRAIN_SEEDS, generator.VALIDATION_SEEDS, generator.TEST_SEEDS]
    for a in range(3):
        for b in range(a + 1, 3):
            assert sets[a].stop <= sets[b].start
    rng = np.random.default_rng(0)
    inst = generator.draw_instance(rng, generator.VALIDATION_SEEDS)
    seed = inst.route.raw.meta["generator_seed"]
    assert seed in generator.VALIDATION_SEEDS
    d = generator.InstanceDistribution()
    assert d.slack[0] <= inst.slack <= d.slack[1]
    assert d.mass_factor[0] * 1.75e6 <= inst.mass_kg <= d.mass_factor[1] * 1.75e6


def test_bad_seed_and_config_are_refused():
    with pytest.raises(ValueError, match="seed"):
        generator.generate_route(-1)
    with pytest.raises(ValueError, match="max_slope"):
        generator.GeneratorConfig(max_slope=0.5)
    with pytest.raises(ValueError, match="line limit"):
        generator.GeneratorConfig(zone_limits_kmh=(120.0,))


WIDE = generator.GeneratorConfig(length_km=(5.0, 80.0), stretch_km=(0.5, 6.0), max_slope=0.035, zones=(0, 14),
                                 zone_km=(0.05, 6.0), zone_gap_km=0.0, line_limits_kmh=(90.0, 100.0, 120.0, 140.0),
                                 zone_limits_kmh=(40.0, 50.0, 60.0, 70.0, 80.0, 90.0, 100.0, 110.0))


@pytest.mark.parametrize("seed", SEEDS)
def test_wide_ranges_drawn_line_limits_and_touching_zones(seed):
    """The wide ranges of configs/general.toml: each route's line limit is one of the listed ones,
    every zone lies below it, and zones never overlap (they may touch: zone_gap_km = 0)."""
    r = generator.generate_route(seed, WIDE)
    assert r.default_limit_kmh in WIDE.line_limits_kmh
    assert 5000 - 50 <= r.length_m <= 80000 + 50
    assert np.abs(r.slope).max() <= WIDE.max_slope + 1e-12
    assert len(r.zones) <= 14
    for z, nxt in zip(r.zones, r.zones[1:] + (None,)):
        assert z.limit_kmh in WIDE.zone_limits_kmh and z.limit_kmh < r.default_limit_kmh
        assert 0 <= z.start_m < z.end_m <= r.length_m
        if nxt is not None:
            assert z.end_m <= nxt.start_m
    again = generator.generate_route(seed, WIDE)
    assert again.zones == r.zones and again.default_limit_kmh == r.default_limit_kmh


def test_a_long_net_descent_is_lifted_above_sea_level():
    """Seed 874 865 of the wide ranges descends ~700 m; its heights are lifted, its slopes unchanged."""
    r = generator.generate_route(874_865, WIDE)
    assert r.elevation_m.min() >= 0.0 and r.elevation_m[0] - r.elevation_m.min() > 500.0
    assert np.abs(r.slope).max() <= WIDE.max_slope + 1e-12


def test_wide_ranges_use_every_line_limit_and_short_touching_zones():
    routes = [generator.generate_route(s, WIDE) for s in range(40)]
    assert {r.default_limit_kmh for r in routes} == set(WIDE.line_limits_kmh)
    gaps = [b.start_m - a.end_m for r in routes for a, b in zip(r.zones, r.zones[1:])]
    assert min(gaps) < 1000.0                                 # closer than the default 1 km gap
    assert min(z.end_m - z.start_m for r in routes for z in r.zones) < 500.0
    # the default gap keeps zones 1 km apart and 1 km from the ends
    for s in range(40):
        r = generator.generate_route(s)
        assert all(b.start_m - a.end_m >= 1000.0 - 1e-6 for a, b in zip(r.zones, r.zones[1:]))
        assert all(z.start_m >= 1000.0 - 1e-6 and z.end_m <= r.length_m - 1000.0 + 1e-6 for z in r.zones)


def test_a_mixture_draws_its_share_of_routes_from_the_wide_ranges():
    narrow = generator.InstanceDistribution()
    mixed = generator.InstanceDistribution(wide=WIDE, p_wide=0.5)
    only_wide = generator.InstanceDistribution(wide=WIDE, p_wide=1.0)
    rng = np.random.default_rng(3)
    limits = [generator.draw_instance(rng, generator.TRAIN_SEEDS, only_wide).route.default_limit_kmh
              for _ in range(12)]
    assert set(limits) > {90.0}                               # every route from the wide ranges
    rng = np.random.default_rng(4)
    wide_share = np.mean([generator.draw_instance(rng, generator.TRAIN_SEEDS, mixed).route.raw.meta["generator"]
                          ["line_limits_kmh"] != () for _ in range(60)])
    assert 0.3 < wide_share < 0.7
    # without a wide half the draws are those of the plain distribution (p_wide = 0 draws nothing extra)
    a = generator.draw_instance(np.random.default_rng(5), generator.TRAIN_SEEDS, narrow)
    b = generator.draw_instance(np.random.default_rng(5), generator.TRAIN_SEEDS,
                                generator.InstanceDistribution(wide=WIDE, p_wide=0.0))
    assert a.route.name == b.route.name and a.t_max_s == b.t_max_s and a.mass_kg == b.mass_kg
    with pytest.raises(ValueError, match="p_wide"):
        generator.InstanceDistribution(p_wide=0.5)
    with pytest.raises(ValueError, match="p_wide"):
        generator.InstanceDistribution(wide=WIDE, p_wide=1.5)
    with pytest.raises(ValueError, match="zone_gap_km"):
        generator.GeneratorConfig(zone_gap_km=-1.0)


HILLY = generator.GeneratorConfig(length_km=(8.0, 40.0), stretch_km=(0.3, 3.0), p_level=0.15, max_slope=0.04,
                                  smooth_sigma_m=200.0, zones=(0, 20), zone_km=(0.1, 3.0), zone_gap_km=0.0,
                                  line_limits_kmh=(100.0, 120.0, 140.0),
                                  zone_limits_kmh=(40.0, 50.0, 60.0, 70.0, 80.0, 90.0, 100.0, 110.0, 120.0))


def test_a_third_family_draws_its_share_and_leaves_the_two_family_draws_alone():
    """configs/general_hilly.toml's mixture: one uniform draw picks defaults / wide / hilly in their
    shares; with p_hilly = 0 every draw is that of the two-family mixture (older configs' training and
    validation instances are unchanged)."""
    three = generator.InstanceDistribution(wide=WIDE, p_wide=0.35, hilly=HILLY, p_hilly=0.3)
    rng = np.random.default_rng(6)
    fams = [generator.draw_instance(rng, generator.TRAIN_SEEDS, three).route.raw.meta["generator"]["max_slope"]
            for _ in range(200)]
    shares = {m: fams.count(m) / len(fams) for m in (0.017, 0.035, 0.04)}
    assert set(fams) == set(shares) and all(abs(shares[m] - p) < 0.1 for m, p in
                                              zip((0.017, 0.035, 0.04), (0.35, 0.35, 0.3))), shares
    hilly_routes = [generator.draw_instance(np.random.default_rng(k), generator.TRAIN_SEEDS,
                                            generator.InstanceDistribution(hilly=HILLY, p_hilly=1.0)).route
                    for k in range(12)]
    for r in hilly_routes:                                   # the family's documented ranges
        assert 8000 - 50 <= r.length_m <= 40000 + 50 and np.abs(r.slope).max() <= 0.04 + 1e-12
        assert r.default_limit_kmh in HILLY.line_limits_kmh and len(r.zones) <= 20
    two = generator.InstanceDistribution(wide=WIDE, p_wide=0.5)
    for k in range(8):
        a = generator.draw_instance(np.random.default_rng(k), generator.TRAIN_SEEDS, two)
        b = generator.draw_instance(np.random.default_rng(k), generator.TRAIN_SEEDS,
                                    generator.InstanceDistribution(wide=WIDE, p_wide=0.5, hilly=HILLY, p_hilly=0.0))
        assert (a.route.name, a.t_max_s, a.mass_kg) == (b.route.name, b.t_max_s, b.mass_kg)
        assert a.route.raw.meta["generator"] == b.route.raw.meta["generator"]
    with pytest.raises(ValueError, match="p_hilly"):
        generator.InstanceDistribution(p_hilly=0.3)
    with pytest.raises(ValueError, match="p_hilly"):
        generator.InstanceDistribution(wide=WIDE, p_wide=0.8, hilly=HILLY, p_hilly=0.3)
    with pytest.raises(ValueError, match="line_limits_kmh"):
        generator.GeneratorConfig(line_limits_kmh=(40.0,))


def test_a_grade_trend_makes_lines_that_descend_or_climb_throughout():
    """trend_slope shifts every stretch of a route by one drawn grade: net grades spread to about the
    trend's range, slopes stay bounded, and trend_slope = 0 leaves the routes exactly as they were."""
    import dataclasses
    trend = dataclasses.replace(WIDE, trend_slope=0.01)
    net = []
    for s in range(60):
        r = generator.generate_route(s, trend)
        assert np.abs(r.slope).max() <= trend.max_slope + 1e-12
        assert r.elevation_m.min() >= 0.0
        net.append((r.elevation_m[-1] - r.elevation_m[0]) / r.length_m)
    plain = [(lambda r: (r.elevation_m[-1] - r.elevation_m[0]) / r.length_m)(generator.generate_route(s, WIDE))
             for s in range(60)]
    net, plain = np.asarray(net), np.asarray(plain)
    assert np.abs(net).mean() > 1.5 * np.abs(plain).mean()    # the trend dominates the net grade
    assert net.min() < -0.007 and net.max() > 0.007 and np.abs(net).max() <= 0.01 + 0.035
    # no trend (the default): not even a draw, so the benchmark's test routes are those generated before
    # the field existed (values recorded with the generator of commit 51ad9c8)
    for seed, length_m, end_m, total_m, first_zone in [(0, 195150.0, 386.607053, 1100211.884, (131371.3, 70.0)),
                                                       (2_000_000, 26600.0, 157.046009, 91886.753, (1536.9, 80.0)),
                                                       (2_000_049, 164550.0, 748.641883, 1636203.62, (11254.2, 80.0))]:
        r = generator.generate_route(seed)
        assert r.length_m == length_m and (r.zones[0].start_m, r.zones[0].limit_kmh) == first_zone
        assert r.elevation_m[-1] == pytest.approx(end_m, abs=1e-5)
        assert r.elevation_m.sum() == pytest.approx(total_m, abs=1e-2)
    with pytest.raises(ValueError, match="trend_slope"):
        generator.GeneratorConfig(trend_slope=0.05)
    with pytest.raises(ValueError, match="trend_slope"):
        generator.GeneratorConfig(trend_slope=-0.01)


@pytest.mark.parametrize("length_km", [0.5, 3.0, 3.25, 5.0])
def test_routes_shorter_than_the_smoothing_kernel_build_and_keep_a_constant_slope(length_km):
    """The 400 m Gaussian spans 4 sigma either side (3.25 km): shorter routes once came out with more
    heights than grid points.  Now every length builds, and a constant slope stays exactly constant
    (the kernel is renormalised at the ends)."""
    r = generator.generate_route(7, generator.GeneratorConfig(length_km=(length_km, length_km)))
    assert r.length_m == pytest.approx(1000.0 * length_km) and r.elevation_m.size == r.raw.distance_m.size
    assert np.abs(r.slope).max() <= 0.017 + 1e-12
    flat = generator._gaussian_smooth(np.full(int(length_km * 20), 0.012), 8.0)
    np.testing.assert_allclose(flat, 0.012, rtol=1e-12)
