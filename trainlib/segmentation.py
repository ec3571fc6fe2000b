"""Route segmentation: where the agent may switch power (thesis 2.3, 3.4, Eqs. 19-20).

Strategies (``segment(route, strategy)``):

* ``"fixed"``  - boundaries every ``length_m`` (6000 m) from the start; the remainder is the
  last segment (180.45 km -> 31 segments, the last 450 m).
* ``"equal"``  - ``count`` segments of equal length (default ``ceil(L / length_m)``: 31 of ~5821 m).
* ``"slope"``  - slope-threshold crossings of the smoothed profile (thesis 2.3, Fig. 18), below.
* ``"speed"``  - every point inside the route where the speed limit changes (each zone entry
  and exit; an edge where the limit is the same on both sides, e.g. two touching zones with equal
  limits, is not a change and gives no boundary).
* ``"combined"`` - the three-stage procedure of thesis 3.4: slope U speed boundaries, then
  every segment longer than ``max_length_m`` (6000 m) is split into the fewest equal parts
  that fit (``ceil(length / max_length_m)`` parts).  A slope boundary within 1e-6 m of a speed
  boundary is the same point and is labelled ``"speed"``.

Slope-threshold crossings, precisely.  With the slope h'(k dS) of Eq. (19) (``route.slope[k-1]``
is the slope of grid step k, between x_{k-1} and x_k, so it belongs to position x_k = k dS):

1. an *up crossing* (dir = +1) at x_k where h'(k dS) > h'_thresh and h'((k-1) dS) <= h'_thresh;
   a *down crossing* (dir = -1) at x_k where h'(k dS) < -h'_thresh and h'((k-1) dS) >= -h'_thresh.
   For k = 1 there is no previous value: a first step already beyond the threshold counts as a
   crossing at x_1.
2. The crossings, ordered along the route, are grouped into runs of equal direction.
3. The first crossing of every run except the first run is a boundary (thesis 3.4: a crossing
   is a boundary "only when [it] is followed by a previous crossing in a different direction").
   The route start stands in for the first run's boundary.

So the boundary sits where the track, after having been clearly rising (falling), first becomes
clearly falling (rising): at the grid point ending the first step whose slope is beyond the
opposite threshold.  Fluctuations inside the band [-h'_thresh, h'_thresh] and repeated
crossings of the same threshold give no boundary.

Boundary noise (Eq. 20, :meth:`Segmentation.with_noise`): each interior boundary moves by
N(0, sigma_seg) drawn from the given seeded Generator.  Draws that would break the order
(a gap below ``min_gap_m`` = 1 m to a neighbour) or leave the route (closer than ``min_gap_m``
to 0 or L) are *resampled*: the offending boundaries (both sides of a broken gap) are redrawn
from the same N(0, sigma) around their unperturbed positions until every constraint holds.
Nothing is clipped or reordered; after 1000 rounds a ``ValueError`` is raised.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from .readers import default_route
from .route import DEFAULT_ROUTE_DIR, RawRoute, Route, SpeedZone, build_route, speed_limit_at, step_speed_limit

STRATEGIES = ("combined", "fixed", "equal", "slope", "speed")
"""Names accepted by :func:`segment`."""
STAGES = ("speed", "slope", "split", "fixed", "equal")
"""Labels of interior boundaries by the stage that produced them."""
DEFAULT_LENGTH_M = 6000.0
"""Fixed segment length and Delta S_max of thesis 3.4."""
DEFAULT_SLOPE_THRESH = 0.002
"""Slope toleration threshold h'_thresh, thesis 3.4."""
DEFAULT_SIGMA_SEG_M = 5.0
"""Boundary noise sigma_seg in metres, thesis 3.4."""
_SAME_M = 1e-6


