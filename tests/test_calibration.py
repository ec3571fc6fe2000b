"""Resistance-parameter estimation (thesis 2.2, 3.3, Eq. 18) against independent truths.

* recovery of known parameters: noise-free recordings made with parameters on the
  grid (exact optimum, error ~0) and the shipped noisy recording (within a grid step);
* the noise level: the reset-mode error at the optimum lies in the band the noise model
  predicts;
* a plain per-pair, per-step loop over :func:`trainlib.physics.exit_speed` (the numpy
  reference solver) with hand-built steps equals the batched grid;
* input checks name the file and the row.
"""
from __future__ import annotations

import importlib.util
import io
import json
import math
import sys
from contextlib import redirect_stdout
from pathlib import Path

import numpy as np
import pytest

from trainlib import calibration as C
from trainlib.physics import TrainParams, exit_speed
from trainlib.readers import default_route
from trainlib.route import RawRoute, SpeedZone, build_route

ROOT = Path(__file__).resolve().parents[1]
RECORDING = ROOT / "data" / "kybartai_paneriai" / "recorded_trip.csv"
MU_STEP, CD_STEP = 0.00025, 0.05
SIGMA = 0.2                      # speed-sensor noise of the shipped recording (its metadata says so too)


def _load_generator():
    """``data/kybartai_paneriai/make_recorded_trip.py``: the synthetic-recording generator, beside its data."""
    spec = importlib.util.spec_from_file_location("make_recorded_trip", RECORDING.parent / "make_recorded_trip.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod                  # its dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


GEN = _load_generator()


def synthetic_route(n: int = 160, length_m: float = 64_000.0, seed: int = 11):
    """An irregularly sampled hilly route with three slower zones (not the default route)."""
    rng = np.random.default_rng(seed)
    gaps = rng.uniform(0.6, 1.4, n - 1)
    x = np.concatenate([[0.0], np.cumsum(gaps)])
    x *= length_m / x[-1]
    h = 90 + 18 * np.sin(x / 7000.0) + 9 * np.sin(x / 2300.0 + 1.0) + rng.normal(0, 2.0, n)
    zones = tuple(SpeedZone(a * length_m, b * length_m, kmh)
                  for a, b, kmh in ((0.19, 0.23, 60.0), (0.47, 0.49, 50.0), (0.78, 0.84, 70.0)))
    return build_route(RawRoute("synthetic", "<test>", x, h, zones=zones))


@pytest.fixture(scope="module")
def route():
    return synthetic_route()


@pytest.fixture(scope="module")
def noise_free(route):
    """Parameters ON the grid, no noise: the grid must find them exactly."""
    rec, v_true, meta = GEN.synthesize_recording(route, 0.003, 0.7, seed=5, noise_mps=0.0)
    return rec, v_true, C.grid_search(route, rec, progress=False)


@pytest.fixture(scope="module")
def default():
    r = default_route()
    rec = C.load_recording(RECORDING, route=r)
    return r, rec, C.grid_search(r, rec, progress=False)


def test_thesis_grid():
    mu, cd = C.thesis_mu_grid(), C.thesis_cd_grid()
    assert mu.size == 17 and cd.size == 29 and mu.size * cd.size == 493
    assert mu[0] == pytest.approx(0.001) and mu[-1] == pytest.approx(0.005)
    assert cd[0] == pytest.approx(0.1) and cd[-1] == pytest.approx(1.5)
    np.testing.assert_allclose(np.diff(mu), 0.00025, rtol=1e-9)
    np.testing.assert_allclose(np.diff(cd), 0.05, rtol=1e-9)


def test_noise_free_on_grid_is_exact(noise_free):
    rec, _, res = noise_free
    assert res.surface_reset_mps.shape == (17, 29) and res.surface_accumulated_mps.shape == (17, 29)
    assert (res.mu, res.cd) == (pytest.approx(0.003), pytest.approx(0.7))
    assert (res.mu_accumulated, res.cd_accumulated) == (pytest.approx(0.003), pytest.approx(0.7))
    assert res.rmse_reset_mps < 1e-8 and res.rmse_accumulated_mps < 1e-8
    # every other pair is measurably worse: the optimum is unique
    others = np.sort(res.surface_reset_mps.ravel())[1:]
    assert others.min() > 1e-4
    assert np.sort(res.surface_accumulated_mps.ravel())[1] > 1e-3
    assert res.n_scored == rec.n_segments - int(rec.braking[:-1].sum())


def test_braking_segments_break_the_physics(route, noise_free):
    """Braking is an unrecorded extra deceleration: the braking-free simulation ends too fast there."""
    rec, v_true, _ = noise_free
    brk = np.flatnonzero(rec.braking_segments)
    ok = np.flatnonzero(~rec.braking_segments)
    assert brk.size >= 3
    v = C.reset_end_speeds(route, rec, 0.003, 0.7, segments=np.arange(rec.n_segments))[0]
    np.testing.assert_allclose(v[ok], v_true[ok + 1], atol=1e-8)
    assert np.all(v[brk] - v_true[brk + 1] > 0.1)
    assert np.all(rec.power_kw[brk] == 0)


def test_driver_is_realistic(route, noise_free):
    rec, v_true, _ = noise_free
    p = rec.power_kw[:-1]
    assert set(np.unique(p)) <= set(TrainParams().power_levels_kw)
    assert np.unique(p).size >= 5                         # many notches used
    changes = np.flatnonzero(np.diff(p) != 0)
    assert changes.size >= 10                             # the notch changes along the route
    runs = np.diff(np.concatenate([[0], changes + 1, [p.size]]))
    assert np.median(runs) >= 2                           # and is held over stretches
    limit = np.minimum(route.speed_limit_mps, TrainParams().max_speed_mps)
    assert np.all(v_true <= np.interp(rec.distance_m, route.x_m, limit) + 1e-6)
    assert np.median(v_true) > 8.0                        # a train that actually runs


def test_synthesis_is_seeded(route):
    a = GEN.synthesize_recording(route, 0.0025, 0.9, seed=1)[0]
    b = GEN.synthesize_recording(route, 0.0025, 0.9, seed=1)[0]
    c = GEN.synthesize_recording(route, 0.0025, 0.9, seed=2)[0]
    np.testing.assert_array_equal(a.speed_mps, b.speed_mps)
    np.testing.assert_array_equal(a.power_kw, b.power_kw)
    assert not np.array_equal(a.speed_mps, c.speed_mps)


def _reference_steps(route, x0, x1):
    """Steps from x0 to x1 built by hand: the route grid points strictly inside, plus both ends."""
    g = route.x_m[(route.x_m > x0 + 1e-6) & (route.x_m < x1 - 1e-6)]
    x = np.concatenate([[x0], g, [x1]])
    h = route.height_at(x)
    mid = 0.5 * (x[:-1] + x[1:])
    # the step limit: the lowest zone limit overlapping the step (the route's own rule)
    lim = np.full(mid.size, route.default_limit_kmh / 3.6)
    for z in route.zones:
        over = (x[:-1] < z.end_m) & (x[1:] > z.start_m)
        lim = np.where(over, np.minimum(lim, z.limit_kmh / 3.6), lim)
    return np.diff(x), np.diff(h), np.minimum(lim, TrainParams().max_speed_mps)


def _reference_rmse(route, rec, mu, cd):
    """Plain loops: per pair, per segment, per step with the numpy solver ``exit_speed``."""
    p = TrainParams()
    geo = [_reference_steps(route, rec.distance_m[i], rec.distance_m[i + 1]) for i in range(rec.n_segments)]
    scored = ~rec.braking[:-1]
    reset_sq, acc_sq, n = 0.0, 0.0, 0
    v_acc = max(rec.speed_mps[0], p.v_floor_mps)
    for i, (ds, dh, vmax) in enumerate(geo):
        v = max(rec.speed_mps[i], p.v_floor_mps)
        w = v_acc
        for k in range(ds.size):
            v = float(exit_speed(v, rec.power_kw[i] * 1e3, ds[k], dh[k], vmax[k], p.mass_kg, mu, cd, p.area_m2))
            w = float(exit_speed(w, rec.power_kw[i] * 1e3, ds[k], dh[k], vmax[k], p.mass_kg, mu, cd, p.area_m2))
        if scored[i]:
            reset_sq += (rec.speed_mps[i + 1] - v) ** 2
            acc_sq += (rec.speed_mps[i + 1] - w) ** 2
            n += 1
            v_acc = w
        else:                    # after a braking segment the simulation restarts from the record
            v_acc = max(rec.speed_mps[i + 1], p.v_floor_mps)
    return math.sqrt(reset_sq / n), math.sqrt(acc_sq / n)


def test_batched_grid_equals_plain_loop():
    r = synthetic_route(n=60, length_m=24_000.0, seed=3)
    rec = GEN.synthesize_recording(r, 0.0025, 0.9, seed=4, driver=GEN.DriverConfig(n_signal_stops=2,
                                                                             first_event_m=3000.0))[0]
    assert rec.braking_segments.sum() >= 1
    mu_grid, cd_grid = np.array([0.0015, 0.0025, 0.004]), np.array([0.3, 1.2])
    res = C.grid_search(r, rec, mu_grid=mu_grid, cd_grid=cd_grid, progress=False)
    for i, mu in enumerate(mu_grid):
        for j, cd in enumerate(cd_grid):
            ref_reset, ref_acc = _reference_rmse(r, rec, mu, cd)
            assert res.surface_reset_mps[i, j] == pytest.approx(ref_reset, abs=1e-7)
            assert res.surface_accumulated_mps[i, j] == pytest.approx(ref_acc, abs=1e-7)


def test_shipped_recording_recovers_truth(default):
    """The shipped noisy recording: optimum within one grid step of the true pair (metadata)."""
    _, rec, res = default
    mu_t, cd_t = res.truth()
    assert (mu_t, cd_t) == (rec.meta["true_params"]["mu"], rec.meta["true_params"]["cd"])
    assert (mu_t, cd_t) != (0.0032, 0.8)                  # not the thesis's published pair
    # accumulated mode: both coordinates within one grid step
    assert abs(res.mu_accumulated - mu_t) <= MU_STEP + 1e-12
    assert abs(res.cd_accumulated - cd_t) <= CD_STEP + 1e-12
    # reset mode (the thesis's criterion): mu within one step; C_d within one step on this seeded
    # recording (at 0.2 m/s noise that is not guaranteed: reset mode determines C_d poorly, see the
    # likelihood-ratio check below, which is the robust statement)
    assert abs(res.mu - mu_t) <= MU_STEP + 1e-12
    assert abs(res.cd - cd_t) <= CD_STEP + 1e-12


def test_truth_inside_confidence_region(default):
    """Gaussian noise: N ln(SSE(true)/SSE(min)) = 2 N ln(RMSE(true)/RMSE(min)) is ~chi2(2), so the
    truth lies in the 99 % likelihood-ratio region (9.21)."""
    _, rec, res = default
    mu_t, cd_t = res.truth()
    i = int(np.argmin(np.abs(res.mu_grid - mu_t)))
    j = int(np.argmin(np.abs(res.cd_grid - cd_t)))
    assert res.mu_grid[i] == pytest.approx(mu_t) and res.cd_grid[j] == pytest.approx(cd_t)
    n = res.n_scored
    for surf in (res.surface_reset_mps, res.surface_accumulated_mps):
        stat = 2 * n * math.log(surf[i, j] / surf.min())
        assert stat <= 9.21
    # and the thesis's published pair lies outside the 99.9 % region (13.8) in both modes
    k, m = int(np.argmin(np.abs(res.mu_grid - 0.0032))), int(np.argmin(np.abs(res.cd_grid - 0.8)))
    for surf in (res.surface_reset_mps, res.surface_accumulated_mps):
        assert 2 * n * math.log(surf[k, m] / surf.min()) > 13.8


def test_reset_error_is_the_noise_level(default):
    """Reset residual = e_end - f' e_start with 0 <= f' <= ~1 (f' = dv_end/dv_start): with
    independent noise sigma at both ends, sigma <= RMSE <= sqrt(2) sigma (+ sampling, ~4 %)."""
    _, rec, res = default
    assert rec.meta["noise_mps"] == SIGMA
    assert SIGMA <= res.rmse_reset_mps <= 1.1 * math.sqrt(2) * SIGMA
    # accumulated mode carries no start noise except at chain starts: about sigma
    assert 0.85 * SIGMA <= res.rmse_accumulated_min_mps <= 1.3 * SIGMA


def test_shipped_recording_matches_its_script():
    """The CSV is what the seeded script makes on the current default route (and has its format)."""
    r = default_route()
    rec, _, meta = GEN.make(r)
    shipped = C.load_recording(RECORDING, route=r)
    assert shipped.n_points == r.raw.distance_m.size == 434
    np.testing.assert_allclose(shipped.distance_m, r.raw.distance_m, atol=1e-5)
    np.testing.assert_allclose(shipped.speed_mps, rec.speed_mps, atol=1e-5)
    np.testing.assert_array_equal(shipped.power_kw, rec.power_kw)
    np.testing.assert_array_equal(shipped.braking, rec.braking)
    saved = json.loads(RECORDING.with_suffix(".json").read_text())
    assert saved["true_params"] == meta["true_params"] and saved["seed"] == meta["seed"]
    assert "SYNTHETIC" in saved["description"]
    header = RECORDING.read_text().splitlines()[0].split(",")
    assert header == list(C.REQUIRED_COLUMNS)
    assert 0 < shipped.braking[:-1].sum() < 0.1 * shipped.n_segments


def test_refine_recovers_off_grid_truth(route):
    """Off-grid truth, no noise: the grid cannot hit it, the continuous refinement does."""
    rec = GEN.synthesize_recording(route, 0.0029, 0.65, seed=6, noise_mps=0.0)[0]
    res = C.grid_search(route, rec, progress=False)
    assert res.rmse_accumulated_min_mps > 1e-3
    ref = C.refine(route, rec, res, mode="accumulated")
    assert ref.mu == pytest.approx(0.0029, abs=2e-7)
    assert ref.cd == pytest.approx(0.65, abs=2e-3)
    assert ref.rmse_mps < 1e-5 < ref.start_rmse_mps


def test_to_frame(noise_free):
    _, _, res = noise_free
    df = res.to_frame()
    assert len(df) == 493
    row = df[(np.isclose(df.mu, 0.003)) & (np.isclose(df.cd, 0.7))]
    assert len(row) == 1 and row.rmse_reset_mps.iloc[0] == res.rmse_reset_mps
    i, j = 4, 10
    sel = df[np.isclose(df.mu, res.mu_grid[i]) & np.isclose(df.cd, res.cd_grid[j])]
    assert sel.rmse_accumulated_mps.iloc[0] == res.surface_accumulated_mps[i, j]


def _rec(n=5, braking=None):
    x = np.arange(n) * 400.0
    return C.Recording(x, np.full(n, 15.0), np.full(n, 800.0),
                       np.zeros(n, bool) if braking is None else braking, source="t.csv")


def test_refuses_braking_only_and_one_segment(route):
    with pytest.raises(ValueError, match=r"t.csv: only 0 of 4 segments are free of braking"):
        C.grid_search(route, _rec(braking=np.ones(5, bool)), progress=False)
    with pytest.raises(ValueError, match=r"t.csv: a recording needs at least two segments.*1 segment"):
        C.grid_search(route, _rec(n=2), progress=False)
    with pytest.raises(ValueError, match="braking"):
        C.refine(route, _rec(braking=np.array([True, True, True, False, False])), (0.003, 0.7))


def _write(tmp_path, text, name="rec.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


GOOD = "distance_m,speed_mps,power_kw,braking\n0,10,800,False\n400,11,800,false\n800,11.5,600,1\n1200,11,0,0\n"


def test_loader_reads_good_file(tmp_path, route):
    rec = C.load_recording(_write(tmp_path, GOOD), route=route)
    np.testing.assert_array_equal(rec.distance_m, [0, 400, 800, 1200])
    np.testing.assert_array_equal(rec.braking, [False, False, True, False])
    out = tmp_path / "round.csv"
    rec.to_csv(out)
    back = C.load_recording(out)
    np.testing.assert_array_equal(back.speed_mps, rec.speed_mps)
    np.testing.assert_array_equal(back.braking, rec.braking)


@pytest.mark.parametrize("text, pattern", [
    ("distance_m,speed_mps,braking\n0,1,False\n", r"missing column\(s\) \['power_kw'\]"),
    (GOOD.replace("400,11,800", "400,,800"), r"line 3 \(data row 2\): speed_mps is missing"),
    (GOOD.replace("800,11.5", "800,nan"), r"line 4 \(data row 3\): speed_mps"),
    (GOOD.replace("1200,11,0", "1200,abc,0"), r"line 5 \(data row 4\): speed_mps 'abc' is not a finite number"),
    (GOOD.replace("800,11.5", "400,11.5"), r"line 4 \(data row 3\): distance_m must increase strictly"),
    (GOOD.replace("400,11,800", "400,11,-5"), r"line 3 \(data row 2\): power_kw -5.0 is negative"),
    (GOOD.replace("800,11.5", "800,-1"), r"line 4 \(data row 3\): speed_mps -1.0 is negative"),
    (GOOD.replace(",1\n", ",maybe\n"), r"line 4 \(data row 3\): braking 'maybe' is not a boolean"),
    (GOOD.replace("1200,11,0,0", "1200,11,0,"), r"line 5 \(data row 4\): braking missing"),
])
def test_loader_errors_name_file_and_row(tmp_path, text, pattern):
    p = _write(tmp_path, text)
    with pytest.raises(ValueError, match=pattern) as exc:
        C.load_recording(p)
    assert str(p) in str(exc.value)


def test_loader_refuses_distance_beyond_route(tmp_path, route):
    L = route.length_m
    p = _write(tmp_path, GOOD.replace("1200,11,0,0", f"{L + 10:.1f},11,0,0"))
    with pytest.raises(ValueError, match=rf"{p}: line 5 \(data row 4\): distance_m .* beyond the end of route"):
        C.load_recording(p, route=route)
    with pytest.raises(ValueError, match=r"line 5 \(data row 4\): distance_m .* beyond"):
        C.grid_search(route, C.load_recording(p), progress=False)
    with pytest.raises(ValueError, match="recording file not found"):
        C.load_recording(tmp_path / "nope.csv")


def test_recording_inside_the_route(route):
    """A recording that starts after 0 and ends before the route's end uses only its own stretch."""
    rec, v_true, _ = GEN.synthesize_recording(route, 0.003, 0.7, seed=5, noise_mps=0.0)
    sub = C.Recording(rec.distance_m[20:90], rec.speed_mps[20:90], rec.power_kw[20:90], rec.braking[20:90])
    res = C.grid_search(route, sub, mu_grid=[0.0025, 0.003, 0.0035], cd_grid=[0.6, 0.7, 0.8], progress=False)
    assert (res.mu, res.cd) == (pytest.approx(0.003), pytest.approx(0.7))
    assert res.rmse_reset_mps < 1e-8 and res.rmse_accumulated_mps < 1e-8


def test_cli_json(default):
    from trainlib.cli import main

    _, _, res = default
    buf = io.StringIO()
    with redirect_stdout(buf):
        assert main(["calibrate", "--json"]) == 0
    out = json.loads(buf.getvalue())
    for key in ("mu", "cd", "rmse_reset_mps", "rmse_accumulated_mps", "grid_seconds", "true_mu", "true_cd"):
        assert key in out
    assert (out["mu"], out["cd"]) == (res.mu, res.cd)
    assert out["rmse_reset_mps"] == pytest.approx(res.rmse_reset_mps, abs=1e-6)


def test_cli_bad_recording_exits_2(tmp_path, capsys):
    from trainlib.cli import main

    p = _write(tmp_path, GOOD.replace("400,11,800", "400,11,-5"))
    assert main(["calibrate", "--recording", str(p), "--json"]) == 2
    assert "line 3 (data row 2): power_kw" in capsys.readouterr().err


def test_error_surface_figure_shows_both_surfaces_and_marks_their_optima(default):
    import matplotlib.pyplot as plt

    from trainlib.plots.calibration import THESIS_PUBLISHED, plot_error_surface

    r, rec, res = default
    fig = plot_error_surface(res)
    ax_r, ax_a = fig.axes[0], fig.axes[1]                 # the colour bars come after the three panels
    for ax, surf in ((ax_r, res.surface_reset_mps), (ax_a, res.surface_accumulated_mps)):
        mesh = ax.collections[0]
        np.testing.assert_allclose(np.asarray(mesh.get_array()).reshape(surf.shape), surf)
        i, j = np.unravel_index(np.argmin(surf), surf.shape)
        star = next(ln for ln in ax.lines if ln.get_label().startswith("grid optimum"))
        assert star.get_xydata()[0] == pytest.approx([res.cd_grid[j], res.mu_grid[i] * 1e3])
        thesis = next(ln for ln in ax.lines if ln.get_label().startswith("thesis published"))
        assert thesis.get_xydata()[0] == pytest.approx([THESIS_PUBLISHED[1], THESIS_PUBLISHED[0] * 1e3])
    assert res.surface_reset_mps.min() == pytest.approx(res.rmse_reset_mps)
    plt.close(fig)


@pytest.mark.parametrize("mode", ["reset", "accumulated"])
def test_speed_comparison_figure_draws_the_given_speeds_and_shades_braking_segments(default, mode):
    import matplotlib.pyplot as plt

    from trainlib.plots.calibration import plot_speed_comparison

    r, rec, res = default
    if mode == "reset":
        v = C.reset_end_speeds(r, rec, res.mu, res.cd, res.params, segments=np.arange(rec.n_segments))[0]
    else:
        v = C.accumulated_speeds(r, rec, res.mu, res.cd, res.params)[0][1:]
    fig = plot_speed_comparison(r, rec, v, res.mu, res.cd, mode, res.params)
    ax, axr = fig.axes
    recorded, simulated = ax.lines[0], ax.lines[1]
    np.testing.assert_allclose(recorded.get_xydata(), np.column_stack([rec.distance_m / 1000, rec.speed_mps]))
    np.testing.assert_allclose(simulated.get_xydata(), np.column_stack([rec.distance_m[1:] / 1000, v]))
    scored = rec.scored_segments
    np.testing.assert_allclose(axr.lines[0].get_ydata(), (rec.speed_mps[1:] - v)[scored])
    assert len(ax.patches) == int((~scored).sum()) > 0                      # one shaded span per braking segment
    err = float(np.sqrt(np.mean((rec.speed_mps[1:][scored] - v[scored]) ** 2)))
    assert f"error {err:.3f} m/s over {int(scored.sum())} segments" in ax.get_title()
    if mode == "reset":
        assert err == pytest.approx(res.rmse_reset_mps, rel=1e-9)
    plt.close(fig)
    with pytest.raises(ValueError, match="one speed per segment"):
        plot_speed_comparison(r, rec, v[:-1], res.mu, res.cd, mode, res.params)


def test_standard_errors_match_monte_carlo(route):
    """The Gauss-Newton se of C_d (mu known) matches the spread of C_d fits over noise draws."""
    rec0, v_true, _ = GEN.synthesize_recording(route, 0.003, 0.7, seed=5, noise_mps=0.0)
    rng = np.random.default_rng(99)
    cd_grid = np.round(np.arange(0.2, 1.2001, 0.01), 6)
    fits, ses = [], []
    for _ in range(30):
        v = np.maximum(v_true + rng.normal(0.0, SIGMA, v_true.size), 0.0)
        rec = C.Recording(rec0.distance_m, v, rec0.power_kw, rec0.braking)
        err = C.accumulated_rmse(route, rec, np.full(cd_grid.size, 0.003), cd_grid, progress=False)
        k = int(np.clip(np.argmin(err), 1, cd_grid.size - 2))
        a, b, _ = np.polyfit(cd_grid[k - 1:k + 2], err[k - 1:k + 2] ** 2, 2)   # parabola through the minimum
        fits.append(-b / (2 * a))
        if len(ses) < 3:
            ses.append(C.standard_errors(route, rec, 0.003, 0.7, mode="accumulated")["se_cd_given_mu"])
    spread = float(np.std(fits, ddof=1))
    assert abs(np.mean(fits) - 0.7) < 3 * spread / math.sqrt(len(fits)) + 0.01
    assert 0.6 < spread / np.mean(ses) < 1.6
