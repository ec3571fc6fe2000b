"""Routes as TTOBench track documents, so other solvers (ms-eetc, OSRD, OptimalTrainControl.jl) can run
the project's problem (issue 30, item 6).

:func:`route_to_ttobench` turns any route into the JSON document of a TTOBench track
(``tracks/README.md`` of nuorail/ttobench): ``metadata``, ``altitude``, ``stops``, ``speed limits``
``[[position m, km/h], ...]`` (a limit holds from its position to the next) and ``gradients``
``[[position m, permil], ...]`` (piecewise constant; consecutive equal values merged).

* A TTOBench track (a ``RawRoute`` read by :func:`trainlib.readers.read_ttobench_track`, or a Route
  built from one) is written back as it was read: the same stops, limits and gradients (and its
  curvatures, tunnels and ETCS braking data, kept in ``RawRoute.meta``).
* Any other route (the default Kybartai-Paneriai stand-in, a CSV/GPX route, a route folder) is
  written as the thesis model sees it: the built Route's grid steps (50 m) with their smoothed slope
  (thesis Eq. 19) and their per-step speed limit (the lowest limit of any zone overlapping the step,
  :func:`trainlib.route.step_speed_limit`), so that
  ``course_from_route(read_ttobench_track(file)) == course_from_route(route)``: the grades are the same
  floats to the bit (each permil value is chosen so that ``permil / 1000`` gives back the slope,
  :func:`exact_permil`; on other routes a few may be one ulp off) and so are the limits (``km/h * (1 / 3.6)`` as the route computes them). A RawRoute that
  needs smoothing is built first with the route's own sigma (``build_route(raw, "auto")``).

Stops: the route's stops (for the default route its stations). TTOBench measures the track's length
by its last stop and starts it at a stop at 0, so a stop within 1 mm of an end is placed on the end
(the default route's last station, Paneriai, lies 0.06 mm before the grid's end), and an end without a
stop gets one.

The document holds plain floats (JSON's shortest round-trip form, :func:`ttobench_json_text`); writing a
file is the caller's (the CLI's) business. The train side is :func:`trainlib.journeys.trains.train_to_ttobench`.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..physics import KMH
from ..route import RawRoute, Route, build_route

END_TOL_M = 1e-3
"""A stop closer than this to an end of the track is placed on the end (as ``route.validate_raw`` allows)."""
TRAINLIB_LICENSE = "MIT License"
"""The licence of documents written from the project's own routes (trainlib's; the default route's
sources are listed in data/README.md)."""


def _version() -> str:
    from .. import __version__

    return f"trainlib {__version__}"


def exact_permil(slope) -> np.ndarray:
    """Permil values ``p`` with ``p / 1000 == slope`` to the bit where such a float exists (it lies within
    an ulp or two of ``1000 slope``), else ``1000 slope`` (then ``p / 1000`` is one ulp off: where the
    float spacing at ``p`` is 1024 times that at ``slope``, about 2 % of random slopes have no exact
    permil; every step of the default route has one); vectorised."""
    g = np.asarray(slope, float)
    p = g * 1000.0
    bad = p / 1000.0 != g
    for steps in range(1, 5):
        if not bad.any():
            break
        for direction in (-np.inf, np.inf):
            q = p.copy()
            for _ in range(steps):
                q = np.nextafter(q, direction)
            ok = bad & (q / 1000.0 == g)
            p = np.where(ok, q, p)
            bad &= ~ok
    return p


def merge_piecewise(position_m, values) -> list[list[float]]:
    """``[[position, value], ...]`` of a piecewise-constant function, consecutive equal values merged."""
    pos = np.asarray(position_m, float)
    val = np.asarray(values, float)
    keep = np.concatenate([[True], val[1:] != val[:-1]])
    return [[float(p), float(v)] for p, v in zip(pos[keep], val[keep])]


def _stops(stops_m, length_m: float) -> list[float]:
    """The route's stops as TTOBench needs them: a stop at 0 and the last at the length."""
    s = sorted(float(x) for x in stops_m)
    s = [0.0 if x <= END_TOL_M else length_m if x >= length_m - END_TOL_M else x for x in s]
    if not s or s[0] != 0.0:
        s.insert(0, 0.0)
    if s[-1] != length_m:
        s.append(length_m)
    return sorted(set(s))


