"""Route readers: route folders, CSV, GPX and TTOBench track JSON -> ``RawRoute`` (thesis 2.1, 3.1).

``read_route(path)`` picks the reader from the path:

* a folder holding ``route.json`` (the default-route format: points, speed zones, stations);
* ``*.csv``: ordered points with columns ``lat``, ``lon`` and optionally an elevation
  column (``elevation_m``, ``elevation`` or ``ele``);
* ``*.gpx``: ``<trkpt lat= lon=>`` points (all tracks and segments, in document order)
  with an optional ``<ele>`` child;
* ``*.json``: a TTOBench track (keys ``stops`` / ``speed limits`` / ``metadata``), or a
  ``route.json`` file (read as its folder).

Point files get the along-track distance by the haversine formula (Eqs. 5-7) and
need smoothing (Eqs. 8-9); TTOBench tracks are exact profiles: the height is
``altitude`` plus the integral of the piecewise-constant ``gradients`` (permil).

Where a CSV/GPX has no elevation, ``dem=`` (a directory of SRTM ``.hgt`` tiles or a
callable ``f(lat_deg, lon_deg) -> elevation_m``) or ``srtm_dir=`` fills it
(:mod:`trainlib.srtm`).

``load_route(path)`` reads and builds a route (:func:`trainlib.route.build_route`);
``default_route()`` is the Kybartai-Paneriai stand-in in ``data/kybartai_paneriai`` built with the
thesis's sigma = 1000 m and dS = 50 m.

Every problem is a ``ValueError`` naming the file and the row or field.  CSV rows
are named by their line number in the file (the header is line 1) and their
1-based data-row number; GPX points by their 1-based ``trkpt`` number; JSON
entries by field name and 0-based list index.  Nothing is dropped silently: only
blank lines and lines starting with ``#`` are skipped in CSV files.
"""
from __future__ import annotations

import csv
import json
import math
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np

from . import srtm
from .fileio import file_kind, require_file, resolve_inside
from .route import DEFAULT_LIMIT_KMH, DEFAULT_ROUTE_DIR, DEFAULT_SIGMA_M, DEFAULT_STEP_M, ELEVATION_RANGE_M, \
    MAX_GRADIENT, MAX_ROUTE_LENGTH_M, MAX_SPEED_LIMIT_KMH, MIN_ROUTE_LENGTH_M, RawRoute, Route, SpeedZone, \
    along_track_m, build_route

_EDGE_TOL_M = 1e-3
"""How far a zone or stop may poke past the route end (float rounding in files), as in route.validate_raw."""

LAT_COLUMNS = ("lat", "latitude")
LON_COLUMNS = ("lon", "lng", "longitude")
ELEVATION_COLUMNS = ("elevation_m", "elevation", "ele")
TTOBENCH_KEYS = ("stops", "speed limits", "metadata")
_ROUTE_JSON = "route.json"
_MPS_TO_KMH = 3.6
MAX_TURN_DEG = 120.0
"""Largest accepted change of direction between consecutive legs of a point route: a sharper
turn means the points double back (out of order, or a point repeated later)."""


def _open_error(path, exc: Exception) -> ValueError:
    """One-line ValueError for a file that cannot be opened or decoded."""
    if isinstance(exc, UnicodeDecodeError):
        return ValueError(f"{path}: not a UTF-8 text file (byte {exc.start}: {exc.reason}); is it binary?")
    if isinstance(exc, OSError):
        return ValueError(f"{path}: cannot read the file ({exc.strerror or type(exc).__name__})")
    return ValueError(f"{path}: {exc}")


class PointsTable(NamedTuple):
    """Ordered track points read from a file."""

    lat_deg: np.ndarray
    lon_deg: np.ndarray
    elevation_m: np.ndarray | None
    """None when the file has no elevation."""
    rows: list[str]
    """How each point is named in messages (e.g. ``line 5 (data row 4)`` or ``trkpt 4``)."""
    source: str


# ---------------------------------------------------------------------------------------------
# CSV helpers


def _read_csv_rows(path: Path) -> tuple[list[str], list[tuple[int, list[str]]]]:
    """Header (lower-cased, stripped) and (line number, cells) of every data row; blank and '#' lines skipped."""
    require_file(path, missing="file not found")
    rows: list[tuple[int, list[str]]] = []
    try:
        return _csv_rows(path, rows)
    except (OSError, UnicodeDecodeError) as exc:
        raise _open_error(path, exc) from None


