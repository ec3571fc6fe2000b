"""Tests of trainlib.readers and trainlib.srtm on small files written by the tests.

Independent truths: meridian arcs (R * dphi) for distances, a synthetic SRTM tile
holding a plane (which bilinear interpolation reproduces exactly) or single marked
nodes, and the TTOBench JSON read directly with ``json`` (gradient * length / 1000,
the file's speed limits, the last stop).
"""
from __future__ import annotations

import glob
import json
import math
import os
import re
from pathlib import Path

import numpy as np
import pytest

from trainlib import srtm
from trainlib.readers import (
    read_points_csv,
    read_points_gpx,
    read_route,
    read_speed_zones,
    read_ttobench_track,
)
from trainlib.route import SpeedZone, build_route, speed_limit_at, step_speed_limit

R = 6_371_000.0
DATA = Path(__file__).resolve().parent.parent / "data" / "ttobench"
TRACKS = sorted(glob.glob(str(DATA / "tracks" / "*.json")))


def meridian_m(lat_deg):
    """Along-track distance of points on one meridian: R * (phi - phi0), exactly."""
    return R * np.radians(np.asarray(lat_deg, float) - lat_deg[0])


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def err(match_path: Path, *parts: str) -> str:
    """Regex requiring the file name and every part, in order."""
    return re.escape(str(match_path)) + ".*" + ".*".join(re.escape(p) for p in parts)


# ---------------------------------------------------------------------------------------------
# CSV


def test_csv_with_elevation(tmp_path):
    p = write(tmp_path / "pts.csv", "lat,lon,elevation_m,note\n54.0,24.0,10,a\n54.01,24.0,12.5,b\n54.03,24.0,11,c\n")
    raw = read_route(p)
    np.testing.assert_allclose(raw.distance_m, meridian_m([54.0, 54.01, 54.03]), rtol=1e-10)
    np.testing.assert_allclose(raw.elevation_m, [10, 12.5, 11])
    np.testing.assert_allclose(raw.lat_deg, [54.0, 54.01, 54.03])
    assert raw.needs_smoothing and raw.source == str(p) and raw.name == "pts"
    assert raw.meta["elevation_source"] == "file"
    r = build_route(raw, sigma_m="auto")
    assert r.sigma_m == 1000.0 and r.length_m == pytest.approx(R * math.radians(0.03))


@pytest.mark.parametrize("col", ["elevation", "ele", "Elevation_M"])
def test_csv_elevation_aliases_and_comments(tmp_path, col):
    p = write(tmp_path / "a.csv", f"# exported by a test\nLat, Lon, {col}\n\n54.0,24.0,1\n54.001,24.0,2\n\n")
    raw = read_route(p)
    np.testing.assert_allclose(raw.elevation_m, [1, 2])


def test_csv_two_elevation_columns_is_ambiguous(tmp_path):
    p = write(tmp_path / "a.csv", "lat,lon,ele,elevation_m\n54,24,1,1\n54.1,24,2,2\n")
    with pytest.raises(ValueError, match=err(p, "ambiguous", "ele", "elevation_m")):
        read_route(p)


@pytest.mark.parametrize("body, parts", [
    ("lon,elevation_m\n24,1\n24.1,2\n", ("missing column 'lat'",)),
    ("lat,elevation_m\n54,1\n54.1,2\n", ("missing column 'lon'",)),
    ("lat,lon,elevation_m\n54,24,1\n54.1,24,nan\n54.2,24,3\n", ("line 3 (data row 2)", "'elevation_m'", "not finite")),
    ("lat,lon,elevation_m\n54,24,1\n54.1,24,2\n54.2,abc,3\n", ("line 4 (data row 3)", "'lon'", "not a number")),
    ("lat,lon,elevation_m\n54,24,1\n54.1,24,\n", ("line 3 (data row 2)", "'elevation_m'", "empty")),
    ("lat,lon,elevation_m\n# c\n54,24,1\n54.1,24,inf\n", ("line 4 (data row 2)", "'elevation_m'", "not finite")),
    ("lat,lon,elevation_m\n54,24,1\n", ("at least two points", "found 1")),
    ("lat,lon,elevation_m\n", ("at least two points", "found 0")),
    ("", ("empty CSV",)),
    ("lat,lon,elevation_m\n54,24,1\n54.1,24,2\n54.1,24,3\n", ("line 4 (data row 3)", "repeats the point of",
                                                             "line 3 (data row 2)")),
    ("lat,lon,elevation_m\n54,24,1\n54.1,24\n", ("line 3 (data row 2)", "2 fields")),
    ("lat,lon,elevation_m\n54,24,1\n95,24,2\n", ("line 3 (data row 2)", "latitude 95")),
    ("lat,lon,elevation_m\n54,24,1\n54,190,2\n", ("line 3 (data row 2)", "longitude 190")),
    ("lat,lat,lon\n54,54,24\n54.1,54.1,24\n", ("line 1", "repeated column")),
])
def test_csv_errors_name_file_and_row(tmp_path, body, parts):
    p = write(tmp_path / "bad.csv", body)
    with pytest.raises(ValueError, match=err(p, *parts)):
        read_route(p)