def _step_limits_kmh(x_m, zones, default_limit_kmh: float) -> np.ndarray:
    """Per grid step the lowest limit (km/h) of any zone overlapping it: ``route.step_speed_limit`` in
    km/h, so that ``limit_kmh * KMH`` equals the route's m/s value to the bit (min commutes with it)."""
    a, b = x_m[:-1], x_m[1:]
    out = np.full(a.shape, float(default_limit_kmh))
    for z in zones:
        overlap = (a < z.end_m) & (b > z.start_m)
        out = np.where(overlap, np.minimum(out, z.limit_kmh), out)
    return out


def _source_name(source: str) -> str:
    """A route's source as written into a document: relative to the repository when inside it."""
    from ..route import DATA_DIR

    repo = DATA_DIR.parent
    try:
        return str(Path(source).resolve().relative_to(repo))
    except (ValueError, OSError):
        return str(source)


def _section(unit_key: str, units, values) -> dict:
    return {unit_key: units, "values": values}


def route_to_ttobench(route_or_raw, name: str | None = None) -> dict:
    """The TTOBench track document of a Route or RawRoute (see the module docstring).

    ``name`` sets ``metadata.id`` (default: the route's name, or the TTOBench track's own id).
    """
    if isinstance(route_or_raw, Route):
        route, raw = route_or_raw, route_or_raw.raw
    elif isinstance(route_or_raw, RawRoute):
        route, raw = None, route_or_raw
    else:
        raise ValueError(f"route_to_ttobench: expected a Route or RawRoute, got {type(route_or_raw).__name__}")
    if raw.meta.get("format") == "ttobench":
        return _ttobench_back(raw, name)
    if route is None:
        route = build_route(raw, sigma_m="auto")
    x = np.asarray(route.x_m, float)
    length = float(x[-1])
    limits = _step_limits_kmh(x, route.zones, route.default_limit_kmh)
    assert np.array_equal(limits * KMH, route.step_speed_limit_mps)
    smoothing = f"smoothed with sigma = {route.sigma_m:g} m" if route.sigma_m else "not smoothed"
    meta = {
        "id": name or route.name,
        "created by": "trainlib",
        "library version": _version(),
        "license": TRAINLIB_LICENSE,
        "description": (f"Written by trainlib ({_version()}) from the route {route.name!r} ({_source_name(raw.source)}): the "
                        f"thesis model's track, i.e. the built route's {route.ds_m:g} m grid steps ({smoothing}) "
                        f"with their slopes (h_k - h_(k-1)) / dS as piecewise-constant gradients and the lowest "
                        f"speed limit overlapping each step; stops are the route's stops."),
    }
    return {
        "metadata": meta,
        "altitude": {"unit": "m", "value": float(route.elevation_m[0])},
        "stops": {"unit": "m", "values": _stops(route.stops_m, length)},
        "speed limits": _section("units", {"position": "m", "velocity": "km/h"}, merge_piecewise(x[:-1], limits)),
        "gradients": _section("units", {"position": "m", "slope": "permil"},
                              merge_piecewise(x[:-1], exact_permil(route.slope))),
    }


