"""One policy for every route (beyond the thesis: its limitation 3).

The thesis's agent sees one route's absolute position and so can only drive that route.  Here the
agent sees only what a driver could know at a segment boundary, so one network drives any route:

* the state: speed, remaining distance, the slack of the remaining time against the fastest
  (full-power) trip from here, the mean speed still needed, the train mass;
* the route ahead: the next ``horizon`` segments' lengths, mean and third slopes (thesis Fig. 8)
  and speed limits, and a summary of the rest (its share of the distance, mean slope, climb per km);
* the preview of each power level (as ``EnvConfig.action_preview`` of the single-route model):
  exit speed, segment energy, lowest speed, and the time slack that would remain after it.

No route index, name or absolute position is in it: two routes that agree from the train's
position on give the same observation (tested).  The shield of the per-route model is kept: a
level from which even full power on every later segment would be late is replaced by the lowest
level that is still on time, so every trip is on time whenever the fastest trip is.

:class:`Course` prepares one instance (route segmented by the thesis's combined strategy, train,
time target); :func:`observe` computes the observation and the preview at a state; the Gymnasium
environment :class:`GeneralPowerEnv` (``trainlib/GeneralPower-v0``) draws a generated instance at
every reset; :func:`drive` runs a policy over a course (from the start, or from a replanning state);
:func:`drive_searched` is how ``python -m trainlib drive`` drives: the policy once per *view* (what its
observation reports of the slack, the mass and the grades, :data:`SEARCH_VIEWS`), all views in lock
step (:func:`drive_views`); then the cheapest views' trips improved by rollout with the policy as base
(:func:`improve_by_rollout`, its one-segment changes in lock step by :func:`drive_deviations`) and
the cheapest results polished by local search over their levels (:func:`polish`); the cheapest
on-time trip is driven.

How the shipped policy is trained is :mod:`trainlib.general_training` (imitation of the exact
optimum, DAgger); this module holds no training.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from functools import cached_property

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from . import generator, physics
from .dqn import QNetwork
from .optimal import local_improve
from .physics import TrainParams, simulate
from .route import Route, SpeedZone
from .segmentation import segment

ENV_ID = "trainlib/GeneralPower-v0"
V_REF_MPS = 25.0
"""Speed scale of the observation (the 90 km/h line limit)."""
SLOPE_REF = 0.01
"""Slope scale of the observation (1 %)."""
LENGTH_REF_M = 6000.0
"""Segment-length scale of the observation (the combined segmentation's longest segment)."""
DISTANCE_REF_M = 100_000.0
"""Remaining-distance scale of the observation."""
FULL_POWER_GRID = 64
"""Speeds of the full-power time-to-go table (floor .. train maximum)."""
SHIELD_MARGIN_S = 30.0
"""The shield trusts the table only with this many seconds to spare (table errors are ~0.1 s)."""


@dataclass(frozen=True)
class ObsConfig:
    """What the route-general observation contains (saved with every policy)."""

    horizon: int = 6
    """Number of upcoming segments described in the observation."""
    slack_clip: float = 4.0
    """Time slacks (remaining time / full-power time - 1) are clipped to [-1, slack_clip]."""
    windows_km: tuple[float, ...] = ()
    """Far ends of distance windows ahead of the train, km, increasing (the first starts at the train):
    per window the share of it inside the route, its mean slope and its lowest speed cap.  They do
    not depend on the segmentation, so a route cut into many short segments is seen as far ahead as
    one cut into few.  Empty: no windows (the first shipped policy)."""

    def __post_init__(self) -> None:
        w = tuple(float(v) for v in self.windows_km)
        if any(not (math.isfinite(v) and v > 0) for v in w) or any(b <= a for a, b in zip(w, w[1:])):
            raise ValueError(f"ObsConfig.windows_km must be positive and increasing, got {self.windows_km!r}")
        object.__setattr__(self, "windows_km", w)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        if not self.windows_km:              # configs saved before the windows existed stay byte-identical
            del d["windows_km"]
        else:
            d["windows_km"] = list(self.windows_km)
        return d


def obs_dim(n_levels: int, config: ObsConfig) -> int:
    """Length of the observation vector."""
    return 5 + 7 * config.horizon + 3 + 3 * len(config.windows_km) + 4 * n_levels


class Course:
    """One instance prepared for driving: segmentation, steps, per-segment features (cached)."""

    def __init__(self, route: Route, t_max_s: float, mass_kg: float | None = None,
                 params: TrainParams | None = None, boundaries_m=None):
        self.route = route
        self.params = p = params or TrainParams()
        self.mass_kg = p.mass_kg if mass_kg is None else float(mass_kg)
        if not (math.isfinite(t_max_s) and t_max_s > 0):
            raise ValueError(f"t_max must be a positive number of seconds, got {t_max_s!r}")
        self.t_max_s = float(t_max_s)
        seg = segment(route, "combined") if boundaries_m is None else None
        b = seg.boundaries_m if seg is not None else route.check_boundaries(boundaries_m)
        self.boundaries_m = b
        self.n = int(b.size - 1)
        self.steps = steps = route.steps(b)
        self.vmax = np.minimum(steps.vmax_mps, p.max_speed_mps)
        edges = steps.segment_edges
        self.edges = edges
        self.lengths_m = np.diff(b)
        h = steps.elevation_m
        self.mean_slope = (h[edges[1:]] - h[edges[:-1]]) / self.lengths_m
        thirds = np.empty((self.n, 3))
        for k in range(3):
            a = b[:-1] + self.lengths_m * k / 3.0
            c = b[:-1] + self.lengths_m * (k + 1) / 3.0
            thirds[:, k] = (route.height_at(c) - route.height_at(a)) / (c - a)
        self.third_slopes = thirds
        self.seg_cap_mps = np.minimum.reduceat(self.vmax, edges[:-1])
        # the rest of the route after each boundary: climb (sum of rises) from each step on
        dh = steps.dh_m
        self._climb_after_step = np.concatenate([np.cumsum(np.maximum(dh, 0)[::-1])[::-1], [0.0]])
        self.levels_w = p.power_levels_w
        self.n_levels = int(self.levels_w.size)
        self.p_max_w = float(self.levels_w[-1])
        self._segment_args: dict[int, tuple] = {}

    @classmethod
    def from_instance(cls, inst: "generator.Instance", params: TrainParams | None = None) -> "Course":
        return cls(inst.route, inst.t_max_s, inst.mass_kg, params)

    # --- exact physics over the course ------------------------------------------------------------
    def final(self, v0_mps, power_w, sl: slice, steps: bool = False):
        """The exact simulation of steps ``sl`` from speeds ``v0_mps`` (B,) at step powers (B, steps): the
        end state (FinalState), or with ``steps`` the state after every step (StepResult)."""
        st = self.steps
        return simulate(v0_mps, power_w, st.ds_m[sl], st.dh_m[sl], self.vmax[sl], self.params, mass_kg=self.mass_kg,
                        final=not steps)

    def full_power_time_s(self, i: int, v_mps: float) -> float:
        """Time of full power from boundary i at speed v to the end."""
        if i >= self.n:
            return 0.0
        start = int(self.edges[i])
        f = self.final(v_mps, np.full((1, self.steps.n_steps - start), self.p_max_w), slice(start, None))
        return float(f.t_s[0])

    @cached_property
    def full_power_table(self) -> tuple[np.ndarray, np.ndarray]:
        """(grid (G,), T (n+1, G)): full-power time from each boundary to the end, entering at grid speeds.

        Backward over the segments, one kernel batch of G speeds each, the exit speed's time-to-go
        interpolated linearly; used for the observation and as the shield's fast path (the shield
        re-checks exactly whenever the table leaves less than ``SHIELD_MARGIN_S``).
        """
        p = self.params
        grid = np.linspace(p.v_floor_mps, p.max_speed_mps, FULL_POWER_GRID)
        T = np.zeros((self.n + 1, grid.size))
        for j in range(self.n - 1, -1, -1):
            sl = slice(int(self.edges[j]), int(self.edges[j + 1]))
            f = self.final(grid, np.full((grid.size, sl.stop - sl.start), self.p_max_w), sl)
            T[j] = f.t_s + np.interp(f.v_mps, grid, T[j + 1])
        return grid, T

    def full_power_after_s(self, j: int, v_mps) -> np.ndarray:
        """Table estimate of the full-power time from boundary j at speeds ``v_mps`` to the end."""
        grid, T = self.full_power_table
        return np.interp(np.asarray(v_mps, float), grid, T[j])

    def _kernel_args(self, i: int, lanes: int = 1) -> tuple:
        """The kernel's inputs of segment i at every level, ``lanes`` times over (prepared once for one
        lane; for more, anew: a (lanes x levels, steps) power matrix per segment is too large to keep)."""
        args = self._segment_args.get(i) if lanes == 1 else None
        if args is None:
            sl = slice(int(self.edges[i]), int(self.edges[i + 1]))
            p, L = self.params, self.n_levels
            power = np.repeat(np.tile(self.levels_w, lanes)[:, None], sl.stop - sl.start, 1)
            args = physics._prepare(np.full(lanes * L, p.v_floor_mps), power, self.steps.ds_m[sl], self.steps.dh_m[sl],
                                    self.vmax[sl], self.mass_kg, p.mu, p.cd, p.area_m2)
            if lanes == 1:
                self._segment_args[i] = args
        return args

    def preview(self, i: int, v_mps: float) -> dict:
        """Per level: segment i's exit speed, time, energy, lowest speed; the full-power time after it
        (table estimate, exact at the last segment: 0)."""
        L = self.n_levels
        args = self._kernel_args(i)
        p = self.params
        v0 = np.full(L, float(v_mps))
        out = [np.empty(L) for _ in range(4)]
        physics._simulate_final_kernel(v0, *args[1:], float(p.v_floor_mps), float(p.g_mps2), float(p.rho_kgm3), *out)
        v, t, e, vmin = out
        after = self.full_power_after_s(i + 1, v) if i + 1 < self.n else np.zeros(L)
        return {"i": i, "v_mps": v, "t_s": t, "energy_j": e, "v_min_mps": vmin, "t_full_after_s": after}

    def preview_lanes(self, i: int, v_mps: np.ndarray) -> dict:
        """:meth:`preview` at boundary i for K speeds in one kernel batch: the same entries, (K, L) each."""
        v_in = np.asarray(v_mps, float)
        K, L = v_in.size, self.n_levels
        args = self._kernel_args(i, K)
        p = self.params
        out = [np.empty(K * L) for _ in range(4)]
        physics._simulate_final_kernel(np.repeat(v_in, L), *args[1:], float(p.v_floor_mps), float(p.g_mps2),
                                       float(p.rho_kgm3), *out)
        v, t, e, vmin = (a.reshape(K, L) for a in out)
        after = self.full_power_after_s(i + 1, v) if i + 1 < self.n else np.zeros((K, L))
        return {"i": i, "v_mps": v, "t_s": t, "energy_j": e, "v_min_mps": vmin, "t_full_after_s": after}

    def exact_full_power_after_s(self, i: int, v_exit_mps: np.ndarray) -> np.ndarray:
        """Exact full-power time from boundary i + 1 to the end from each exit speed (one batch)."""
        if i + 1 >= self.n:
            return np.zeros(np.size(v_exit_mps))
        start = int(self.edges[i + 1])
        v = np.asarray(v_exit_mps, float)
        return self.final(v, np.full((v.size, self.steps.n_steps - start), self.p_max_w), slice(start, None)).t_s

    def shield(self, level: int, t_s: float, pv: dict) -> int:
        """The level driven: ``level`` unless it makes arrival by t_max impossible (module doc).

        Exact wherever it matters: the table estimate decides only when it leaves at least
        ``SHIELD_MARGIN_S`` to spare; otherwise the chosen level is re-simulated to the end, and where
        it would be late, every level.
        """
        if t_s + pv["t_s"][level] + pv["t_full_after_s"][level] <= self.t_max_s - SHIELD_MARGIN_S:
            return level                      # the table's answer, with the margin to spare
        return int(self.shield_lanes(np.array([level]), np.array([float(t_s)]),
                                     {k: (v[None] if isinstance(v, np.ndarray) else v) for k, v in pv.items()})[0])

    def shield_lanes(self, levels: np.ndarray, t_s: np.ndarray, pv: dict) -> np.ndarray:
        """:meth:`shield` for K trips at the same boundary (levels and times (K,), the preview of
        :meth:`Course.preview_lanes`); the exact re-checks of all trips in one kernel batch."""
        levels = np.asarray(levels, dtype=np.int64).copy()
        K, L = pv["t_s"].shape
        k = np.arange(K)
        est = t_s + pv["t_s"][k, levels] + pv["t_full_after_s"][k, levels]
        check = np.flatnonzero(est > self.t_max_s - SHIELD_MARGIN_S)
        if check.size:                        # the chosen level exactly first; every level only where it is late
            a = levels[check]
            after = self.exact_full_power_after_s(pv["i"], pv["v_mps"][check, a])
            check = check[t_s[check] + pv["t_s"][check, a] + after > self.t_max_s]
        if check.size:
            after = self.exact_full_power_after_s(pv["i"], pv["v_mps"][check].ravel()).reshape(check.size, L)
            ok = (t_s[check, None] + pv["t_s"][check] + after <= self.t_max_s) & (np.arange(L) >= levels[check, None])
            levels[check] = np.where(ok.any(axis=1), np.argmax(ok, axis=1), L - 1)
        return levels

    def is_standing_start(self, i: int, v_mps: float, t_s: float) -> bool:
        """True at the trip's own start: boundary 0, the floor speed, no time elapsed."""
        return i == 0 and t_s == 0.0 and abs(v_mps - self.params.v_floor_mps) < 1e-12

    def rest(self, i: int) -> tuple[Route, np.ndarray]:
        """The route from boundary i on and its boundaries, positions from 0 (the course itself at i = 0)."""
        if i == 0:
            return self.route, self.boundaries_m
        return self.subroute(i), self.boundaries_m[i:] - self.boundaries_m[i]

    def subroute(self, i: int) -> Route:
        """The route from boundary i to the end as a route of its own (positions from 0)."""
        x0 = float(self.boundaries_m[i])
        st = self.steps
        j = int(self.edges[i])
        x = st.x_m[j:] - x0
        x[0] = 0.0
        zones = tuple(SpeedZone(max(0.0, z.start_m - x0), z.end_m - x0, z.limit_kmh)
                      for z in self.route.zones if z.end_m > x0)
        r = self.route
        return Route(name=f"{r.name}@{x0:.0f}m", x_m=x, elevation_m=st.elevation_m[j:].copy(), zones=zones,
                     default_limit_kmh=r.default_limit_kmh, raw=r.raw, sigma_m=r.sigma_m, ds_m=r.ds_m)


def route_ahead(course: Course, horizon: int) -> np.ndarray:
    """(n+1, 7 horizon + 3): at each boundary the description of the next ``horizon`` segments
    (present flag, length, mean slope, three third slopes, speed cap; zeros past the end) and of the
    rest of the route after them (share of the remaining distance, mean slope, climb per km)."""
    c = course
    key = ("ahead", horizon)
    hit = c._segment_args.get(key)
    if hit is not None:
        return hit
    seg = np.zeros((c.n + horizon, 7))
    seg[:c.n] = np.column_stack([np.ones(c.n), c.lengths_m / LENGTH_REF_M, c.mean_slope / SLOPE_REF,
                                 c.third_slopes / SLOPE_REF, c.seg_cap_mps / V_REF_MPS])
    out = np.zeros((c.n + 1, 7 * horizon + 3))
    h = c.steps.elevation_m
    L = c.route.length_m
    for i in range(c.n + 1):
        out[i, :7 * horizon] = seg[i:i + horizon].ravel()
        j_end = min(i + horizon, c.n)
        rest_m = L - float(c.boundaries_m[j_end])
        if rest_m > 1.0:
            e = int(c.edges[j_end])
            rem_m = L - float(c.boundaries_m[min(i, c.n)])
            out[i, 7 * horizon:] = [rest_m / max(rem_m, 1.0), (h[-1] - h[e]) / rest_m / SLOPE_REF,
                                    c._climb_after_step[e] / (rest_m / 1000.0) / 10.0]
    c._segment_args[key] = out
    return out


def route_windows(course: Course, windows_km: tuple[float, ...]) -> np.ndarray:
    """(n+1, 3 W): at each boundary, per distance window ahead (:attr:`ObsConfig.windows_km`) the share
    of the window inside the route, its mean slope and its lowest speed cap (zeros past the end)."""
    c = course
    key = ("windows", windows_km)
    hit = c._segment_args.get(key)
    if hit is not None:
        return hit
    edges = 1000.0 * np.concatenate([[0.0], windows_km])
    L = c.route.length_m
    x0 = c.boundaries_m[:, None]
    lo, hi = x0 + edges[None, :-1], x0 + edges[None, 1:]
    a, b = np.minimum(lo, L), np.minimum(hi, L)
    inside = b - a
    share = inside / (hi - lo)
    with np.errstate(invalid="ignore", divide="ignore"):
        slope = np.where(inside > 1.0, (c.route.height_at(b) - c.route.height_at(a)) / inside, 0.0)
    xs = c.steps.x_m
    j0 = np.clip(np.searchsorted(xs, a, side="right") - 1, 0, c.vmax.size - 1)
    j1 = np.clip(np.searchsorted(xs, b, side="left"), 1, c.vmax.size)
    cap = np.zeros_like(share)
    for k in np.ndindex(share.shape):
        if inside[k] > 1.0:
            cap[k] = c.vmax[j0[k]:max(j1[k], j0[k] + 1)].min()
    out = np.stack([share, slope / SLOPE_REF, cap / V_REF_MPS], axis=-1).reshape(c.n + 1, -1)
    c._segment_args[key] = out
    return out


def observe(course: Course, i: int, v_mps: float, t_s: float, config: ObsConfig,
            t_max_s: float | None = None, mass_kg: float | None = None,
            grade_scale: float = 1.0) -> tuple[np.ndarray, dict]:
    """Route-agnostic observation at boundary i with speed v and elapsed time t; and the preview."""
    pv = course.preview(i, v_mps)
    return observation(course, i, v_mps, t_s, pv, config, t_max_s, mass_kg, grade_scale), pv


def route_ahead_block(course: Course, i: int, config: ObsConfig) -> np.ndarray:
    """The observation's description of the route ahead at boundary i: :func:`route_ahead`, then (with
    distance windows) :func:`route_windows`."""
    ahead = route_ahead(course, config.horizon)[i]
    return np.concatenate([ahead, route_windows(course, config.windows_km)[i]]) if config.windows_km else ahead


def grade_factors(config: ObsConfig, grade_scale: float) -> np.ndarray:
    """Factors over the observation's route-ahead block (:func:`route_ahead`, then :func:`route_windows`):
    ``grade_scale`` at every grade entry (the segments' mean and third slopes, the rest's mean slope and
    climb per km, the windows' mean slopes), 1 elsewhere."""
    h = config.horizon
    f = np.ones(7 * h + 3 + 3 * len(config.windows_km))
    for j in range(h):
        f[7 * j + 2:7 * j + 6] = grade_scale
    f[7 * h + 1:7 * h + 3] = grade_scale
    f[7 * h + 4::3] = grade_scale
    return f


def observation(course: Course, i: int, v_mps: float, t_s: float, pv: dict, config: ObsConfig,
                t_max_s: float | None = None, mass_kg: float | None = None, grade_scale: float = 1.0) -> np.ndarray:
    """The observation at boundary i from the level preview ``pv`` of :meth:`Course.preview` there.

    ``t_max_s``, ``mass_kg`` and ``grade_scale`` are what the observation *reports*: the time target,
    the mass, and the route's grades times that factor (default: the course's own); only
    :func:`drive`'s views set others.  The preview's physics and the shield always keep the course's."""
    c = course
    rem_m = c.route.length_m - float(c.boundaries_m[i])
    t_left = (c.t_max_s if t_max_s is None else t_max_s) - t_s
    t_seg = pv["t_s"]
    seg_t_full = float(t_seg[-1])
    t_full = seg_t_full + float(pv["t_full_after_s"][-1])
    lo, hi = -1.0, config.slack_clip
    head = np.array([v_mps / V_REF_MPS, rem_m / DISTANCE_REF_M, min(max(t_left / t_full - 1.0, lo), hi),
                     min(max(rem_m / max(t_left, 1.0) / V_REF_MPS, 0.0), 4.0),
                     (c.mass_kg if mass_kg is None else mass_kg) / c.params.mass_kg])
    if i + 1 < c.n:
        slack_after = (t_left - t_seg) / np.maximum(pv["t_full_after_s"], 1.0) - 1.0
    else:
        slack_after = (t_left - t_seg) / max(seg_t_full, 1.0)
    ahead = route_ahead_block(c, i, config)
    if grade_scale != 1.0:
        ahead = ahead * grade_factors(config, grade_scale)
    parts = [head, ahead, pv["v_mps"] / V_REF_MPS, pv["energy_j"] / (c.p_max_w * seg_t_full),
             pv["v_min_mps"] / V_REF_MPS, np.clip(slack_after, lo, hi)]
    return np.concatenate(parts).astype(np.float32)


def observation_lanes(course: Course, i: int, v_mps: np.ndarray, t_s: np.ndarray, pv: dict, config: ObsConfig,
                      t_max_s: np.ndarray, mass_kg: np.ndarray, grade_factor_rows: np.ndarray | None = None) -> np.ndarray:
    """:func:`observation` of K trips at the same boundary i (speeds, times, reported targets and masses
    (K,), the preview of :meth:`Course.preview_lanes`, and per trip the :func:`grade_factors` (K, A) or
    None), as rows (K, D): the batch path of
    :func:`drive_views`, checked against :func:`observation` row by row (tests; a batch of one costs
    three times :func:`observation`'s ~50 us, so :func:`drive` keeps the plain one)."""
    c = course
    v, t = np.asarray(v_mps, float), np.asarray(t_s, float)
    K = v.size
    rem_m = c.route.length_m - float(c.boundaries_m[i])
    t_left = np.asarray(t_max_s, float) - t
    t_seg = pv["t_s"]
    seg_t_full = t_seg[:, -1]
    t_full = seg_t_full + pv["t_full_after_s"][:, -1]
    lo, hi = -1.0, config.slack_clip
    head = np.column_stack([v / V_REF_MPS, np.full(K, rem_m / DISTANCE_REF_M), np.clip(t_left / t_full - 1.0, lo, hi),
                            np.clip(rem_m / np.maximum(t_left, 1.0) / V_REF_MPS, 0.0, 4.0),
                            np.asarray(mass_kg, float) / c.params.mass_kg])
    if i + 1 < c.n:
        slack_after = (t_left[:, None] - t_seg) / np.maximum(pv["t_full_after_s"], 1.0) - 1.0
    else:
        slack_after = (t_left[:, None] - t_seg) / np.maximum(seg_t_full, 1.0)[:, None]
    ahead = route_ahead_block(c, i, config)
    ahead = np.broadcast_to(ahead, (K, ahead.size)) if grade_factor_rows is None else ahead * grade_factor_rows
    parts = [head, ahead, pv["v_mps"] / V_REF_MPS,
             pv["energy_j"] / (c.p_max_w * seg_t_full[:, None]), pv["v_min_mps"] / V_REF_MPS, np.clip(slack_after, lo, hi)]
    return np.concatenate(parts, axis=1).astype(np.float32)


# --- the policy ----------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PolicyConfig:
    """Network and observation of a route-general policy (saved beside its weights)."""

    hidden: int = 256
    """Width of both hidden layers."""
    obs: ObsConfig = field(default_factory=ObsConfig)
    """Observation contents."""
    params: TrainParams = field(default_factory=TrainParams)
    """Train parameters the policy drives (power levels)."""
    members: int = 1
    """Networks of the policy: 1, or an ensemble of that many independently initialised networks
    fitted to the same labels and deciding together (:class:`EnsembleNet`)."""

    def __post_init__(self) -> None:
        for name in ("hidden", "members"):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
                raise ValueError(f"{name} must be a positive integer, got {v!r}")

    def to_dict(self) -> dict:
        d = {"hidden": self.hidden, "obs": self.obs.to_dict(), "params": self.params.to_dict()}
        return d if self.members == 1 else {**d, "members": self.members}    # one network: as before

    @classmethod
    def from_dict(cls, d: dict) -> "PolicyConfig":
        return cls(hidden=int(d["hidden"]), obs=ObsConfig(**d["obs"]), params=TrainParams.from_dict(d["params"]),
                   members=d.get("members", 1))


class EnsembleNet(torch.nn.Module):
    """Networks that score the same observation and decide together (deep ensembles, Lakshminarayanan,
    Pritzel and Blundell 2017): the output is the log of the mean of the members' softmax, so its
    largest entry is the level of highest mean probability.  Its ``state_dict`` holds the members' as
    ``members.K.*``."""

    def __init__(self, n_obs: int, n_actions: int, hidden: int, n_members: int):
        super().__init__()
        self.members = torch.nn.ModuleList(QNetwork(n_obs, n_actions, hidden) for _ in range(n_members))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        logp = torch.stack([torch.log_softmax(m(x), dim=1) for m in self.members])
        return torch.logsumexp(logp, dim=0) - math.log(len(self.members))


class Policy:
    """A network (or an :class:`EnsembleNet`) that scores the power levels from the route-general
    observation, plus its config."""

    def __init__(self, config: PolicyConfig, net: torch.nn.Module | None = None):
        self.config = config
        n_obs, n_levels = obs_dim(config.params.n_levels, config.obs), config.params.n_levels
        if net is None:
            net = (QNetwork(n_obs, n_levels, config.hidden) if config.members == 1
                   else EnsembleNet(n_obs, n_levels, config.hidden, config.members))
        self.net = net
        self.net.eval()

    @property
    def networks(self) -> list[torch.nn.Module]:
        """The networks a fit trains one by one: the members of an ensemble, else the network itself."""
        return list(self.net.members) if isinstance(self.net, EnsembleNet) else [self.net]

    def act(self, obs: np.ndarray) -> int:
        with torch.no_grad():
            return int(self.net(torch.as_tensor(obs, dtype=torch.float32)[None]).argmax(dim=1)[0])

    def act_batch(self, obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return self.net(torch.as_tensor(np.asarray(obs), dtype=torch.float32)).argmax(dim=1).numpy()

    def frozen(self) -> "FrozenPolicy":
        """A numpy copy of the current weights for fast batch-of-one decisions (inference only)."""
        return FrozenPolicy(self)


def log_mean_softmax(scores: np.ndarray) -> np.ndarray:
    """Log of the mean over the first axis of the softmax over the last, of stacked members' scores
    (M, ..., L): how an ensemble decides (:class:`EnsembleNet`; its argmax is the level of highest
    mean probability)."""
    s = np.asarray(scores, np.float64)
    logp = s - s.max(axis=-1, keepdims=True)
    logp -= np.log(np.exp(logp).sum(axis=-1, keepdims=True))          # log softmax per member
    top = logp.max(axis=0)
    return top + np.log(np.exp(logp - top).mean(axis=0))


class FrozenPolicy:
    """The same network evaluated with numpy (three matrix products), for one decision at a time.

    A torch call costs far more than the ~90 000 multiply-adds of one decision; this fast path is
    checked against the torch network (tests).  The weights are a snapshot: retrain, then freeze anew.
    An ensemble is frozen member by member, and its scores are, as :class:`EnsembleNet`'s, the log
    of the members' mean softmax.
    """

    def __init__(self, policy: Policy):
        self.members = []
        for net in policy.networks:
            sd = {k: v.detach().numpy().astype(np.float32) for k, v in net.state_dict().items()}
            self.members.append([(sd[f"net.{j}.weight"].T.copy(), sd[f"net.{j}.bias"]) for j in (0, 3, 5)])
        self.config = policy.config

    @property
    def layers(self) -> list:
        """The first (for one network: the only) member's (weight, bias) pairs."""
        return self.members[0]

    @staticmethod
    def _logits(layers, h: np.ndarray) -> np.ndarray:
        (w0, b0), (w1, b1), (w2, b2) = layers
        h = np.maximum(h @ w0 + b0, 0.0)
        h = np.maximum(h @ w1 + b1, 0.0)
        return h @ w2 + b2

    def scores(self, obs: np.ndarray) -> np.ndarray:
        h = np.asarray(obs, np.float32)
        if len(self.members) == 1:
            return self._logits(self.layers, h)
        return log_mean_softmax(np.stack([self._logits(layers, h) for layers in self.members]))

    def act(self, obs: np.ndarray) -> int:
        return int(np.argmax(self.scores(obs)))


@dataclass
class DriveState:
    """Where a trip is: next segment to drive, speed, elapsed time and energy so far."""

    i: int = 0
    v_mps: float = 0.1
    t_s: float = 0.0
    energy_j: float = 0.0


def scaled_t_max_s(course: Course, state: DriveState, slack_scale):
    """The time target whose slack over the fastest trip from ``state`` is ``slack_scale`` times the
    real one: t + T_full (1 + m s), where s = (t_max - t) / T_full - 1; for a scale or an array of
    them (the fastest trip simulated once).  The real t_max at m = 1, where s <= 0 and at the end."""
    m = np.asarray(slack_scale, float)
    real = np.full(m.shape, course.t_max_s)
    if state.i >= course.n or np.all(m == 1.0):
        return real
    t_full = course.full_power_time_s(state.i, state.v_mps)
    slack = (course.t_max_s - state.t_s) / t_full - 1.0
    return real if slack <= 0.0 else np.where(m == 1.0, real, state.t_s + t_full * (1.0 + m * slack))


def drive(policy, course: Course, state: DriveState | None = None, shield: bool = True,
          slack_scale: float = 1.0, mass_scale: float = 1.0, grade_scale: float = 1.0,
          levels: np.ndarray | None = None) -> dict:
    """Drive ``course`` from ``state`` (default: the standing start) with ``policy`` (a :class:`Policy`
    or a function obs -> level index); the one rollout loop of the route-general policy.

    ``slack_scale`` m: the observation reports a time target whose slack over the fastest trip from
    ``state`` is m times the real one (:func:`scaled_t_max_s`; a policy that drives too fast for a
    line is told it has more time, m > 1); the shield keeps the real target.  ``mass_scale`` k: the
    observation reports k times the train's mass, ``grade_scale`` g the route's grades times g (the
    preview's physics keeps the real ones).  All 1: the policy as trained.  ``levels``: a level index
    per segment from ``state`` on that is driven instead of the policy's (shielded like it), -1 where
    the policy decides (:func:`drive_deviations`); a forced level needs no observation, so its row's
    observe time is the preview's alone.

    Returns per segment the level chosen and driven, and the state after it, plus totals and the
    time per decision (observation + network) in milliseconds.
    """
    st = state or DriveState(0, course.params.v_floor_mps, 0.0, 0.0)
    i, v, t, e = st.i, st.v_mps, st.t_s, st.energy_j
    act = policy.act if hasattr(policy, "act") else policy
    cfg = policy.config.obs if hasattr(policy, "config") else ObsConfig()
    t_max_obs = float(scaled_t_max_s(course, st, slack_scale))
    mass_obs = course.mass_kg * mass_scale
    rows, dec = [], []
    while i < course.n:
        forced = -1 if levels is None else int(levels[i - st.i])
        t0 = time.perf_counter()
        if forced < 0:
            obs, pv = observe(course, i, v, t, cfg, t_max_obs, mass_obs, grade_scale)
        else:                                 # a forced level: its preview, no observation
            pv = course.preview(i, v)
        t1 = time.perf_counter()
        a = int(act(obs)) if forced < 0 else forced
        t2 = time.perf_counter()
        d = course.shield(a, t, pv) if shield else a
        dec.append(((t1 - t0) * 1e3, (t2 - t1) * 1e3))
        v_new, dt, de = float(pv["v_mps"][d]), float(pv["t_s"][d]), float(pv["energy_j"][d])
        rows.append({"segment": i, "start_m": float(course.boundaries_m[i]), "end_m": float(course.boundaries_m[i + 1]),
                     "level_chosen": a, "level": d, "power_kw": float(course.levels_w[d] / 1000.0),
                     "speed_mps": v_new, "time_s": t + dt, "energy_j": e + de, "shielded": d != a})
        i, v, t, e = i + 1, v_new, t + dt, e + de
    dec = np.asarray(dec) if dec else np.zeros((1, 2))
    return {"segments": rows, "levels": np.array([r["level"] for r in rows], dtype=np.int64),
            "energy_kwh": e / 3.6e6, "arrival_s": t, "on_time": t <= course.t_max_s + 1e-9,
            "observe_ms": float(np.median(dec[:, 0])), "network_ms": float(np.median(dec[:, 1])),
            "shielded": int(sum(r["shielded"] for r in rows)), "slack_scale": float(slack_scale),
            "mass_scale": float(mass_scale), "grade_scale": float(grade_scale)}


SLACK_SCALES = tuple(float(m) for m in np.round(np.geomspace(0.25, 4.0, 17), 3))
"""Slack scales of the search: 0.25 .. 4 in 17 geometric steps (1 among them)."""
MASS_SCALES = (0.7, 0.8, 0.9, 1.0, 1.1, 1.25, 1.4)
"""Mass scales of the search (1 among them)."""
GRADE_SCALES = (0.5, 0.7, 1.4, 2.0)
"""Grade scales of the search besides 1, each with a coarser grid of the other two (:data:`SEARCH_VIEWS`)."""
SEARCH_VIEWS = tuple([(m, k, 1.0) for k in MASS_SCALES for m in SLACK_SCALES]
                     + [(m, k, g) for g in GRADE_SCALES for k in (0.7, 0.9, 1.0, 1.25) for m in SLACK_SCALES[::4]])
"""The (slack, mass, grade) views :func:`drive_searched` drives, 199: every slack x mass scale at the
real grades (119), and 5 slack x 4 mass scales at each other grade scale (80).  Chosen on validation
instances (README, "Shipped since: the departure search")."""


ROLLOUT_VIEWS = 3
"""How many of the cheapest views' trips :func:`drive_searched` improves by rollout: 3, chosen on
validation instances against 1 and 2 (README, "Shipped since: the rollout").  Each adds about half
the views' search time there."""


def _scores(policy, obs: np.ndarray) -> np.ndarray:
    """Level indices a policy chooses for observation rows (K, D)."""
    if hasattr(policy, "scores"):
        return np.argmax(policy.scores(obs), axis=-1)
    if hasattr(policy, "act_batch"):
        return np.asarray(policy.act_batch(obs))
    act = policy.act if hasattr(policy, "act") else policy
    return np.array([int(act(o)) for o in obs])


def _drive_lanes(policy, course: Course, st: DriveState, v, t, e, levels, start, forced, t_obs, m_obs, g_rows,
                 bound_kwh: float):
    """The lock-step loop of :func:`drive_views` and :func:`drive_deviations`: K trips (lanes) from their
    states v, t, e (K,), lane k joining at segment ``start[k]`` (counted from ``st``) with level
    ``forced[k]`` there (-1: the policy's), then the policy told ``t_obs``, ``m_obs`` and the grade
    factor rows ``g_rows`` (K, A) or None, shielded.  Per boundary one kernel batch previews every lane,
    one network batch decides for all, one shield batch re-checks them.  ``levels`` (K, segments) holds
    the levels before each lane's start and is filled in.  A lane whose forced level the shield raises
    stops there (it repeats another), and one whose energy passes ``bound_kwh`` is dropped, since
    energy only adds up: its totals those of the moment it stopped.  Returns v, t, e, levels and
    ``alive`` (K,), False for the lanes that stopped."""
    cfg = policy.config.obs if hasattr(policy, "config") else ObsConfig()
    alive = np.ones(v.size, dtype=bool)
    bound_j = bound_kwh * 3.6e6
    for rel in range(int(start.min()) if start.size else 0, levels.shape[1]):
        alive &= e <= bound_j
        live = np.flatnonzero(alive & (start <= rel))
        if not live.size:
            if not (alive & (start > rel)).any():
                break
            continue
        i = st.i + rel
        pv = course.preview_lanes(i, v[live])
        obs = observation_lanes(course, i, v[live], t[live], pv, cfg, t_obs[live], m_obs[live],
                                None if g_rows is None else g_rows[live])
        starting = (start[live] == rel) & (forced[live] >= 0)
        want = np.where(starting, forced[live], _scores(policy, obs).astype(np.int64))
        a = course.shield_lanes(want, t[live], pv)
        alive[live[starting & (a != want)]] = False
        r = np.arange(live.size)
        levels[live, rel] = a
        v[live], t[live], e[live] = pv["v_mps"][r, a], t[live] + pv["t_s"][r, a], e[live] + pv["energy_j"][r, a]
    alive &= e <= bound_j
    return v, t, e, levels, alive


def drive_views(policy, course: Course, views, state: DriveState | None = None,
                bound_kwh: float = math.inf) -> dict:
    """:func:`drive` (shielded) for several *views* (slack_scale, mass_scale, grade_scale) at once, in
    lock step (:func:`_drive_lanes`): at every boundary one kernel batch previews every trip, one
    network batch decides for all.

    The fast path of :func:`drive_searched`; returns arrays (K,) "energy_kwh", "arrival_s", "on_time",
    "pruned" and (K, segments) "levels".  A trip whose energy passes ``bound_kwh`` (in the search: the
    policy's own trip) is dropped there, since energy only adds up: "pruned", its totals those of the
    moment it was dropped, its later levels 0.  A batch of rows can round differently from one row in
    the network's matrix products, so a near-tie may go the other way than in :func:`drive`; the search
    therefore re-drives the view it picks with :func:`drive` (tests compare the two).
    """
    st = state or DriveState(0, course.params.v_floor_mps, 0.0, 0.0)
    slack_scales, mass_scales, grade_scales = np.asarray(views, float).reshape(-1, 3).T
    K = slack_scales.size
    cfg = policy.config.obs if hasattr(policy, "config") else ObsConfig()
    g_rows = None if np.all(grade_scales == 1.0) else np.stack([grade_factors(cfg, g) for g in grade_scales])
    v, t, e, levels, alive = _drive_lanes(
        policy, course, st, np.full(K, st.v_mps), np.full(K, st.t_s), np.full(K, st.energy_j),
        np.zeros((K, max(course.n - st.i, 0)), dtype=np.int64), np.zeros(K, dtype=np.int64),
        np.full(K, -1), scaled_t_max_s(course, st, slack_scales), course.mass_kg * mass_scales, g_rows, bound_kwh)
    return {"energy_kwh": e / 3.6e6, "arrival_s": t, "on_time": (t <= course.t_max_s + 1e-9) & alive,
            "pruned": ~alive, "levels": levels}


def drive_deviations(policy, course: Course, trip: dict, view=(1.0, 1.0, 1.0), state: DriveState | None = None,
                     first: int = 0, bound_kwh: float = math.inf) -> dict:
    """Every one-segment deviation of ``trip`` (a :func:`drive` result from ``state``) at its segment j
    >= ``first``, completed by the policy: lane (j, l) drives the trip's levels before j, level l (not
    the trip's) at j, then the policy under ``view`` (slack, mass, grade scale, as in :func:`drive`) to
    the end, shielded; all lanes in lock step (:func:`_drive_lanes`), each starting at its j from the
    trip's state there.  A lane whose level the shield would raise at j is not driven (it repeats
    another), and one whose energy passes ``bound_kwh`` is dropped ("pruned").

    Returns arrays (K,) "segment" (j, counted from ``state``), "level", "energy_kwh", "arrival_s",
    "on_time", "pruned" and (K, segments) "levels"; the rollout step of :func:`drive_searched`.
    """
    st = state or DriveState(0, course.params.v_floor_mps, 0.0, 0.0)
    base = np.asarray(trip["levels"], dtype=np.int64)
    rows = trip["segments"]
    v0 = np.array([st.v_mps] + [r["speed_mps"] for r in rows])
    t0 = np.array([st.t_s] + [r["time_s"] for r in rows])
    e0 = np.array([st.energy_j] + [r["energy_j"] for r in rows])
    J, A = (x.ravel() for x in np.meshgrid(np.arange(first, base.size), np.arange(course.n_levels), indexing="ij"))
    keep = A != base[J]
    J, A = J[keep], A[keep]
    K = J.size
    m, k, g = (float(x) for x in view)
    cfg = policy.config.obs if hasattr(policy, "config") else ObsConfig()
    g_rows = None if g == 1.0 else np.tile(grade_factors(cfg, g), (K, 1))
    v, t, e, levels, alive = _drive_lanes(
        policy, course, st, v0[J], t0[J], e0[J], np.tile(base, (K, 1)), J, A,
        np.full(K, float(scaled_t_max_s(course, st, m))), np.full(K, course.mass_kg * k), g_rows, bound_kwh)
    return {"segment": J, "level": A, "energy_kwh": e / 3.6e6, "arrival_s": t,
            "on_time": (t <= course.t_max_s + 1e-9) & alive, "pruned": ~alive, "levels": levels}


def improve_by_rollout(policy, course: Course, trip: dict, view=(1.0, 1.0, 1.0),
                       state: DriveState | None = None) -> tuple[dict, int]:
    """``trip`` (an on-time :func:`drive` result from ``state`` under ``view``) improved by rollout with
    the policy as base (Bertsekas' policy improvement): all its one-segment deviations completed by
    the policy under ``view`` (:func:`drive_deviations`) are driven; the cheapest on-time one, if
    cheaper, replaces the trip, and the next round tries deviations after the one taken (those before
    it were driven already), until none is cheaper.  Returns the trip (its level sequence driven by
    :func:`drive`) and the number of deviations taken."""
    first, steps = 0, 0
    while trip["on_time"]:
        dev = drive_deviations(policy, course, trip, view, state, first, bound_kwh=trip["energy_kwh"])
        cost = np.where(dev["on_time"], dev["energy_kwh"], np.inf)
        if not np.isfinite(cost).any():
            break
        j = int(np.argmin(cost))
        new = drive(policy, course, state, slack_scale=view[0], mass_scale=view[1], grade_scale=view[2],
                    levels=dev["levels"][j])
        if not (new["on_time"] and new["energy_kwh"] < trip["energy_kwh"]):
            break
        trip, first, steps = new, int(dev["segment"][j]) + 1, steps + 1
    return trip, steps


class _RestOfCourse:
    """The rest of ``course`` from ``state`` around a *base* schedule ``levels`` (level indices, one per
    segment from ``state`` on), as :func:`trainlib.optimal.local_improve` takes it: ``n`` segments,
    ``n_levels``, and ``simulate_many`` (schedules (B, n) -> their exact FinalState over the course's
    50 m steps, the state's own time and energy included).

    The base is simulated once, its state kept at every boundary; each schedule is then simulated from
    the first segment where it leaves the base, from the base's state there (a round's moves change
    at most two segments), one kernel batch per such segment; the base itself is its end state."""

    def __init__(self, course: Course, state: DriveState, levels):
        self.course, self.state = course, state
        self.n, self.n_levels = course.n - state.i, course.n_levels
        self.base = np.asarray(levels, dtype=np.int64)
        start = int(course.edges[state.i])
        tr = course.final(state.v_mps, self._power(start, self.base[None]), slice(start, None), steps=True)
        at = course.edges[state.i:] - start
        v = tr.v_mps[0]
        self.states = np.column_stack([v[at], state.t_s + tr.t_s[0, at], state.energy_j + tr.energy_j[0, at],
                                       np.minimum.accumulate(v)[at]])   # (n + 1, 4): v, t, e, lowest v

    def _power(self, start: int, levels: np.ndarray) -> np.ndarray:
        """Step powers (B, steps from step ``start`` on) of schedules (B, n)."""
        return self.course.levels_w[levels][:, self.course.steps.segment_index[start:] - self.state.i]

    def simulate_many(self, levels_idx) -> physics.FinalState:
        lv = np.atleast_2d(np.asarray(levels_idx, dtype=np.int64))
        diff = lv != self.base
        first = np.where(diff.any(axis=1), np.argmax(diff, axis=1), self.n)
        v, t, e, vmin = self.states[first].T.copy()     # the base's end state where nothing changes
        for j in np.unique(first[first < self.n]):
            rows = np.flatnonzero(first == j)
            s0 = self.states[j]
            start = int(self.course.edges[self.state.i + j])
            f = self.course.final(np.full(rows.size, s0[0]), self._power(start, lv[rows]), slice(start, None))
            v[rows], t[rows], e[rows] = f.v_mps, s0[1] + f.t_s, s0[2] + f.energy_j
            vmin[rows] = np.minimum(s0[3], f.v_min_mps)
        return physics.FinalState(v_mps=v, t_s=t, energy_j=e, v_min_mps=vmin)


POLISH_ROUNDS = 100
"""At most this many moves of the polish (:func:`polish`)."""
POLISH_TRIPS = 3
"""How many of the rollout's cheapest trips :func:`drive_searched` polishes (:func:`polish`): 3, chosen
on validation instances against 1, and moves at any distance against 8 segments at most (README,
"Shipped since: the polish")."""


def polish(policy, course: Course, trip: dict, state: DriveState | None = None,
           rounds: int = POLISH_ROUNDS) -> tuple[dict, int]:
    """``trip`` (an on-time :func:`drive` result from ``state``) polished by steepest descent over its
    levels, the policy no longer asked (:func:`trainlib.optimal.local_improve`, the exact solver's
    last step, on the rest of the course, :class:`_RestOfCourse`): one segment one level up or down,
    or one down and another anywhere up, every move exactly
    re-simulated, the cheapest on-time one taken until none saves energy.  Returns the trip (its
    levels driven by :func:`drive`: the shield never raises an on-time schedule's level) and the
    number of moves taken."""
    st = state or DriveState(0, course.params.v_floor_mps, 0.0, 0.0)
    n = course.n - st.i
    if not trip["on_time"] or n < 1:
        return trip, 0
    lv, moves = np.asarray(trip["levels"], dtype=np.int64), 0
    while moves < rounds:                     # one round a call (a cheaper move, or the same levels)
        nxt = local_improve(_RestOfCourse(course, st, lv), lv, course.t_max_s, max_rounds=1, window=n)[0]
        if np.array_equal(nxt, lv):
            break
        lv, moves = nxt, moves + 1
    if not moves:
        return trip, 0
    new = drive(policy, course, state, slack_scale=trip["slack_scale"], mass_scale=trip["mass_scale"],
                grade_scale=trip["grade_scale"], levels=lv)
    if new["on_time"] and new["energy_kwh"] < trip["energy_kwh"]:
        return new, moves
    return trip, 0


def drive_searched(policy, course: Course, state: DriveState | None = None, views=SEARCH_VIEWS,
                   rollout: int = ROLLOUT_VIEWS, polished: int = POLISH_TRIPS) -> dict:
    """The policy's trip with what it is told searched before departure: every view (slack scale m,
    mass scale k, grade scale g) of :func:`drive` is driven (shielded, from ``state``;
    :func:`drive_views` in lock step), and the cheapest on-time one is driven again by :func:`drive`;
    then the trips of the ``rollout`` cheapest on-time views are each improved by rollout
    (:func:`improve_by_rollout`; 0: the views' pick as it is), the ``polished`` cheapest distinct
    results are each polished by local search (:func:`polish`; 0: none), and the cheapest trip is
    returned.

    The view (1, 1, 1), the policy as trained, must be among ``views``; it is driven first, its energy
    bounds the others (:func:`drive_views`), and its trip is returned whenever nothing found is cheaper
    and on time (a fortified search: never dearer than the policy's own trip).  The search is per trip,
    its wall time ``search_ms``; ``observe_ms`` and ``network_ms`` are those of one decision of the
    policy as trained.  ``views_energy_kwh``: the views' pick before the rollout; ``rollout_steps``:
    the deviations taken in the trip returned; ``rollout_energy_kwh``: the rollout's best before the
    polish; ``polish_moves``: the polish's moves in the trip returned.  Views of equal cost are taken
    nearest the real values first (the sum of |log| of the scales).
    """
    views = [tuple(float(x) for x in w) for w in views]
    if (1.0, 1.0, 1.0) not in views:
        raise ValueError("drive_searched: the views must include (1, 1, 1) (the policy as trained)")
    t0 = time.perf_counter()
    own = drive(policy, course, state)
    lanes = drive_views(policy, course, views, state, bound_kwh=own["energy_kwh"] if own["on_time"] else math.inf)
    cost = np.where(lanes["on_time"], lanes["energy_kwh"], np.inf)
    picks = []                                   # the cheapest on-time views' trips, re-driven by drive
    near = np.abs(np.log(np.asarray(views))).sum(axis=1)   # ties go to the view nearest the truth
    for j in np.lexsort((near, cost))[:max(int(rollout), 1)]:
        if not np.isfinite(cost[j]):
            break
        m, k, g = views[int(j)]
        trip = own if (m, k, g) == (1.0, 1.0, 1.0) else drive(policy, course, state, slack_scale=m,
                                                              mass_scale=k, grade_scale=g)
        if trip["on_time"]:
            picks.append(trip)
    best = min(picks + [own], key=lambda r: (not r["on_time"], r["energy_kwh"], r is not own))
    views_kwh, steps = best["energy_kwh"], 0
    improved = []
    for trip in picks[:int(rollout)]:
        new, n = improve_by_rollout(policy, course, trip, (trip["slack_scale"], trip["mass_scale"],
                                                           trip["grade_scale"]), state)
        improved.append((new, n))
        if new["energy_kwh"] < best["energy_kwh"]:
            best, steps = new, n
    rollout_kwh, moves = best["energy_kwh"], 0
    if polished:
        cands, seen = [], set()
        for trip, n in sorted(improved, key=lambda x: x[0]["energy_kwh"]) or [(best, steps)]:
            if tuple(trip["levels"]) not in seen:       # the same levels polish to the same trip
                seen.add(tuple(trip["levels"]))
                cands.append((trip, n))
        for trip, n in cands[:int(polished)]:
            new, m = polish(policy, course, trip, state)
            if new["energy_kwh"] < best["energy_kwh"]:
                best, steps, moves = new, n, m
    ms = (time.perf_counter() - t0) * 1e3
    return {**best, "search_ms": ms, "views": len(views), "rollout_steps": steps, "views_energy_kwh": views_kwh,
            "rollout_energy_kwh": rollout_kwh, "polish_moves": moves,
            "observe_ms": own["observe_ms"], "network_ms": own["network_ms"],
            "policy_energy_kwh": own["energy_kwh"], "policy_arrival_s": own["arrival_s"],
            "policy_on_time": own["on_time"]}


# --- the Gymnasium environment ---------------------------------------------------------------------

@dataclass(frozen=True)
class GeneralEnvConfig:
    """The multi-route environment: where instances come from and what the agent sees."""

    obs: ObsConfig = field(default_factory=ObsConfig)
    """Observation contents."""
    distribution: generator.InstanceDistribution = field(default_factory=generator.InstanceDistribution)
    """Training distribution of generated instances (route, mass, slack)."""
    seeds: tuple[int, int] = (generator.TRAIN_SEEDS.start, generator.TRAIN_SEEDS.stop)
    """Route seeds drawn from (default: the training range; never the default route or TTOBench)."""
    late_penalty: float = 1.0
    """Reward on arrival after t_max (only possible when not even full power is on time)."""


class GeneralPowerEnv(gym.Env):
    """Each episode a new generated instance; one action (power level) per segment, shielded.

    Reward: ``-E_segment / (P_max t_max)`` per segment (thesis Eq. 37's energy term, without its
    constant), and ``-late_penalty`` on a late arrival.  ``reset(options={"instance": inst})``
    drives a given :class:`trainlib.generator.Instance` instead of a drawn one; ``options={"state":
    DriveState(...)}`` starts mid-route (replanning).  ``info["action_driven"]`` is the shielded level.
    """

    metadata = {"render_modes": []}

    def __init__(self, config: GeneralEnvConfig | None = None, params: TrainParams | None = None):
        super().__init__()
        self.config = config or GeneralEnvConfig()
        self.params = params or TrainParams()
        n = obs_dim(self.params.n_levels, self.config.obs)
        self.action_space = spaces.Discrete(self.params.n_levels)
        big = float(np.finfo(np.float32).max)
        self.observation_space = spaces.Box(-big, big, (n,), dtype=np.float32)
        self.course: Course | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"instance", "state"}
        if unknown:
            raise ValueError(f"GeneralPowerEnv.reset: unknown option(s) {sorted(unknown)}")
        inst = options.get("instance")
        if inst is None:
            lo, hi = self.config.seeds
            inst = generator.draw_instance(self.np_random, range(lo, hi), self.config.distribution, self.params)
        self.instance = inst
        self.course = Course.from_instance(inst, self.params)
        st = options.get("state") or DriveState(0, self.params.v_floor_mps, 0.0, 0.0)
        self._s = DriveState(st.i, st.v_mps, st.t_s, st.energy_j)
        obs, self._pv = observe(self.course, self._s.i, self._s.v_mps, self._s.t_s, self.config.obs)
        return obs, {"route": inst.route.name, "t_max_s": inst.t_max_s, "mass_kg": inst.mass_kg,
                     "n_segments": self.course.n}

    def step(self, action):
        if self.course is None:
            raise RuntimeError("call reset() before step()")
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} is not in {self.action_space}")
        c, s = self.course, self._s
        if s.i >= c.n:
            raise RuntimeError("episode is over; call reset()")
        d, reward, terminated = self._advance(action)
        if terminated:
            obs = np.zeros(self.observation_space.shape, np.float32)
        else:
            obs, self._pv = observe(c, s.i, s.v_mps, s.t_s, self.config.obs)
        info = {"action_driven": d, "shielded": d != int(action), "time_s": s.t_s, "energy_j": s.energy_j,
                "speed_mps": s.v_mps, "segment": s.i - 1}
        return obs, float(reward), terminated, False, info

    def _advance(self, action) -> tuple[int, float, bool]:
        """The transition: the shielded level driven over the segment previewed; (level, reward, ended)."""
        c, s, pv = self.course, self._s, self._pv
        d = c.shield(int(action), s.t_s, pv)
        dt, de = float(pv["t_s"][d]), float(pv["energy_j"][d])
        s.i, s.v_mps, s.t_s, s.energy_j = s.i + 1, float(pv["v_mps"][d]), s.t_s + dt, s.energy_j + de
        terminated = s.i == c.n
        reward = -de / (c.p_max_w * c.t_max_s)
        if terminated and s.t_s > c.t_max_s:
            reward -= self.config.late_penalty
        return d, reward, terminated