def test_csv_without_elevation_needs_a_dem(tmp_path):
    p = write(tmp_path / "noele.csv", "lat,lon\n54.0,24.0\n54.01,24.0\n")
    with pytest.raises(ValueError, match=err(p, "no elevation", "srtm_dir")):
        read_route(p)
    t = read_points_csv(p)
    assert t.elevation_m is None and t.rows[0] == "line 2 (data row 1)"


def test_csv_dem_callable(tmp_path):
    p = write(tmp_path / "noele.csv", "lat,lon\n54.0,24.0\n54.01,24.0\n54.02,24.01\n")
    raw = read_route(p, dem=lambda lat, lon: 100.0 * (lat - 54.0) + lon)
    np.testing.assert_allclose(raw.elevation_m, [24.0, 25.0, 26.01])
    with pytest.raises(ValueError, match=err(p, "line 3 (data row 2)", "no finite elevation")):
        read_route(p, dem=lambda lat, lon: np.where(lat > 54.005, np.nan, 1.0))


def test_unknown_file_type_and_missing_file(tmp_path):
    p = write(tmp_path / "route.txt", "lat,lon\n")
    with pytest.raises(ValueError, match=err(p, "unknown route file type", ".txt")):
        read_route(p)
    with pytest.raises(ValueError, match=err(tmp_path / "nope.csv", "no such file")):
        read_route(tmp_path / "nope.csv")
    q = write(tmp_path / "other.json", '{"a": 1}')
    with pytest.raises(ValueError, match=err(q, "unknown JSON route format")):
        read_route(q)
    q = write(tmp_path / "broken.json", '{"stops": [1, 2,]}')
    with pytest.raises(ValueError, match=err(q, "line 1", "invalid JSON")):
        read_route(q)


# ---------------------------------------------------------------------------------------------
# speed zones CSV


def test_read_speed_zones(tmp_path):
    p = write(tmp_path / "z.csv", "start_m,end_m,limit_kmh,why\n100,300,60,station\n200,400,40,bridge\n")
    z = read_speed_zones(p, length_m=1000.0)
    assert z == (SpeedZone(100.0, 300.0, 60.0), SpeedZone(200.0, 400.0, 40.0))


@pytest.mark.parametrize("body, parts", [
    ("start_m,end_m\n0,10\n", ("missing column 'limit_kmh'",)),
    ("start_m,end_m,limit_mps\n0,10,20\n", ("missing column 'limit_kmh'", "km/h", "limit_mps")),
    ("start_m,end_m,limit_kmh\n0,10,50\n20,30,0\n", ("line 3 (data row 2)", "'limit_kmh'", "must be positive")),
    ("start_m,end_m,limit_kmh\n0,10,-5\n", ("line 2 (data row 1)", "must be positive")),
    ("start_m,end_m,limit_kmh\n0,10,50\n30,20,50\n", ("line 3 (data row 2)", "end_m (20.0) must exceed")),
    ("start_m,end_m,limit_kmh\n0,10,50\n900,1200,50\n", ("line 3 (data row 2)", "outside the route",
                                                         "1000.000")),
    ("start_m,end_m,limit_kmh\n-1,10,50\n", ("line 2 (data row 1)", "outside the route")),
    ("start_m,end_m,limit_kmh\n0,10,x\n", ("line 2 (data row 1)", "'limit_kmh'", "not a number")),
    ("start_m,end_m,limit_kmh\n0,10,120\n", ("line 2 (data row 1)", "exceeds the route's default limit")),
])
def test_speed_zone_errors(tmp_path, body, parts):
    p = write(tmp_path / "zones.csv", body)
    with pytest.raises(ValueError, match=err(p, *parts)):
        read_speed_zones(p, length_m=1000.0, max_limit_kmh=90.0)


