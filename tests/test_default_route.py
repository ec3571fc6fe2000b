"""The default route stand-in data/kybartai_paneriai, its build script, the route/simulate CLI and the trip plot.

Truths used: the copied public sources (sources/*.csv), the thesis's published numbers
(434 points, 180.45 km, 29 speed-limit changes, 15 540 s / 3453.4 kWh at 800 kW), an
independent great-circle formula (3-D chord, not haversine), a brute-force sweep of the
zone table, the scipy reference solver, energy = P t at constant power, and re-running the
seeded generator.
"""
from __future__ import annotations

import csv
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from trainlib.physics import TrainParams, simulate_trip
from trainlib.readers import load_route
from trainlib.route import DEFAULT_ROUTE_DIR, build_route, speed_limit_at

FOLDER = DEFAULT_ROUTE_DIR
REPO = FOLDER.parents[1]
THESIS_LENGTH_M = 180_450.0
THESIS_ARRIVAL_S = 15_540.0
THESIS_ENERGY_KWH = 3453.4
R_EARTH_M = 6_371_000.0
FILES = ("route.json", "points.csv", "speed_zones.csv", "stations.csv", "fit.json")


def _rows(path: Path) -> list[dict]:
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def _build_module():
    spec = importlib.util.spec_from_file_location("kp_build_route", FOLDER / "build_route.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod                  # dataclasses look their module up here
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def route():
    return load_route()


@pytest.fixture(scope="module")
def points():
    rows = _rows(FOLDER / "points.csv")
    return {k: np.array([float(r[k]) for r in rows]) for k in ("lat", "lon", "elevation_m")}


@pytest.fixture(scope="module")
def reference_trip(route):
    return simulate_trip(route, 800e3, TrainParams(mass_kg=1.75e6, mu=0.0032, cd=0.8, area_m2=12.5, step_m=50.0),
                         v0_mps=0.1, t_max_s=15_000.0)


def _chord_length_m(lat, lon):
    """Great-circle length from 3-D unit vectors (2 asin(chord / 2)): independent of haversine."""
    la, lo = np.radians(lat), np.radians(lon)
    p = np.stack([np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)], axis=1)
    chord = np.linalg.norm(np.diff(p, axis=0), axis=1)
    return R_EARTH_M * 2.0 * np.arcsin(chord / 2.0)


# ---------------------------------------------------------------------------
# the folder


def test_folder_loads_with_the_thesis_sizes(route, points):
    spec = json.loads((FOLDER / "route.json").read_text(encoding="utf-8"))
    assert {"name", "points", "speed_zones", "stations", "default_limit_kmh", "sigma_m", "description"} <= set(spec)
    assert spec["default_limit_kmh"] == 90.0 and spec["sigma_m"] == 1000.0
    assert route.raw.distance_m.size == 434 == points["lat"].size
    assert route.sigma_m == 1000.0 and route.ds_m == 50.0
    assert route.raw.needs_smoothing


def test_length_is_the_thesis_length(route, points):
    seg = _chord_length_m(points["lat"], points["lon"])
    assert abs(seg.sum() - THESIS_LENGTH_M) / THESIS_LENGTH_M < 0.005
    assert abs(route.length_m - seg.sum()) < 0.05               # the reader's haversine agrees
    # a track, not a scatter: spacing of a few hundred metres, no jumps
    assert seg.min() > 50 and seg.max() < 1500


def test_track_is_curved_not_straight(points):
    """Between stations the track deviates from the chord (a straight line would be 174.5 km)."""
    stations = _rows(FOLDER / "stations.csv")
    idx = [int(s["point_index"]) for s in stations]
    lat, lon = points["lat"], points["lon"]
    chord_total = _chord_length_m(lat[idx], lon[idx]).sum()
    assert 170_000 < chord_total < 178_000
    assert _chord_length_m(lat, lon).sum() > chord_total + 3_000
    # Kaunas -> Kaisiadorys runs north of the Kaunas reservoir: north of both stations' latitude
    k, ks = [n["name"] for n in stations].index("Kaunas"), [n["name"] for n in stations].index("Kaišiadorys")
    between = lat[idx[k] + 1: idx[ks]]
    assert between.max() > max(lat[idx[k]], lat[idx[ks]]) + 0.03     # > 3 km north


