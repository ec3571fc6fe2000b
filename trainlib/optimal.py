"""The least-energy schedule of one power level per segment that arrives by t_max (beyond the thesis).

Problem.  Route steps split at the segment boundaries (``route.steps(boundaries)``), the step
physics of :mod:`trainlib.physics` (thesis Eq. 10), a start speed v0, the train's power levels.
Choose one level per segment, minimise the engine energy E (Eq. 17) subject to the arrival time
T <= t_max (and, optionally, T >= t_min, e.g. 0.9 t_max, the thesis's goal window).

Method (Lagrangian DP for bounds and an incumbent, then a label search with exact simulation):

1. *Speed-grid tables.*  For every segment i, grid speed v_g (``n_speed`` = 481 points from the
   floor to the train's maximum) and level p, the exact segment transition (exit speed, time,
   energy): one kernel batch per segment.
2. *Lagrangian relaxation.*  For multipliers lambda (W = J/s) a backward DP over the tables,
   ``V_i(v) = min_p [dE + lambda dt + V_{i+1}(v')]`` with V linear in v between grid points,
   is the cost-to-go of ``E + lambda T``.  A log-spaced sweep and a bisection on lambda (greedy
   policy on the tables) bracket T(lambda) = t_max; the greedy schedules of ``n_candidates``
   lambdas near the bracket are simulated exactly in one batch and the least-energy one that
   arrives in time is the incumbent (an upper bound).  ``max_lambda [V_0(v0) - lambda t_max]`` is
   the Lagrangian lower bound; it is exact duality only up to the speed-grid interpolation of V
   (on the default route it is within ~0.01 kWh; it can overshoot the optimum by that much).
   A Lagrangian DP alone only reaches points on the convex hull of the energy-time trade-off
   (the duality gap is real: up to ~1 % on small hilly instances), hence step 3.
3. *Label search.*  Forward over the segments keep labels (v, t, E, back-pointer): every label is
   a real partial schedule whose state comes from exact simulation of its segments from its exact
   speed (no rounding to a grid).  Each boundary's labels are expanded by all levels in one kernel
   batch.  A new label is dropped when

   * it cannot arrive in time even at full power: ``t + T_fast(v) > t_max + feas_slack_s``
     (T_fast interpolated from the full-power table, 5 s slack);
   * its Lagrangian bound exceeds the incumbent:
     ``E + max_lambda [V_{i+1}(v) - lambda (t_max - t)] > E_inc (1 + prune_slack_rel)``
     (a valid bound for every completion arriving by t_max, up to the interpolation of V);
   * it is dominated: another label at the same boundary has speed >= v, time <= t and energy
     <= E.  This is exact because the step map is monotone in the entry speed at speeds above
     ``v_mono`` (``d phi / d v0 < 0`` in Eq. 10, see :func:`monotone_speed_mps`, ~4.5 m/s): a
     faster entry gives a pointwise faster trajectory, a shorter time and less energy
     (E = sum P dt) for every completion, as long as the slower trajectory stays above v_mono.
     Labels below ``v_mono`` (standing start, stalls) are never dropped by dominance.
   * *the goal window* (``t_min``): the plain problem is solved first; if its optimum arrives at
     or after t_min it is the window optimum (exact).  Otherwise the window is searched with
     dominance only inside ``bucket_time_s`` buckets of elapsed time (arriving earlier is then not
     always better), which is weaker: expect up to ~0.2 % above the optimum for windows of seconds.
   * *discretisation*: labels in the same (``bucket_speed_mps`` = 0.05 m/s, ``bucket_time_s`` = 1 s)
     bucket are merged, keeping the least E, the least t and the least E + lambda t of the bucket.
     Setting both to 0 turns merging off (pure dominance: exhaustive up to the bound prunings).

4. *Local repair.*  :func:`local_improve` (one level up/down, or one down and a nearby one up;
   each round one exact batch) polishes the best schedule found.

The reported energy and time are always those of a full re-simulation of the returned schedule,
which never loses to the incumbent.  What is exact: with merging off, the search enumerates every
non-dominated schedule that the bounds cannot exclude; the tests match brute-force enumeration of
all 9^5 (and 5^7, with a moving start and the goal window) schedules to 1e-9.  With the default
merging the result is exact up to the (0.05 m/s, 1 s) buckets; on the default route refining to
961 speed points and (0.02 m/s, 0.5 s) buckets changes the energy by ~0.0004 % (bench/optimal.py),
and the gap to the Lagrangian lower bound is ~0.03 kWh (0.001 %).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numba
import numpy as np
from tqdm.auto import tqdm

from .physics import TrainParams, Trip, simulate, simulate_trip


@dataclass(frozen=True)
class SolverConfig:
    """Discretisation and pruning settings of :func:`solve` (serialise beside results)."""

    n_speed: int = 481
    """Speed-grid points for the bound tables (floor .. train maximum)."""
    n_lambda: int = 40
    """Multipliers in the initial log-spaced lambda sweep."""
    bisect_iter: int = 30
    """Bisection steps on lambda (greedy policy on the tables)."""
    n_candidates: int = 48
    """Lambdas near the bracket whose greedy schedules are simulated exactly (incumbent)."""
    prune_slack_rel: float = 1e-5
    """Relative slack on the incumbent energy before a label is cut by its Lagrangian bound."""
    feas_slack_s: float = 5.0
    """Seconds of slack on the full-power reachability test."""
    dominance: bool = True
    """Drop dominated labels (speed >=, time <=, energy <=) above v_mono."""
    bucket_speed_mps: float = 0.05
    """Labels within one (speed, time) bucket are merged (the least E, t and E + lambda t kept): speed width."""
    bucket_time_s: float = 1.0
    """Time width of the merge buckets (0 in both: no merging, pure dominance)."""
    label_budget: int = 8000
    """Labels kept at one boundary: beyond it that boundary's buckets are doubled until it fits
    (the largest factor is reported as ``coarsen_max``; 1 means the stated buckets held)."""

    def to_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass(frozen=True, eq=False)
class OptimalResult:
    """The least-energy schedule and its re-simulated trip."""

    levels_kw: np.ndarray
    """Power level of each segment (n,) in kW."""
    energy_kwh: float
    """Re-simulated trip energy."""
    arrival_s: float
    """Re-simulated arrival time."""
    boundaries_m: np.ndarray
    """Segment edges (n+1,)."""
    seconds: float
    """Wall time of the solve."""
    trip: Trip
    """The re-simulated trip."""
    lower_bound_kwh: float = float("nan")
    """Lagrangian lower bound on the optimum (convex-hull value at t_max)."""
    meta: dict = field(default_factory=dict)
    """Label counts, lambda, incumbent, settings."""

    def summary(self) -> dict:
        return {"energy_kwh": self.energy_kwh, "arrival_s": self.arrival_s,
                "levels_kw": [float(x) for x in self.levels_kw],
                "boundaries_m": [float(x) for x in self.boundaries_m], "seconds": self.seconds,
                "lower_bound_kwh": self.lower_bound_kwh, **self.meta}


def monotone_speed_mps(params: TrainParams, ds_max_m: float, v_top_mps: float | None = None,
                       mass_kg: float | None = None) -> float:
    """Lowest entry speed above which a step's exit speed rises with its entry speed (Eq. 10).

    From ``d phi / d v0 = -m v0 + 2 k (v0 + v1) + 2 P dS / (v0 + v1)^2 < 0`` for every exit
    speed up to ``v_top`` and every level: sufficient is ``m v0 > 2 k (v0 + v_top) + 2 P_max dS / v0^2``.
    """
    m = params.mass_kg if mass_kg is None else mass_kg
    v_top = params.max_speed_mps if v_top_mps is None else v_top_mps
    k = params.rho_kgm3 * params.cd * params.area_m2 * ds_max_m / 8.0
    p = params.power_levels_w.max()
    lo, hi = 1e-3, 1e3
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        ok = m * mid > 2 * k * (mid + v_top) + 2 * p * ds_max_m / (mid * mid)
        lo, hi = (lo, mid) if ok else (mid, hi)
    return hi * 1.001


def _pareto_keep(v, t, e, v_mono, t_bucket):
    """Mask of labels not dominated by another with v >=, t <=, e <= (only among v >= v_mono).

    With ``t_bucket > 0`` labels compare only within the same bucket floor(t / t_bucket).
    Per bucket: labels by speed descending, a Fenwick tree over time ranks holds the prefix
    minimum of energy of the labels seen so far (all faster or as fast).
    """
    key = np.floor(t / t_bucket) if t_bucket > 0 else np.zeros(v.size)
    order = np.lexsort((e, t, -v, key))
    by_time = np.lexsort((t, key))
    return _pareto_kernel(v, t, e, float(v_mono), key, order, by_time)


@numba.njit(cache=True)
def _pareto_kernel(v, t, e, v_mono, key, order, by_time):
    """``order`` sorts the labels by (key, -v, t, e), ``by_time`` by (key, t)."""
    n = v.size
    keep = np.ones(n, dtype=np.bool_)
    rank = np.empty(n, dtype=np.int64)   # per bucket: how many labels have t <= t[j] (ties share the top)
    start = 0
    while start < n:
        stop = start
        while stop < n and key[by_time[stop]] == key[by_time[start]]:
            stop += 1
        hi = stop
        for jj in range(stop - 1, start - 1, -1):
            if jj < stop - 1 and t[by_time[jj]] != t[by_time[jj + 1]]:
                hi = jj + 1
            rank[by_time[jj]] = hi - start
        start = stop
    tree = np.empty(n + 1)
    start = 0
    while start < n:
        stop = start
        while stop < n and key[order[stop]] == key[order[start]]:
            stop += 1
        m = stop - start
        for i in range(m + 1):
            tree[i] = np.inf
        for jj in range(start, stop):
            j = order[jj]
            if v[j] < v_mono:
                continue
            r = rank[j]
            best = np.inf
            i = r
            while i > 0:
                if tree[i] < best:
                    best = tree[i]
                i -= i & (-i)
            if best <= e[j]:
                keep[j] = False
                continue
            i = r
            while i <= m:
                if e[j] < tree[i]:
                    tree[i] = e[j]
                i += i & (-i)
        start = stop
    return keep


class Problem:
    """A route, segmentation and train prepared for :func:`solve` (tables are built lazily)."""

    def __init__(self, route, boundaries_m, params: TrainParams | None = None, v0_mps: float | None = None,
                 mass_kg: float | None = None, config: SolverConfig | None = None):
        self.route = route
        self.params = params or TrainParams()
        self.config = config or SolverConfig()
        self.steps = route.steps(boundaries_m)
        self.boundaries_m = self.steps.boundaries_m
        self.n = self.steps.n_segments
        self.mass = self.params.mass_kg if mass_kg is None else float(mass_kg)
        self.v0 = self.params.v_floor_mps if v0_mps is None else float(v0_mps)
        self.vmax = np.minimum(self.steps.vmax_mps, self.params.max_speed_mps)
        self.levels_w = self.params.power_levels_w
        self.n_levels = self.levels_w.size
        self.v_mono = monotone_speed_mps(self.params, float(np.hypot(self.steps.ds_m, self.steps.dh_m).max()),
                                         mass_kg=self.mass)
        self.grid = np.linspace(self.params.v_floor_mps, self.params.max_speed_mps, self.config.n_speed)
        self.floor_tol = self.params.v_floor_mps * (1.0 + 1e-12)
        """Speeds at or below this are the stall floor (a step that cannot move the train ends there)."""
        self._tables = None
        self.n_simulated = 0

    def segment_stalls(self, i: int, v_start) -> np.ndarray:
        """(N, L): whether segment i from each speed (N,) at each level stalls (a step ends at the floor).

        From an entry above the floor the segment's lowest speed tells (:meth:`transition`); this method
        simulates every step, for entries at the floor (a standing start), where the lowest speed is the
        entry itself."""
        sl = self.steps.segment(i)
        v = np.asarray(v_start, float)
        vv = np.repeat(v, self.n_levels)
        pw = np.tile(self.levels_w, v.size)
        k = sl.stop - sl.start
        tr = simulate(vv, np.repeat(pw[:, None], k, axis=1), self.steps.ds_m[sl], self.steps.dh_m[sl],
                      self.vmax[sl], self.params, mass_kg=self.mass)
        return (tr.v_mps[:, 1:] <= self.floor_tol).any(axis=1).reshape(v.size, self.n_levels)

    def stalls(self, levels_idx) -> bool:
        """Whether the schedule's trip stalls: some step ends at the speed floor (:attr:`Trip.floor_m` > 0)."""
        return self.simulate(levels_idx).floor_m > 0.0

    # --- exact segment transitions ------------------------------------------------------
    def transition(self, i: int, v_start, level_idx=None):
        """Exact (exit speed, time, energy, min speed) of segment i from speeds (N,) at levels.

        ``level_idx`` None: every level, results (N, L); else an index array (N,), results (N,).
        """
        sl = self.steps.segment(i)
        v = np.asarray(v_start, float)
        if level_idx is None:
            vv = np.repeat(v, self.n_levels)
            pw = np.tile(self.levels_w, v.size)
        else:
            vv, pw = v, self.levels_w[np.asarray(level_idx)]
        k = sl.stop - sl.start
        f = simulate(vv, np.repeat(pw[:, None], k, axis=1), self.steps.ds_m[sl], self.steps.dh_m[sl],
                     self.vmax[sl], self.params, mass_kg=self.mass, final=True)
        self.n_simulated += vv.size * k
        out = (f.v_mps, f.t_s, f.energy_j, f.v_min_mps)
        if level_idx is None:
            out = tuple(a.reshape(v.size, self.n_levels) for a in out)
        return out

    @property
    def tables(self):
        """(v', dt, dE) of shape (n, G, L) on the speed grid."""
        if self._tables is None:
            G = self.grid.size
            tv = np.empty((self.n, G, self.n_levels))
            tt, te = np.empty_like(tv), np.empty_like(tv)
            for i in range(self.n):
                tv[i], tt[i], te[i], _ = self.transition(i, self.grid)
            self._tables = (tv, tt, te)
        return self._tables

    # --- interpolation on the uniform speed grid ----------------------------------------
    def _where(self, v):
        g = self.grid
        pos = (np.asarray(v, float) - g[0]) / (g[1] - g[0])
        pos = np.clip(pos, 0.0, g.size - 1 - 1e-9)
        j = np.floor(pos).astype(np.int64)
        return j, pos - j

    def interp(self, values, v):
        """Linear interpolation over speed of ``values`` (..., G) at speeds v (broadcast on the last axis)."""
        j, w = self._where(v)
        return values[..., j] * (1.0 - w) + values[..., j + 1] * w

    # --- Lagrangian DP ------------------------------------------------------------------
    def backward(self, lams) -> np.ndarray:
        """Cost-to-go of E + lambda T on the grid: V (n+1, Lambda, G), V[n] = 0."""
        tv, tt, te = self.tables
        lams = np.atleast_1d(np.asarray(lams, float))
        V = np.zeros((self.n + 1, lams.size, self.grid.size))
        for i in range(self.n - 1, -1, -1):
            j, w = self._where(tv[i])                                   # (G, L)
            nxt = V[i + 1][:, j] * (1 - w) + V[i + 1][:, j + 1] * w     # (Lam, G, L)
            q = te[i][None] + lams[:, None, None] * tt[i][None] + nxt
            V[i] = q.min(axis=2)
        return V

    def t_fast(self) -> np.ndarray:
        """Full-power time to go from each grid speed at each boundary (n+1, G)."""
        tv, tt, _ = self.tables
        T = np.zeros((self.n + 1, self.grid.size))
        for i in range(self.n - 1, -1, -1):
            T[i] = tt[i][:, -1] + self.interp(T[i + 1], tv[i][:, -1])
        return T

    def greedy(self, V, lams):
        """Forward greedy policy of each lambda on the tables: levels (Lam, n), T, E (Lam,)."""
        tv, tt, te = self.tables
        lams = np.atleast_1d(np.asarray(lams, float))
        v = np.full(lams.size, self.v0)
        T = np.zeros(lams.size)
        E = np.zeros(lams.size)
        levels = np.empty((lams.size, self.n), dtype=np.int64)
        rows = np.arange(lams.size)
        for i in range(self.n):
            j, w = self._where(v)                                       # (Lam,)
            nv = tv[i][j] * (1 - w)[:, None] + tv[i][j + 1] * w[:, None]  # (Lam, L)
            nt = tt[i][j] * (1 - w)[:, None] + tt[i][j + 1] * w[:, None]
            ne = te[i][j] * (1 - w)[:, None] + te[i][j + 1] * w[:, None]
            jn, wn = self._where(nv)
            vn = V[i + 1][rows[:, None], jn] * (1 - wn) + V[i + 1][rows[:, None], jn + 1] * wn
            k = np.argmin(ne + lams[:, None] * nt + vn, axis=1)
            levels[:, i] = k
            v, T, E = nv[rows, k], T + nt[rows, k], E + ne[rows, k]
        return levels, T, E

    def sweep(self):
        """Log-spaced lambdas (0 and 1e-3..1e3 P_max), their V (n+1, Lam, G) and table-greedy T (cached)."""
        if getattr(self, "_sweep", None) is None:
            p_max = self.levels_w.max()
            lams = np.concatenate([[0.0], np.geomspace(1e-3 * p_max, 1e3 * p_max, self.config.n_lambda - 1)])
            V = self.backward(lams)
            _, T, _ = self.greedy(V, lams)
            self._sweep = (lams, V, T)
        return self._sweep

    def simulate_many(self, levels_idx):
        """Exact full trips of many schedules (B, n) of level indices in one batch: FinalState (B,)."""
        lv = np.atleast_2d(np.asarray(levels_idx))
        pw = self.levels_w[lv][:, self.steps.segment_index]
        self.n_simulated += pw.size
        return simulate(self.v0, pw, self.steps.ds_m, self.steps.dh_m, self.vmax, self.params, mass_kg=self.mass,
                        final=True)

    def simulate(self, levels_idx) -> Trip:
        """Full re-simulation of one schedule of level indices (n,)."""
        return simulate_trip(self.route, self.levels_w[np.asarray(levels_idx)], self.params, self.v0,
                             boundaries_m=self.boundaries_m, mass_kg=self.mass)