def _csv_rows(path: Path, rows: list) -> tuple[list[str], list[tuple[int, list[str]]]]:
    header = None
    with open(path, newline="", encoding="utf-8-sig") as fh:
        reader = csv.reader(fh, strict=False)
        cells_iter = iter(reader)
        while True:
            try:
                cells = next(cells_iter)
            except StopIteration:
                break
            except csv.Error as exc:
                raise ValueError(f"{path}: line {reader.line_num}: unreadable CSV ({exc})") from None
            line = reader.line_num
            if any("\x00" in c for c in cells):
                raise ValueError(f"{path}: line {line}: a NUL byte in the text (is it a binary file?)")
            if not cells or (len(cells) == 1 and not cells[0].strip()):  # blank line
                continue
            if cells[0].lstrip().startswith("#"):
                continue
            if header is None:
                header = [c.strip().lower() for c in cells]
                dup = {c for c in header if header.count(c) > 1 and c}
                if dup:
                    raise ValueError(f"{path}: line {line}: repeated column name(s) {sorted(dup)}")
                continue
            if len(cells) != len(header):
                raise ValueError(f"{path}: line {line} (data row {len(rows) + 1}): {len(cells)} fields, "
                                 f"the header has {len(header)}")
            rows.append((line, cells))
    if header is None:
        raise ValueError(f"{path}: empty CSV file (no header row)")
    return header, rows


def _find_column(path: Path, header: list[str], names: tuple[str, ...], required: bool) -> int | None:
    found = [header.index(n) for n in names if n in header]
    if len(found) > 1:
        raise ValueError(f"{path}: ambiguous columns {[header[i] for i in found]}; keep only one of {list(names)}")
    if not found:
        if required:
            raise ValueError(f"{path}: missing column '{names[0]}' (accepted names: {', '.join(names)}; "
                             f"found columns: {', '.join(header)})")
        return None
    return found[0]


def _row_label(line: int, k: int) -> str:
    return f"line {line} (data row {k})"


def _float_column(path: Path, rows, col: int, name: str) -> np.ndarray:
    """Parse one column to floats; a ValueError names the first unparseable or non-finite cell."""
    out = np.empty(len(rows))
    for k, (line, cells) in enumerate(rows):
        text = cells[col].strip()
        try:
            v = float(text)
        except ValueError:
            what = "is empty" if not text else f"is not a number ({text!r})"
            raise ValueError(f"{path}: {_row_label(line, k + 1)}, column '{name}': value {what}") from None
        if not math.isfinite(v):
            raise ValueError(f"{path}: {_row_label(line, k + 1)}, column '{name}': value {text!r} is not finite")
        out[k] = v
    return out


def _check_points(source: str, lat: np.ndarray, lon: np.ndarray, rows: list[str]) -> np.ndarray:
    """Range, count and repeated-point checks; returns the along-track distance (Eqs. 5-7)."""
    if lat.size < 2:
        raise ValueError(f"{source}: a route needs at least two points, found {lat.size}")
    bad = np.flatnonzero(np.abs(lat) > 90)
    if bad.size:
        raise ValueError(f"{source}: {rows[bad[0]]}: latitude {lat[bad[0]]} outside [-90, 90]")
    bad = np.flatnonzero(np.abs(lon) > 180)
    if bad.size:
        raise ValueError(f"{source}: {rows[bad[0]]}: longitude {lon[bad[0]]} outside [-180, 180]")
    same = np.flatnonzero((lat[1:] == lat[:-1]) & (lon[1:] == lon[:-1]))
    if same.size:
        i = int(same[0])
        raise ValueError(f"{source}: {rows[i + 1]}: repeats the point of {rows[i]} "
                         f"({lat[i]}, {lon[i]}); remove the duplicate")
    x = along_track_m(lat, lon)
    bad = np.flatnonzero(np.diff(x) <= 0)
    if bad.size:  # distinct coordinates closer than float resolution
        i = int(bad[0])
        raise ValueError(f"{source}: {rows[i + 1]}: zero distance from {rows[i]}; positions must increase strictly")
    _check_no_doubling_back(source, lat, lon, rows)
    return x


