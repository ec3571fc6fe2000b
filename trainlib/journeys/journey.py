"""Journeys: timing points with time windows and speed bounds, legs between stops (TTOBench journeys).

A TTOBench journey (Kouzoupis et al., Oper. Res. Forum 4:67, 2023, journeys/README.md) is an ordered
list of timing points [position m, earliest s, latest s, min km/h, max km/h] (null = free). A stopping
point has both speed bounds 0; an intermediate station is two consecutive stopping points at one
position (arrival, then departure: the dwell lies between them); any other point is a passing point.
Times count from the journey's start. Inside, everything is SI (m, s, m/s).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from ..physics import KMH
from ..readers import load_json


@dataclass(frozen=True)
class TimingPoint:
    """A position with an optional time window and optional speed bounds (SI; None = free)."""

    position_m: float
    earliest_s: float | None = None
    latest_s: float | None = None
    min_speed_mps: float | None = None
    max_speed_mps: float | None = None

    @property
    def is_stop(self) -> bool:
        """A stopping point: both speed bounds 0."""
        return self.min_speed_mps == 0 and self.max_speed_mps == 0


@dataclass(frozen=True)
class Journey:
    """Ordered timing points on one track; a station = two consecutive stopping points at one position."""

    name: str
    points: tuple[TimingPoint, ...]
    source: str = ""
    track: str = ""
    """The associated track's id (TTOBench ``metadata.associated track``), "" if not given."""
    min_dwell_s: float = 0.0
    """Least time standing at every intermediate station (between its arrival and departure points),
    beside their windows; 0 for TTOBench files (their windows say it), set by journey_between_stops."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "points", tuple(self.points))
        _check_points(self.points, self.source or self.name)

    def legs(self) -> list[tuple[int, int]]:
        """(start index, end index) of each leg: consecutive stopping points at different positions."""
        stops = [i for i, p in enumerate(self.points) if p.is_stop]
        return [(a, b) for a, b in zip(stops, stops[1:]) if self.points[b].position_m > self.points[a].position_m]

    @property
    def stops_m(self) -> tuple[float, ...]:
        """Positions of the stopping points (each station once)."""
        out: list[float] = []
        for p in self.points:
            if p.is_stop and (not out or p.position_m != out[-1]):
                out.append(p.position_m)
        return tuple(out)

    @property
    def start_m(self) -> float:
        return self.points[0].position_m

    @property
    def end_m(self) -> float:
        return self.points[-1].position_m


def _check_points(points, where: str) -> None:
    """The TTOBench timing point rules (journeys/README.md); ValueError naming 'timing points[i]'."""
    def bad(i, what):
        return ValueError(f"{where}: field 'timing points[{i}]': {what}")

    if len(points) < 2:
        raise ValueError(f"{where}: field 'timing points': at least two timing points are needed, got {len(points)}")
    for i, p in enumerate(points):
        for name in ("position_m", "earliest_s", "latest_s", "min_speed_mps", "max_speed_mps"):
            v = getattr(p, name)
            if v is None and name == "position_m" or v is not None and not (math.isfinite(v) and v >= 0):
                raise bad(i, f"{name} must be a finite number >= 0" + ("" if name == "position_m" else " or null")
                          + f", got {v!r}")
        for lo, hi, what in ((p.earliest_s, p.latest_s, "time"), (p.min_speed_mps, p.max_speed_mps, "speed")):
            if lo is not None and hi is not None and lo > hi:
                raise bad(i, f"the lower {what} constraint {lo:g} exceeds the upper one {hi:g}")
        if i and p.position_m < points[i - 1].position_m:
            raise bad(i, f"positions must not decrease ({points[i - 1].position_m:g} m then {p.position_m:g} m)")
        if i and p.position_m == points[i - 1].position_m:
            if not (p.is_stop and points[i - 1].is_stop):
                raise bad(i, f"equal positions ({p.position_m:g} m) are only allowed for consecutive stopping points")
            if i > 1 and points[i - 2].position_m == p.position_m:
                raise bad(i, f"a station is two stopping points (arrival, departure); a third at {p.position_m:g} m")
    for i in (0, len(points) - 1):
        if not points[i].is_stop:
            raise bad(i, "the first and the last timing point must be stopping points (both speed bounds 0)")


def _value(path, i: int, j: int, v):
    names = ("position", "lower time constraint", "upper time constraint", "lower speed constraint",
             "upper speed constraint")
    if v is None and j > 0:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"{path}: field 'timing points[{i}]': {names[j]} must be a finite number"
                         f"{'' if j == 0 else ' or null'}, got {v!r}")
    return float(v)


def read_ttobench_journey(path) -> Journey:
    """Read a TTOBench journey JSON (journeys/README.md) and check its timing point rules.

    Units: position m, times s, speeds km/h or m/s (converted to m/s). Every problem is one line naming
    the file and ``'timing points[i]'`` (or the field).
    """
    path = Path(path)
    doc = load_json(path)
    sec = doc.get("timing points") if isinstance(doc, dict) else None
    if not isinstance(sec, dict):
        raise ValueError(f"{path}: field 'timing points': missing (not a TTOBench journey)")
    units = sec.get("units") if isinstance(sec.get("units"), dict) else {}
    want = {"position": ("m",), "lower time constraint": ("s",), "upper time constraint": ("s",),
            "lower speed constraint": ("km/h", "m/s"), "upper speed constraint": ("km/h", "m/s")}
    for key, ok in want.items():
        if units.get(key) not in ok:
            raise ValueError(f"{path}: field 'timing points.units.{key}': unit {units.get(key)!r}, expected "
                             f"{' or '.join(ok)}")
    vals = sec.get("values")
    if not isinstance(vals, list):
        raise ValueError(f"{path}: field 'timing points.values': expected a list of timing points")
    points = []
    for i, row in enumerate(vals):
        if not isinstance(row, list) or len(row) != 5:
            raise ValueError(f"{path}: field 'timing points[{i}]': expected [position, earliest, latest, min speed, "
                             f"max speed], got {row!r}")
        x, t0, t1, v0, v1 = (_value(path, i, j, v) for j, v in enumerate(row))
        f = [KMH if units[k] == "km/h" else 1.0 for k in ("lower speed constraint", "upper speed constraint")]
        points.append(TimingPoint(x, t0, t1, None if v0 is None else v0 * f[0], None if v1 is None else v1 * f[1]))
    meta = doc.get("metadata") if isinstance(doc.get("metadata"), dict) else {}
    name = meta.get("id") if isinstance(meta.get("id"), str) else path.stem
    track = meta.get("associated track") if isinstance(meta.get("associated track"), str) else ""
    return Journey(name, tuple(points), str(path), track)


def journey_between_stops(stops_m, i: int, j: int, t_max_s: float, *, stop_at_intermediate: bool = False,
                          dwell_s: float = 0.0, name: str = "") -> Journey:
    """One trip from stop i to stop j (indices into ``stops_m``), departing at 0 and arriving by ``t_max_s``.

    Intermediate stops are passed (no timing point), or with ``stop_at_intermediate`` stopped at: an
    arrival and a departure point each, free windows, at least ``dwell_s`` between them (min_dwell_s).
    """
    stops = [float(s) for s in stops_m]
    if not (0 <= i < j < len(stops)):
        raise ValueError(f"stops {i} -> {j}: need 0 <= i < j < {len(stops)} (the track's stops)")
    if not (math.isfinite(t_max_s) and t_max_s > 0) or not (math.isfinite(dwell_s) and dwell_s >= 0):
        raise ValueError(f"t_max_s must be positive and dwell_s >= 0, got {t_max_s} and {dwell_s}")
    pts = [TimingPoint(stops[i], 0.0, 0.0, 0.0, 0.0)]
    if stop_at_intermediate:
        for s in stops[i + 1:j]:
            pts += [TimingPoint(s, None, None, 0.0, 0.0), TimingPoint(s, None, None, 0.0, 0.0)]
    pts.append(TimingPoint(stops[j], None, float(t_max_s), 0.0, 0.0))
    return Journey(name or f"stops_{i}_to_{j}", tuple(pts), min_dwell_s=float(dwell_s) if stop_at_intermediate else 0.0)


__all__ = ["Journey", "TimingPoint", "journey_between_stops", "read_ttobench_journey"]