# ---------------------------------------------------------------------------------------------
# GPX

GPX11 = """<?xml version="1.0" encoding="UTF-8"?>
<gpx version="1.1" creator="test" xmlns="http://www.topografix.com/GPX/1/1">
 <trk><name>t</name>
  <trkseg>
   <trkpt lat="54.0" lon="24.0"><ele>100.5</ele></trkpt>
   <trkpt lat="54.01" lon="24.0"><ele>101</ele><time>2020-01-01T00:00:00Z</time></trkpt>
  </trkseg>
  <trkseg>
   <trkpt lat="54.02" lon="24.0"><ele>99</ele></trkpt>
  </trkseg>
 </trk>
</gpx>
"""

GPX10_NOELE = """<?xml version="1.0"?>
<gpx version="1.0" xmlns="http://www.topografix.com/GPX/1/0">
 <trk><trkseg>
  <trkpt lat="54.2" lon="23.2"></trkpt>
  <trkpt lat="54.5" lon="23.5"/>
  <trkpt lat="54.8" lon="23.8"/>
 </trkseg></trk>
</gpx>
"""


def test_gpx_with_ele(tmp_path):
    p = write(tmp_path / "t.gpx", GPX11)
    raw = read_route(p)
    np.testing.assert_allclose(raw.distance_m, meridian_m([54.0, 54.01, 54.02]), rtol=1e-10)
    np.testing.assert_allclose(raw.elevation_m, [100.5, 101.0, 99.0])
    assert raw.name == "t" and raw.needs_smoothing


def test_gpx_without_namespace(tmp_path):
    body = GPX11.replace(' xmlns="http://www.topografix.com/GPX/1/1"', "")
    raw = read_route(write(tmp_path / "plain.gpx", body))
    np.testing.assert_allclose(raw.elevation_m, [100.5, 101.0, 99.0])


def test_gpx_without_ele_needs_dem(tmp_path):
    p = write(tmp_path / "n.gpx", GPX10_NOELE)
    with pytest.raises(ValueError, match=err(p, "no elevation", "srtm_dir")):
        read_route(p)
    assert read_points_gpx(p).elevation_m is None
    raw = read_route(p, dem=lambda lat, lon: lat + lon)
    np.testing.assert_allclose(raw.elevation_m, [77.4, 78.0, 78.6])


@pytest.mark.parametrize("body, parts", [
    (GPX11.replace("<ele>101</ele>", ""), ("trkpt 2", "missing <ele>", "2 of 3")),
    (GPX11.replace("<ele>99</ele>", "<ele>high</ele>"), ("trkpt 3", "<ele> is not a number")),
    (GPX11.replace("<ele>99</ele>", "<ele>NaN</ele>"), ("trkpt 3", "<ele> is not finite")),
    (GPX11.replace('lat="54.01" ', ""), ("trkpt 2", "missing attribute 'lat'")),
    (GPX11.replace('lon="24.0"><ele>99', 'lon="x"><ele>99'), ("trkpt 3", "'lon' is not a number")),
    (GPX11.replace('lat="54.02"', 'lat="54.01"'), ("trkpt 3", "repeats the point of", "trkpt 2")),
    (GPX11.replace("</trkseg>\n  <trkseg>", "</trkseg>\n  <trksegX>"), ("line", "not well-formed XML")),
    ('<gpx xmlns="http://www.topografix.com/GPX/1/1"><wpt lat="1" lon="2"/></gpx>', ("no <trkpt>",)),
    ('<gpx><trk><trkseg><trkpt lat="1" lon="2"><ele>3</ele></trkpt></trkseg></trk></gpx>',
     ("at least two points", "found 1")),
])
def test_gpx_errors_name_file_and_point(tmp_path, body, parts):
    p = write(tmp_path / "bad.gpx", body)
    with pytest.raises(ValueError, match=err(p, *parts)):
        read_route(p)


# ---------------------------------------------------------------------------------------------
# route folder