@dataclass(frozen=True)
class SegmentationConfig:
    """Parameters of :func:`segment` (thesis 2.3, 3.4); serialised beside results.

    ``EnvConfig.segmentation`` holds one of these (the experiment files keep their flat
    ``[env]`` keys ``segmentation``, ``segment_length_m``, ``segment_count``, ``slope_thresh``,
    ``max_segment_length_m``; see :data:`trainlib.env.SEGMENTATION_KEYS`).
    """

    strategy: str = "combined"
    """One of ``STRATEGIES``: "fixed", "equal", "slope", "speed" or "combined" (thesis 2.3, 3.4)."""
    length_m: float = DEFAULT_LENGTH_M
    """Segment length of "fixed" in metres, and ceil(L / length_m) the default count of "equal" (thesis 3.6-3.7)."""
    count: int | None = None
    """Number of segments of "equal" (None: ceil(L / length_m)); ignored by the other strategies (thesis 3.7)."""
    slope_thresh: float = DEFAULT_SLOPE_THRESH
    """Slope toleration threshold h'_thresh of the slope stage, a slope (Eq. 19; thesis 3.4)."""
    max_length_m: float = DEFAULT_LENGTH_M
    """Delta S_max in metres: the split stage of "combined" cuts longer segments into equal parts (thesis 3.4)."""

    def __post_init__(self) -> None:
        if self.strategy not in STRATEGIES:
            raise ValueError(f"segment: unknown strategy {self.strategy!r}; expected one of {STRATEGIES}")
        for name in ("length_m", "max_length_m"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"segment: {name} must be positive, got {v!r}")
        v = self.slope_thresh
        if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise ValueError(f"segment: slope_thresh must be >= 0, got {v!r}")
        if self.count is not None and (isinstance(self.count, bool) or not isinstance(self.count, int)
                                       or self.count < 1):
            raise ValueError(f"segment: count must be a positive integer, got {self.count!r}")

    def to_dict(self) -> dict:
        return {"strategy": self.strategy, "length_m": self.length_m, "count": self.count,
                "slope_thresh": self.slope_thresh, "max_length_m": self.max_length_m}

    def segment(self, route: Route) -> "Segmentation":
        """:func:`segment` of ``route`` with these parameters (``count`` only for "equal")."""
        return segment(route, self.strategy, length_m=self.length_m,
                       count=self.count if self.strategy == "equal" else None,
                       slope_thresh=self.slope_thresh, max_length_m=self.max_length_m)