def test_stations_match_the_sources_copy(route, points):
    src = [r for r in _rows(FOLDER / "sources" / "stations_kybartai_paneriai.csv") if r["lat"].strip()]
    ours = _rows(FOLDER / "stations.csv")
    assert [r["name"] for r in ours] == [r["name"] for r in src]
    assert ours[0]["name"] == "Kybartai" and ours[-1]["name"] == "Paneriai"
    x = route.raw.distance_m
    for s, o in zip(src, ours):
        assert float(o["lat"]) == pytest.approx(float(s["lat"]), abs=1e-6)
        assert float(o["lon"]) == pytest.approx(float(s["lon"]), abs=1e-6)
        i = int(o["point_index"])                                   # the station is a track point
        assert points["lat"][i] == pytest.approx(float(s["lat"]), abs=1e-6)
        assert points["lon"][i] == pytest.approx(float(s["lon"]), abs=1e-6)
        assert float(o["distance_m"]) == pytest.approx(x[i], abs=1e-3)
    assert np.allclose(route.stops_m, [float(o["distance_m"]) for o in ours], atol=1e-3)
    assert int(ours[0]["point_index"]) == 0 and int(ours[-1]["point_index"]) == 433


def test_runtime_data_does_not_point_at_shared():
    for f in FILES + ("build_route.py",):
        assert "/work/shared" not in (FOLDER / f).read_text(encoding="utf-8")
    for f in ("SOURCES.md", "stations_kybartai_paneriai.csv", "speed_and_line_facts.csv"):
        assert (FOLDER / "sources" / f).is_file()


def test_raw_elevations_at_cited_stations(points):
    src = {r["name"]: r for r in _rows(FOLDER / "sources" / "stations_kybartai_paneriai.csv")}
    ours = _rows(FOLDER / "stations.csv")
    cited = 0
    for o in ours:
        s = src[o["name"]]
        if s["elev_m"].strip():
            cited += 1
            assert abs(points["elevation_m"][int(o["point_index"])] - float(s["elev_m"])) <= 3.0, o["name"]
    assert cited == 6                 # Kybartai, Vilkaviskis, Kaunas, Kaisiadorys, Vievis, Lentvaris


def test_smoothing_matters_and_grades_are_rail_like(route):
    raw = route.raw
    raw_slope = np.abs(np.diff(raw.elevation_m) / np.diff(raw.distance_m))
    rough = {}
    for sigma in (200.0, 1000.0, 1500.0):
        r = build_route(raw, sigma_m=sigma)
        rough[sigma] = float(np.std(raw.elevation_m - r.height_at(raw.distance_m)))
    # the wider the kernel the further from the noisy points (thesis Fig. 12)
    assert rough[200.0] < rough[1000.0] < rough[1500.0]
    assert rough[1000.0] > 2.0                                       # the noise is a few metres
    sl = np.abs(route.slope)
    assert np.mean(sl < 0.01) > 0.95                                 # rail grades after smoothing
    assert np.quantile(raw_slope, 0.95) > 2 * np.quantile(sl, 0.95)  # raw point-to-point is much rougher
    assert 30.0 < route.elevation_m.min() < 60.0 and 140.0 < route.elevation_m.max() < 175.0


# ---------------------------------------------------------------------------
# speed zones