def _check_no_doubling_back(source: str, lat: np.ndarray, lon: np.ndarray, rows: list[str]) -> None:
    """Refuse a point that repeats an earlier one, and a turn sharper than MAX_TURN_DEG between legs."""
    pairs = np.stack([lat, lon], axis=1)
    _, first, inverse = np.unique(pairs, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.ravel()
    again = np.flatnonzero(first[inverse] != np.arange(lat.size))
    if again.size:
        j = int(again[0])
        i = int(first[inverse[j]])
        raise ValueError(f"{source}: {rows[j]}: repeats the point of {rows[i]} ({lat[j]}, {lon[j]}); "
                         f"the route doubles back")
    if lat.size < 3:
        return
    phi = np.radians(lat)
    dlam = np.radians((np.diff(lon) + 180.0) % 360.0 - 180.0)
    east = dlam * np.cos(0.5 * (phi[1:] + phi[:-1]))
    north = np.diff(phi)
    norm = np.hypot(east, north)
    cos_turn = (east[1:] * east[:-1] + north[1:] * north[:-1]) / (norm[1:] * norm[:-1])
    bad = np.flatnonzero(cos_turn < math.cos(math.radians(MAX_TURN_DEG)))
    if bad.size:
        k = int(bad[0]) + 1
        turn = math.degrees(math.acos(max(-1.0, min(1.0, float(cos_turn[k - 1])))))
        raise ValueError(f"{source}: {rows[k]}: the track turns by {turn:.0f} degrees here (more than "
                         f"{MAX_TURN_DEG:g}); the route doubles back (points out of order?)")


def read_points_csv(path) -> PointsTable:
    """Read ordered points from a CSV with columns lat, lon and optionally elevation_m (or elevation, ele).

    Column names are case-insensitive; other columns are ignored.  Raises ``ValueError``
    naming the file and the line for a missing column, an empty/unparseable/non-finite
    value, fewer than two points, coordinates out of range or a repeated consecutive point.
    """
    path = Path(path)
    header, rows = _read_csv_rows(path)
    ilat = _find_column(path, header, LAT_COLUMNS, True)
    ilon = _find_column(path, header, LON_COLUMNS, True)
    iele = _find_column(path, header, ELEVATION_COLUMNS, False)
    lat = _float_column(path, rows, ilat, header[ilat])
    lon = _float_column(path, rows, ilon, header[ilon])
    ele = None if iele is None else _float_column(path, rows, iele, header[iele])
    labels = [_row_label(line, k + 1) for k, (line, _) in enumerate(rows)]
    _check_points(str(path), lat, lon, labels)
    return PointsTable(lat, lon, ele, labels, str(path))


def read_speed_zones(path, length_m: float | None = None,
                     max_limit_kmh: float | None = None) -> tuple[SpeedZone, ...]:
    """Read speed zones from a CSV with columns start_m, end_m, limit_kmh (positions along the track).

    Zones may overlap (the lowest limit applies).  Raises ``ValueError`` naming the
    file and the line for a missing column, a bad value, ``end_m <= start_m``, a
    non-positive limit, (when ``length_m`` is given) a zone outside [0, length_m], or
    (when ``max_limit_kmh``, the route's default limit, is given) a zone above it: zones
    only lower the limit (``route.speed_limit_at``), so a higher one would be ignored.
    """
    path = Path(path)
    header, rows = _read_csv_rows(path)
    cols = {}
    for name in ("start_m", "end_m", "limit_kmh"):
        if name not in header:
            alt = [h for h in header if h.startswith("limit")]
            hint = f" (speed limits must be given in km/h as 'limit_kmh', found {alt})" if alt and \
                name == "limit_kmh" else ""
            raise ValueError(f"{path}: missing column '{name}'{hint}; found columns: {', '.join(header)}")
        cols[name] = header.index(name)
    start = _float_column(path, rows, cols["start_m"], "start_m")
    end = _float_column(path, rows, cols["end_m"], "end_m")
    limit = _float_column(path, rows, cols["limit_kmh"], "limit_kmh")
    zones = []
    for k, (line, _) in enumerate(rows):
        where = f"{path}: {_row_label(line, k + 1)}"
        if limit[k] <= 0:
            raise ValueError(f"{where}, column 'limit_kmh': speed limit must be positive, got {limit[k]}")
        if end[k] <= start[k]:
            raise ValueError(f"{where}: end_m ({end[k]}) must exceed start_m ({start[k]})")
        if start[k] < 0 or (length_m is not None and end[k] > length_m + _EDGE_TOL_M):
            span = "[0, ?]" if length_m is None else f"[0, {length_m:.3f}]"
            raise ValueError(f"{where}: zone [{start[k]}, {end[k]}] m lies outside the route {span} m")
        if limit[k] > MAX_SPEED_LIMIT_KMH:
            raise ValueError(f"{where}, column 'limit_kmh': {limit[k]:g} km/h exceeds the accepted "
                             f"{MAX_SPEED_LIMIT_KMH:g} km/h")
        if max_limit_kmh is not None and limit[k] > max_limit_kmh:
            raise ValueError(f"{where}, column 'limit_kmh': {limit[k]} km/h exceeds the route's default limit "
                             f"{max_limit_kmh} km/h; zones may only lower the limit")
        zones.append(SpeedZone(float(start[k]), float(end[k]), float(limit[k])))
    return tuple(zones)


def read_stations_csv(path, length_m: float | None = None) -> tuple[tuple[str, ...], np.ndarray]:
    """Station names and along-track positions (column ``distance_m``, strictly increasing) from a CSV."""
    path = Path(path)
    header, rows = _read_csv_rows(path)
    idist = _find_column(path, header, ("distance_m",), True)
    iname = _find_column(path, header, ("name",), False)
    dist = _float_column(path, rows, idist, "distance_m")
    labels = [_row_label(line, k + 1) for k, (line, _) in enumerate(rows)]
    bad = np.flatnonzero(np.diff(dist) <= 0)
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"{path}: {labels[i + 1]}, column 'distance_m': stations must be in increasing order "
                         f"({dist[i]} m then {dist[i + 1]} m)")
    for k, d in enumerate(dist):
        if d < -_EDGE_TOL_M or (length_m is not None and d > length_m + _EDGE_TOL_M):
            span = "[0, ?]" if length_m is None else f"[0, {length_m:.3f}]"
            raise ValueError(f"{path}: {labels[k]}, column 'distance_m': station at {d} m lies outside "
                             f"the route {span} m")
    names = tuple(cells[iname].strip() if iname is not None else "" for _, cells in rows)
    return names, dist


