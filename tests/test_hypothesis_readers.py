"""Property test of the route readers (issue 11): random and mutated CSV, GPX, TTOBench JSON and route
folders give a clean ``Route`` or a one-line ``ValueError`` naming the file, never another exception,
never a NaN.

Hypothesis draws are derandomized (a fixed seed per test, no example database written), so a run is
reproducible and leaves nothing in the repository.  Budget: ~20-40 s for the four tests together.
"""
from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from trainlib.readers import load_route

REPO = Path(__file__).resolve().parents[1]
TRACK = json.loads((REPO / "data" / "ttobench" / "tracks" / "CH_Stadelhofen_Altstetten.json").read_text())
SETTINGS = dict(deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def check(path: Path, name: str | None = None) -> str:
    """The property; returns "route" or "error" (for the example statistics)."""
    try:
        route = load_route(path)
    except ValueError as exc:
        msg = str(exc)
        assert "\n" not in msg and msg.strip(), repr(msg)
        assert str(name or path) in msg, (name or path, msg)
        event("one-line ValueError")
        return "error"
    for arr in (route.x_m, route.elevation_m, route.speed_limit_mps, route.slope):
        assert np.all(np.isfinite(arr)), route.name
    assert route.length_m > 0 and np.all(np.diff(route.x_m) > 0)
    event("clean Route")
    return "route"


# --- building blocks ------------------------------------------------------------------------------------

numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.floats(min_value=-1e4, max_value=1e4),
    st.sampled_from([0.0, -0.0, 1e300, -1e300, 5e-324, 90.0, 180.0, -90.0, 9000.0]),
    st.integers(min_value=-10 ** 20, max_value=10 ** 20).map(float))
cells = st.one_of(numbers.map(repr), numbers.map(str), st.sampled_from(["", " ", "nan", "inf", "-", "1e", "0x10",
                                                                          '"', "#", "1,2", "١٢"]),
                  st.text(max_size=8))


@st.composite
def track_points(draw, n_min=2, n_max=25):
    """A plausible ordered track (lat/lon steps of ~100 m to ~2 km, heights 0-300 m) to be mutated."""
    n = draw(st.integers(n_min, n_max))
    lat0, lon0 = draw(st.floats(-60, 60)), draw(st.floats(-170, 170))
    heading = draw(st.floats(0, 2 * math.pi))
    steps = draw(st.lists(st.floats(0.001, 0.02), min_size=n - 1, max_size=n - 1))
    turns = draw(st.lists(st.floats(-0.3, 0.3), min_size=n - 1, max_size=n - 1))
    lat, lon = [lat0], [lon0]
    for s, t in zip(steps, turns):
        heading += t
        lat.append(lat[-1] + s * math.cos(heading))
        lon.append(lon[-1] + s * math.sin(heading))
    ele = draw(st.lists(st.floats(0, 300), min_size=n, max_size=n))
    return lat, lon, ele


def mutate_text(draw, text: str) -> str:
    """Apply a few random edits: replace a line, delete/insert characters, truncate, swap lines."""
    for _ in range(draw(st.integers(0, 3))):
        lines = text.split("\n")
        op = draw(st.sampled_from(["line", "delete", "insert", "truncate", "swap", "none"]))
        if op == "line" and lines:
            i = draw(st.integers(0, len(lines) - 1))
            lines[i] = ",".join(draw(st.lists(cells, min_size=0, max_size=4)))
            text = "\n".join(lines)
        elif op == "delete" and text:
            i = draw(st.integers(0, len(text) - 1))
            text = text[:i] + text[i + draw(st.integers(1, 5)):]
        elif op == "insert":
            i = draw(st.integers(0, len(text)))
            text = text[:i] + draw(st.text(max_size=6)) + text[i:]
        elif op == "truncate" and text:
            text = text[:draw(st.integers(0, len(text)))]
        elif op == "swap" and len(lines) > 2:
            i, j = draw(st.integers(1, len(lines) - 1)), draw(st.integers(1, len(lines) - 1))
            lines[i], lines[j] = lines[j], lines[i]
            text = "\n".join(lines)
    return text


def write(folder: Path, name: str, data) -> Path:
    p = folder / name
    if isinstance(data, bytes):
        p.write_bytes(data)
    else:
        p.write_text(data, encoding="utf-8", errors="surrogatepass")
    return p


# --- the four formats ----------------------------------------------------------------------------------

@st.composite
def csv_files(draw):
    lat, lon, ele = draw(track_points())
    header = draw(st.sampled_from(["lat,lon,elevation_m", "latitude,longitude,ele", "lat,lon", "Lat, Lon ,Elevation",
                                   "lat,lon,elevation_m,elevation", "lon,lat,elevation_m", "x,y,z"]))
    rows = [f"{a!r},{b!r},{c!r}" for a, b, c in zip(lat, lon, ele)]
    text = header + "\n" + "\n".join(rows) + "\n"
    if draw(st.booleans()):
        text = mutate_text(draw, text)
    if draw(st.integers(0, 9)) == 0:
        return draw(st.binary(max_size=200))
    return text