PROGRESS_DELAY_S = 2.0
"""A solve shows progress bars (tqdm, on a terminal) only for phases that last longer than this."""


def _unstall(problem: Problem, levels_idx, max_raises: int | None = None):
    """A schedule that stalls, repaired: the level of the segment where the trip first stalls (or of the
    nearest earlier one below full power) raised by one, until the trip does not stall: (levels, Trip) or None."""
    lv = np.asarray(levels_idx, dtype=np.int64).copy()
    seg_of_step = problem.steps.segment_index
    for _ in range(max_raises or problem.n * (problem.n_levels - 1)):
        trip = problem.simulate(lv)
        at = np.flatnonzero(trip.v_mps[1:] <= problem.floor_tol)
        if at.size == 0:
            return lv, trip
        s = int(seg_of_step[at[0]])
        while s >= 0 and lv[s] == problem.n_levels - 1:
            s -= 1
        if s < 0:
            return None
        lv[s] += 1
    return None


def _lagrange(problem: Problem, t_max_s: float, t_min_s: float | None, t_check_s: float | None = None,
              allow_stall: bool = True, progress: bool = False):
    """Lagrangian step (module doc step 2).

    The log-spaced lambda sweep and a bisection, both with the greedy policy on the tables (no
    kernel calls), bracket T(lambda) = t_max.  The greedy schedules of ``n_candidates`` lambdas
    around the bracket are then simulated exactly in one batch; the least-energy one that arrives
    in time is the incumbent.  Returns lambda, the bound tables V for a set of lambdas, the
    incumbent (levels, E_J, T_s) and the Lagrangian lower bound in J.  ``t_check_s`` (default
    t_max_s) is the latest arrival an incumbent may have (used to aim inside a goal window).
    ``allow_stall=False``: a schedule that stalls (:meth:`Problem.stalls`) is no incumbent.
    """
    cfg = problem.config
    t_check_s = t_max_s if t_check_s is None else t_check_s
    lams, V_sweep, T_sweep = problem.sweep()
    ok = np.flatnonzero(T_sweep <= t_max_s)
    hi = int(ok[0]) if ok.size else lams.size - 1
    lam_lo, lam_hi = (lams[hi - 1] if hi > 0 else 0.0), lams[hi]
    for _ in tqdm(range(cfg.bisect_iter if hi > 0 else 0), desc="optimum: Lagrangian bisection", leave=False,
                  disable=None if progress else True, delay=PROGRESS_DELAY_S):
        mid = 0.5 * (lam_lo + lam_hi)
        _, Tm, _ = problem.greedy(problem.backward([mid]), [mid])
        lam_lo, lam_hi = (lam_lo, mid) if Tm[0] <= t_max_s else (mid, lam_hi)
    local = np.unique(np.concatenate([[lam_lo, lam_hi], lam_hi * np.geomspace(0.85, 1.5, cfg.n_candidates)]))
    V_local = problem.backward(local)
    lev, _, _ = problem.greedy(V_local, local)
    lev = np.unique(lev, axis=0)
    fin = problem.simulate_many(lev)
    ok = fin.t_s <= t_check_s
    if t_min_s is not None:
        ok &= fin.t_s >= t_min_s
    best = None
    if ok.any():
        # the least energy first (the first of equals, as argmin); a stalling schedule is skipped, and the
        # (at most 3) cheaper ones that stall are repaired (levels raised where they stall) as candidates too
        stalled = []
        for j in np.flatnonzero(ok)[np.argsort(fin.energy_j[ok], kind="stable")]:
            if allow_stall or not problem.stalls(lev[j]):
                best = (lev[j], float(fin.energy_j[j]), float(fin.t_s[j]))
                break
            stalled.append(j)
        for j in stalled[:3]:
            fixed = _unstall(problem, lev[j])
            if fixed is None:
                continue
            f_lv, trip = fixed
            if trip.arrival_s <= t_check_s and (t_min_s is None or trip.arrival_s >= t_min_s):
                # polished by the local repair (moves that stall refused): an incumbent close to the optimum
                f_lv, e_j, t_s, _ = local_improve(problem, f_lv, t_check_s, t_min_s,
                                                  accept=lambda x: not problem.stalls(x))
                if best is None or e_j < best[1]:
                    best = (f_lv, e_j, t_s)
    lam_set = np.concatenate([lams, local])
    V_bound = np.concatenate([V_sweep, V_local], axis=1)                          # (n+1, Lam, G)
    lower = float(np.max(problem.interp(V_bound[0], problem.v0) - lam_set * t_max_s))
    return {"lambda": lam_hi, "lambda_lo": lam_lo, "lambdas": lam_set, "V": V_bound,
            "incumbent": best, "lower_j": lower, "candidates": int(lev.shape[0])}