# ---------------------------------------------------------------------------------------------
# GPX


def _local(tag: str) -> str:
    return tag.rsplit("}", 1)[-1]


def read_points_gpx(path) -> PointsTable:
    """Read ``<trkpt>`` points (lat, lon attributes, optional ``<ele>``) from a GPX 1.0/1.1 file, any namespace.

    All tracks and segments are joined in document order.  Points are named by their
    1-based trkpt number.  Either every point has ``<ele>`` or none has.
    """
    path = require_file(path, missing="file not found")
    try:
        root = ET.parse(path).getroot()
    except (OSError, UnicodeDecodeError) as exc:
        raise _open_error(path, exc) from None
    except ET.ParseError as exc:
        line, col = exc.position
        raise ValueError(f"{path}: line {line}, column {col}: not well-formed XML ({exc})") from None
    pts = [el for el in root.iter() if _local(el.tag) == "trkpt"]
    if not pts:
        raise ValueError(f"{path}: no <trkpt> track points found (a GPX route needs <trk><trkseg><trkpt>)")
    lat, lon, ele = np.empty(len(pts)), np.empty(len(pts)), np.full(len(pts), np.nan)
    has_ele = np.zeros(len(pts), bool)
    labels = [f"trkpt {k + 1}" for k in range(len(pts))]
    for k, el in enumerate(pts):
        for name, arr in (("lat", lat), ("lon", lon)):
            text = el.get(name)
            if text is None:
                raise ValueError(f"{path}: {labels[k]}: missing attribute '{name}'")
            try:
                arr[k] = float(text)
            except ValueError:
                raise ValueError(f"{path}: {labels[k]}: attribute '{name}' is not a number ({text!r})") from None
            if not math.isfinite(arr[k]):
                raise ValueError(f"{path}: {labels[k]}: attribute '{name}' is not finite ({text!r})")
        e = [c for c in el if _local(c.tag) == "ele"]
        if e:
            text = (e[0].text or "").strip()
            try:
                ele[k] = float(text)
            except ValueError:
                raise ValueError(f"{path}: {labels[k]}: <ele> is not a number ({text!r})") from None
            if not math.isfinite(ele[k]):
                raise ValueError(f"{path}: {labels[k]}: <ele> is not finite ({text!r})")
            has_ele[k] = True
    if has_ele.any() and not has_ele.all():
        k = int(np.flatnonzero(~has_ele)[0])
        raise ValueError(f"{path}: {labels[k]}: missing <ele> while {int(has_ele.sum())} of {len(pts)} points "
                         f"have one; give every point an elevation or none (then use a DEM)")
    _check_points(str(path), lat, lon, labels)
    return PointsTable(lat, lon, ele if has_ele.all() else None, labels, str(path))


# ---------------------------------------------------------------------------------------------
# elevation from a DEM


