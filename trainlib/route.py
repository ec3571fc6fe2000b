"""Route data: distances, smoothed height profile, slopes and speed limits (thesis 2.1, 3.1).

A route is read as ordered points (``RawRoute``: along-track distance, raw
elevation, optional lat/lon, speed zones) and built into a ``Route`` on a
uniform grid of step dS (default 50 m):

* along-track distance by the haversine formula, Eqs. (5)-(7);
* Nadaraya-Watson Gaussian-kernel smoothing of the elevation, Eqs. (8)-(9),
  with the distance between a grid point and an observed point measured along
  the track;
* slope h'(k dS), Eq. (19);
* the speed limit v_max(x): a default limit (90 km/h) lowered inside zones.

Readers for CSV, GPX, TTOBench JSON, route folders and SRTM tiles, and
:func:`trainlib.readers.load_route` / :func:`trainlib.readers.default_route` (read and build a
route), live in :mod:`trainlib.readers`, which imports this module (never the other way).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from .physics import KMH

EARTH_RADIUS_M = 6_371_000.0
"""Earth radius R in metres, thesis Eq. (5)."""
DEFAULT_LIMIT_KMH = 90.0
"""Speed limit outside any zone, thesis 3.1."""
DEFAULT_SIGMA_M = 1000.0
"""Smoothing sigma chosen in thesis 3.1."""
DEFAULT_STEP_M = 50.0
"""Simulation step dS, thesis 3.2."""
_EDGE_TOL_M = 1e-6
ELEVATION_RANGE_M = (-500.0, 9000.0)
"""Accepted heights in m (the Dead Sea shore is at -430 m, Everest at 8849 m); outside is an error."""
MAX_GRADIENT = 0.1
"""Largest accepted |slope| of a built profile and of a TTOBench gradient (100 permil; adhesion
railways stay below ~70 permil, the shipped tracks below 40)."""
MAX_SPEED_LIMIT_KMH = 500.0
"""Largest accepted speed limit in km/h."""
MAX_ROUTE_LENGTH_M = 1.0e7
"""Largest accepted route length (10 000 km; the Trans-Siberian is 9 289 km)."""
MIN_ROUTE_LENGTH_M = 100.0
"""Shortest route a file may describe (two 50 m steps); shorter ones are refused by :func:`trainlib.readers.load_route`."""


def haversine_m(lat1_deg, lon1_deg, lat2_deg, lon2_deg, radius_m: float = EARTH_RADIUS_M):
    """Great-circle distance in metres by the haversine formula, thesis Eqs. (5)-(7)."""
    phi1, phi2 = np.radians(lat1_deg), np.radians(lat2_deg)
    dphi = phi2 - phi1
    dlam = np.radians(np.asarray(lon2_deg, float) - np.asarray(lon1_deg, float))
    hav = np.sin(dphi / 2.0) ** 2 + np.cos(phi1) * np.cos(phi2) * np.sin(dlam / 2.0) ** 2   # Eq. (7)
    hav = np.clip(hav, 0.0, 1.0)
    c = 2.0 * np.arctan2(np.sqrt(hav), np.sqrt(1.0 - hav))                                   # Eq. (6)
    return radius_m * c                                                                       # Eq. (5)


def along_track_m(lat_deg, lon_deg) -> np.ndarray:
    """Cumulative along-track distance of ordered points, starting at 0 (sum of Eq. 5)."""
    lat, lon = np.asarray(lat_deg, float), np.asarray(lon_deg, float)
    d = haversine_m(lat[:-1], lon[:-1], lat[1:], lon[1:])
    return np.concatenate([[0.0], np.cumsum(d)])


_NW_TAIL = 40.0
"""Weights below exp(-_NW_TAIL) ~ 4e-18 of the nearest point's are left out of Eq. (9)."""
_NW_BLOCK = 2_000_000
"""Largest (grid points x observations) block the windowed sum holds in memory at once."""
_NW_DENSE = 4_000_000
"""Up to this many (chunk x observations) weights the plain dense sum is used (the default route: 1.8e6)."""