def _search(problem: Problem, t_max_s, t_min_s, lam, V, e_inc, lam_star=0.0, progress=True, allow_stall=True):
    """Label-setting search (module doc step 3). Returns (levels_idx, E, T, stats) or None.

    ``allow_stall=False``: a label whose segment stalls (a step ends at the speed floor) is dropped."""
    cfg = problem.config
    Tf = problem.t_fast()
    e_cut = e_inc * (1 + cfg.prune_slack_rel) if np.isfinite(e_inc) else np.inf
    v = np.array([problem.v0])
    t = np.zeros(1)
    e = np.zeros(1)
    parents, levels = [], []
    counts = []
    t_bucket = max(cfg.bucket_time_s, 1e-9) if t_min_s is not None else 0.0
    coarsen = 1.0
    if lam is not None:                                   # the bound's screening lambdas (nearest lam*)
        screen = np.argsort(np.abs(np.log(np.maximum(lam, 1e-300)) - np.log(max(lam_star, 1e-300))),
                            kind="stable")[:4]
    for i in tqdm(range(problem.n), desc="optimum: label search", disable=None if progress else True, leave=False,
                  delay=PROGRESS_DELAY_S, unit="segment"):
        nv, nt, ne, vmin = problem.transition(i, v)
        if not allow_stall:      # a stall: a step of the segment ends at the floor
            stalled = (vmin <= problem.floor_tol) & (v > problem.floor_tol)[:, None]
            at_floor = np.flatnonzero(v <= problem.floor_tol)         # a standing start: every step checked
            if at_floor.size:
                stalled[at_floor] = problem.segment_stalls(i, v[at_floor])
            moving = ~stalled.ravel()
        nt = nt + t[:, None]
        ne = ne + e[:, None]
        par = np.repeat(np.arange(v.size), problem.n_levels)
        lev = np.tile(np.arange(problem.n_levels), v.size)
        nv, nt, ne = nv.ravel(), nt.ravel(), ne.ravel()
        keep = nt + problem.interp(Tf[i + 1], nv) <= t_max_s + cfg.feas_slack_s
        if not allow_stall:
            keep &= moving
        idx = np.flatnonzero(keep)
        if lam is not None and np.isfinite(e_cut) and idx.size:
            # convex-hull (Lagrangian) bound, the best over the lambda set, for each label.  First the few
            # lambdas nearest lam*: a label they already cut is cut by the full set too (the bound is a max
            # over lambdas, each computed alike), so only the others need every lambda
            vals = problem.interp(V[i + 1][screen], nv[idx]) - lam[screen, None] * (t_max_s - nt[idx])[None, :]
            idx = idx[ne[idx] + vals.max(axis=0) <= e_cut]
            lb = np.full(idx.size, -np.inf)
            for c in range(0, idx.size, 20000):
                sl = idx[c:c + 20000]
                vals = problem.interp(V[i + 1], nv[sl]) - lam[:, None] * (t_max_s - nt[sl])[None, :]
                lb[c:c + 20000] = ne[sl] + vals.max(axis=0)
            idx = idx[lb <= e_cut]
        if cfg.dominance and idx.size > 1:
            idx = idx[_pareto_keep(nv[idx], nt[idx], ne[idx], problem.v_mono, t_bucket)]
        dv, dt, factor = cfg.bucket_speed_mps, cfg.bucket_time_s, 1.0
        merged = idx
        while True:
            if (dv > 0 or dt > 0) and idx.size > 1:
                merged = _merge_buckets(idx, nv, nt, ne, dv, dt, lam_star)
            if merged.size <= cfg.label_budget:
                break
            # too many labels: coarsen the buckets of this boundary (reported in the result)
            factor *= 2.0
            dv = 2.0 * dv if dv > 0 else 0.05
            dt = 2.0 * dt if dt > 0 else 1.0
        idx = merged
        coarsen = max(coarsen, factor)
        if idx.size == 0:
            return None
        v, t, e = nv[idx], nt[idx], ne[idx]
        parents.append(par[idx])
        levels.append(lev[idx])
        counts.append(int(idx.size))
    ok = t <= t_max_s
    if t_min_s is not None:
        ok &= t >= t_min_s
    if not ok.any():
        return None
    j = int(np.flatnonzero(ok)[np.argmin(e[ok])])
    sched = np.empty(problem.n, dtype=np.int64)
    for i in range(problem.n - 1, -1, -1):
        sched[i] = levels[i][j]
        j = parents[i][j]
    return sched, counts, coarsen