def _fill_elevation(table: PointsTable, dem, srtm_dir) -> tuple[np.ndarray, str]:
    """Elevations of a point table: from the file, else from the DEM; ValueError if neither."""
    if table.elevation_m is not None:
        return table.elevation_m, "file"
    if dem is not None and srtm_dir is not None:
        raise ValueError(f"{table.source}: give either dem= or srtm_dir=, not both")
    dem = srtm_dir if dem is None else dem
    if dem is None:
        raise ValueError(f"{table.source}: the file has no elevation (CSV column elevation_m/elevation/ele, or "
                         f"GPX <ele>); add it to the file or supply a DEM: read_route(path, srtm_dir=DIR) "
                         f"with local SRTM .hgt tiles (or dem=callable(lat, lon))")
    if callable(dem):
        h = np.asarray(dem(table.lat_deg, table.lon_deg), dtype=float)
        label = getattr(dem, "__name__", "callable")
    else:
        try:
            h = srtm.elevation_at(table.lat_deg, table.lon_deg, dem)
        except ValueError as exc:
            raise ValueError(f"{table.source}: filling elevation from SRTM tiles in {dem} "
                             f"(point i = the file's i-th point, from 0): {exc}") from None
        label = f"srtm:{dem}"
    if h.shape != table.lat_deg.shape:
        raise ValueError(f"{table.source}: the DEM returned shape {h.shape} for {table.lat_deg.size} points")
    bad = np.flatnonzero(~np.isfinite(h))
    if bad.size:
        raise ValueError(f"{table.source}: {table.rows[bad[0]]}: the DEM gave no finite elevation")
    return h, label


def _points_route(table: PointsTable, name: str, source: str, dem, srtm_dir, **kw) -> RawRoute:
    h, how = _fill_elevation(table, dem, srtm_dir)
    lo, hi = ELEVATION_RANGE_M
    bad = np.flatnonzero((h < lo) | (h > hi))
    if bad.size:
        raise ValueError(f"{table.source}: {table.rows[bad[0]]}: elevation {h[bad[0]]:g} m ({how}) outside the "
                         f"accepted range [{lo:g}, {hi:g}] m")
    x = _check_points(table.source, table.lat_deg, table.lon_deg, table.rows)
    meta = dict(kw.pop("meta", {}))
    meta["elevation_source"] = how
    return RawRoute(name=name, source=source, distance_m=x, elevation_m=h, lat_deg=table.lat_deg,
                    lon_deg=table.lon_deg, needs_smoothing=True, meta=meta, **kw)


# ---------------------------------------------------------------------------------------------
# route folder


def read_route_folder(path, dem=None, srtm_dir=None) -> RawRoute:
    """Read a route folder: ``route.json`` naming points.csv, speed_zones.csv and stations.csv.

    ``route.json`` keys: ``points`` (required), ``speed_zones``, ``stations``, ``name``,
    ``default_limit_kmh`` (90 if absent), ``sigma_m``, ``description`` (kept in ``meta``).
    """
    folder = Path(path)
    spec_path = folder / _ROUTE_JSON
    if file_kind(spec_path) == "no such file or folder":
        raise ValueError(f"{folder}: not a route folder (no {_ROUTE_JSON})")
    spec = load_json(spec_path)
    if not isinstance(spec, dict):
        raise ValueError(f"{spec_path}: expected a JSON object")
    if "points" not in spec:
        raise ValueError(f"{spec_path}: missing field 'points' (the points CSV file name)")

    def sub(field: str) -> Path:
        val = spec[field]
        if not isinstance(val, str) or not val:
            raise ValueError(f"{spec_path}: field '{field}' must be a file name, got {val!r}")
        if "\x00" in val:
            raise ValueError(f"{spec_path}: field '{field}': a file name may not hold a NUL character")
        p = resolve_inside(folder, val, f"{spec_path}: field '{field}'")    # never read what lies outside
        kind = file_kind(p)
        if kind != "file":
            raise ValueError(f"{spec_path}: field '{field}': file {p} "
                             + ("not found" if kind == "no such file or folder" else f"is {kind}, not a file"))
        return p

    table = read_points_csv(sub("points"))
    x = along_track_m(table.lat_deg, table.lon_deg)
    length = float(x[-1])
    limit = spec.get("default_limit_kmh", DEFAULT_LIMIT_KMH)
    if isinstance(limit, bool) or not isinstance(limit, (int, float)) or not math.isfinite(limit) or limit <= 0 \
            or limit > MAX_SPEED_LIMIT_KMH:
        raise ValueError(f"{spec_path}: field 'default_limit_kmh' must be a positive number up to {MAX_SPEED_LIMIT_KMH:g} "
                         f"km/h, got {limit!r}")
    zones = read_speed_zones(sub("speed_zones"), length, max_limit_kmh=float(limit)) \
        if spec.get("speed_zones") else ()
    stops, station_names = (), ()
    if spec.get("stations"):
        station_names, d = read_stations_csv(sub("stations"), length)
        stops = tuple(float(v) for v in d)
    sigma = spec.get("sigma_m")
    if sigma is not None and (isinstance(sigma, bool) or not isinstance(sigma, (int, float))
                              or not math.isfinite(sigma) or sigma <= 0):
        raise ValueError(f"{spec_path}: field 'sigma_m' must be a positive number, got {sigma!r}")
    meta = {k: v for k, v in spec.items() if k not in ("points", "speed_zones", "stations")}
    meta["station_names"] = list(station_names)
    name = spec.get("name") or folder.name
    return _points_route(table, str(name), str(folder), dem, srtm_dir, zones=zones,
                         default_limit_kmh=float(limit), stops_m=stops, meta=meta)