def make_folder(tmp_path: Path, points=None, zones=None, stations=None, spec=None) -> Path:
    d = tmp_path / "myroute"
    d.mkdir(exist_ok=True)
    lat = [54.0, 54.01, 54.02, 54.05]
    write(d / "points.csv", points or "lat,lon,elevation_m\n" + "".join(f"{a},24.0,{i}\n" for i, a in enumerate(lat)))
    write(d / "speed_zones.csv", zones or "start_m,end_m,limit_kmh\n100,500,60\n400,900,40\n")
    write(d / "stations.csv", stations or "name,lat,lon,distance_m,source\nA,54.0,24.0,0,x\n"
          f"B,54.05,24.0,{R * math.radians(0.05):.6f},y\n")
    s = {"name": "My route", "points": "points.csv", "speed_zones": "speed_zones.csv",
         "stations": "stations.csv", "default_limit_kmh": 80.0, "sigma_m": 500.0, "description": "test"}
    s.update(spec or {})
    write(d / "route.json", json.dumps({k: v for k, v in s.items() if v is not None}))
    return d


def test_route_folder(tmp_path):
    d = make_folder(tmp_path)
    raw = read_route(d)
    assert raw.name == "My route" and raw.source == str(d)
    np.testing.assert_allclose(raw.distance_m, meridian_m([54.0, 54.01, 54.02, 54.05]), rtol=1e-10)
    np.testing.assert_allclose(raw.elevation_m, [0, 1, 2, 3])
    assert raw.zones == (SpeedZone(100.0, 500.0, 60.0), SpeedZone(400.0, 900.0, 40.0))
    assert raw.default_limit_kmh == 80.0
    assert raw.stops_m == pytest.approx((0.0, R * math.radians(0.05)))
    assert raw.meta["sigma_m"] == 500.0 and raw.meta["station_names"] == ["A", "B"]
    # route.json itself is read as its folder; zones and stops are optional
    assert read_route(d / "route.json").zones == raw.zones
    bare = read_route(make_folder(tmp_path, spec={"speed_zones": None, "stations": None}))
    assert bare.zones == () and bare.stops_m == ()
    r = build_route(raw, sigma_m=500.0)
    np.testing.assert_allclose(r.speed_limit_mps, speed_limit_at(r.x_m, raw.zones, 80.0))


def test_route_folder_errors(tmp_path):
    d = tmp_path / "empty"
    d.mkdir()
    with pytest.raises(ValueError, match=err(d, "not a route folder", "route.json")):
        read_route(d)
    d = make_folder(tmp_path, spec={"points": "missing.csv"})
    with pytest.raises(ValueError, match=err(d / "route.json", "'points'", "missing.csv", "not found")):
        read_route(d)
    d = make_folder(tmp_path, spec={"points": None})
    with pytest.raises(ValueError, match=err(d / "route.json", "missing field 'points'")):
        read_route(d)
    d = make_folder(tmp_path, spec={"default_limit_kmh": -1})
    with pytest.raises(ValueError, match=err(d / "route.json", "'default_limit_kmh'", "positive")):
        read_route(d)
    d = make_folder(tmp_path, zones="start_m,end_m,limit_kmh\n100,9000,60\n")
    with pytest.raises(ValueError, match=err(d / "speed_zones.csv", "line 2 (data row 1)", "outside the route")):
        read_route(d)
    d = make_folder(tmp_path, zones="start_m,end_m,limit_kmh\n100,200,60\n300,400,0\n")
    with pytest.raises(ValueError, match=err(d / "speed_zones.csv", "line 3 (data row 2)", "must be positive")):
        read_route(d)
    d = make_folder(tmp_path, zones="start_m,end_m,limit_kmh\n100,200,100\n")
    with pytest.raises(ValueError, match=err(d / "speed_zones.csv", "line 2 (data row 1)", "exceeds")):
        read_route(d)
    d = make_folder(tmp_path, stations="name,lat,lon,distance_m\nA,54,24,0\nB,54.1,24,99999\n")
    with pytest.raises(ValueError, match=err(d / "stations.csv", "line 3 (data row 2)", "outside the route")):
        read_route(d)
    d = make_folder(tmp_path, stations="name,lat,lon,distance_m\nA,54,24,500\nB,54.1,24,100\n")
    with pytest.raises(ValueError, match=err(d / "stations.csv", "line 3 (data row 2)", "increasing order")):
        read_route(d)
    d = make_folder(tmp_path, points="lat,lon,elevation_m\n54,24,1\n54.01,24,x\n")
    with pytest.raises(ValueError, match=err(d / "points.csv", "line 3 (data row 2)", "not a number")):
        read_route(d)


# ---------------------------------------------------------------------------------------------
# SRTM tiles


def plane_tile(n: int, a: int, b: int, c: int) -> np.ndarray:
    """h[row, col] = a*row + b*col + c (row 0 = north edge): bilinear interpolation is exact."""
    return a * np.arange(n)[:, None] + b * np.arange(n)[None, :] + c