def _merge_buckets(idx, nv, nt, ne, dv, dt, lam_star):
    """Labels ``idx`` merged by (speed, time) buckets: per bucket keep least E, least t, least E + lam* t."""
    kv = np.floor(nv[idx] / dv) if dv > 0 else nv[idx]
    kt = np.floor(nt[idx] / dt) if dt > 0 else nt[idx]
    keep_b = np.zeros(idx.size, bool)
    # one stable sort by bucket (equal buckets keep the labels' order), then per score the first label of
    # each bucket with the bucket's least score: the first of lexsort((score, kt, kv)) in each bucket
    o = np.lexsort((kt, kv))
    kvo, kto = kv[o], kt[o]
    new = np.ones(o.size, bool)
    new[1:] = (kvo[1:] != kvo[:-1]) | (kto[1:] != kto[:-1])
    starts = np.flatnonzero(new)
    group = np.cumsum(new) - 1
    for score in (ne[idx], nt[idx], ne[idx] + lam_star * nt[idx]):
        so = score[o]
        at_min = np.flatnonzero(so == np.minimum.reduceat(so, starts)[group])
        g = group[at_min]
        first = np.ones(at_min.size, bool)
        first[1:] = g[1:] != g[:-1]
        keep_b[o[at_min[first]]] = True
    return idx[keep_b]


