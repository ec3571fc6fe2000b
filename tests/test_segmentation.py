"""Segmentation strategies of thesis 2.3 / 3.4 against analytic profiles and a loop reference."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from trainlib.physics import KMH
from trainlib.route import RawRoute, SpeedZone, build_route
from trainlib.segmentation import (Segmentation, lookahead_slopes, segment, slope_boundaries,
                                   speed_boundaries, synthetic_route)


def linear_route(breaks_m, slopes, zones=(), step=50.0):
    """Exact piecewise-linear profile (no smoothing): slope slopes[i] on [breaks[i], breaks[i+1]]."""
    b = np.asarray(breaks_m, float)
    h = np.concatenate([[100.0], 100.0 + np.cumsum(np.diff(b) * np.asarray(slopes, float))])
    raw = RawRoute("lin", "test", b, h, zones=tuple(zones), needs_smoothing=False)
    return build_route(raw, sigma_m=None, ds_m=step)


@pytest.fixture(scope="module")
def synth():
    return synthetic_route()


def test_fixed_and_equal_counts(synth):
    assert synth.length_m == pytest.approx(180_450.0)
    fx = segment(synth, "fixed")
    assert fx.n_segments == 31
    assert fx.lengths_m[-1] == pytest.approx(450.0)
    np.testing.assert_allclose(fx.lengths_m[:-1], 6000.0)
    eq = segment(synth, "equal")
    assert eq.n_segments == 31
    np.testing.assert_allclose(eq.lengths_m, 180_450.0 / 31)
    assert segment(synth, "equal", count=7).n_segments == 7
    assert set(fx.stage) == {"fixed"} and set(eq.stage) == {"equal"}


def test_slope_boundaries_analytic():
    # +0.005, flat, +0.004 (same direction: no boundary), -0.003 (boundary), +-0.001 wiggle
    # inside the band (nothing), +0.003 (boundary), -0.0025 (boundary)
    breaks = [0, 10_000, 20_000, 30_000, 40_000, 45_000, 50_000, 60_000, 70_000, 80_000]
    slopes = [0.005, 0.0, 0.004, -0.003, 0.001, -0.001, 0.003, 0.0, -0.0025]
    r = linear_route(breaks, slopes)
    b = slope_boundaries(r, 0.002)
    # the slope of the step ending at x_k belongs to x_k (Eq. 19): first step beyond the
    # opposite threshold is [30000, 30050] -> boundary at 30050
    np.testing.assert_allclose(b, [30_050.0, 50_050.0, 70_050.0])
    seg = segment(r, "slope")
    assert seg.n_segments == 4 and set(seg.stage) == {"slope"}
    np.testing.assert_allclose(seg.mean_slope[0], (0.005 * 1e4 + 0.004 * 1e4 - 0.003 * 50) / 30_050)
    # a threshold above every slope: no crossings at all
    assert slope_boundaries(r, 0.01).size == 0


def _loop_reference(route, thresh):
    """Thesis 2.3 read literally, one value at a time."""
    crossings = []
    prev = 0.0
    for k in range(1, route.x_m.size):
        s = (route.elevation_m[k] - route.elevation_m[k - 1]) / (route.x_m[k] - route.x_m[k - 1])
        if s > thresh and not prev > thresh:
            crossings.append((route.x_m[k], +1))
        elif s < -thresh and not prev < -thresh:
            crossings.append((route.x_m[k], -1))
        prev = s
    out, last = [], None
    for x, d in crossings:
        if last is not None and d != last:
            out.append(x)
        last = d
    return np.array(out)


def test_slope_boundaries_match_loop_reference(synth):
    for thresh in (0.001, 0.002, 0.003):
        np.testing.assert_allclose(slope_boundaries(synth, thresh), _loop_reference(synth, thresh))
        b = slope_boundaries(synth, thresh)
        assert b.size > 3
    # boundaries alternate: the track rises and falls between them
    b = np.concatenate([[0.0], slope_boundaries(synth, 0.002), [synth.length_m]])
    s = synth.slope
    x_end = synth.x_m[1:]
    for a, e in zip(b[1:-2], b[2:-1]):
        inside = s[(x_end >= a) & (x_end < e)]
        assert (inside > 0.002).any() != (inside < -0.002).any()


def test_speed_boundaries_zone_edges():
    zones = [SpeedZone(0.0, 2000.0, 60.0), SpeedZone(10_000.0, 12_000.0, 50.0),
             SpeedZone(12_000.0, 15_000.0, 50.0),          # touches the previous one, same limit
             SpeedZone(20_000.0, 22_500.0, 70.0), SpeedZone(22_500.0, 25_000.0, 40.0),
             SpeedZone(28_000.0, 30_000.0, 60.0)]          # ends at the route end
    r = linear_route([0, 30_000], [0.0], zones)
    np.testing.assert_allclose(speed_boundaries(r), [2000, 10_000, 15_000, 20_000, 22_500, 25_000, 28_000])
    seg = segment(r, "speed")
    np.testing.assert_allclose(seg.speed_limit_mps * 3.6, [60, 90, 50, 90, 70, 40, 90, 60])
    # a segment's limit is the minimum inside: the fixed cut 6000..12000 holds 90 and 50 km/h
    fx = segment(r, "fixed")
    np.testing.assert_allclose(fx.speed_limit_mps * 3.6, [60, 50, 50, 40, 40])


def test_combined_stages(synth):
    sp = segment(synth, "speed").interior_m
    sl = segment(synth, "slope").interior_m
    comb = segment(synth, "combined")
    c = comb.counts()
    assert c["speed"] == sp.size and c["slope"] == np.setdiff1d(sl, sp).size
    assert comb.lengths_m.max() <= 6000.0 + 1e-9
    base = np.union1d(sp, sl)
    full = np.concatenate([[0.0], base, [synth.length_m]])
    parts = np.ceil(np.diff(full) / 6000.0 - 1e-12).astype(int)
    assert c["split"] == int((parts - 1).sum())
    assert comb.n_segments == full.size - 1 + c["split"]
    # each original segment is cut into equal parts
    for a, e, k in zip(full[:-1], full[1:], parts):
        inside = comb.boundaries_m[(comb.boundaries_m >= a - 1e-9) & (comb.boundaries_m <= e + 1e-9)]
        assert inside.size == k + 1
        np.testing.assert_allclose(np.diff(inside), (e - a) / k)
    st = np.array(comb.stage)
    np.testing.assert_allclose(np.sort(comb.interior_m[st == "speed"]), np.sort(sp))


def test_features_on_linear_profile():
    r = linear_route([0, 9000, 18_000], [0.003, -0.006], [SpeedZone(4000.0, 5000.0, 40.0)])
    seg = Segmentation(r, "manual", np.array([0.0, 6000.0, 18_000.0]), ("fixed",))
    np.testing.assert_allclose(seg.mean_slope, [0.003, (0.003 * 3000 - 0.006 * 9000) / 12000])
    np.testing.assert_allclose(seg.third_slopes[0], [0.003] * 3)
    np.testing.assert_allclose(seg.third_slopes[1], [0.003 * 3 / 4 - 0.006 / 4, -0.006, -0.006])
    np.testing.assert_allclose(seg.speed_limit_mps, [40 * KMH, 90 * KMH])
    # lookahead: windows of 2 km; the profile is flat past the end
    la = lookahead_slopes(r, 7000.0, 4, 2000.0)
    np.testing.assert_allclose(la, [(0.003 * 2000 - 0.006 * 0) / 2000 * 1.0, -0.006, -0.006, -0.006])
    la = lookahead_slopes(r, 15_000.0, 3, 2000.0)
    np.testing.assert_allclose(la, [-0.006, -0.006 / 2, 0.0])
    assert lookahead_slopes(r, np.array([[0.0, 1.0]]), 5).shape == (1, 2, 5)
    with pytest.raises(ValueError, match="stage"):
        Segmentation(r, "manual", np.array([0.0, 6000.0, 18_000.0]), ())
    with pytest.raises(ValueError, match="boundar"):
        Segmentation(r, "manual", np.array([0.0, 7000.0, 6000.0, 18_000.0]), ("fixed", "fixed"))
    with pytest.raises(ValueError, match="strategy"):
        segment(r, "nonsense")


def test_noise_seeded_ordered_and_gaussian(synth):
    comb = segment(synth, "combined")
    a = comb.with_noise(np.random.default_rng(3))
    b = comb.with_noise(np.random.default_rng(3))
    np.testing.assert_array_equal(a.boundaries_m, b.boundaries_m)
    assert a.stage == comb.stage and a.n_segments == comb.n_segments
    assert a.boundaries_m[0] == 0 and a.boundaries_m[-1] == synth.length_m
    fx = segment(synth, "fixed")
    offs = np.concatenate([fx.with_noise(np.random.default_rng(s)).interior_m - fx.interior_m
                           for s in range(200)])
    assert abs(offs.mean()) < 0.25 and offs.std() == pytest.approx(5.0, rel=0.05)
    # two boundaries 2 m apart stay ordered (resampled, never swapped) and near their places
    close = Segmentation(synth, "manual", np.array([0.0, 1000.0, 1002.0, synth.length_m]), ("speed", "slope"))
    for s in range(50):
        n = close.with_noise(np.random.default_rng(s))
        assert np.all(np.diff(n.boundaries_m) >= 1.0)
        assert np.all(np.abs(n.interior_m - close.interior_m) < 40)


def test_cli_segment_json(capsys):
    from trainlib.cli import main

    assert main(["segment", "--strategy", "fixed", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    b = np.array(out["boundaries_m"])
    assert out["n_segments"] == b.size - 1 == out["counts"]["segments"]
    assert math.isclose(b[-1], out["length_m"])
    assert np.all(np.diff(b[:-1]) == 6000.0)


def test_segmentation_plot_puts_one_dot_per_boundary_on_the_profile_coloured_by_stage(synth):
    import matplotlib.pyplot as plt
    from matplotlib.colors import to_rgba

    from trainlib.plots.segmentation import STAGE_COLOURS, plot_segmentation, plot_slope_crossings
    from trainlib.segmentation import slope_crossings

    seg = segment(synth, "combined")
    fig = plot_segmentation(seg)
    ax = fig.axes[0]
    np.testing.assert_allclose(ax.lines[0].get_xydata(), np.column_stack([synth.x_m / 1000, synth.elevation_m]))
    stages = np.array(seg.stage)
    dots = ax.collections
    assert sum(len(c.get_offsets()) for c in dots) == seg.n_segments - 1 == len(seg.interior_m)
    for c in dots:
        stage, count = c.get_label().split(" (")
        m = stages == stage
        assert int(count.rstrip(")")) == m.sum() == len(c.get_offsets())
        np.testing.assert_allclose(c.get_offsets(), np.column_stack([seg.interior_m[m] / 1000,
                                                                     synth.height_at(seg.interior_m[m])]))
        assert tuple(c.get_facecolor()[0]) == pytest.approx(to_rgba(STAGE_COLOURS[stage]))
    limits = fig.axes[1].lines[0]                              # the speed limit on the twin axis
    np.testing.assert_allclose(limits.get_ydata(), synth.speed_limit_mps * 3.6)
    plt.close(fig)
    fig = plot_segmentation(seg, show_limits=False)
    assert len(fig.axes) == 1
    plt.close(fig)
    x_c, d_c = slope_crossings(synth, 0.002)
    fig = plot_slope_crossings(synth, 0.002, (x_c, d_c))
    ax = fig.axes[0]
    assert [ln.get_label() for ln in ax.lines if not ln.get_label().startswith("_")] == \
        ["slope h' (Eq. 19)", "crossing, dir +1", "crossing, dir -1"]
    up, down = ax.lines[-2], ax.lines[-1]
    np.testing.assert_allclose(up.get_xdata(), x_c[d_c > 0] / 1000)
    np.testing.assert_allclose(down.get_xdata(), x_c[d_c < 0] / 1000)
    assert len(up.get_xdata()) + len(down.get_xdata()) == len(x_c)
    plt.close(fig)
