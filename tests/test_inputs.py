"""Strict inputs (issue 11): every number a command takes is range-checked, every user error is one
line with exit 2, JSON output is strict, smoothing memory is O(points), the punctual heuristic is
punctual.

Independent truths: the file's own text (rows and fields named in the messages), meridian arcs for
lengths, the dense Nadaraya-Watson sum (Eqs. 8-9 over every point) for the windowed one, a full-power
trip for "the fastest trip", and tracemalloc for memory.
"""
from __future__ import annotations

import glob
import json
import math
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from trainlib import baselines, calibration, route as R, segmentation
from trainlib.cli import main as cli
from trainlib.physics import TrainParams, simulate_trip
from trainlib.readers import default_route, load_route, read_route

REPO = Path(__file__).resolve().parents[1]
TRACKS = sorted(glob.glob(str(REPO / "data" / "ttobench" / "tracks" / "*.json")))
PARAMS = TrainParams()


def one_line_error(capsys, argv, *parts) -> str:
    """Run the command in-process: exit 2, one stderr line starting with 'error:' that holds every part."""
    rc = cli(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    assert err.startswith("error:"), err
    for p in parts:
        assert str(p) in err, (p, err)
    return err


def points_csv(path: Path, lat, lon=None, ele=None) -> Path:
    lon = [24.0] * len(lat) if lon is None else lon
    ele = [100.0] * len(lat) if ele is None else ele
    path.write_text("lat,lon,elevation_m\n" + "".join(f"{a},{b},{c}\n" for a, b, c in zip(lat, lon, ele)))
    return path


LAT = [54.0 + 0.006 * k for k in range(21)]          # a 13.3 km meridian


# ---------------------------------------------------------------------------------------------
# routes: heights, gradients, speed limits, lengths, doubling back


def test_height_out_of_range_names_row(tmp_path, capsys):
    p = points_csv(tmp_path / "h.csv", LAT, ele=[100.0] * 5 + [1e300] + [100.0] * 15)
    with pytest.raises(ValueError, match=r"h\.csv: line 7 \(data row 6\): elevation 1e\+300 m"):
        read_route(p)
    one_line_error(capsys, ["simulate", "--route", str(p), "--json"], p, "line 7", "outside the accepted range")


def test_every_shipped_route_passes_the_range_checks():
    for path in [R.DEFAULT_ROUTE_DIR] + TRACKS:
        r = load_route(path)
        assert np.isfinite(r.elevation_m).all() and r.length_m >= R.MIN_ROUTE_LENGTH_M
        assert np.abs(r.slope).max() <= R.MAX_GRADIENT


def ttobench_variant(tmp_path, change) -> Path:
    doc = json.loads(Path(TRACKS[0]).read_text())
    change(doc)
    p = tmp_path / "t.json"
    p.write_text(json.dumps(doc))
    return p


@pytest.mark.parametrize("change, parts", [
    (lambda d: d["gradients"]["values"][0].__setitem__(1, 1e6), ("gradients.values[0]", "1e+06 permil")),
    (lambda d: d["stops"]["values"].__setitem__(-1, 1e300), ("stops.values[", "1e+300 m")),
    (lambda d: d["speed limits"]["values"][0].__setitem__(1, 5000), ("speed limits.values[0]", "5000 km/h")),
    (lambda d: d.__setitem__("altitude", {"unit": "m", "value": 1e5}), ("altitude.value", "100000 m")),
])
def test_ttobench_ranges_name_the_field(tmp_path, capsys, change, parts):
    p = ttobench_variant(tmp_path, change)
    with pytest.raises(ValueError) as info:
        read_route(p)
    assert str(p) in str(info.value) and all(s in str(info.value) for s in parts), str(info.value)
    one_line_error(capsys, ["route", "--route", str(p)], p, parts[0])


def test_point_repeated_later_is_refused(tmp_path):
    lat = LAT[:10] + [LAT[5]] + LAT[10:]
    p = points_csv(tmp_path / "back.csv", lat)
    with pytest.raises(ValueError, match=r"back\.csv: line 12 \(data row 11\): repeats the point of line 7 "
                                         r"\(data row 6\).*doubles back"):
        read_route(p)


def test_out_of_order_points_are_refused(tmp_path):
    lat = list(LAT)
    lat[7], lat[8] = lat[8], lat[7]
    p = points_csv(tmp_path / "order.csv", lat)
    with pytest.raises(ValueError, match=r"order\.csv: line 9 \(data row 8\): the track turns by 180 degrees"):
        read_route(p)


def test_gpx_doubling_back_is_refused(tmp_path):
    pts = [(54.0, 24.0), (54.01, 24.0), (54.005, 24.0001), (54.02, 24.0)]
    body = "".join(f'<trkpt lat="{a}" lon="{b}"><ele>10</ele></trkpt>' for a, b in pts)
    p = tmp_path / "t.gpx"
    p.write_text(f"<gpx><trk><trkseg>{body}</trkseg></trk></gpx>")
    with pytest.raises(ValueError, match=r"t\.gpx: trkpt 2: the track turns by"):
        read_route(p)


def test_curved_track_is_accepted(tmp_path):
    """A 90-degree curve drawn with points every 1 degree of heading: no turn above 1 degree."""
    th = np.radians(np.arange(0, 91))
    lat, lon = 54.0 + 0.02 * np.sin(th), 24.0 + 0.02 * (1 - np.cos(th)) / math.cos(math.radians(54.0))
    raw = read_route(points_csv(tmp_path / "curve.csv", lat.tolist(), lon.tolist()))
    assert raw.length_m == pytest.approx(R.EARTH_RADIUS_M * math.radians(0.02) * math.pi / 2, rel=2e-3)


def test_micrometre_route_is_refused(tmp_path, capsys):
    p = points_csv(tmp_path / "micro.csv", [54.0, 54.0 + 1e-10])
    with pytest.raises(ValueError, match=r"micro\.csv: the route is 1\.1\d*e-05 m long; at least 100 m"):
        load_route(p)
    one_line_error(capsys, ["route", "--route", str(p)], p, "at least 100 m")


def test_steep_profile_is_refused(tmp_path):
    p = points_csv(tmp_path / "steep.csv", LAT[:3], ele=[0.0, 500.0, 0.0])        # 75 % over 667 m
    with pytest.raises(ValueError, match=r"steep\.csv: the profile's slope reaches .* permil between"):
        load_route(p, sigma_m=None)


# ---------------------------------------------------------------------------------------------
# files that cannot be read


@pytest.mark.parametrize("name, data, part", [
    ("b.csv", b"lat,lon\n\xff\xfe\x00\x81\x82\n", "not a UTF-8 text file"),
    ("b.json", b"\xff\xfe\x00\x81\x82{}", "not a UTF-8 text file"),
    ("big.csv", b'lat,lon,elevation_m\n54,24,"' + b"1" * 140_000 + b'"\n54.1,24,5\n', "line 2: unreadable CSV"),
    ("nul.csv", b"lat,lon,elevation_m\n54,24,1\x00\n54.1,24,5\n", "NUL byte"),
    ("deep.json", b"[" * 100_000 + b"]" * 100_000, "invalid JSON"),
])
def test_unreadable_files_are_one_line(tmp_path, capsys, name, data, part):
    p = tmp_path / name
    p.write_bytes(data)
    with pytest.raises(ValueError, match=part):
        read_route(p)
    one_line_error(capsys, ["route", "--route", str(p)], p, part)


def test_permission_error_names_the_file(tmp_path, capsys, monkeypatch):
    """Root ignores chmod, so the PermissionError is injected where the reader opens the file."""
    import trainlib.readers as readers

    p = points_csv(tmp_path / "locked.csv", LAT)

    def denied(*a, **k):
        raise PermissionError(13, "Permission denied", str(p))

    monkeypatch.setattr(readers, "open", denied, raising=False)
    one_line_error(capsys, ["route", "--route", str(p)], p, "cannot read the file (Permission denied)")


def test_os_errors_from_commands_are_one_line(tmp_path, capsys):
    one_line_error(capsys, ["calibrate", "--save", str(tmp_path)], tmp_path, "is a folder")
    one_line_error(capsys, ["train", str(tmp_path)], tmp_path, "is a folder")


# ---------------------------------------------------------------------------------------------
# command-line numbers


@pytest.mark.parametrize("args, part", [
    (["--t-max", "0"], "--t-max must be a positive finite"),
    (["--t-max", "-100"], "--t-max must be a positive finite"),
    (["--t-max", "nan"], "--t-max must be a positive finite"),
    (["--t-max", "inf"], "--t-max must be a positive finite"),
    (["--power-kw", "1e9"], "--power-kw must lie in [0, 1600] kW"),
    (["--power-kw", "-1"], "--power-kw must lie in [0, 1600] kW"),
    (["--v0", "1e6"], "--v0 must be a speed in (0, 27.78] m/s"),
    (["--v0", "0"], "--v0 must be a speed in (0, 27.78] m/s"),
    (["--mass-kg", "5"], "--mass-kg must lie in [10000, 2e+07] kg"),
])
def test_simulate_ranges(capsys, args, part):
    one_line_error(capsys, ["simulate", *args, "--json"], part)


def test_simulate_json_is_strict_and_unchanged(capsys):
    assert cli(["simulate", "--power-kw", "800", "--json"]) == 0
    out = capsys.readouterr().out
    d = json.loads(out, parse_constant=lambda c: pytest.fail(f"non-strict JSON constant {c}"))
    # thesis Fig. 14 / README: 15 539.99 s, 3453.33 kWh
    assert (d["arrival_s"], d["energy_kwh"]) == (15539.991, 3453.3313)


def test_print_json_refuses_nan_and_names_the_key(capsys):
    from trainlib.cli import print_json

    with pytest.raises(ValueError, match=r"non-finite number at \$\.a\.b\[1\]"):
        print_json({"a": {"b": [1.0, float("nan")]}})
    print_json({"a": None})
    assert capsys.readouterr().out == '{"a": null}\n'


def test_t_max_below_the_fastest_trip_is_refused(capsys):
    fast = simulate_trip(default_route(), PARAMS.power_levels_w[-1], PARAMS).arrival_s     # 9 715.8 s
    err = one_line_error(capsys, ["baselines", "--t-max", "100"], "below the fastest trip", "no schedule")
    assert f"{fast:.1f} s" in err
    one_line_error(capsys, ["optimum", "--t-max", "9000"], "below the fastest trip")


def test_segment_lengths_are_checked(capsys):
    one_line_error(capsys, ["segment", "--strategy", "fixed", "--length-m", "1e-3"], "--length-m", "dS = 50 m")
    one_line_error(capsys, ["segment", "--max-length-m", "nan"], "--max-length-m")
    one_line_error(capsys, ["segment", "--strategy", "equal", "--count", "100000"], "--count must lie in [1, 3608]")
    one_line_error(capsys, ["segment", "--slope-thresh", "5"], "--slope-thresh")
    one_line_error(capsys, ["segment", "--noise-seed", "-1"], "--noise-seed")


def test_route_option_on_segment_baselines_optimum(tmp_path, capsys):
    p = points_csv(tmp_path / "r.csv", LAT, ele=[100 + 10 * math.sin(k / 3) for k in range(21)])
    route = load_route(p)
    assert cli(["segment", "--route", str(p), "--json"]) == 0
    seg = json.loads(capsys.readouterr().out)
    assert seg["route"] == "r" and seg["length_m"] == pytest.approx(route.length_m)
    assert seg["boundaries_m"] == pytest.approx(segmentation.segment(route).boundaries_m.tolist())
    assert cli(["baselines", "--route", str(p), "--t-max", "1200", "--json"]) == 0
    b = json.loads(capsys.readouterr().out)
    c800 = simulate_trip(route, 8e5, PARAMS, t_max_s=1200.0)
    assert b["constant_levels"][4]["energy_kwh"] == pytest.approx(c800.energy_kwh, rel=1e-12)
    assert cli(["optimum", "--route", str(p), "--t-max", "1200", "--json"]) == 0
    o = json.loads(capsys.readouterr().out)
    assert o["route"] == "r" and o["arrival_s"] <= 1200.0 + 1e-6


def test_srtm_option_fills_missing_heights(tmp_path, capsys):
    """A route without heights + --srtm DIR: the heights of a plane tile (bilinear is exact on a plane)."""
    from trainlib import srtm

    n = 1201
    rows = np.arange(n)[:, None]
    cols = np.arange(n)[None, :]
    tile = (100.0 + 50.0 * (cols / (n - 1))).repeat(n, axis=0) + 0 * rows     # h = 100 + 50 * (lon - 24)
    tiles = tmp_path / "tiles"
    tiles.mkdir()
    srtm.write_tile(srtm.tile_path(54, 24, tiles), np.round(tile).astype(np.int16))
    lat = [54.1 + 0.006 * k for k in range(21)]
    p = tmp_path / "noheights.csv"
    p.write_text("lat,lon\n" + "".join(f"{a},24.5\n" for a in lat))
    one_line_error(capsys, ["route", "--route", str(p)], p, "has no elevation")
    assert cli(["route", "--route", str(p), "--srtm", str(tiles), "--sigma", "none", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    np.testing.assert_allclose(d["elevation_m"], 125.0, atol=0.51)       # tile rounded to whole metres


# ---------------------------------------------------------------------------------------------
# calibration


def test_short_recording_is_refused(tmp_path, capsys):
    p = tmp_path / "rec3.csv"
    p.write_text("distance_m,speed_mps,power_kw,braking\n0,0,1600,False\n500,9,1600,False\n1000,12,1600,False\n")
    one_line_error(capsys, ["calibrate", "--recording", str(p)], p, "only 2 of 2 segments", "at least 10")


def test_fit_on_the_grid_edge_is_flagged(capsys):
    route = default_route()
    rec = calibration.load_recording(None, route=route)
    inner = calibration.grid_search(route, rec, mu_grid=[0.0025, 0.00275, 0.003], cd_grid=[0.5, 0.6, 0.7],
                                    progress=False)
    assert inner.on_grid_edge == [] and inner.summary()["on_grid_edge"] == []
    edge = calibration.grid_search(route, rec, mu_grid=[0.001, 0.0015, 0.002], cd_grid=[0.5, 0.6, 0.7],
                                   progress=False)            # true mu 0.00275 lies above this grid
    assert "mu at the grid maximum 0.002" in edge.on_grid_edge


# ---------------------------------------------------------------------------------------------
# smoothing in O(points)


def test_windowed_smoothing_equals_the_dense_sum(monkeypatch):
    raw = read_route(R.DEFAULT_ROUTE_DIR)
    x = R.uniform_grid(raw.length_m, 50.0)
    for sigma in (50.0, 1000.0, 3000.0):
        dense = R._nw_dense(x, raw.distance_m, raw.elevation_m, sigma, 4096)
        monkeypatch.setattr(R, "_NW_DENSE", 0)                       # force the windowed path
        windowed = R.nadaraya_watson(x, raw.distance_m, raw.elevation_m, sigma)
        monkeypatch.undo()
        assert np.abs(windowed - dense).max() < 1e-9
    assert np.array_equal(R.build_route(raw).elevation_m,
                          R._nw_dense(x, raw.distance_m, raw.elevation_m, 1000.0, 4096))   # default: unchanged


def test_windowed_smoothing_far_points_and_unsorted_eval(monkeypatch):
    monkeypatch.setattr(R, "_NW_DENSE", 0)
    got = R.nadaraya_watson([1e6 + 500.0, -1e6], [0.0, 100.0, 500.0], [1.0, 2.0, 3.0], sigma_m=1.0)
    np.testing.assert_allclose(got, [3.0, 1.0])


def test_smoothing_memory_is_linear_in_points():
    """120 000 points (a 120 km CSV at 1 m): the dense sum would need 4096 x 120 000 x 8 B = 3.9 GB per array."""
    n = 120_000
    x = np.arange(n, dtype=float)
    h = 100.0 + 5.0 * np.sin(x / 500.0)
    grid = np.arange(0.0, n - 1, 50.0)
    tracemalloc.start()
    out = R.nadaraya_watson(grid, x, h, 250.0)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 300e6, peak
    # a sine of wavelength 3.1 km under sigma 250 m: damped by exp(-(sigma k)^2 / 2) in the interior
    k = 1.0 / 500.0
    inner = (grid > 5_000) & (grid < n - 5_000)
    np.testing.assert_allclose(out[inner], 100.0 + 5.0 * math.exp(-(250.0 * k) ** 2 / 2) * np.sin(grid[inner] * k),
                               atol=1e-6)


# ---------------------------------------------------------------------------------------------
# the punctual heuristic


def t_fast(route, b) -> float:
    return simulate_trip(route, PARAMS.power_levels_w[-1], PARAMS, boundaries_m=b).arrival_s


def assert_punctual(route, t_max, seg="combined"):
    b = segmentation.segment(route, seg).boundaries_m
    if t_fast(route, b) > t_max:
        return None
    h = baselines.punctual_heuristic(route, b, PARAMS, t_max)
    trip = simulate_trip(route, np.array(h["levels_kw"]) * 1e3, PARAMS, boundaries_m=b)
    assert trip.arrival_s == pytest.approx(h["arrival_s"], rel=1e-12)
    assert h["arrival_s"] <= t_max + 1e-6, (route.name, t_max, h["arrival_s"])
    return h


def test_heuristic_on_time_on_the_default_route():
    h = assert_punctual(default_route(), 15000.0)
    assert not any(h["shielded"])                      # the README's 3270.5 kWh at 14 918 s is unchanged
    assert (round(h["energy_kwh"], 1), round(h["arrival_s"])) == (3270.5, 14918)


@pytest.mark.parametrize("path", TRACKS, ids=[Path(t).stem for t in TRACKS])
def test_heuristic_on_time_on_every_ttobench_track(path):
    route = load_route(path)
    t_max = round(baselines.constant_power(route, 800.0, PARAMS, t_max_s=1e9)["arrival_s"] / 1.036, 1)  # notebook 13
    assert assert_punctual(route, t_max) is not None


def test_bare_rule_is_late_where_the_shield_is_not():
    route = load_route(REPO / "data" / "ttobench" / "tracks" / "CH_StGallen_Wil.json")
    t_max = round(baselines.constant_power(route, 800.0, PARAMS, t_max_s=1e9)["arrival_s"] / 1.036, 1)
    b = segmentation.segment(route).boundaries_m
    bare = baselines.punctual_heuristic(route, b, PARAMS, t_max, shield=False)
    assert bare["arrival_s"] > t_max + 60                       # measured: 83.7 s late
    shielded = assert_punctual(route, t_max)
    assert any(shielded["shielded"])


@pytest.mark.parametrize("seed", range(4))
def test_heuristic_on_time_on_synthetic_routes_near_the_fastest_trip(seed):
    route = segmentation.synthetic_route(length_m=60_000.0, seed=seed)
    rng = np.random.default_rng(seed)
    b = segmentation.segment(route).boundaries_m
    fast = t_fast(route, b)
    for f in [1.0 + 1e-9, *rng.uniform(1.0, 1.4, 3)]:
        assert assert_punctual(route, fast * f) is not None