def _move_pairs(n: int, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Segment pairs (i, j), i != j, |i - j| <= window, ordered by i then j (O(n window), not an n x n grid)."""
    offs = np.concatenate([np.arange(-window, 0), np.arange(1, window + 1)])
    pi = np.repeat(np.arange(n), offs.size)
    pj = pi + np.tile(offs, n)
    keep = (pj >= 0) & (pj < n)
    return pi[keep], pj[keep]


MOVE_HORIZON_STEPS = 2000
"""Steps a repair move's trip is simulated past its last changed segment before it is compared with the
current trip (:func:`_move_outcomes`); further windows of this length follow until the two agree."""


def _move_outcomes(problem: Problem, lv: np.ndarray, cand: np.ndarray, tol_v_mps: float = 1e-12):
    """Energy (J) and time (s) of the trips of ``cand`` (C, n), schedules that differ from ``lv`` on a few
    segments: each is simulated from its first changed segment (from the current trip's state there) until
    its speed, past its last changed segment, agrees with the current trip's within ``tol_v_mps``; the rest
    of the route is then the current trip's (same speeds, so the same step times and energies).

    The cost of a move is its changed stretch plus the distance the speeds take to agree, not the route's
    length, so a round costs O(n).  The values differ from a full re-simulation by rounding (the state is
    handed over mid-route): ~1e-12 relative, which :func:`local_improve` settles by simulating in full
    every move its decision could depend on."""
    steps, p = problem.steps, problem.params
    edges = steps.segment_edges
    K = steps.n_steps
    base = simulate(problem.v0, problem.levels_w[lv][steps.segment_index][None], steps.ds_m, steps.dh_m,
                    problem.vmax, p, mass_kg=problem.mass)
    problem.n_simulated += K
    vb, tb, eb = base.v_mps[0], base.t_s[0], base.energy_j[0]
    diff = cand != lv[None]
    first = diff.argmax(axis=1)
    last = problem.n - 1 - diff[:, ::-1].argmax(axis=1)
    E, T = np.empty(cand.shape[0]), np.empty(cand.shape[0])
    for s0 in np.unique(first):
        rows = np.flatnonzero(first == s0)
        pos = int(edges[s0])
        v, e_acc, t_acc = np.full(rows.size, vb[pos]), np.full(rows.size, eb[pos]), np.full(rows.size, tb[pos])
        changed_to = edges[last[rows] + 1]
        stop = min(K, int(changed_to.max()) + MOVE_HORIZON_STEPS)
        while rows.size:
            pw = problem.levels_w[cand[rows]][:, steps.segment_index[pos:stop]]
            f = simulate(v, pw, steps.ds_m[pos:stop], steps.dh_m[pos:stop], problem.vmax[pos:stop], p,
                         mass_kg=problem.mass, final=True)
            problem.n_simulated += pw.size
            v, e_acc, t_acc = f.v_mps, e_acc + f.energy_j, t_acc + f.t_s
            done = (np.abs(v - vb[stop]) <= tol_v_mps * max(1.0, vb[stop])) & (changed_to <= stop) \
                if stop < K else np.ones(rows.size, bool)
            E[rows[done]] = e_acc[done] + (eb[K] - eb[stop])
            T[rows[done]] = t_acc[done] + (tb[K] - tb[stop])
            rows, v, e_acc, t_acc, changed_to = rows[~done], v[~done], e_acc[~done], t_acc[~done], changed_to[~done]
            pos, stop = stop, min(K, stop + MOVE_HORIZON_STEPS)
    return E, T


def local_improve(problem: Problem, levels_idx, t_max_s: float, t_min_s: float | None = None,
                  max_rounds: int = 10, window: int = 8, accept=None, progress: bool = False):
    """Steepest-descent repair of a feasible schedule by exact full re-simulation.

    Moves: one segment one level up or down; one segment down and another (at most ``window``
    segments away) up.  All moves of a round are simulated in one batch; the feasible move with
    the largest energy saving is taken, until none saves energy.  Returns (levels, E_J, T_s, rounds).
    ``problem``: a :class:`Problem`, or anything with ``n``, ``n_levels`` and a ``simulate_many``
    giving the trips' ``energy_j`` and ``t_s`` (the route-general planner's polish drives it on the
    rest of a course from a mid-route state, ``trainlib.general.polish``).  ``accept``: None, or a test
    ``levels -> bool`` a move's schedule must pass (the best move that passes is taken; :func:`solve`
    refuses stalling schedules with it).

    On a :class:`Problem` the moves are first simulated only where they change the trip
    (:func:`_move_outcomes`, O(n) a round instead of O(n^2)); every move the round's decision could
    depend on (within 1e-9 of the best energy, of the saving threshold, or 1e-6 s of the time bounds) is
    then simulated in full, so the moves taken and the numbers returned are those of full re-simulation.
    """
    lv = np.asarray(levels_idx, dtype=np.int64).copy()
    n, L = problem.n, problem.n_levels
    f0 = problem.simulate_many(lv)
    e_best, t_best = float(f0.energy_j[0]), float(f0.t_s[0])
    pi, pj = _move_pairs(n, window)
    local = isinstance(problem, Problem)
    rounds = 0
    bar = tqdm(total=max_rounds, desc="optimum: local repair", leave=False, disable=None if progress else True,
               delay=PROGRESS_DELAY_S, unit="round")
    for rounds in range(1, max_rounds + 1):
        bar.update()
        cand = []
        for d in (-1, 1):
            c = np.repeat(lv[None], n, axis=0)
            c[np.arange(n), np.arange(n)] += d
            cand.append(c)
        c = np.repeat(lv[None], pi.size, axis=0)
        c[np.arange(pi.size), pi] -= 1
        c[np.arange(pi.size), pj] += 1
        cand.append(c)
        cand = np.concatenate(cand)
        cand = cand[np.all((cand >= 0) & (cand < L), axis=1)]
        if cand.size == 0:
            break
        if local:
            E, T = _settle_moves(problem, lv, cand, e_best, t_max_s, t_min_s)
        else:
            f = problem.simulate_many(cand)
            E, T = f.energy_j, f.t_s
        ok = (T <= t_max_s) & (E < e_best * (1 - 1e-12))
        if t_min_s is not None:
            ok &= T >= t_min_s
        if not ok.any():
            break
        order = np.flatnonzero(ok)[np.argsort(E[ok], kind="stable")]     # argmin first
        j = next((int(k) for k in order if accept is None or accept(cand[k])), None)
        if j is None:
            break
        lv, e_best, t_best = cand[j], float(E[j]), float(T[j])
    bar.close()
    return lv, e_best, t_best, rounds


def _settle_moves(problem: Problem, lv, cand, e_best: float, t_max_s: float, t_min_s: float | None,
                  tol_rel: float = 1e-9, tol_s: float = 1e-6):
    """Energies and times of the moves ``cand``: :func:`_move_outcomes`, with every move whose place in the
    round's decision is not clear by more than the tolerances simulated in full (exact values)."""
    E, T = _move_outcomes(problem, lv, cand)
    exact = np.zeros(E.size, bool)
    tol_e = tol_rel * abs(e_best)
    while True:
        late = T > t_max_s + np.where(exact, 0.0, tol_s)
        if t_min_s is not None:
            late |= T < t_min_s - np.where(exact, 0.0, tol_s)
        maybe = ~late & (E < e_best * (1 - 1e-12) + np.where(exact, 0.0, tol_e))
        if not maybe.any():
            break
        near = maybe & (E <= E[maybe].min() + np.where(exact, 0.0, 2 * tol_e))           # could be the best
        near |= maybe & ((np.abs(T - t_max_s) <= tol_s)                                  # feasibility unclear
                         | (np.abs(E - e_best * (1 - 1e-12)) <= tol_e))                  # saving unclear
        if t_min_s is not None:
            near |= maybe & (np.abs(T - t_min_s) <= tol_s)
        todo = np.flatnonzero(near & ~exact)
        if todo.size == 0:
            break
        # in a batch of at least two: a batch of one runs the scalar kernel, whose bits differ in the last place
        f = problem.simulate_many(cand[todo if todo.size > 1 else np.repeat(todo, 2)])
        E[todo], T[todo], exact[todo] = f.energy_j[:todo.size], f.t_s[:todo.size], True
    return E, T