def latlon_of(row, col, n, lat0, lon0):
    """SRTM convention: row 0 is the north edge (lat0 + 1), column 0 the west edge (lon0)."""
    return lat0 + 1.0 - np.asarray(row, float) / (n - 1), lon0 + np.asarray(col, float) / (n - 1)


@pytest.fixture(scope="module")
def tiles(tmp_path_factory):
    d = tmp_path_factory.mktemp("srtm")
    srtm.write_tile(d / "N54E023.hgt", plane_tile(1201, -3, 2, 1000))
    srtm.write_tile(d / "N54E024.hgt", plane_tile(1201, -3, 2, 1000 + 2 * 1200))  # continues the plane east
    srtm.write_tile(d / "S01W023.hgt", plane_tile(3601, -2, 1, 5000))
    return d


def test_tile_names():
    assert srtm.tile_name(54, 23) == "N54E023.hgt"
    assert srtm.tile_name(-1, -23) == "S01W023.hgt"
    assert srtm.tile_name(0, -180) == "N00W180.hgt"


def test_tile_is_big_endian_north_up(tiles):
    raw = np.fromfile(tiles / "N54E023.hgt", dtype=">i2").reshape(1201, 1201)
    assert raw[0, 0] == 1000 and raw[1, 0] == 997 and raw[0, 1] == 1002
    assert (tiles / "N54E023.hgt").stat().st_size == 2 * 1201 * 1201


@pytest.mark.parametrize("name, n, a, b, c, lat0, lon0", [
    ("N54E023.hgt", 1201, -3, 2, 1000, 54, 23),
    ("S01W023.hgt", 3601, -2, 1, 5000, -1, -23),
])
def test_srtm_exact_on_a_plane(tiles, name, n, a, b, c, lat0, lon0):
    rng = np.random.default_rng(0)
    # grid nodes, including the four corners
    rows = np.concatenate([[0, 0, n - 1, n - 1], rng.integers(0, n, 50)])
    cols = np.concatenate([[0, n - 1, 0, n - 1], rng.integers(0, n, 50)])
    lat, lon = latlon_of(rows, cols, n, lat0, lon0)
    np.testing.assert_allclose(srtm.elevation_at(lat, lon, tiles), a * rows + b * cols + c, atol=1e-6)
    # anywhere in between: bilinear interpolation of a plane is the plane
    fr, fc = rng.uniform(0, n - 1, 200), rng.uniform(0, n - 1, 200)
    lat, lon = latlon_of(fr, fc, n, lat0, lon0)
    got = srtm.elevation_at(lat.reshape(20, 10), lon.reshape(20, 10), tiles)
    assert got.shape == (20, 10)
    np.testing.assert_allclose(got.ravel(), a * fr + b * fc + c, atol=1e-6)


def test_srtm_bilinear_between_marked_nodes(tmp_path):
    n = 1201
    h = np.zeros((n, n), dtype=np.int16)
    h[10, 20], h[10, 21], h[11, 20], h[11, 21] = 100, 200, 300, 500   # a saddle: not a plane
    srtm.write_tile(tmp_path / "N54E023.hgt", h)
    lat, lon = latlon_of([10, 11, 10, 10.5, 10.25], [20, 21, 21, 20.5, 20.75], n, 54, 23)
    got = srtm.elevation_at(lat, lon, tmp_path)
    # by hand: (1-fr)(1-fc) h00 + (1-fr) fc h01 + fr (1-fc) h10 + fr fc h11
    quarter = 0.75 * 0.25 * 100 + 0.75 * 0.75 * 200 + 0.25 * 0.25 * 300 + 0.25 * 0.75 * 500
    np.testing.assert_allclose(got, [100, 500, 200, (100 + 200 + 300 + 500) / 4, quarter], atol=1e-6)
    # one node beyond the marked cell: zero
    lat, lon = latlon_of([9, 12], [20, 22], n, 54, 23)
    np.testing.assert_allclose(srtm.elevation_at(lat, lon, tmp_path), [0, 0], atol=1e-9)


def test_srtm_points_across_tiles(tiles):
    # the east tile continues the plane, so the interpolated height is one plane over both tiles
    fr = np.array([0.0, 600.2, 1200.0, 33.3])
    fcol = np.array([5.5, 1199.9, 1200.0, 1800.25])          # column counted from lon 23
    lat = 55.0 - fr / 1200
    lon = 23.0 + fcol / 1200
    np.testing.assert_allclose(srtm.elevation_at(lat, lon, tiles), -3 * fr + 2 * fcol + 1000, atol=1e-6)