# ---------------------------------------------------------------------------------------------
# TTOBench track JSON


def load_json(path: Path):
    """A JSON file's document; every problem (missing, not a regular file, invalid JSON) one line naming the file."""
    require_file(path, missing="file not found")
    try:
        with open(path, encoding="utf-8") as fh:
            return json.load(fh)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: line {exc.lineno}, column {exc.colno}: invalid JSON ({exc.msg})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise _open_error(path, exc) from None
    except RecursionError:
        raise ValueError(f"{path}: invalid JSON (nested too deeply)") from None


def _is_ttobench(doc) -> bool:
    return isinstance(doc, dict) and any(k in doc for k in TTOBENCH_KEYS)


def _number(path, where: str, v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"{path}: field {where}: expected a finite number, got {v!r}")
    return float(v)


def _field(path, doc: dict, key: str, where: str | None = None):
    if not isinstance(doc, dict) or key not in doc:
        raise ValueError(f"{path}: missing field '{where or key}'")
    return doc[key]


def _unit(path, units, key: str, where: str, allowed: tuple[str, ...]) -> str:
    u = units.get(key) if isinstance(units, dict) else None
    if u not in allowed:
        raise ValueError(f"{path}: field '{where}': unknown unit {u!r}; supported: {', '.join(allowed)}")
    return u