@dataclass(frozen=True, eq=False)
class Segmentation:
    """A route cut into segments; per-segment features are derived arrays of shape (n,)."""

    route: Route
    """The route that is cut."""
    strategy: str
    """The strategy that produced the boundaries (``+noise`` appended after :meth:`with_noise`)."""
    boundaries_m: np.ndarray
    """Segment edges (n+1,), strictly increasing from 0 to the route length."""
    stage: tuple[str, ...]
    """Stage of each interior boundary (n-1,): speed | slope | split | fixed | equal."""
    meta: dict = field(default_factory=dict)
    """Counts by stage, configuration, noise seed info."""

    def __post_init__(self) -> None:
        b = self.route.check_boundaries(self.boundaries_m)
        object.__setattr__(self, "boundaries_m", b)
        if len(self.stage) != b.size - 2:
            raise ValueError(f"Segmentation.stage: {len(self.stage)} labels for {b.size - 2} interior boundaries")
        bad = [s for s in self.stage if s not in STAGES]
        if bad:
            raise ValueError(f"Segmentation.stage: unknown label {bad[0]!r}; expected one of {STAGES}")
        object.__setattr__(self, "stage", tuple(self.stage))

    # --- derived per-segment arrays -------------------------------------------------------
    @property
    def n_segments(self) -> int:
        return int(self.boundaries_m.size - 1)

    @property
    def interior_m(self) -> np.ndarray:
        """Interior boundaries (n-1,)."""
        return self.boundaries_m[1:-1]

    @property
    def starts_m(self) -> np.ndarray:
        return self.boundaries_m[:-1]

    @property
    def ends_m(self) -> np.ndarray:
        return self.boundaries_m[1:]

    @property
    def lengths_m(self) -> np.ndarray:
        return np.diff(self.boundaries_m)

    @cached_property
    def mean_slope(self) -> np.ndarray:
        """Mean slope of each segment, (h(end) - h(start)) / length (smoothed profile)."""
        return self.route.slope_between(self.starts_m, self.ends_m)

    @cached_property
    def third_slopes(self) -> np.ndarray:
        """Mean slopes of the three equal thirds of each segment (n, 3)."""
        a, L = self.starts_m, self.lengths_m
        edges = a[:, None] + L[:, None] * np.array([0.0, 1 / 3, 2 / 3, 1.0])[None, :]
        edges[:, -1] = self.ends_m
        return self.route.slope_between(edges[:, :-1], edges[:, 1:])

    @cached_property
    def speed_limit_mps(self) -> np.ndarray:
        """Route speed limit of each segment: the minimum over the segment (m/s)."""
        steps = self.route.steps(self.boundaries_m)
        return np.minimum.reduceat(steps.vmax_mps, steps.segment_edges[:-1])

    def lookahead_slopes(self, x_m, m_points: int = 4, spacing_m: float = 2000.0) -> np.ndarray:
        """:func:`lookahead_slopes` on this segmentation's route."""
        return lookahead_slopes(self.route, x_m, m_points, spacing_m)

    def counts(self) -> dict:
        """Number of interior boundaries by stage, and of segments."""
        out = {s: int(sum(1 for t in self.stage if t == s)) for s in STAGES if s in self.stage}
        out["boundaries"] = len(self.stage)
        out["segments"] = self.n_segments
        return out

    def with_noise(self, rng: np.random.Generator, sigma_m: float = DEFAULT_SIGMA_SEG_M,
                   min_gap_m: float = 1.0, max_rounds: int = 1000) -> "Segmentation":
        """Boundaries moved by N(0, sigma_m) (thesis Eq. 20); violators resampled (module doc)."""
        if not (np.isfinite(sigma_m) and sigma_m >= 0):
            raise ValueError(f"with_noise: sigma_m must be >= 0, got {sigma_m}")
        x0 = self.interior_m
        if x0.size == 0 or sigma_m == 0:
            return self
        if np.any(np.diff(self.boundaries_m) < min_gap_m):
            raise ValueError(f"with_noise: some segments are shorter than min_gap_m={min_gap_m} m already")
        L = self.route.length_m
        x = x0 + rng.normal(0.0, sigma_m, x0.size)
        for _ in range(max_rounds):
            full = np.concatenate([[0.0], x, [L]])
            short = np.diff(full) < min_gap_m            # gap j lies between full[j] and full[j+1]
            if not short.any():
                break
            redo = np.zeros(full.size, bool)
            redo[:-1] |= short
            redo[1:] |= short
            redo = redo[1:-1]
            x[redo] = x0[redo] + rng.normal(0.0, sigma_m, int(redo.sum()))
        else:
            raise ValueError(f"with_noise: could not keep boundaries {min_gap_m} m apart in {max_rounds} rounds")
        meta = dict(self.meta, noise_sigma_m=float(sigma_m))
        return Segmentation(self.route, self.strategy + "+noise", np.concatenate([[0.0], x, [L]]),
                            self.stage, meta)

    def to_dict(self) -> dict:
        return {"strategy": self.strategy, "n_segments": self.n_segments,
                "counts": self.counts(), "boundaries_m": self.boundaries_m.tolist(),
                "stage": list(self.stage), "meta": self.meta}


# ---------------------------------------------------------------------------
# the stages
# ---------------------------------------------------------------------------

def fixed_boundaries(length_total_m: float, length_m: float = DEFAULT_LENGTH_M) -> np.ndarray:
    """Interior boundaries every ``length_m``; the remainder is the last segment."""
    if not (np.isfinite(length_m) and length_m > 0):
        raise ValueError(f"segment: length_m must be positive, got {length_m}")
    n_full = int(math.floor(length_total_m / length_m + 1e-9))
    x = np.arange(1, n_full + 1) * length_m
    return x[x < length_total_m - _SAME_M]


def equal_boundaries(length_total_m: float, count: int) -> np.ndarray:
    """Interior boundaries of ``count`` equal segments."""
    if int(count) != count or count < 1:
        raise ValueError(f"segment: count must be a positive integer, got {count}")
    return length_total_m * np.arange(1, int(count)) / int(count)