def _incumbent(problem: Problem, fast: Trip, t_max_s, t_min_s, allow_stall: bool, progress: bool):
    """The Lagrangian step (:func:`_lagrange`) and its incumbent ``(levels, energy J, arrival s)`` or None:
    with a window and no incumbent, the step aimed at targets inside the window; last, full power
    (``fast``) if it arrives inside."""
    lag = _lagrange(problem, t_max_s, t_min_s, allow_stall=allow_stall, progress=progress)
    inc = lag["incumbent"]
    if inc is None and t_min_s is not None:          # aim the Lagrangian step inside the window
        for target in np.linspace(t_min_s, t_max_s, 6)[1:-1][::-1]:
            inc = _lagrange(problem, float(target), t_min_s, t_max_s, allow_stall)["incumbent"]
            if inc is not None:
                break
    if inc is None and fast.arrival_s <= t_max_s and (t_min_s is None or fast.arrival_s >= t_min_s):
        inc = (np.full(problem.n, problem.n_levels - 1), float(fast.energy_j[-1]), fast.arrival_s)
    return lag, inc


def solve(route, boundaries_m, params: TrainParams | None = None, t_max_s: float = 15000.0,
          v0_mps: float | None = None, t_min_s: float | None = None, mass_kg: float | None = None,
          config: SolverConfig | None = None, problem: Problem | None = None,
          search: bool = True, improve: bool = True, progress: bool = True,
          allow_stall: bool = False) -> OptimalResult:
    """Least-energy schedule, one level per segment, arriving by ``t_max_s`` (module doc).

    A schedule whose trip stalls (a step ends at the 0.1 m/s speed floor, the thesis's numerical device
    against a zero speed: the train stands or crawls there) is no trip, and is never returned, unless
    ``allow_stall=True``; the result's ``meta["floor_m"]`` is the distance at the floor (0 without it).

    ``search=False`` skips the label search (the best exactly feasible Lagrangian schedule,
    with the lower bound beside it); ``improve`` then runs :func:`local_improve` on the result.  Raises ``ValueError`` if not even full power
    arrives by ``t_max_s`` (or nothing fits the window [t_min_s, t_max_s]).  Pass a prepared
    :class:`Problem` to reuse its tables.
    """
    t0 = time.perf_counter()
    if not (np.isfinite(t_max_s) and t_max_s > 0):
        raise ValueError(f"optimal.solve: t_max_s must be positive, got {t_max_s}")
    if t_min_s is not None and not (0 <= t_min_s < t_max_s):
        raise ValueError(f"optimal.solve: t_min_s must lie in [0, t_max_s), got {t_min_s}")
    if problem is None:
        problem = Problem(route, boundaries_m, params, v0_mps, mass_kg, config)
    if t_min_s is not None:
        # the window problem is the plain one plus T >= t_min: if the plain optimum already
        # arrives inside the window it is the window optimum too (a relaxation's optimum that is
        # feasible is optimal); only otherwise search the window itself
        plain = solve(route, boundaries_m, params, t_max_s, v0_mps, None, mass_kg, config, problem,
                      search, improve, progress, allow_stall)
        if plain.arrival_s >= t_min_s:
            meta = dict(plain.meta, t_min_s=t_min_s, window_active=False)
            return OptimalResult(plain.levels_kw, plain.energy_kwh, plain.arrival_s, plain.boundaries_m,
                                 time.perf_counter() - t0, plain.trip, plain.lower_bound_kwh, meta)
    sims0 = problem.n_simulated
    fast = problem.simulate(np.full(problem.n, problem.n_levels - 1))
    if fast.arrival_s > t_max_s:
        raise ValueError(f"optimal.solve: even full power arrives at {fast.arrival_s:.1f} s > t_max_s={t_max_s}")
    if not allow_stall and fast.floor_m > 0:
        raise ValueError(f"optimal.solve: even full power stalls ({fast.floor_m:.0f} m at the "
                         f"{problem.params.v_floor_mps:g} m/s floor): the train cannot run this route")
    lag, inc = _incumbent(problem, fast, t_max_s, t_min_s, allow_stall, progress)
    t_lag = time.perf_counter() - t0
    found = None
    if search:
        found = _search(problem, t_max_s, t_min_s, lag["lambdas"], lag["V"],
                        inc[1] if inc else np.inf, lag["lambda"], progress, allow_stall)
    if found is None:
        if inc is None:
            raise ValueError(f"optimal.solve: no schedule arrives within [{t_min_s}, {t_max_s}] s")
        sched, counts, coarsen = inc[0], [], 1.0
    else:
        sched, counts, coarsen = found
    rounds = 0
    if improve:
        f = problem.simulate_many(sched)
        if f.t_s[0] <= t_max_s and (t_min_s is None or f.t_s[0] >= t_min_s):
            sched, _, _, rounds = local_improve(problem, sched, t_max_s, t_min_s, progress=progress,
                                                accept=None if allow_stall else (lambda lv: not problem.stalls(lv)))
    trip = problem.simulate(sched)
    late = trip.arrival_s > t_max_s or (t_min_s is not None and trip.arrival_s < t_min_s)
    stalled = not allow_stall and trip.floor_m > 0
    if stalled and inc is None:
        raise ValueError(f"optimal.solve: every schedule found stalls at the {problem.params.v_floor_mps:g} m/s "
                         f"floor (allow_stall=True to accept a stall as a trip)")
    if inc is not None and (trip.energy_j[-1] > inc[1] or late or stalled):
        sched = inc[0]                                   # never worse than the feasible incumbent
        trip = problem.simulate(sched)
    trip = Trip(**{**trip.__dict__, "t_max_s": t_max_s})
    levels_kw = np.asarray(problem.params.power_levels_kw)[sched]
    meta = {"n_segments": problem.n, "t_max_s": t_max_s, "t_min_s": t_min_s, "searched": bool(search),
            "labels_max": max(counts) if counts else 0, "labels_total": int(sum(counts)),
            "improve_rounds": rounds, "coarsen_max": coarsen, "window_active": t_min_s is not None, "lambda_w": lag["lambda"], "incumbent_kwh": (inc[1] / 3.6e6) if inc else None,
            "lagrange_seconds": t_lag, "step_evaluations": int(problem.n_simulated - sims0),
            "v_mono_mps": problem.v_mono, "config": problem.config.to_dict(), "floor_m": trip.floor_m,
            "allow_stall": bool(allow_stall)}
    return OptimalResult(levels_kw=levels_kw, energy_kwh=trip.energy_kwh, arrival_s=trip.arrival_s,
                         boundaries_m=problem.boundaries_m, seconds=time.perf_counter() - t0, trip=trip,
                         lower_bound_kwh=lag["lower_j"] / 3.6e6, meta=meta)