def test_srtm_void_is_an_error(tmp_path):
    n = 1201
    h = np.full((n, n), 50, dtype=np.int16)
    h[600, 600] = srtm.VOID
    srtm.write_tile(tmp_path / "N54E023.hgt", h)
    lat, lon = latlon_of([599.5, 10.0], [600.2, 10.0], n, 54, 23)
    with pytest.raises(ValueError, match=r"N54E023\.hgt.*void.*point 0.*row 599\.\.600"):
        srtm.elevation_at(lat, lon, tmp_path)
    # a query that does not touch the void node is fine
    lat, lon = latlon_of([601.0, 10.0], [601.0, 10.0], n, 54, 23)
    np.testing.assert_allclose(srtm.elevation_at(lat, lon, tmp_path), [50, 50])


def test_srtm_wrong_size_and_missing_tile(tmp_path):
    np.zeros((1000, 1000), ">i2").tofile(tmp_path / "N10E010.hgt")
    with pytest.raises(ValueError, match=r"N10E010\.hgt.*2000000 bytes.*1201x1201"):
        srtm.elevation_at(10.5, 10.5, tmp_path)
    with pytest.raises(ValueError, match=r"N11E012\.hgt.*not found"):
        srtm.elevation_at([11.5, 11.6], [12.5, 12.5], tmp_path)
    with pytest.raises(ValueError, match="not a valid latitude"):
        srtm.elevation_at([np.nan], [10.0], tmp_path)
    with pytest.raises(ValueError, match="1201x1201 or 3601x3601"):
        srtm.write_tile(tmp_path / "x.hgt", np.zeros((10, 10)))


def test_srtm_tile_cache_sees_rewrites(tmp_path):
    p = srtm.write_tile(tmp_path / "N54E023.hgt", np.full((1201, 1201), 7, np.int16))
    assert srtm.read_tile(p) is srtm.read_tile(p)
    assert srtm.elevation_at(54.5, 23.5, tmp_path) == 7.0
    srtm.write_tile(p, np.full((1201, 1201), 9, np.int16))
    st = p.stat()
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert srtm.elevation_at(54.5, 23.5, tmp_path) == 9.0


def test_csv_and_gpx_filled_from_srtm(tiles, tmp_path):
    rows, cols = np.array([100.0, 250.5, 700.0]), np.array([30.0, 31.25, 900.0])
    lat, lon = latlon_of(rows, cols, 1201, 54, 23)
    want = -3 * rows + 2 * cols + 1000
    p = write(tmp_path / "p.csv", "lat,lon\n" + "".join(f"{float(a)!r},{float(o)!r}\n" for a, o in zip(lat, lon)))
    for kw in ({"srtm_dir": tiles}, {"dem": tiles}, {"dem": str(tiles)}):
        raw = read_route(p, **kw)
        np.testing.assert_allclose(raw.elevation_m, want, atol=1e-6)
        assert raw.meta["elevation_source"].startswith("srtm:")
    g = write(tmp_path / "p.gpx", "<gpx><trk><trkseg>" + "".join(
        f'<trkpt lat="{float(a)!r}" lon="{float(o)!r}"/>' for a, o in zip(lat, lon)) + "</trkseg></trk></gpx>")
    np.testing.assert_allclose(read_route(g, srtm_dir=tiles).elevation_m, want, atol=1e-6)
    # a file with elevations keeps them
    q = write(tmp_path / "e.csv", f"lat,lon,ele\n{float(lat[0])!r},{float(lon[0])!r},1\n{float(lat[1])!r},{float(lon[1])!r},2\n")
    np.testing.assert_allclose(read_route(q, srtm_dir=tiles).elevation_m, [1, 2])
    # missing tile: the route file and the tile are named
    far = write(tmp_path / "far.csv", "lat,lon\n10.5,10.5\n10.6,10.5\n")
    with pytest.raises(ValueError, match=err(far, "SRTM", "N10E010.hgt", "not found")):
        read_route(far, srtm_dir=tiles)


# ---------------------------------------------------------------------------------------------
# TTOBench tracks


