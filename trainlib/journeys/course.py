"""The track a journey runs on: nodes, a constant grade and speed limit per step, and the stops.

The step model (the journeys contract) needs per step k (s_k -> s_{k+1}) a constant grade g_k
(rise over run, positive uphill) and a constant track limit vlim_k. :func:`course_from_route` makes
them:

* a TTOBench track (Kouzoupis et al., Oper. Res. Forum 4:67, 2023; ``RawRoute.meta['format'] ==
  'ttobench'``): the exact piecewise-constant ``gradients`` (permil / 1000) and ``speed limits``,
  nodes at every change point, stop and extra node, and no step longer than ``ds_m`` (a longer
  piece is split evenly);
* any other route (the default Kybartai-Paneriai stand-in): the built Route's own grid, its
  smoothed slope (thesis Eq. 19, (h_k - h_{k-1}) / dS) and its per-step limit
  (``Route.step_speed_limit_mps``), so the journey sees the track the thesis model sees; extra
  nodes and a smaller ``ds_m`` split grid steps, keeping their slope and limit (a grid node within
  GRID_MERGE_M of a stop or extra node gives way to it).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..physics import KMH
from ..route import RawRoute, Route, build_route

_MERGE_M = 1e-6
"""Nodes closer than this are one node."""
GRID_MERGE_M = 1.0
"""On a built (non-TTOBench) route, a grid node closer than this to a stop or extra node is dropped
(the stop is kept, the merged step gets the exact mean slope of the grid's heights and the lower of
the two grid steps' limits), so no step is a fraction of a millimetre long; a stop within it of the
route's start or end is put there (the default route's last station lies 0.06 mm before its end)."""


@dataclass(frozen=True, eq=False)
class Course:
    """Nodes along a track with a constant grade and track speed limit per step (SI)."""

    name: str
    position_m: np.ndarray
    """(N+1,) node positions, strictly increasing."""
    grade: np.ndarray
    """(N,) rise over run of each step (permil / 1000), positive uphill."""
    limit_mps: np.ndarray
    """(N,) track speed limit of each step, m/s (not capped by a train)."""
    stops_m: tuple[float, ...] = ()
    """The track's stops (absolute positions)."""
    source: str = ""
    height_m: np.ndarray | None = field(default=None, repr=False)
    """(N+1,) height at the nodes (the start's height + the integral of the grade)."""

    def __post_init__(self) -> None:
        x = np.asarray(self.position_m, float)
        g = np.asarray(self.grade, float)
        lim = np.asarray(self.limit_mps, float)
        if x.ndim != 1 or x.size < 2 or g.shape != (x.size - 1,) or lim.shape != g.shape:
            raise ValueError(f"course {self.name}: need (N+1,) positions and (N,) grades and limits, got "
                             f"{x.shape}, {g.shape}, {lim.shape}")
        if not (np.all(np.isfinite(x)) and np.all(np.diff(x) > 0)):
            raise ValueError(f"course {self.name}: positions must be finite and strictly increasing")
        if not (np.all(np.isfinite(g)) and np.all(lim > 0) and np.all(np.isfinite(lim))):
            raise ValueError(f"course {self.name}: grades must be finite and limits positive and finite")
        h = np.concatenate([[0.0], np.cumsum(g * np.diff(x))]) if self.height_m is None else self.height_m
        for name, arr in (("position_m", x), ("grade", g), ("limit_mps", lim), ("height_m", np.asarray(h, float))):
            arr = arr.copy()
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "stops_m", tuple(float(s) for s in self.stops_m))

    @property
    def ds_m(self) -> np.ndarray:
        """(N,) step lengths, m."""
        return np.diff(self.position_m)

    @property
    def length_m(self) -> float:
        return float(self.position_m[-1] - self.position_m[0])

    @property
    def n_steps(self) -> int:
        return int(self.grade.size)

    def step_at(self, x_m) -> np.ndarray:
        """Index of the step holding each position (a node belongs to the step it starts)."""
        k = np.searchsorted(self.position_m, np.asarray(x_m, float), side="right") - 1
        return np.clip(k, 0, self.n_steps - 1)

    def node_index(self, x_m: float) -> int:
        """Index of the node at position ``x_m`` (ValueError if there is none within 1e-6 m)."""
        k = int(np.argmin(np.abs(self.position_m - x_m)))
        if abs(self.position_m[k] - x_m) > 1e-6:
            raise ValueError(f"course {self.name}: no node at {x_m} m")
        return k

    def sub(self, a_m: float, b_m: float, rebase: bool = False) -> "Course":
        """The part between positions a_m < b_m, with nodes at a and b (re-based to 0 if ``rebase``)."""
        x = self.position_m
        if not (x[0] - _MERGE_M <= a_m < b_m <= x[-1] + _MERGE_M):
            raise ValueError(f"course {self.name}: sub({a_m}, {b_m}) is not inside [{x[0]}, {x[-1]}] m")
        a, b = max(float(a_m), x[0]), min(float(b_m), x[-1])
        inner = x[(x > a + _MERGE_M) & (x < b - _MERGE_M)]
        nodes = np.concatenate([[a], inner, [b]])
        k = self.step_at(0.5 * (nodes[:-1] + nodes[1:]))
        h = np.interp(nodes, x, self.height_m)
        stops = tuple(s for s in self.stops_m if a - _MERGE_M <= s <= b + _MERGE_M)
        shift = a if rebase else 0.0
        return Course(self.name, nodes - shift, self.grade[k], self.limit_mps[k],
                      tuple(s - shift for s in stops), self.source, height_m=h)