def slope_crossings(route: Route, slope_thresh: float = DEFAULT_SLOPE_THRESH) -> tuple[np.ndarray, np.ndarray]:
    """Threshold crossings of the slope (Eq. 19): positions x_k (m) and directions dir(k) = +-1."""
    if not (np.isfinite(slope_thresh) and slope_thresh >= 0):
        raise ValueError(f"segment: slope_thresh must be >= 0, got {slope_thresh}")
    s = route.slope
    prev = np.concatenate([[0.0], s[:-1]])                 # k = 1: no previous value, treat as in band
    up = (s > slope_thresh) & ~(prev > slope_thresh)
    down = (s < -slope_thresh) & ~(prev < -slope_thresh)
    idx = np.flatnonzero(up | down)
    return route.x_m[idx + 1], np.where(up[idx], 1, -1)


def slope_boundaries(route: Route, slope_thresh: float = DEFAULT_SLOPE_THRESH) -> np.ndarray:
    """Boundaries where the crossing direction changes (thesis 2.3, Fig. 18; module doc)."""
    x, d = slope_crossings(route, slope_thresh)
    if x.size < 2:
        return np.empty(0)
    change = np.flatnonzero(d[1:] != d[:-1]) + 1
    b = x[change]
    return b[(b > _SAME_M) & (b < route.length_m - _SAME_M)]


def speed_boundaries(route: Route) -> np.ndarray:
    """Points inside the route where the speed limit changes (zone entries and exits)."""
    cand = np.unique(np.array([e for z in route.zones for e in (z.start_m, z.end_m)], float))
    cand = cand[(cand > _SAME_M) & (cand < route.length_m - _SAME_M)]
    if cand.size == 0:
        return cand
    left = speed_limit_at(cand - 1e-3, route.zones, route.default_limit_kmh)
    right = speed_limit_at(cand, route.zones, route.default_limit_kmh)
    return cand[np.abs(left - right) > 1e-9]


def split_long(boundaries_m: np.ndarray, max_length_m: float = DEFAULT_LENGTH_M) -> np.ndarray:
    """Points that split every segment longer than ``max_length_m`` into the fewest equal parts."""
    if not (np.isfinite(max_length_m) and max_length_m > 0):
        raise ValueError(f"segment: max_length_m must be positive, got {max_length_m}")
    b = np.asarray(boundaries_m, float)
    out = []
    for a, e in zip(b[:-1], b[1:]):
        parts = int(math.ceil((e - a) / max_length_m - 1e-9))
        if parts > 1:
            out.extend(a + (e - a) * np.arange(1, parts) / parts)
    return np.asarray(out, float)


def _merge(length_m: float, groups: list[tuple[str, np.ndarray]]) -> tuple[np.ndarray, tuple[str, ...]]:
    """Union of labelled boundary sets; a point within 1e-6 m of an earlier group's is dropped."""
    xs, labels = np.empty(0), []
    for name, pts in groups:
        pts = np.asarray(pts, float)
        if xs.size:
            near = np.abs(pts[:, None] - xs[None, :]).min(axis=1) < _SAME_M if pts.size else np.empty(0, bool)
            pts = pts[~near]
        xs = np.concatenate([xs, pts])
        labels += [name] * pts.size
    order = np.argsort(xs, kind="stable")
    return np.concatenate([[0.0], xs[order], [length_m]]), tuple(labels[i] for i in order)


def segment(route: Route, strategy: str = "combined", *, length_m: float = DEFAULT_LENGTH_M,
            count: int | None = None, slope_thresh: float = DEFAULT_SLOPE_THRESH,
            max_length_m: float = DEFAULT_LENGTH_M) -> Segmentation:
    """Cut ``route`` into segments by ``strategy`` (thesis 2.3 and 3.4; see the module doc)."""
    cfg = SegmentationConfig(strategy, float(length_m), count, float(slope_thresh), float(max_length_m))
    L = route.length_m
    if strategy == "fixed":
        b, st = _merge(L, [("fixed", fixed_boundaries(L, length_m))])
    elif strategy == "equal":
        n = int(math.ceil(L / length_m - 1e-9)) if count is None else count
        b, st = _merge(L, [("equal", equal_boundaries(L, n))])
    elif strategy == "slope":
        b, st = _merge(L, [("slope", slope_boundaries(route, slope_thresh))])
    elif strategy == "speed":
        b, st = _merge(L, [("speed", speed_boundaries(route))])
    elif strategy == "combined":
        b0, st0 = _merge(L, [("speed", speed_boundaries(route)),
                             ("slope", slope_boundaries(route, slope_thresh))])
        extra = split_long(b0, max_length_m)
        b, st = _merge(L, [(s, [x]) for s, x in zip(st0, b0[1:-1])] + [("split", extra)])
    else:
        raise ValueError(f"segment: unknown strategy {strategy!r}; expected one of {STRATEGIES}")
    seg = Segmentation(route, strategy, b, st, {"config": cfg.to_dict()})
    seg.meta["counts"] = seg.counts()
    return seg