def test_29_speed_limit_boundaries(route):
    rows = _rows(FOLDER / "speed_zones.csv")
    start = np.array([float(r["start_m"]) for r in rows])
    end = np.array([float(r["end_m"]) for r in rows])
    lim = np.array([float(r["limit_kmh"]) for r in rows])
    # brute force on a 1 m grid straight from the table: lowest covering limit, else 90
    x = np.arange(0.0, route.length_m, 1.0)
    inside = (x[None, :] >= start[:, None]) & (x[None, :] < end[:, None])
    v = np.where(inside, lim[:, None], 90.0).min(axis=0)
    assert np.count_nonzero(np.diff(v) != 0) == 29
    # the route's profile on its 50 m grid sees the same 29 changes
    assert np.count_nonzero(np.diff(route.speed_limit_mps) != 0) == 29
    assert np.all((lim >= 40) & (lim <= 80)) and start[0] == 0.0
    assert speed_limit_at([5.0], route.zones)[0] == pytest.approx(40 / 3.6)


def test_kaunas_tunnel_zone(route):
    rows = _rows(FOLDER / "speed_zones.csv")
    kaunas = [float(r["distance_m"]) for r in _rows(FOLDER / "stations.csv") if r["name"] == "Kaunas"][0]
    tunnel = [r for r in rows if "tunnel" in r["note"].lower()]
    assert len(tunnel) == 1
    a, b = float(tunnel[0]["start_m"]), float(tunnel[0]["end_m"])
    facts = {r["fact"]: r for r in _rows(FOLDER / "sources" / "speed_and_line_facts.csv")
             if r["section"] == "Kaunas railway tunnel"}
    assert b - a == pytest.approx(float(facts["length"]["value"]), abs=0.5)
    assert kaunas < a < kaunas + 2000                                # east of the station (towards Vilnius)
    assert float(tunnel[0]["limit_kmh"]) < 90


# ---------------------------------------------------------------------------
# the fitted reference trip


def test_reference_trip_hits_the_thesis_numbers(reference_trip):
    t = reference_trip
    assert abs(t.arrival_s / THESIS_ARRIVAL_S - 1) < 0.01
    assert abs(t.energy_kwh / THESIS_ENERGY_KWH - 1) < 0.01
    assert t.late_s == pytest.approx(t.arrival_s - 15_000.0)
    assert t.energy_j[-1] == pytest.approx(800e3 * t.t_s[-1], rel=1e-9)   # constant power: E = P t
    assert t.start_speed_mps == 0.1
    # speed trimming near km 75 (thesis 3.2): at the limit somewhere in 70..80 km
    at_limit = np.isclose(t.v_mps[1:], t.speed_limit_mps)
    km = t.x_m[1:] / 1000
    assert at_limit[(km > 70) & (km < 80)].any()
    assert t.v_mps[20:].min() > 2.0                                       # never stalls after the start


def test_reference_trip_with_the_scipy_reference_solver(route, reference_trip):
    from trainlib.reference import simulate_trip_ref

    ref = simulate_trip_ref(route, 800e3, TrainParams(), v0_mps=0.1, t_max_s=15_000.0)
    assert abs(ref.arrival_s / THESIS_ARRIVAL_S - 1) < 0.01
    assert ref.arrival_s == pytest.approx(reference_trip.arrival_s, rel=1e-7)


def test_fit_json_describes_the_fit(reference_trip):
    fit = json.loads((FOLDER / "fit.json").read_text(encoding="utf-8"))
    rt = fit["reference_trip"]
    assert fit["terrain_fit"]["parameter"] == "undulation_rms_m"
    lo, hi = fit["terrain_fit"]["bracket_m"]
    assert lo < fit["terrain_fit"]["value"] < hi
    assert rt["target_arrival_s"] == THESIS_ARRIVAL_S and rt["target_energy_kwh"] == THESIS_ENERGY_KWH
    assert rt["achieved_arrival_s"] == pytest.approx(reference_trip.arrival_s, abs=0.01)
    assert rt["start_speed_mps"] == 0.1
    assert fit["speed_limit_changes"] == 29 and fit["n_points"] == 434


