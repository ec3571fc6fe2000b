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

Readers for CSV, GPX, TTOBench JSON, route folders and SRTM tiles live in
:mod:`trainlib.readers`; :func:`load_route` dispatches to them.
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


def nadaraya_watson(x_eval_m, x_obs_m, h_obs_m, sigma_m: float, chunk: int = 4096) -> np.ndarray:
    """Gaussian-kernel Nadaraya-Watson regression, thesis Eqs. (8)-(9).

    ``w_i = exp(-(x - x_i)^2 / (2 sigma^2))`` and ``h(x) = sum w_i h_i / sum w_i``,
    evaluated for all ``x_eval_m`` at once (chunked to bound memory).  Weights are
    shifted by the nearest observation's exponent so far-away grid points cannot
    underflow to 0/0.
    """
    if not (np.isfinite(sigma_m) and sigma_m > 0):
        raise ValueError(f"sigma_m must be positive, got {sigma_m!r}")
    x_eval = np.asarray(x_eval_m, float)
    x_obs = np.asarray(x_obs_m, float)
    h_obs = np.asarray(h_obs_m, float)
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
    steps = np.diff(x)
    bad = np.flatnonzero(steps <= 0)
    if bad.size:
        raise ValueError(f"{src}: point {bad[0] + 1} (0-based): positions must increase strictly "
                         f"({x[bad[0]]} m then {x[bad[0] + 1]} m; repeated or backward point)")
    if not (np.isfinite(raw.default_limit_kmh) and raw.default_limit_kmh > 0):
        raise ValueError(f"{src}: default_limit_kmh must be positive, got {raw.default_limit_kmh}")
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
    x = uniform_grid(raw.length_m, ds_m)
    if sigma_m == "auto":
        sigma_m = raw.meta.get("sigma_m", DEFAULT_SIGMA_M) if raw.needs_smoothing else None
    if sigma_m is None or sigma_m == 0:
        h = np.interp(x, raw.distance_m, raw.elevation_m)
        sigma = None
    else:
        h = nadaraya_watson(x, raw.distance_m, raw.elevation_m, float(sigma_m))
        sigma = float(sigma_m)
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


def load_route(path=None, sigma_m="auto", ds_m: float = DEFAULT_STEP_M) -> Route:
    """Read and build a route: a CSV, GPX, TTOBench JSON file or a route folder.

    With no path, the default Kybartai-Paneriai stand-in in ``data/kybartai_paneriai``.
    ``sigma_m="auto"`` smooths point samples with 1000 m and leaves exact profiles as they are.
    """
    from . import readers

    raw = readers.read_route(DEFAULT_ROUTE_DIR if path is None else Path(path))
    return build_route(raw, sigma_m=sigma_m, ds_m=ds_m)


def default_route(sigma_m: float = DEFAULT_SIGMA_M, ds_m: float = DEFAULT_STEP_M) -> Route:
    """The default route built with the thesis's sigma = 1000 m and dS = 50 m."""
    return load_route(None, sigma_m=sigma_m, ds_m=ds_m)