def _refine(breaks: np.ndarray, ds_m: float) -> np.ndarray:
    """Merge breakpoints closer than _MERGE_M, then split every piece longer than ds_m evenly."""
    b = np.unique(np.asarray(breaks, float))
    b = b[np.concatenate([[True], np.diff(b) > _MERGE_M])]
    pieces = [b[:1]]
    for lo, hi in zip(b[:-1], b[1:]):
        n = max(1, math.ceil((hi - lo) / ds_m - 1e-9))
        pieces.append(np.linspace(lo, hi, n + 1)[1:])
    return np.concatenate(pieces)


def _piecewise(pos_m, values, x_m) -> np.ndarray:
    """Value of a piecewise-constant function (value i holds from pos i to pos i+1) at x_m."""
    i = np.searchsorted(np.asarray(pos_m, float), x_m, side="right") - 1
    return np.asarray(values, float)[np.clip(i, 0, len(values) - 1)]


def course_from_route(route_or_raw, ds_m: float = 50.0, extra_nodes_m=()) -> Course:
    """The Course of a Route or RawRoute (see the module docstring); at most ``ds_m`` between nodes."""
    if not (isinstance(ds_m, (int, float)) and math.isfinite(ds_m) and ds_m > 0):
        raise ValueError(f"ds_m must be a positive number of metres, got {ds_m!r}")
    raw = route_or_raw.raw if isinstance(route_or_raw, Route) else route_or_raw
    if not isinstance(raw, RawRoute):
        raise ValueError(f"course_from_route: expected a Route or RawRoute, got {type(route_or_raw).__name__}")
    length = raw.length_m
    extra = np.asarray(extra_nodes_m, float).ravel()
    bad = np.flatnonzero(~np.isfinite(extra) | (extra < -_MERGE_M) | (extra > length + _MERGE_M))
    if bad.size:
        raise ValueError(f"{raw.source}: extra node {bad[0]} at {extra[bad[0]]} m lies outside [0, {length}] m")
    extra = np.clip(extra, 0.0, length)
    stops = np.clip(np.asarray(raw.stops_m, float), 0.0, length)   # readers allow 1 mm past the end
    stops = np.where(stops < GRID_MERGE_M, 0.0, np.where(stops > length - GRID_MERGE_M, length, stops))
    if raw.meta.get("format") == "ttobench":
        gp, gv = raw.meta["gradients"]["position_m"], raw.meta["gradients"]["permil"]
        sp, sv = raw.meta["speed_limits"]["position_m"], raw.meta["speed_limits"]["limit_kmh"]
        x = _refine(np.concatenate([[0.0, length], gp, sp, stops, extra]), ds_m)
        mid = 0.5 * (x[:-1] + x[1:])
        grade = _piecewise(gp, gv, mid) / 1000.0
        limit = _piecewise(sp, sv, mid) * KMH
        h0 = float(raw.elevation_m[0])
    else:
        route = route_or_raw if isinstance(route_or_raw, Route) else build_route(raw)
        fixed = np.concatenate([stops, extra])
        grid = route.x_m
        near = np.zeros(grid.size, bool) if fixed.size == 0 else \
            np.abs(grid[:, None] - fixed[None, :]).min(axis=1) < GRID_MERGE_M
        near[[0, -1]] = False
        x = _refine(np.concatenate([grid[~near], fixed]), ds_m)
        grade = route.slope_between(x[:-1], x[1:])          # = the grid's slope inside a grid step
        lim = route.step_speed_limit_mps
        k_lo = np.clip(np.searchsorted(grid, x[:-1] + _MERGE_M, side="right") - 1, 0, lim.size - 1)
        k_hi = np.clip(np.searchsorted(grid, x[1:] - _MERGE_M, side="right") - 1, 0, lim.size - 1)
        limit = np.minimum(lim[k_lo], lim[k_hi])            # a merged step spans at most two grid steps
        h0 = float(route.elevation_m[0])
    height = h0 + np.concatenate([[0.0], np.cumsum(grade * np.diff(x))])
    return Course(raw.name, x, grade, limit, tuple(stops), raw.source, height_m=height)


__all__ = ["Course", "course_from_route"]