# ---------------------------------------------------------------------------
# the build script


def _numbers(obj):
    """All numbers of a JSON document, in order (for a tolerant comparison)."""
    if isinstance(obj, dict):
        return [n for k in sorted(obj) for n in _numbers(obj[k])]
    if isinstance(obj, list):
        return [n for v in obj for n in _numbers(v)]
    return [float(obj)] if isinstance(obj, (int, float)) and not isinstance(obj, bool) else []


def test_build_is_deterministic(tmp_path):
    """Same seed -> the same folder: geometry, stations, zones byte-for-byte; fitted numbers to rounding."""
    mod = _build_module()
    mod.build(tmp_path, seed=mod.SEED)
    for f in ("route.json", "speed_zones.csv", "stations.csv"):
        assert (tmp_path / f).read_bytes() == (FOLDER / f).read_bytes(), f
    for f in mod.SOURCE_FILES:
        assert (tmp_path / "sources" / f).read_bytes() == (FOLDER / "sources" / f).read_bytes()
    new = np.loadtxt(tmp_path / "points.csv", delimiter=",", skiprows=1)
    old = np.loadtxt(FOLDER / "points.csv", delimiter=",", skiprows=1)
    assert np.array_equal(new[:, :2], old[:, :2])
    # elevations depend on the fitted amplitude (rounded to 1e-4 m): equal up to the 0.01 m rounding
    assert np.abs(new[:, 2] - old[:, 2]).max() <= 0.011
    a = json.loads((tmp_path / "fit.json").read_text(encoding="utf-8"))
    b = json.loads((FOLDER / "fit.json").read_text(encoding="utf-8"))
    assert set(a) == set(b)
    assert np.allclose(_numbers(a), _numbers(b), rtol=1e-5, atol=1e-3)
    r = load_route(tmp_path)                                         # the copy is a loadable folder
    assert r.raw.distance_m.size == 434


def test_other_seed_gives_other_terrain_and_the_fit_still_recovers(tmp_path):
    mod = _build_module()
    rec = mod.build(tmp_path, seed=mod.SEED + 1)
    ours = np.loadtxt(FOLDER / "points.csv", delimiter=",", skiprows=1)
    other = np.loadtxt(tmp_path / "points.csv", delimiter=",", skiprows=1)
    assert other.shape == ours.shape
    assert not np.allclose(other[:, 2], ours[:, 2])
    r = load_route(tmp_path)
    assert abs(r.length_m - THESIS_LENGTH_M) / THESIS_LENGTH_M < 0.005
    t = simulate_trip(r, 800e3, TrainParams(), t_max_s=15_000.0)
    assert abs(t.arrival_s / THESIS_ARRIVAL_S - 1) < 0.01
    assert rec["reference_trip"]["achieved_arrival_s"] == pytest.approx(t.arrival_s, abs=0.01)
    assert np.count_nonzero(np.diff(r.speed_limit_mps) != 0) == 29


# ---------------------------------------------------------------------------
# command line and plot