@st.composite
def gpx_files(draw):
    lat, lon, ele = draw(track_points())
    with_ele = draw(st.booleans())
    pts = "".join(f'<trkpt lat="{a!r}" lon="{b!r}">' + (f"<ele>{c!r}</ele>" if with_ele else "") + "</trkpt>"
                  for a, b, c in zip(lat, lon, ele))
    ns = draw(st.sampled_from(['', ' xmlns="http://www.topografix.com/GPX/1/1"']))
    text = f'<?xml version="1.0"?><gpx{ns}><trk><trkseg>{pts}</trkseg></trk></gpx>'
    return mutate_text(draw, text) if draw(st.booleans()) else text


json_values = st.recursive(st.one_of(st.none(), st.booleans(), numbers, st.text(max_size=5)),
                           lambda inner: st.one_of(st.lists(inner, max_size=3),
                                                   st.dictionaries(st.text(max_size=5), inner, max_size=3)),
                           max_leaves=6)


@st.composite
def ttobench_files(draw):
    doc = json.loads(json.dumps(TRACK))
    for _ in range(draw(st.integers(0, 3))):
        section = draw(st.sampled_from(["stops", "gradients", "speed limits", "altitude", "curvatures", "metadata"]))
        op = draw(st.sampled_from(["delete", "value", "pair", "unit", "scale"]))
        if op == "delete":
            doc.pop(section, None)
        elif section not in doc or not isinstance(doc[section], dict):
            doc[section] = draw(json_values)
        elif op == "value":
            key = draw(st.sampled_from(sorted(doc[section]) or ["values"]))
            doc[section][key] = draw(json_values)
        elif op == "pair" and isinstance(doc[section].get("values"), list) and doc[section]["values"]:
            vals = doc[section]["values"]
            i = draw(st.integers(0, len(vals) - 1))
            if isinstance(vals[i], list) and vals[i]:
                vals[i][draw(st.integers(0, len(vals[i]) - 1))] = draw(numbers)
            else:
                vals[i] = draw(numbers)
        elif op == "unit" and isinstance(doc[section].get("units"), dict):
            doc[section]["units"][draw(st.sampled_from(["position", "slope", "velocity"]))] = draw(
                st.sampled_from(["m", "km", "permil", "%", "km/h", "m/s", None, 3]))
        elif op == "scale" and isinstance(doc[section].get("values"), list):
            f = draw(st.sampled_from([1e3, -1.0, 0.0, 1e-9, 1e6]))
            doc[section]["values"] = [[v[0], v[1] * f] if isinstance(v, list) and len(v) == 2 and
                                      all(isinstance(x, (int, float)) for x in v) else v
                                      for v in doc[section]["values"]]
    text = json.dumps(doc, allow_nan=True)
    return mutate_text(draw, text) if draw(st.integers(0, 3)) == 0 else text


@st.composite
def route_folders(draw):
    lat, lon, ele = draw(track_points(n_min=3))
    pts = "lat,lon,elevation_m\n" + "".join(f"{a!r},{b!r},{c!r}\n" for a, b, c in zip(lat, lon, ele))
    zones = "start_m,end_m,limit_kmh\n" + "".join(
        f"{a!r},{b!r},{c!r}\n" for a, b, c in draw(st.lists(st.tuples(numbers, numbers, numbers), max_size=3)))
    stations = "name,distance_m\n" + "".join(f"s{k},{d!r}\n" for k, d in enumerate(
        sorted(draw(st.lists(st.floats(0, 2000), max_size=3)))))
    spec = {"points": "points.csv", "speed_zones": "zones.csv", "stations": "stations.csv",
            "default_limit_kmh": draw(st.one_of(st.just(90.0), numbers, json_values)),
            "sigma_m": draw(st.one_of(st.just(1000.0), numbers, st.none()))}
    if draw(st.booleans()):
        spec[draw(st.sampled_from(sorted(spec)))] = draw(json_values)
    files = {"points.csv": pts, "zones.csv": zones, "stations.csv": stations,
             "route.json": json.dumps(spec, allow_nan=True)}
    victim = draw(st.sampled_from(sorted(files)))
    if draw(st.booleans()):
        files[victim] = mutate_text(draw, files[victim])
    return files


# --- the properties ---------------------------------------------------------------------------------------

def _one_file(suffix: str, data) -> str:
    with tempfile.TemporaryDirectory() as d:
        return check(write(Path(d), f"track{suffix}", data))   # not "route.json": that names a route folder


@settings(max_examples=250, **SETTINGS)
@given(csv_files())
def test_random_csv_gives_a_route_or_one_line_error(data):
    _one_file(".csv", data)


@settings(max_examples=150, **SETTINGS)
@given(gpx_files())
def test_random_gpx_gives_a_route_or_one_line_error(data):
    _one_file(".gpx", data)


@settings(max_examples=200, **SETTINGS)
@given(ttobench_files())
def test_mutated_ttobench_gives_a_route_or_one_line_error(data):
    _one_file(".json", data)


@settings(max_examples=150, **SETTINGS)
@given(route_folders())
def test_mutated_route_folder_gives_a_route_or_one_line_error(files):
    with tempfile.TemporaryDirectory() as d:
        folder = Path(d) / "myroute"
        folder.mkdir()
        for name, text in files.items():
            write(folder, name, text)
        check(folder, name=str(folder))