def test_ttobench_copy_has_licence_and_attribution():
    assert "BSD 2-Clause" in (DATA / "LICENSE").read_text()
    att = (DATA / "ATTRIBUTION.md").read_text()
    assert "419fc08b638ebf9af867178a14ee1b7ad8315843" in att and "Kouzoupis" in att and "unchanged" in att
    assert len(TRACKS) == 14


@pytest.mark.parametrize("path", TRACKS, ids=[Path(p).stem for p in TRACKS])
def test_every_ttobench_track_loads_and_builds(path):
    doc = json.loads(Path(path).read_text())
    length = doc["stops"]["values"][-1]
    raw = read_route(path)
    assert raw.name == doc["metadata"]["id"] and not raw.needs_smoothing
    assert raw.length_m == length and raw.stops_m == tuple(doc["stops"]["values"])
    alt = doc.get("altitude", {"value": 0})["value"]
    assert raw.elevation_m[0] == alt
    r = build_route(raw, sigma_m="auto")
    assert r.sigma_m is None and r.length_m == length

    # heights: a change point at every gradient position, and the height difference over each
    # constant-gradient interval is gradient * length / 1000
    grads = doc["gradients"]["values"]
    assert doc["gradients"]["units"]["slope"] == "permil"
    pos = [p for p, _ in grads] + [length]
    np.testing.assert_array_equal(raw.distance_m, pos)
    for (p0, g), p1 in zip(grads, pos[1:]):
        i = pos.index(p0)
        assert raw.elevation_m[i + 1] - raw.elevation_m[i] == pytest.approx(g * (p1 - p0) / 1000, abs=1e-9)
        # on the built 50 m grid: grid points inside the interval lie on the same straight line
        inside = (r.x_m >= p0) & (r.x_m <= p1)
        if inside.sum() >= 2:
            xs, hs = r.x_m[inside], r.elevation_m[inside]
            np.testing.assert_allclose(hs - hs[0], g * (xs - xs[0]) / 1000, atol=1e-9)
    # overall drop equals the sum of gradient * length
    total = sum(g * (p1 - p0) / 1000 for (p0, g), p1 in zip(grads, pos[1:]))
    assert r.elevation_m[-1] - r.elevation_m[0] == pytest.approx(total, abs=1e-9)

    # speed limits: the file's value at the start and the middle of every section
    lims = doc["speed limits"]["values"]
    assert doc["speed limits"]["units"]["velocity"] == "km/h"
    ends = [p for p, _ in lims[1:]] + [length]
    for (p0, v), p1 in zip(lims, ends):
        xs = np.array([p0, 0.5 * (p0 + p1), p1 - 1e-6])
        np.testing.assert_allclose(speed_limit_at(xs, raw.zones, raw.default_limit_kmh), v / 3.6, rtol=1e-14)
        # and every grid step wholly inside the section
        a, b = r.x_m[:-1], r.x_m[1:]
        sel = (a >= p0) & (b <= p1)
        np.testing.assert_allclose(r.step_speed_limit_mps[sel], v / 3.6, rtol=1e-14)
    assert raw.default_limit_kmh == max(v for _, v in lims)


def test_ttobench_real_tracks_end_at_the_towns_height():
    # independent geography: Bern station lies at ~540 m a.s.l., Wil SG at ~571 m
    bern = read_route(DATA / "tracks" / "CH_Fribourg_Bern.json")
    wil = read_route(DATA / "tracks" / "CH_StGallen_Wil.json")
    assert abs(bern.elevation_m[-1] - 540) < 15
    assert abs(wil.elevation_m[-1] - 571) < 15


def base_track() -> dict:
    return {"metadata": {"id": "t1", "library version": "TTOBench v1.1"},
            "altitude": {"unit": "m", "value": 10.0},
            "stops": {"unit": "m", "values": [0.0, 500.0, 1000.0]},
            "speed limits": {"units": {"position": "m", "velocity": "km/h"},
                             "values": [[0.0, 80], [300.0, 50], [700.0, 100]]},
            "gradients": {"units": {"position": "m", "slope": "permil"},
                          "values": [[0.0, 2.0], [400.0, -5.0]]}}


def write_track(tmp_path, doc, name="track.json") -> Path:
    return write(tmp_path / name, json.dumps(doc))


def test_ttobench_small_track(tmp_path):
    raw = read_route(write_track(tmp_path, base_track()))
    np.testing.assert_array_equal(raw.distance_m, [0.0, 400.0, 1000.0])
    np.testing.assert_allclose(raw.elevation_m, [10.0, 10.8, 7.8], atol=1e-12)
    assert raw.default_limit_kmh == 100.0
    assert raw.zones == (SpeedZone(0.0, 300.0, 80.0), SpeedZone(300.0, 700.0, 50.0))
    assert raw.stops_m == (0.0, 500.0, 1000.0)