def _run(*args):
    return subprocess.run([sys.executable, "-m", "trainlib", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=120)


def test_cli_route_json(route):
    p = _run("route", "--json")
    assert p.returncode == 0, p.stderr
    d = json.loads(p.stdout)
    assert len(d["x_m"]) == len(d["elevation_m"]) == len(d["speed_limit_mps"]) == route.x_m.size
    assert d["length_m"] == pytest.approx(route.length_m) and d["x_m"][-1] == pytest.approx(route.length_m)
    assert np.allclose(d["elevation_m"], route.elevation_m)
    assert "name" in d


def test_cli_simulate_json(reference_trip):
    p = _run("simulate", "--power-kw", "800", "--json")
    assert p.returncode == 0, p.stderr
    d = json.loads(p.stdout)
    assert set(d) >= {"arrival_s", "late_s", "energy_kwh", "start_speed_mps"}
    assert d["arrival_s"] == pytest.approx(reference_trip.arrival_s, abs=1e-2)
    assert d["late_s"] == pytest.approx(d["arrival_s"] - 15_000.0, abs=1e-2)
    assert d["energy_kwh"] == pytest.approx(800.0 * d["arrival_s"] / 3600.0, rel=1e-6)
    assert d["start_speed_mps"] == 0.1


def test_cli_in_process_text_plot_and_errors(tmp_path, capsys):
    from trainlib.cli import main

    png = tmp_path / "fig14.png"
    assert main(["simulate", "--power-kw", "1600", "--t-max", "12000", "--plot", str(png)]) == 0
    out = capsys.readouterr().out
    assert "arrival" in out and "kWh" in out
    import matplotlib.image as mpimg

    assert mpimg.imread(png).shape[:2] == (1080, 1320)                # the 11 x 9 in Fig. 14 at 120 dpi
    assert main(["route", "--sigma", "200"]) == 0
    assert "434 points" in capsys.readouterr().out
    assert main(["simulate", "--power-kw", "-5"]) == 2
    assert "power-kw" in capsys.readouterr().err
    assert main(["route", "--route", str(tmp_path / "missing.csv")]) == 2


def test_plot_trip_draws_the_trip(route, reference_trip):
    import matplotlib.pyplot as plt

    from trainlib.plots.trip import plot_trip

    fig = plot_trip(reference_trip, route=route)
    ax_t, ax_p, ax_h, ax_v = fig.axes
    speed = [ln for ln in ax_v.get_lines() if ln.get_label() == "speed"][0]
    assert np.allclose(speed.get_ydata(), reference_trip.v_mps * 3.6)
    target = [ln for ln in ax_t.get_lines() if ln.get_label() == "time target"][0]
    assert target.get_ydata()[0] == 15_000.0
    assert np.allclose(ax_t.get_lines()[0].get_ydata(), reference_trip.t_s)
    power = ax_p.get_lines()[0]
    assert np.allclose(power.get_xdata(), reference_trip.x_m / 1000)
    assert np.allclose(power.get_ydata()[:-1], reference_trip.power_w / 1000) and power.get_drawstyle() == "steps-post"
    height = [ln for ln in ax_h.get_lines() if ln.get_label().startswith("smoothed height")][0]
    assert np.allclose(height.get_ydata(), reference_trip.elevation_m)
    raw = [ln for ln in ax_h.get_lines() if ln.get_label() == "raw points"][0]
    assert len(raw.get_xdata()) == route.raw.distance_m.size
    plt.close(fig)
    fig = plot_trip(reference_trip)                                  # without a route: no raw points
    assert len(fig.axes) == 4
    assert [ln.get_label() for ln in fig.axes[2].get_lines()] == ["smoothed height"]
    plt.close(fig)


def test_plot_trips_draws_every_trip_with_its_energy_and_arrival(route, reference_trip):
    import matplotlib.pyplot as plt

    from trainlib.plots.trip import plot_trips

    fast = simulate_trip(route, 1200e3, TrainParams(), t_max_s=15_000.0)
    fig = plot_trips({"800 kW": reference_trip, "1200 kW": fast})
    ax_p, ax_v = fig.axes
    assert [ln.get_label() for ln in ax_p.get_lines()] == \
        [f"800 kW: {reference_trip.energy_kwh:.0f} kWh, {reference_trip.arrival_s:.0f} s",
         f"1200 kW: {fast.energy_kwh:.0f} kWh, {fast.arrival_s:.0f} s"]
    for ln, trip in zip(ax_v.get_lines(), (reference_trip, fast)):
        assert np.allclose(ln.get_ydata(), trip.v_mps * 3.6)
    assert np.allclose(ax_p.get_lines()[1].get_ydata()[:-1], 1200.0)
    plt.close(fig)
    with pytest.raises(ValueError, match="no trips"):
        plot_trips({})