def gap_pct(energy_kwh: float, optimum_kwh: float) -> float | None:
    """Energy above the exact optimum in percent, ``100 (E / E* - 1)``; the one definition every gap uses.

    Where the optimum needs no energy (E* = 0: the train coasts to the end, e.g. a late replan downhill)
    there is no percentage: ``None`` (0.0 if E is 0 too).  Report the absolute excess beside it
    (:func:`gap_fields`: ``gap_kwh`` and ``gap_reason``)."""
    e, o = float(energy_kwh), float(optimum_kwh)
    if o > 0:
        return 100.0 * (e / o - 1.0)
    return 0.0 if e == o else None


def gap_fields(energy_kwh: float, optimum_kwh: float) -> dict:
    """``gap_pct`` (:func:`gap_pct`), ``gap_kwh`` (E - E*) and ``gap_reason`` (None, or why there is no %)."""
    g = gap_pct(energy_kwh, optimum_kwh)
    return {"gap_pct": g, "gap_kwh": float(energy_kwh) - float(optimum_kwh),
            "gap_reason": None if g is not None else "the optimum needs 0 kWh: no percentage; see gap_kwh"}


def schedule_outcomes(route, boundaries_m, params: TrainParams | None = None, v0_mps: float | None = None,
                      mass_kg: float | None = None, chunk: int = 20000) -> tuple[np.ndarray, np.ndarray]:
    """Every schedule (L^n; schedule k has level ``(k // L^(n-1-j)) % L`` on segment j) simulated with the
    batch kernel: its energy (J) and arrival time (s), arrays (L^n,).  For small instances only."""
    params = params or TrainParams()
    steps = route.steps(boundaries_m)
    n, L = steps.n_segments, params.n_levels
    total = L ** n
    if total > 5_000_000:
        raise ValueError(f"brute_force: {total} schedules is too many")
    vmax = np.minimum(steps.vmax_mps, params.max_speed_mps)
    v0 = params.v_floor_mps if v0_mps is None else v0_mps
    m = params.mass_kg if mass_kg is None else mass_kg
    energy_j, t_s = np.empty(total), np.empty(total)
    for s in range(0, total, chunk):
        codes = np.arange(s, min(total, s + chunk))
        pw = params.power_levels_w[_schedule_levels(codes, n, L)][:, steps.segment_index]
        f = simulate(v0, pw, steps.ds_m, steps.dh_m, vmax, params, mass_kg=m, final=True)
        energy_j[codes], t_s[codes] = f.energy_j, f.t_s
    return energy_j, t_s