def lookahead_slopes(route: Route, x_m, m_points: int = 4, spacing_m: float = 2000.0) -> np.ndarray:
    """Mean slopes of the M consecutive windows [x + j l, x + (j+1) l), j = 0..M-1, beyond x.

    The profile is extended flat past the route end, so a window past the end has slope 0 and a
    window crossing the end has (h(L) - h(a)) / l.  ``x_m`` scalar -> (M,); array (...,) -> (..., M).
    """
    if int(m_points) != m_points or m_points < 1:
        raise ValueError(f"lookahead_slopes: m_points must be a positive integer, got {m_points}")
    if not (np.isfinite(spacing_m) and spacing_m > 0):
        raise ValueError(f"lookahead_slopes: spacing_m must be positive, got {spacing_m}")
    x = np.asarray(x_m, float)
    edges = x[..., None] + spacing_m * np.arange(int(m_points) + 1)
    h = route.height_at(np.clip(edges, 0.0, route.length_m))   # np.interp: flat past the ends
    return np.diff(h, axis=-1) / spacing_m


# ---------------------------------------------------------------------------
# a synthetic route for tests, docs and benchmarks while the default route is missing
# ---------------------------------------------------------------------------

def synthetic_route(length_m: float = 180_450.0, seed: int = 0, sigma_m: float | None = 1000.0) -> Route:
    """A hilly 180.45 km test route with a few speed zones (not real data).

    Elevation: 120 m plus a sum of sines (wavelengths 9-40 km, amplitudes 3-15 m) and seeded
    N(0, 1 m) noise on 100 m samples, smoothed like a DEM profile.  Zones: 60 km/h at both ends
    and around three stations, 80 km/h in two stretches (zones beyond a shorter ``length_m`` dropped).
    """
    rng = np.random.default_rng(seed)
    x = np.arange(0.0, length_m, 100.0)
    x = np.append(x, length_m) if x[-1] < length_m else x
    h = (120.0 + 15.0 * np.sin(2 * np.pi * x / 40_000.0) + 8.0 * np.sin(2 * np.pi * x / 17_000.0 + 1.0)
         + 4.0 * np.sin(2 * np.pi * x / 9_000.0 + 2.0) + rng.normal(0.0, 1.0, x.size))
    zones = (SpeedZone(0.0, 2500.0, 60.0), SpeedZone(40_000.0, 43_000.0, 60.0),
             SpeedZone(70_000.0, 82_000.0, 80.0), SpeedZone(101_000.0, 104_500.0, 50.0),
             SpeedZone(130_000.0, 139_000.0, 80.0), SpeedZone(length_m - 2450.0, length_m, 60.0))
    # shorter routes keep the zones that start inside them (cut at the end)
    zones = tuple(SpeedZone(z.start_m, min(z.end_m, length_m), z.limit_kmh) for z in zones
                  if 0.0 <= z.start_m < length_m - 1.0 and z.end_m > z.start_m)
    raw = RawRoute("synthetic", f"trainlib.segmentation.synthetic_route(seed={seed})", x, h, zones=zones)
    return build_route(raw, sigma_m=sigma_m)


def route_or_synthetic() -> Route:
    """The default route if its data folder is present, else :func:`synthetic_route` (with a warning: a library prints nothing)."""
    if (DEFAULT_ROUTE_DIR / "route.json").exists():
        return default_route()
    warnings.warn(f"{DEFAULT_ROUTE_DIR} missing; using the synthetic route", stacklevel=2)
    return synthetic_route()