def _pairs(path, section: dict, name: str, length: float) -> tuple[np.ndarray, np.ndarray]:
    """(position, value) pairs of a TTOBench section: first position 0, strictly increasing, below the length."""
    vals = _field(path, section, "values", f"{name}.values")
    if not isinstance(vals, list) or not vals:
        raise ValueError(f"{path}: field '{name}.values' must be a non-empty list of [position, value] pairs")
    pos, val = np.empty(len(vals)), np.empty(len(vals))
    for i, pair in enumerate(vals):
        if not isinstance(pair, list) or len(pair) != 2:
            raise ValueError(f"{path}: field '{name}.values[{i}]': expected [position, value], got {pair!r}")
        pos[i] = _number(path, f"'{name}.values[{i}]' position", pair[0])
        val[i] = _number(path, f"'{name}.values[{i}]' value", pair[1])
    if pos[0] != 0.0:
        raise ValueError(f"{path}: field '{name}.values[0]': the first position must be 0, got {pos[0]}")
    bad = np.flatnonzero(np.diff(pos) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise ValueError(f"{path}: field '{name}.values[{i}]': positions must increase strictly "
                         f"({pos[i - 1]} m then {pos[i]} m)")
    if pos[-1] >= length:
        raise ValueError(f"{path}: field '{name}.values[{len(pos) - 1}]': position {pos[-1]} m is not inside "
                         f"the track (length {length} m = last stop)")
    return pos, val


def ttobench_profile(altitude_m: float, gradient_pos_m, gradient_permil, length_m: float):
    """Exact height profile of piecewise-constant gradients: points at every change point and the end.

    h(p_0) = altitude, h(p_{i+1}) = h(p_i) + g_i (p_{i+1} - p_i) / 1000 with g in permil
    (positive uphill); linear in between.
    """
    p = np.append(np.asarray(gradient_pos_m, float), float(length_m))
    g = np.asarray(gradient_permil, float)
    dh = g * np.diff(p) / 1000.0
    return p, altitude_m + np.concatenate([[0.0], np.cumsum(dh)])


def read_ttobench_track(path) -> RawRoute:
    """Read a TTOBench track JSON (tracks/README.md) into an exact, unsmoothed ``RawRoute``.

    Length = last stop.  Height = ``altitude`` (0 m if absent) plus the integral of the
    ``gradients`` in permil (a level track if absent).  ``speed limits`` [position, limit]
    segments become ``SpeedZone``s below a default limit equal to the highest limit;
    velocities in km/h or m/s.  Curvatures, tunnels and braking data are kept in ``meta``.
    """
    path = Path(path)
    doc = load_json(path)
    if not _is_ttobench(doc):
        raise ValueError(f"{path}: not a TTOBench track (none of the fields {', '.join(TTOBENCH_KEYS)})")
    if "timing points" in doc:
        raise ValueError(f"{path}: this is a TTOBench journey (field 'timing points'), not a track; "
                         f"read the track it names in 'metadata.associated track'")
    meta_in = doc.get("metadata", {})
    if not isinstance(meta_in, dict):
        raise ValueError(f"{path}: field 'metadata' must be an object")

    stops = _ttobench_stops(path, doc)
    length = float(stops[-1])
    gpos, gval, x, h = _ttobench_heights(path, doc, length)
    spos, limit_kmh, top, zones = _ttobench_limits(path, doc, length)

    meta = {"format": "ttobench", "metadata": meta_in,
            "speed_limits": {"position_m": spos.tolist(), "limit_kmh": limit_kmh.tolist()},
            "gradients": {"position_m": gpos.tolist(), "permil": gval.tolist()}}
    for k in ("curvatures", "tunnels", "ETCS braking data"):
        if k in doc:
            meta[k] = doc[k]
    name = meta_in.get("id") or path.stem
    return RawRoute(name=str(name), source=str(path), distance_m=x, elevation_m=h, zones=zones,
                    default_limit_kmh=top, stops_m=tuple(float(s) for s in stops),
                    needs_smoothing=False, meta=meta)


def _ttobench_stops(path: Path, doc: dict) -> np.ndarray:
    """The track's ``stops`` (m): at least two, the first at 0, strictly increasing, within the accepted length."""
    stops_sec = _field(path, doc, "stops")
    _unit(path, stops_sec, "unit", "stops.unit", ("m",))
    stops = _field(path, stops_sec, "values", "stops.values")
    if not isinstance(stops, list) or len(stops) < 2:
        raise ValueError(f"{path}: field 'stops.values' needs at least two positions (0 and the track length)")
    stops = np.array([_number(path, f"'stops.values[{i}]'", s) for i, s in enumerate(stops)])
    if stops[0] != 0.0:
        raise ValueError(f"{path}: field 'stops.values[0]': the first stop must be at 0, got {stops[0]}")
    bad = np.flatnonzero(np.diff(stops) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise ValueError(f"{path}: field 'stops.values[{i}]': stops must increase strictly "
                         f"({stops[i - 1]} m then {stops[i]} m)")
    length = float(stops[-1])
    if length > MAX_ROUTE_LENGTH_M:
        raise ValueError(f"{path}: field 'stops.values[{len(stops) - 1}]': the last stop at {length:g} m is "
                         f"beyond the accepted route length {MAX_ROUTE_LENGTH_M:g} m")
    return stops


def _ttobench_heights(path: Path, doc: dict, length: float):
    """``altitude`` and ``gradients`` (permil) as change points and the exact height profile (x, h)."""
    altitude = 0.0
    if "altitude" in doc:
        alt = doc["altitude"]
        _unit(path, alt, "unit", "altitude.unit", ("m",))
        altitude = _number(path, "'altitude.value'", _field(path, alt, "value", "altitude.value"))

    if "gradients" in doc:
        gsec = doc["gradients"]
        units = _field(path, gsec, "units", "gradients.units")
        _unit(path, units, "position", "gradients.units.position", ("m",))
        _unit(path, units, "slope", "gradients.units.slope", ("permil",))
        gpos, gval = _pairs(path, gsec, "gradients", length)
        bad = np.flatnonzero(np.abs(gval) > MAX_GRADIENT * 1000.0)
        if bad.size:
            raise ValueError(f"{path}: field 'gradients.values[{bad[0]}]': gradient {gval[bad[0]]:g} permil "
                             f"outside the accepted [-{MAX_GRADIENT * 1000:g}, {MAX_GRADIENT * 1000:g}] permil")
    else:
        gpos, gval = np.array([0.0]), np.array([0.0])
    x, h = ttobench_profile(altitude, gpos, gval, length)
    bad = np.flatnonzero((h < ELEVATION_RANGE_M[0]) | (h > ELEVATION_RANGE_M[1]))
    if bad.size:
        where = "'altitude.value'" if bad[0] == 0 else f"'gradients' up to position {x[bad[0]]:g} m"
        raise ValueError(f"{path}: field {where}: the height reaches {h[bad[0]]:g} m, outside the accepted "
                         f"[{ELEVATION_RANGE_M[0]:g}, {ELEVATION_RANGE_M[1]:g}] m")
    return gpos, gval, x, h


def _ttobench_limits(path: Path, doc: dict, length: float):
    """``speed limits`` (km/h or m/s) as positions, limits in km/h, the top limit and the zones below it."""
    ssec = _field(path, doc, "speed limits")
    units = _field(path, ssec, "units", "speed limits.units")
    _unit(path, units, "position", "speed limits.units.position", ("m",))
    vunit = _unit(path, units, "velocity", "speed limits.units.velocity", ("km/h", "m/s"))
    spos, slim = _pairs(path, ssec, "speed limits", length)
    bad = np.flatnonzero(slim <= 0)
    if bad.size:
        raise ValueError(f"{path}: field 'speed limits.values[{bad[0]}]': speed limit must be positive, "
                         f"got {slim[bad[0]]}")
    limit_kmh = slim * _MPS_TO_KMH if vunit == "m/s" else slim
    bad = np.flatnonzero(limit_kmh > MAX_SPEED_LIMIT_KMH)
    if bad.size:
        raise ValueError(f"{path}: field 'speed limits.values[{bad[0]}]': speed limit {slim[bad[0]]:g} {vunit} "
                         f"exceeds the accepted {MAX_SPEED_LIMIT_KMH:g} km/h")
    top = float(limit_kmh.max())
    ends = np.append(spos[1:], length)
    zones = tuple(SpeedZone(float(a), float(b), float(v))
                  for a, b, v in zip(spos, ends, limit_kmh) if v < top)
    return spos, limit_kmh, top, zones


# ---------------------------------------------------------------------------------------------
# dispatcher


def read_route(path, dem: str | Path | Callable | None = None, *, srtm_dir=None) -> RawRoute:
    """Read any supported route file or folder into a ``RawRoute`` (see the module docstring).

    ``dem`` (a directory of SRTM ``.hgt`` tiles, or ``f(lat_deg, lon_deg) -> elevation_m``)
    or ``srtm_dir`` fills the elevation of CSV/GPX points that have none; it is not used
    when the file has elevations.
    """
    path = Path(path)
    if path.is_dir():
        return read_route_folder(path, dem=dem, srtm_dir=srtm_dir)
    require_file(path, missing="no such file or folder")
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return _points_route(read_points_csv(path), path.stem, str(path), dem, srtm_dir)
    if suffix == ".gpx":
        return _points_route(read_points_gpx(path), path.stem, str(path), dem, srtm_dir)
    if suffix == ".json":
        if path.name == _ROUTE_JSON:
            return read_route_folder(path.parent, dem=dem, srtm_dir=srtm_dir)
        doc = load_json(path)
        if _is_ttobench(doc):
            return read_ttobench_track(path)
        keys = list(doc)[:8] if isinstance(doc, dict) else type(doc).__name__
        raise ValueError(f"{path}: unknown JSON route format (fields {keys}); expected a TTOBench track with "
                         f"{', '.join(TTOBENCH_KEYS)} or a route folder's {_ROUTE_JSON}")
    raise ValueError(f"{path}: unknown route file type {path.suffix!r}; supported: a route folder "
                     f"(with {_ROUTE_JSON}), .csv, .gpx, TTOBench .json")


# ---------------------------------------------------------------------------
# Built routes
# ---------------------------------------------------------------------------

def load_route(path=None, sigma_m="auto", ds_m: float = DEFAULT_STEP_M, *, srtm_dir=None) -> Route:
    """Read and build a route: a CSV, GPX, TTOBench JSON file or a route folder.

    With no path, the default Kybartai-Paneriai stand-in in ``data/kybartai_paneriai``.
    ``sigma_m="auto"`` smooths point samples with 1000 m and leaves exact profiles as they are.
    ``srtm_dir``: a folder of SRTM ``.hgt`` tiles that fills the heights of a CSV/GPX without any.
    A route shorter than ``MIN_ROUTE_LENGTH_M`` (100 m) is refused.
    """
    raw = read_route(DEFAULT_ROUTE_DIR if path is None else Path(path), srtm_dir=srtm_dir)
    if raw.length_m < MIN_ROUTE_LENGTH_M:
        raise ValueError(f"{raw.source}: the route is {raw.length_m:.6g} m long; at least "
                         f"{MIN_ROUTE_LENGTH_M:g} m is needed")
    return build_route(raw, sigma_m=sigma_m, ds_m=ds_m)


def default_route(sigma_m: float = DEFAULT_SIGMA_M, ds_m: float = DEFAULT_STEP_M) -> Route:
    """The default route built with the thesis's sigma = 1000 m and dS = 50 m."""
    return load_route(None, sigma_m=sigma_m, ds_m=ds_m)