def test_ttobench_defaults_and_mps(tmp_path):
    doc = base_track()
    del doc["altitude"], doc["gradients"]
    doc["speed limits"] = {"units": {"position": "m", "velocity": "m/s"}, "values": [[0.0, 25.0], [600.0, 12.5]]}
    raw = read_route(write_track(tmp_path, doc))
    np.testing.assert_array_equal(raw.distance_m, [0.0, 1000.0])
    np.testing.assert_array_equal(raw.elevation_m, [0.0, 0.0])
    assert raw.default_limit_kmh == pytest.approx(90.0)
    np.testing.assert_allclose(speed_limit_at([100.0, 700.0], raw.zones, raw.default_limit_kmh), [25.0, 12.5])
    np.testing.assert_allclose(step_speed_limit([0.0, 500.0, 650.0, 1000.0], raw.zones, raw.default_limit_kmh),
                               [25.0, 12.5, 12.5])


def _mod(path_keys, value):
    def f(doc):
        d = doc
        for k in path_keys[:-1]:
            d = d[k]
        if value is KeyError:
            del d[path_keys[-1]]
        else:
            d[path_keys[-1]] = value
    return f


@pytest.mark.parametrize("change, parts", [
    (_mod(["gradients", "units", "slope"], "percent"), ("'gradients.units.slope'", "'percent'", "permil")),
    (_mod(["gradients", "units", "position"], "km"), ("'gradients.units.position'", "'km'")),
    (_mod(["speed limits", "units", "velocity"], "mph"), ("'speed limits.units.velocity'", "'mph'")),
    (_mod(["stops", "unit"], "ft"), ("'stops.unit'", "'ft'")),
    (_mod(["altitude", "unit"], "ft"), ("'altitude.unit'", "'ft'")),
    (_mod(["speed limits", "values"], [[0.0, 80], [300.0, 0]]), ("'speed limits.values[1]'", "must be positive")),
    (_mod(["speed limits", "values"], [[0.0, 80], [300.0, -20]]), ("'speed limits.values[1]'", "must be positive")),
    (_mod(["speed limits", "values"], [[0.0, 80], [1000.0, 60]]), ("'speed limits.values[1]'", "not inside")),
    (_mod(["speed limits", "values"], [[10.0, 80]]), ("'speed limits.values[0]'", "first position must be 0")),
    (_mod(["gradients", "values"], [[0.0, 1.0], [600.0, 2.0], [600.0, 3.0]]),
     ("'gradients.values[2]'", "increase strictly")),
    (_mod(["gradients", "values"], [[0.0, 1.0], [1200.0, 2.0]]), ("'gradients.values[1]'", "not inside")),
    (_mod(["gradients", "values"], [[0.0, None]]), ("'gradients.values[0]' value", "finite number")),
    (_mod(["gradients", "values"], [[0.0, 1.0, 2.0]]), ("'gradients.values[0]'", "[position, value]")),
    (_mod(["stops", "values"], [0.0, 700.0, 600.0]), ("'stops.values[2]'", "increase strictly")),
    (_mod(["stops", "values"], [0.0]), ("'stops.values'", "at least two")),
    (_mod(["stops", "values"], [5.0, 600.0]), ("'stops.values[0]'", "first stop must be at 0")),
    (_mod(["stops"], KeyError), ("missing field 'stops'",)),
    (_mod(["speed limits"], KeyError), ("missing field 'speed limits'",)),
    (_mod(["speed limits", "units"], KeyError), ("missing field 'speed limits.units'",)),
    (_mod(["timing points"], {"values": []}), ("TTOBench journey",)),
])
def test_ttobench_errors_name_the_field(tmp_path, change, parts):
    doc = base_track()
    change(doc)
    p = write_track(tmp_path, doc)
    with pytest.raises(ValueError, match=err(p, *parts)):
        read_route(p)
    with pytest.raises(ValueError, match=err(p, *parts)):
        read_ttobench_track(p)


def test_ttobench_journey_file_is_refused():
    p = DATA / "journeys" / "CH_StGallen_Wil_Journey_01.json"
    with pytest.raises(ValueError, match=err(p, "journey", "associated track")):
        read_route(p)