def nadaraya_watson(x_eval_m, x_obs_m, h_obs_m, sigma_m: float, chunk: int = 4096) -> np.ndarray:
    """Gaussian-kernel Nadaraya-Watson regression, thesis Eqs. (8)-(9).

    ``w_i = exp(-(x - x_i)^2 / (2 sigma^2))`` and ``h(x) = sum w_i h_i / sum w_i``.  Weights are
    taken relative to the nearest observation's (so far-away grid points cannot underflow to 0/0),
    and only observations whose relative weight exceeds exp(-40) ~ 4e-18 enter the sums (the rest
    change h by less than 1e-17 of the height range): each grid point sees the points within
    about 9 sigma, found by binary search in the sorted positions, so memory is O(points) and
    the work O(grid points x points per 9 sigma).  ``chunk`` caps the grid points per block.
    Small problems (``min(chunk, grid points) x points <= 4e6``, e.g. the default route's 434
    points) take the plain dense sum over every point (the terms left out elsewhere are below
    double rounding); the two agree to 3e-14 m on the default route.
    """
    if not (np.isfinite(sigma_m) and sigma_m > 0):
        raise ValueError(f"sigma_m must be positive, got {sigma_m!r}")
    x_eval = np.asarray(x_eval_m, float)
    x_obs = np.asarray(x_obs_m, float).ravel()
    h_obs = np.asarray(h_obs_m, float).ravel()
    if x_obs.size == 0 or x_obs.shape != h_obs.shape:
        raise ValueError(f"nadaraya_watson: need matching non-empty observations, got {x_obs.shape} and {h_obs.shape}")
    if min(int(chunk), x_eval.size) * x_obs.size <= _NW_DENSE:
        return _nw_dense(x_eval, x_obs, h_obs, sigma_m, max(1, int(chunk)))
    if np.any(np.diff(x_obs) < 0):
        o = np.argsort(x_obs, kind="stable")
        x_obs, h_obs = x_obs[o], h_obs[o]
    flat = x_eval.ravel()
    order = np.argsort(flat, kind="stable")
    xe = flat[order]
    n = x_obs.size
    j = np.searchsorted(x_obs, xe)
    d_left = np.where(j > 0, xe - x_obs[np.maximum(j - 1, 0)], np.inf)
    d_right = np.where(j < n, x_obs[np.minimum(j, n - 1)] - xe, np.inf)
    d_min = np.minimum(d_left, d_right)
    reach = np.sqrt(d_min * d_min + 2.0 * _NW_TAIL * sigma_m * sigma_m)
    lo = np.searchsorted(x_obs, xe - reach, side="left")
    hi = np.searchsorted(x_obs, xe + reach, side="right")
    lo = np.minimum(lo, np.maximum(j - 1, 0))            # the nearest point is always inside
    hi = np.maximum(hi, np.minimum(j + 1, n))
    out_sorted = np.empty(xe.size)
    start, chunk = 0, max(1, int(chunk))
    while start < xe.size:
        width = int(hi[start] - lo[start])
        stop = min(xe.size, start + chunk, start + max(1, _NW_BLOCK // max(width, 1)))
        a, b = int(lo[start:stop].min()), int(hi[start:stop].max())
        while stop - start > 1 and (stop - start) * (b - a) > _NW_BLOCK:
            stop = start + (stop - start) // 2
            a, b = int(lo[start:stop].min()), int(hi[start:stop].max())
        cols = np.arange(a, b)
        inside = (cols[None, :] >= lo[start:stop, None]) & (cols[None, :] < hi[start:stop, None])
        z = -np.square(xe[start:stop, None] - x_obs[None, a:b]) / (2.0 * sigma_m * sigma_m)     # Eq. (8)
        z = np.where(inside, z, -np.inf)
        z -= z.max(axis=1, keepdims=True)
        w = np.exp(z)
        out_sorted[start:stop] = (w @ h_obs[a:b]) / w.sum(axis=1)                            # Eq. (9)
        start = stop
    out = np.empty(flat.size)
    out[order] = out_sorted
    return out.reshape(x_eval.shape)


def _nw_dense(x_eval, x_obs, h_obs, sigma_m: float, chunk: int) -> np.ndarray:
    """Eqs. (8)-(9) summed over every observation, ``chunk`` grid points at a time."""
    out = np.empty(x_eval.shape)
    flat_x, flat_out = x_eval.ravel(), out.ravel()
    for start in range(0, flat_x.size, chunk):
        xe = flat_x[start:start + chunk, None]
        z = -np.square(xe - x_obs[None, :]) / (2.0 * sigma_m * sigma_m)                       # Eq. (8)
        z -= z.max(axis=1, keepdims=True)
        w = np.exp(z)
        flat_out[start:start + chunk] = (w @ h_obs) / w.sum(axis=1)                            # Eq. (9)
    return out


def slope(elevation_m, ds_m) -> np.ndarray:
    """Slope h'(k dS) = (h(k dS) - h((k-1) dS)) / dS for k = 1..K, thesis Eq. (19)."""
    h = np.asarray(elevation_m, float)
    return np.diff(h) / np.broadcast_to(np.asarray(ds_m, float), (h.size - 1,))


@dataclass(frozen=True)
class SpeedZone:
    """A limited-speed zone [start_m, end_m) with its limit in km/h."""

    start_m: float
    end_m: float
    limit_kmh: float


@dataclass(frozen=True, eq=False)
class RawRoute:
    """A route as read from a file: ordered points along the track, before smoothing."""

    name: str
    source: str
    """File or folder the route came from (named in every error)."""
    distance_m: np.ndarray
    """Along-track position of each point, strictly increasing from 0."""
    elevation_m: np.ndarray
    """Raw elevation of each point in metres."""
    lat_deg: np.ndarray | None = None
    lon_deg: np.ndarray | None = None
    zones: tuple[SpeedZone, ...] = ()
    default_limit_kmh: float = DEFAULT_LIMIT_KMH
    stops_m: tuple[float, ...] = ()
    needs_smoothing: bool = True
    """True for noisy point samples (DEM elevations); False for exact profiles (TTOBench)."""
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        validate_raw(self)

    @property
    def length_m(self) -> float:
        return float(self.distance_m[-1])


def validate_raw(raw: RawRoute) -> None:
    """Check a raw route; raise ``ValueError`` naming the source and the row or field."""
    src = raw.source
    x = np.asarray(raw.distance_m, float)
    h = np.asarray(raw.elevation_m, float)
    if x.ndim != 1 or h.shape != x.shape:
        raise ValueError(f"{src}: distance and elevation must be 1-D of equal length, got {x.shape} and {h.shape}")
    if x.size < 2:
        raise ValueError(f"{src}: a route needs at least two points, got {x.size}")
    for name, arr in (("distance_m", x), ("elevation_m", h)):
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            raise ValueError(f"{src}: point {bad[0]} (0-based): {name} is not a finite number")
    if abs(x[0]) > _EDGE_TOL_M:
        raise ValueError(f"{src}: point 0: the first position must be 0 m, got {x[0]}")
    lo, hi = ELEVATION_RANGE_M
    bad = np.flatnonzero((h < lo) | (h > hi))
    if bad.size:
        raise ValueError(f"{src}: point {bad[0]} (0-based): elevation {h[bad[0]]:g} m outside the accepted "
                         f"range [{lo:g}, {hi:g}] m")
    if x[-1] > MAX_ROUTE_LENGTH_M:
        raise ValueError(f"{src}: route length {x[-1]:g} m exceeds the accepted {MAX_ROUTE_LENGTH_M:g} m")
    steps = np.diff(x)
    bad = np.flatnonzero(steps <= 0)
    if bad.size:
        raise ValueError(f"{src}: point {bad[0] + 1} (0-based): positions must increase strictly "
                         f"({x[bad[0]]} m then {x[bad[0] + 1]} m; repeated or backward point)")
    if not (np.isfinite(raw.default_limit_kmh) and raw.default_limit_kmh > 0):
        raise ValueError(f"{src}: default_limit_kmh must be positive, got {raw.default_limit_kmh}")
    if raw.default_limit_kmh > MAX_SPEED_LIMIT_KMH:
        raise ValueError(f"{src}: default_limit_kmh {raw.default_limit_kmh:g} exceeds the accepted "
                         f"{MAX_SPEED_LIMIT_KMH:g} km/h")
    length = x[-1]
    for i, z in enumerate(raw.zones):
        where = f"{src}: speed zone {i}"
        if not all(np.isfinite([z.start_m, z.end_m, z.limit_kmh])):
            raise ValueError(f"{where}: start_m, end_m and limit_kmh must be finite")
        if z.limit_kmh <= 0:
            raise ValueError(f"{where}: limit_kmh must be positive, got {z.limit_kmh}")
        if z.limit_kmh > raw.default_limit_kmh:
            raise ValueError(f"{where}: limit_kmh {z.limit_kmh} exceeds default_limit_kmh "
                             f"{raw.default_limit_kmh}; zones may only lower the limit")
        if z.end_m <= z.start_m:
            raise ValueError(f"{where}: end_m ({z.end_m}) must exceed start_m ({z.start_m})")
        if z.start_m < -_EDGE_TOL_M or z.end_m > length + 1e-3:
            raise ValueError(f"{where}: [{z.start_m}, {z.end_m}] m lies outside the route [0, {length:.3f}] m")
    for i, s in enumerate(raw.stops_m):
        if not (-_EDGE_TOL_M <= s <= length + 1e-3):
            raise ValueError(f"{src}: stop {i} at {s} m lies outside the route [0, {length:.3f}] m")


def speed_limit_at(x_m, zones, default_limit_kmh: float = DEFAULT_LIMIT_KMH) -> np.ndarray:
    """v_max(x) in m/s at positions ``x_m``: the lowest limit of the zones containing x (thesis 3.1)."""
    x = np.asarray(x_m, float)
    out = np.full(x.shape, default_limit_kmh * KMH)
    for z in zones:
        inside = (x >= z.start_m) & (x < z.end_m)
        out = np.where(inside, np.minimum(out, z.limit_kmh * KMH), out)
    return out


def step_speed_limit(x_m, zones, default_limit_kmh: float = DEFAULT_LIMIT_KMH) -> np.ndarray:
    """Speed limit of each step [x_k, x_{k+1}]: the lowest limit of any zone overlapping it, in m/s."""
    x = np.asarray(x_m, float)
    a, b = x[:-1], x[1:]
    out = np.full(a.shape, default_limit_kmh * KMH)
    for z in zones:
        overlap = (a < z.end_m) & (b > z.start_m)
        out = np.where(overlap, np.minimum(out, z.limit_kmh * KMH), out)
    return out


@dataclass(frozen=True, eq=False)
class Steps:
    """The simulation steps of a route, optionally split at segment boundaries."""

    x_m: np.ndarray
    """Step edges (K+1,)."""
    elevation_m: np.ndarray
    """Smoothed height at the edges (K+1,)."""
    ds_m: np.ndarray
    """Horizontal length of each step (K,)."""
    dh_m: np.ndarray
    """Height change over each step (K,)."""
    vmax_mps: np.ndarray
    """Route speed limit on each step (K,), before the train's own maximum."""
    segment_index: np.ndarray
    """Segment that each step belongs to (K,)."""
    boundaries_m: np.ndarray
    """Segment edges (n+1,), from 0 to the route length."""
    segment_edges: np.ndarray
    """Index into ``x_m`` of each segment edge (n+1,)."""

    @property
    def n_steps(self) -> int:
        return int(self.ds_m.size)

    @property
    def n_segments(self) -> int:
        return int(self.boundaries_m.size - 1)

    def segment(self, i: int) -> slice:
        """Slice of the step arrays belonging to segment i."""
        return slice(int(self.segment_edges[i]), int(self.segment_edges[i + 1]))


@dataclass(frozen=True, eq=False)
class Route:
    """A route on a uniform grid: smoothed heights, slopes and speed limits."""

    name: str
    x_m: np.ndarray
    """Grid positions 0, dS, 2 dS, ..., L (the last step may be shorter)."""
    elevation_m: np.ndarray
    """Smoothed height on the grid (Eq. 9)."""
    zones: tuple[SpeedZone, ...]
    default_limit_kmh: float
    raw: RawRoute
    sigma_m: float | None
    ds_m: float
    stops_m: tuple[float, ...] = ()

    @property
    def length_m(self) -> float:
        return float(self.x_m[-1])

    @property
    def slope(self) -> np.ndarray:
        """Slope of each grid step, Eq. (19) (K,)."""
        return slope(self.elevation_m, np.diff(self.x_m))

    @property
    def speed_limit_mps(self) -> np.ndarray:
        """v_max at each grid point (K+1,)."""
        return speed_limit_at(self.x_m, self.zones, self.default_limit_kmh)

    @cached_property
    def step_speed_limit_mps(self) -> np.ndarray:
        """Speed limit of each grid step (K,)."""
        return step_speed_limit(self.x_m, self.zones, self.default_limit_kmh)

    def height_at(self, x_m) -> np.ndarray:
        """Smoothed height at any positions (linear between grid points)."""
        return np.interp(x_m, self.x_m, self.elevation_m)

    def slope_between(self, a_m, b_m) -> np.ndarray:
        """Mean slope (h(b) - h(a)) / (b - a) over intervals; vectorised."""
        a, b = np.asarray(a_m, float), np.asarray(b_m, float)
        return (self.height_at(b) - self.height_at(a)) / (b - a)

    def check_boundaries(self, boundaries_m) -> np.ndarray:
        """Validate segment edges: strictly increasing from 0 to the route length."""
        b = np.asarray(boundaries_m, float)
        if b.ndim != 1 or b.size < 2:
            raise ValueError(f"route {self.name}: boundaries need at least two edges, got shape {b.shape}")
        if not np.all(np.isfinite(b)):
            raise ValueError(f"route {self.name}: boundaries contain non-finite values")
        if abs(b[0]) > 1e-3 or abs(b[-1] - self.length_m) > 1e-3:
            raise ValueError(f"route {self.name}: boundaries must run from 0 to {self.length_m} m, "
                             f"got {b[0]} .. {b[-1]}")
        bad = np.flatnonzero(np.diff(b) <= 0)
        if bad.size:
            raise ValueError(f"route {self.name}: boundary {bad[0] + 1} ({b[bad[0] + 1]} m) does not "
                             f"exceed the previous one ({b[bad[0]]} m)")
        b = b.copy()
        b[0], b[-1] = 0.0, self.length_m
        return b

    @cached_property
    def _grid_steps(self) -> Steps:
        n = self.x_m.size - 1
        return Steps(x_m=self.x_m, elevation_m=self.elevation_m, ds_m=np.diff(self.x_m),
                     dh_m=np.diff(self.elevation_m), vmax_mps=self.step_speed_limit_mps,
                     segment_index=np.zeros(n, dtype=np.int64),
                     boundaries_m=np.array([0.0, self.length_m]),
                     segment_edges=np.array([0, n], dtype=np.int64))

    def steps(self, boundaries_m=None) -> Steps:
        """Simulation steps: the grid, split at the segment edges ``boundaries_m`` if given."""
        if boundaries_m is None:
            return self._grid_steps
        b = self.check_boundaries(boundaries_m)
        grid = self.x_m
        # grid points that coincide with a boundary are replaced by the boundary
        near = np.abs(grid[:, None] - b[None, :]).min(axis=1) < 1e-6 if b.size * grid.size < 5e7 else \
            np.isin(np.round(grid, 6), np.round(b, 6))
        x = np.union1d(grid[~near], b)
        edges = np.searchsorted(x, b)
        seg = np.repeat(np.arange(b.size - 1), np.diff(edges))
        h = self.height_at(x)
        return Steps(x_m=x, elevation_m=h, ds_m=np.diff(x), dh_m=np.diff(h),
                     vmax_mps=step_speed_limit(x, self.zones, self.default_limit_kmh),
                     segment_index=seg, boundaries_m=b, segment_edges=edges.astype(np.int64))

    def to_dict(self) -> dict:
        """The smoothed route on its grid, JSON-able."""
        return {"name": self.name, "sigma_m": self.sigma_m, "ds_m": self.ds_m,
                "x_m": self.x_m.tolist(), "elevation_m": self.elevation_m.tolist(),
                "speed_limit_mps": self.speed_limit_mps.tolist()}


def uniform_grid(length_m: float, ds_m: float) -> np.ndarray:
    """0, dS, 2 dS, ... up to the length; a last shorter step if dS does not divide it."""
    if not (ds_m > 0):
        raise ValueError(f"ds_m must be positive, got {ds_m}")
    n = int(np.floor(length_m / ds_m + 1e-9))
    x = np.arange(n + 1) * ds_m
    if length_m - x[-1] > 1e-6:
        x = np.append(x, length_m)
    else:
        x[-1] = length_m
    return x


def build_route(raw: RawRoute, sigma_m: float | None = DEFAULT_SIGMA_M, ds_m: float = DEFAULT_STEP_M) -> Route:
    """Smooth a raw route onto a uniform grid (Eqs. 8-9) and attach its speed limits.

    ``sigma_m=None`` (or a raw route that does not need smoothing, such as a
    TTOBench profile, with ``sigma_m="auto"``) interpolates the points linearly.
    """
    if not (isinstance(ds_m, (int, float)) and math.isfinite(ds_m) and ds_m > 0):
        raise ValueError(f"{raw.source}: ds_m must be a positive number of metres, got {ds_m!r}")
    if raw.length_m / ds_m > 2e7:
        raise ValueError(f"{raw.source}: {raw.length_m:g} m at dS = {ds_m:g} m would be "
                         f"{raw.length_m / ds_m:.3g} grid steps (at most 2e7)")
    x = uniform_grid(raw.length_m, ds_m)
    if sigma_m == "auto":
        sigma_m = raw.meta.get("sigma_m", DEFAULT_SIGMA_M) if raw.needs_smoothing else None
    if sigma_m is None or sigma_m == 0:
        h = np.interp(x, raw.distance_m, raw.elevation_m)
        sigma = None
    else:
        h = nadaraya_watson(x, raw.distance_m, raw.elevation_m, float(sigma_m))
        sigma = float(sigma_m)
    if x.size > 1:
        g = np.abs(slope(h, np.diff(x)))
        k = int(np.argmax(g))
        if not (g[k] <= MAX_GRADIENT):
            raise ValueError(f"{raw.source}: the profile's slope reaches {g[k] * 1000:.1f} permil between "
                             f"{x[k]:.1f} and {x[k + 1]:.1f} m; more than the accepted "
                             f"{MAX_GRADIENT * 1000:g} permil (heights in the wrong unit or a bad point?)")
    return Route(name=raw.name, x_m=x, elevation_m=h, zones=tuple(raw.zones),
                 default_limit_kmh=float(raw.default_limit_kmh), raw=raw, sigma_m=sigma,
                 ds_m=float(ds_m), stops_m=tuple(raw.stops_m))


def profile_roughness_m(elevation_m) -> float:
    """Roughness of a height profile on a uniform grid: RMS of its second difference, in m.

    ``sqrt(mean((h[k+1] - 2 h[k] + h[k-1])^2))``: zero for a straight line, and it
    falls as the Gaussian smoothing (thesis Eqs. 8-9) widens.
    """
    h = np.asarray(elevation_m, float)
    if h.ndim != 1 or h.size < 3:
        raise ValueError(f"elevation_m: need a 1-D profile of at least 3 points, got shape {h.shape}")
    return float(np.sqrt(np.mean(np.square(np.diff(h, 2)))))


def fit_deviation_m(route) -> float:
    """RMS difference between the raw elevation points and the smoothed profile at them, in m."""
    raw = route.raw
    return float(np.sqrt(np.mean(np.square(route.height_at(raw.distance_m) - raw.elevation_m))))


def smoothing_study(raw, sigmas_m, ds_m: float = 50.0) -> dict:
    """Build the route at each sigma (thesis 3.1, Fig. 12): roughness and fit deviation per sigma.

    Returns ``{"sigma_m": [...], "roughness_m": [...], "deviation_m": [...], "routes": [Route, ...]}``.
    """
    sigmas = [float(s) for s in sigmas_m]
    if not sigmas or any(not (math.isfinite(s) and s > 0) for s in sigmas):
        raise ValueError(f"sigmas_m: need positive finite values, got {sigmas_m!r}")
    routes = [build_route(raw, sigma_m=s, ds_m=ds_m) for s in sigmas]
    return {"sigma_m": sigmas,
            "roughness_m": [profile_roughness_m(r.elevation_m) for r in routes],
            "deviation_m": [fit_deviation_m(r) for r in routes],
            "routes": routes}


DATA_DIR = Path(__file__).resolve().parent.parent / "data"
DEFAULT_ROUTE_DIR = DATA_DIR / "kybartai_paneriai"