def _schedule_levels(codes: np.ndarray, n: int, L: int) -> np.ndarray:
    """(B, n) level indices of the schedules numbered ``codes`` (:func:`schedule_outcomes`)."""
    return (codes[:, None] // (L ** np.arange(n)[::-1])[None, :]) % L


def brute_force(route, boundaries_m, params: TrainParams | None = None, t_max_s: float = 15000.0,
                v0_mps: float | None = None, t_min_s: float | None = None, mass_kg: float | None = None,
                chunk: int = 20000, outcomes: tuple[np.ndarray, np.ndarray] | None = None):
    """Enumerate every schedule (L^n) with the batch kernel; return (levels_kw, E_kWh, T_s) of the best.

    For small instances only (the reference for the tests); every schedule counts, those that stall at the
    speed floor too (compare with ``solve(..., allow_stall=True)``).  ``outcomes``: the instance's
    :func:`schedule_outcomes`, computed once for several targets.
    """
    params = params or TrainParams()
    energy_j, t_s = outcomes if outcomes is not None else schedule_outcomes(route, boundaries_m, params, v0_mps,
                                                                            mass_kg, chunk)
    ok = t_s <= t_max_s
    if t_min_s is not None:
        ok &= t_s >= t_min_s
    if not ok.any():
        return None, np.inf, np.nan
    j = int(np.flatnonzero(ok)[np.argmin(energy_j[ok])])
    idx = _schedule_levels(np.array([j]), np.asarray(boundaries_m).size - 1, params.n_levels)[0]
    return np.asarray(params.power_levels_kw)[idx], float(energy_j[j]) / 3.6e6, float(t_s[j])


def tradeoff_curve(route, boundaries_m, params: TrainParams | None = None, t_max_s: float = 15000.0,
                   n_points: int = 24, t_hi_factor: float = 1.2, v0_mps: float | None = None,
                   mass_kg: float | None = None, config: SolverConfig | None = None, search: bool = False,
                   progress: bool = True, allow_stall: bool = False) -> dict:
    """Least energy for arrival targets from the fastest trip (full power) to ``t_hi_factor * t_max``.

    Each point is :func:`solve` for that target (tables shared); ``search=False`` (default) keeps
    the Lagrangian schedules, each with its lower bound, so the gap to the optimum is reported.  Returns arrays ``target_s``,
    ``arrival_s``, ``energy_kwh``, ``lower_bound_kwh`` and the seconds taken.
    """
    t0 = time.perf_counter()
    problem = Problem(route, boundaries_m, params, v0_mps, mass_kg, config)
    fast = problem.simulate(np.full(problem.n, problem.n_levels - 1))
    targets = np.linspace(fast.arrival_s, t_hi_factor * t_max_s, n_points)
    targets[0] = fast.arrival_s + 1e-6
    out = {"target_s": [], "arrival_s": [], "energy_kwh": [], "lower_bound_kwh": [], "levels_kw": []}
    for T in tqdm(targets, desc="trade-off", disable=None if progress else True):
        r = solve(route, problem.boundaries_m, problem.params, float(T), problem=problem, search=search,
                  progress=False, allow_stall=allow_stall)
        out["target_s"].append(float(T))
        out["arrival_s"].append(r.arrival_s)
        out["energy_kwh"].append(r.energy_kwh)
        out["lower_bound_kwh"].append(r.lower_bound_kwh)
        out["levels_kw"].append(r.levels_kw.tolist())
    out["fastest_s"] = fast.arrival_s
    out["seconds"] = time.perf_counter() - t0
    return out