def make_env(config: GeneralEnvConfig | None = None, params: TrainParams | None = None) -> GeneralPowerEnv:
    """Entry point of the registered id ``trainlib/GeneralPower-v0``."""
    return GeneralPowerEnv(config, params)


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="trainlib.general:make_env")


def preview_batch(courses, segments, speeds_mps) -> list[dict]:
    """:meth:`Course.preview` of several courses at once: one kernel batch of (courses x levels) lanes.

    The courses' segments have different step counts and routes; the lanes are padded with
    zero-length steps, which the kernel treats as no-ops (:func:`trainlib.physics.simulate_steps`).
    """
    n = len(courses)
    L = courses[0].n_levels
    sls = [slice(int(c.edges[i]), int(c.edges[i + 1])) for c, i in zip(courses, segments)]
    k_max = max(sl.stop - sl.start for sl in sls)
    ds = np.zeros((n * L, k_max))
    dh = np.zeros_like(ds)
    vmax = np.full_like(ds, 1.0)
    power = np.zeros_like(ds)
    mass = np.empty(n * L)
    for e, (c, sl) in enumerate(zip(courses, sls)):
        k = sl.stop - sl.start
        rows = slice(e * L, (e + 1) * L)
        ds[rows, :k] = c.steps.ds_m[sl]
        dh[rows, :k] = c.steps.dh_m[sl]
        vmax[rows, :k] = c.vmax[sl]
        power[rows, :k] = c.levels_w[:, None]
        mass[rows] = c.mass_kg
    p = courses[0].params
    f = simulate(np.repeat(np.asarray(speeds_mps, float), L), power, ds, dh, vmax, p, mass_kg=mass, final=True)
    out = []
    for e, (c, i) in enumerate(zip(courses, segments)):
        r = slice(e * L, (e + 1) * L)
        v = f.v_mps[r]
        after = c.full_power_after_s(i + 1, v) if i + 1 < c.n else np.zeros(L)
        out.append({"i": i, "v_mps": v, "t_s": f.t_s[r], "energy_j": f.energy_j[r], "v_min_mps": f.v_min_mps[r],
                    "t_full_after_s": after})
    return out


class GeneralPowerVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` multi-route environments stepping together, their physics in one kernel batch.

    Same transitions, rewards and observations as ``num_envs`` copies of :class:`GeneralPowerEnv`
    (tested); an episode that ends is reset in the same step (``autoreset_mode`` SAME_STEP: the
    returned observation is the new episode's first, ``infos["final_energy_j"]`` the finished one's).
    """

    metadata = {"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}

    def __init__(self, num_envs: int, config: GeneralEnvConfig | None = None, params: TrainParams | None = None):
        from gymnasium.vector.utils import batch_space

        self.num_envs = int(num_envs)
        self.envs = [GeneralPowerEnv(config, params) for _ in range(self.num_envs)]
        self.single_observation_space = self.envs[0].observation_space
        self.single_action_space = self.envs[0].action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._obs = np.zeros(self.observation_space.shape, np.float32)

    def reset(self, *, seed=None, options=None):
        infos = {}
        for e, env in enumerate(self.envs):
            s = None if seed is None else (seed + e if isinstance(seed, int) else seed[e])
            self._obs[e], info = env.reset(seed=s, options=options)
            infos = self._add_info(infos, info, e)
        return self._obs.copy(), infos

    def step(self, actions):
        actions = np.asarray(actions)
        rewards = np.zeros(self.num_envs)
        terminated = np.zeros(self.num_envs, bool)
        infos: dict = {}
        going = []
        for e, (env, a) in enumerate(zip(self.envs, actions)):
            d, rewards[e], terminated[e] = env._advance(a)
            infos = self._add_info(infos, {"action_driven": d, "shielded": d != int(a), "time_s": env._s.t_s,
                                           "energy_j": env._s.energy_j}, e)
            if not terminated[e]:
                going.append(e)
        if going:
            envs = [self.envs[e] for e in going]
            pvs = preview_batch([v.course for v in envs], [v._s.i for v in envs], [v._s.v_mps for v in envs])
            for e, env, pv in zip(going, envs, pvs):
                env._pv = pv
                self._obs[e] = observation(env.course, env._s.i, env._s.v_mps, env._s.t_s, pv, env.config.obs)
        for e in np.flatnonzero(terminated):
            infos = self._add_info(infos, {"final_energy_j": self.envs[e]._s.energy_j,
                                           "final_time_s": self.envs[e]._s.t_s}, int(e))
            self._obs[e], info = self.envs[e].reset()
        return self._obs.copy(), rewards, terminated, np.zeros(self.num_envs, bool), infos