def _ttobench_back(raw: RawRoute, name: str | None) -> dict:
    """A TTOBench track written back from what :func:`trainlib.readers.read_ttobench_track` kept."""
    src = dict(raw.meta.get("metadata") or {})
    origin = ", ".join(f"{k} {src[k]}" for k in ("created by", "library version", "license") if k in src)
    meta = {
        "id": name or src.get("id") or raw.name,
        "created by": "trainlib",
        "library version": _version(),
        "license": src.get("license", "BSD 2-Clause License"),
        "description": (f"Written by trainlib ({_version()}) from the TTOBench track {src.get('id', raw.name)!r} "
                        f"({_source_name(raw.source)}; {origin or 'no metadata'}): its stops, speed limits and gradients "
                        f"unchanged."),
    }
    for k, v in src.items():
        if k not in meta and k != "description":
            meta[f"source {k}"] = v
    sl, gr = raw.meta["speed_limits"], raw.meta["gradients"]
    doc = {
        "metadata": meta,
        "altitude": {"unit": "m", "value": float(raw.elevation_m[0])},
        "stops": {"unit": "m", "values": [float(s) for s in raw.stops_m]},
        "speed limits": _section("units", {"position": "m", "velocity": "km/h"},
                                 merge_piecewise(sl["position_m"], sl["limit_kmh"])),
        "gradients": _section("units", {"position": "m", "slope": "permil"},
                              merge_piecewise(gr["position_m"], gr["permil"])),
    }
    for k in ("curvatures", "tunnels", "ETCS braking data"):
        if k in raw.meta:
            doc[k] = raw.meta[k]
    return doc


def track_part(doc: dict, start_m: float, end_m: float, name: str | None = None) -> dict:
    """The part [start_m, end_m] of a TTOBench track document, re-based to start at 0: its stops inside
    (the two ends become stops), the speed limits and gradients in force over it, the altitude at its
    start (the integral of the gradients), curvatures and tunnels left out. A part of the default
    route's document is the thesis model's track over that part: the same 50 m grid when it starts on
    a multiple of 50 m, the same slopes and limits."""
    start, end = float(start_m), float(end_m)
    stops = [float(s) for s in doc["stops"]["values"]]
    if not (stops[0] <= start < end <= stops[-1]):
        raise ValueError(f"track_part: [{start}, {end}] m is not inside the track [{stops[0]}, {stops[-1]}] m")

    def cut(values):
        pos = [float(p) for p, _ in values]
        first = max(i for i, p in enumerate(pos) if p <= start)
        out = [[0.0, float(values[first][1])]]
        out += [[p - start, float(v)] for p, v in values[first + 1:] if start < p < end]
        return out

    grad = [[float(p), float(v)] for p, v in doc.get("gradients", {"values": [[0.0, 0.0]]})["values"]]
    pos = np.array([p for p, _ in grad] + [stops[-1]])
    h = float(doc.get("altitude", {}).get("value", 0.0)) + np.concatenate(
        [[0.0], np.cumsum(np.array([v for _, v in grad]) * np.diff(pos) / 1000.0)])
    meta = dict(doc.get("metadata", {}))
    meta["id"] = name or f"{meta.get('id', 'track')} {start:g}-{end:g} m"
    meta["description"] = (f"{meta.get('description', '')} The part {start:g}-{end:g} m of it, positions "
                           f"re-based to start at 0 (trainlib.journeys.export.track_part).").strip()
    out = {"metadata": meta,
           "altitude": {"unit": "m", "value": float(np.interp(start, pos, h))},
           "stops": {"unit": "m", "values": [0.0] + [s - start for s in stops if start < s < end] + [end - start]},
           "speed limits": {"units": dict(doc["speed limits"]["units"]), "values": cut(doc["speed limits"]["values"])}}
    if "gradients" in doc:
        out["gradients"] = {"units": dict(doc["gradients"]["units"]), "values": cut(doc["gradients"]["values"])}
    return out


def ttobench_json_text(doc: dict) -> str:
    """A TTOBench document as JSON text (indented, floats in their shortest round-trip form, a final
    newline); a non-finite number is an error naming its key (TTOBench writes the curvatures' straight
    lines as the string "infinity", which passes)."""
    def check(obj, where):
        if isinstance(obj, float) and not math.isfinite(obj):
            raise ValueError(f"TTOBench document: {where} is not a finite number ({obj!r})")
        if isinstance(obj, dict):
            for k, v in obj.items():
                check(v, f"{where}.{k}")
        elif isinstance(obj, list):
            for i, v in enumerate(obj):
                check(v, f"{where}[{i}]")

    check(doc, "$")
    return json.dumps(doc, indent=1, ensure_ascii=False) + "\n"


__all__ = ["route_to_ttobench", "track_part", "ttobench_json_text", "exact_permil", "merge_piecewise"]
