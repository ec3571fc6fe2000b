"""The least-energy schedule of one power level per segment that arrives by t_max (beyond the thesis).

Problem.  Route steps split at the segment boundaries (``route.steps(boundaries)``), the step
physics of :mod:`trainlib.physics` (thesis Eq. 10), a start speed v0, the train's power levels.
Choose one level per segment, minimise the engine energy E (Eq. 17) subject to the arrival time
T <= t_max (and, optionally, T >= t_min, e.g. 0.9 t_max, the thesis's goal window).

Method (label-setting search with exact simulation, Lagrangian bounds and dominance):

1. *Speed-grid tables.*  For every segment i, grid speed v_g (``n_speed`` points from the floor
   to the train's maximum) and level p, the exact segment transition (exit speed, time, energy)
   from one batch of the compiled kernel.
2. *Lagrangian relaxation.*  For multipliers lambda (W = J/s) a backward DP over the tables,
   ``V_i(v) = min_p [dE + lambda dt + V_{i+1}(v')]`` with V linear in v between grid points,
   gives the cost-to-go of ``E + lambda T``; the greedy forward policy gives a trip time T(lambda)
   that decreases with lambda.  Bisection on lambda brackets T(lambda) = t_max.  The schedule on
   the feasible side, fully re-simulated, is the incumbent (an upper bound).  Its
   ``V_0(v0) - lambda t_max`` is the Lagrangian lower bound (exact Lagrangian duality up to the
   speed-grid interpolation).  A pure Lagrangian DP only reaches points on the convex hull of the
   energy-time trade-off, hence step 3.
3. *Exact search.*  Forward over the segments keep labels (v, t, E, back-pointer): every label is
   a real partial schedule whose state comes from exact simulation of its segments from its exact
   speed (no rounding to a grid).  Each label is expanded by all levels in one kernel batch.
   A new label is dropped when

   * it cannot arrive in time even at full power: ``t + T_fast(v) > t_max + feas_slack_s``
     (T_fast from the full-power table);
   * its Lagrangian bound exceeds the incumbent:
     ``E + V_{i+1}(v) - lambda (t_max - t) > E_inc (1 + prune_slack_rel)``
     (valid for every completion arriving by t_max, for any lambda >= 0);
   * it is dominated: another label at the same boundary has speed >= v, time <= t and energy
     <= E.  This is exact because the step map is monotone in the entry speed at speeds above
     ``v_mono`` (``d phi / d v0 < 0`` in Eq. 10, see :func:`monotone_speed_mps`): a faster
     entry gives a pointwise faster trajectory, a shorter time and less energy (E = sum P dt)
     for every completion.  Labels below ``v_mono`` (standing start, stalls) are never dropped by
     dominance.  (With ``t_min`` set, arriving earlier is not always better, so a label only
     dominates within the same 1 s bucket of elapsed time.)

   The answer is the least-energy label at the destination with t_min <= T <= t_max, and its
   schedule is re-simulated in one full trip (the reported energy and time are the re-simulated
   ones).  Exactness: the search is exhaustive except for the two bound-based prunings, which use
   the grid-interpolated V and T_fast with slacks (defaults: 0.2 % of the energy and 5 s); the
   tests compare with brute-force enumeration, and refining ``n_speed``/the slacks leaves the
   energy unchanged.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numba
import numpy as np

from .physics import TrainParams, Trip, simulate_steps_final, simulate_trip


@dataclass(frozen=True)
class SolverConfig:
    """Discretisation and pruning settings of :func:`solve` (serialise beside results)."""

    n_speed: int = 241
    """Speed-grid points for the bound tables (floor .. train maximum)."""
    n_lambda: int = 40
    """Multipliers in the initial log-spaced lambda sweep."""
    bisect_iter: int = 30
    """Bisection steps on lambda."""
    prune_slack_rel: float = 2e-3
    """Relative slack on the incumbent energy before a label is cut by its Lagrangian bound."""
    feas_slack_s: float = 5.0
    """Seconds of slack on the full-power reachability test."""
    dominance: bool = True
    """Drop dominated labels (speed >=, time <=, energy <=) above v_mono."""
    max_labels: int = 400_000
    """Hard cap on labels at one boundary (ValueError if exceeded)."""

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
    return _pareto_kernel(v, t, e, float(v_mono), key, order)


@numba.njit(cache=True)
def _pareto_kernel(v, t, e, v_mono, key, order):
    n = v.size
    keep = np.ones(n, dtype=np.bool_)
    start = 0
    while start < n:
        stop = start
        while stop < n and key[order[stop]] == key[order[start]]:
            stop += 1
        m = stop - start
        idx = order[start:stop]
        ts = np.sort(t[idx])
        tree = np.full(m + 1, np.inf)
        for jj in range(m):
            j = idx[jj]
            if v[j] < v_mono:
                continue
            r = np.searchsorted(ts, t[j], side="right")   # ties share the top rank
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
        self._tables = None
        self.n_simulated = 0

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
        p = self.params
        f = simulate_steps_final(vv, np.repeat(pw[:, None], k, axis=1), self.steps.ds_m[sl], self.steps.dh_m[sl],
                                 self.vmax[sl], self.mass, p.mu, p.cd, p.area_m2, p.v_floor_mps,
                                 p.g_mps2, p.rho_kgm3)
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

    def simulate(self, levels_idx) -> Trip:
        """Full re-simulation of one schedule of level indices (n,)."""
        return simulate_trip(self.route, self.levels_w[np.asarray(levels_idx)], self.params, self.v0,
                             boundaries_m=self.boundaries_m, mass_kg=self.mass)


def _lagrange(problem: Problem, t_max_s: float, t_min_s: float | None):
    """Bracket T(lambda) = t_max; return lambda, V, the incumbent (levels, E, T) and the lower bound."""
    cfg = problem.config
    p_max = problem.levels_w.max()
    lams = np.concatenate([[0.0], np.geomspace(1e-3 * p_max, 1e3 * p_max, cfg.n_lambda - 1)])
    V = problem.backward(lams)
    lv, T, _ = problem.greedy(V, lams)
    ok = np.flatnonzero(T <= t_max_s)
    if ok.size == 0:
        return None
    hi = int(ok[0])
    if hi == 0:
        lam_lo = lam_hi = 0.0
    else:
        lam_lo, lam_hi = lams[hi - 1], lams[hi]
        for _ in range(cfg.bisect_iter):
            mid = 0.5 * (lam_lo + lam_hi)
            Vm = problem.backward([mid])
            _, Tm, _ = problem.greedy(Vm, [mid])
            lam_lo, lam_hi = (lam_lo, mid) if Tm[0] <= t_max_s else (mid, lam_hi)
    # incumbent: the feasible-side greedy schedule, fully re-simulated; raise lambda until feasible
    incumbent = None
    lam = lam_hi
    for _ in range(60):
        Vl = problem.backward([lam])
        lv, _, _ = problem.greedy(Vl, [lam])
        trip = problem.simulate(lv[0])
        if trip.arrival_s <= t_max_s and (t_min_s is None or trip.arrival_s >= t_min_s):
            incumbent = (lv[0], float(trip.energy_j[-1]), trip.arrival_s)
            break
        if trip.arrival_s > t_max_s:
            lam = lam * 1.05 + 1.0
        else:
            break
    V_bound = problem.backward([lam_hi])[:, 0, :]
    lower = float(problem.interp(V_bound[0], problem.v0) - lam_hi * t_max_s)
    return {"lambda": lam_hi, "lambda_lo": lam_lo, "V": V_bound, "incumbent": incumbent, "lower_j": lower}


def _search(problem: Problem, t_max_s, t_min_s, lam, V, e_inc, progress=True):
    """Label-setting search (module doc step 3). Returns (levels_idx, E, T, stats) or None."""
    from tqdm.auto import tqdm

    cfg = problem.config
    Tf = problem.t_fast()
    e_cut = e_inc * (1 + cfg.prune_slack_rel) if np.isfinite(e_inc) else np.inf
    v = np.array([problem.v0])
    t = np.zeros(1)
    e = np.zeros(1)
    parents, levels = [], []
    counts = []
    t_bucket = 1.0 if t_min_s is not None else 0.0
    for i in tqdm(range(problem.n), desc="optimum", disable=None if progress else True, leave=False):
        nv, nt, ne, _ = problem.transition(i, v)
        nt = nt + t[:, None]
        ne = ne + e[:, None]
        par = np.repeat(np.arange(v.size), problem.n_levels)
        lev = np.tile(np.arange(problem.n_levels), v.size)
        nv, nt, ne = nv.ravel(), nt.ravel(), ne.ravel()
        keep = nt + problem.interp(Tf[i + 1], nv) <= t_max_s + cfg.feas_slack_s
        if lam is not None and np.isfinite(e_cut):
            lb = ne + problem.interp(V[i + 1], nv) - lam * (t_max_s - nt)
            keep &= lb <= e_cut
        idx = np.flatnonzero(keep)
        if cfg.dominance and idx.size > 1:
            idx = idx[_pareto_keep(nv[idx], nt[idx], ne[idx], problem.v_mono, t_bucket)]
        if idx.size > cfg.max_labels:
            raise ValueError(f"optimal.solve: {idx.size} labels at boundary {i + 1} exceed max_labels={cfg.max_labels}")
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
    return sched, counts


def solve(route, boundaries_m, params: TrainParams | None = None, t_max_s: float = 15000.0,
          v0_mps: float | None = None, t_min_s: float | None = None, mass_kg: float | None = None,
          config: SolverConfig | None = None, problem: Problem | None = None,
          progress: bool = True) -> OptimalResult:
    """Least-energy schedule, one level per segment, arriving by ``t_max_s`` (module doc).

    Raises ``ValueError`` if not even full power arrives by ``t_max_s`` (or nothing fits the
    window [t_min_s, t_max_s]).  Pass a prepared :class:`Problem` to reuse its tables.
    """
    t0 = time.perf_counter()
    if not (np.isfinite(t_max_s) and t_max_s > 0):
        raise ValueError(f"optimal.solve: t_max_s must be positive, got {t_max_s}")
    if t_min_s is not None and not (0 <= t_min_s < t_max_s):
        raise ValueError(f"optimal.solve: t_min_s must lie in [0, t_max_s), got {t_min_s}")
    if problem is None:
        problem = Problem(route, boundaries_m, params, v0_mps, mass_kg, config)
    sims0 = problem.n_simulated
    lag = _lagrange(problem, t_max_s, t_min_s)
    fast = problem.simulate(np.full(problem.n, problem.n_levels - 1))
    if lag is None and fast.arrival_s > t_max_s:
        raise ValueError(f"optimal.solve: even full power arrives at {fast.arrival_s:.1f} s > t_max_s={t_max_s}")
    if fast.arrival_s > t_max_s:
        raise ValueError(f"optimal.solve: even full power arrives at {fast.arrival_s:.1f} s > t_max_s={t_max_s}")
    inc = lag["incumbent"] if lag else None
    e_inc = inc[1] if inc else np.inf
    found = _search(problem, t_max_s, t_min_s, lag["lambda"] if lag else None,
                    lag["V"] if lag else None, e_inc, progress)
    if found is None:
        if inc is None:
            raise ValueError(f"optimal.solve: no schedule arrives within [{t_min_s}, {t_max_s}] s")
        sched, counts = inc[0], []
    else:
        sched, counts = found
    trip = problem.simulate(sched)
    if inc is not None and (trip.energy_j[-1] > inc[1] or trip.arrival_s > t_max_s):
        sched = inc[0]                                   # never worse than the feasible incumbent
        trip = problem.simulate(sched)
    trip = Trip(**{**trip.__dict__, "t_max_s": t_max_s})
    levels_kw = np.asarray(problem.params.power_levels_kw)[sched]
    meta = {"n_segments": problem.n, "t_max_s": t_max_s, "t_min_s": t_min_s,
            "labels_max": max(counts) if counts else 0, "labels_total": int(sum(counts)),
            "lambda_w": lag["lambda"] if lag else None,
            "incumbent_kwh": (inc[1] / 3.6e6) if inc else None,
            "step_evaluations": int(problem.n_simulated - sims0), "v_mono_mps": problem.v_mono,
            "config": problem.config.to_dict()}
    lower = lag["lower_j"] / 3.6e6 if lag else float("nan")
    return OptimalResult(levels_kw=levels_kw, energy_kwh=trip.energy_kwh, arrival_s=trip.arrival_s,
                         boundaries_m=problem.boundaries_m, seconds=time.perf_counter() - t0, trip=trip,
                         lower_bound_kwh=lower, meta=meta)


def brute_force(route, boundaries_m, params: TrainParams | None = None, t_max_s: float = 15000.0,
                v0_mps: float | None = None, t_min_s: float | None = None, mass_kg: float | None = None,
                chunk: int = 20000):
    """Enumerate every schedule (L^n) with the batch kernel; return (levels_kw, E_kWh, T_s) of the best.

    For small instances only (the reference for the tests).
    """
    params = params or TrainParams()
    steps = route.steps(boundaries_m)
    n, L = steps.n_segments, params.n_levels
    total = L ** n
    if total > 5_000_000:
        raise ValueError(f"brute_force: {total} schedules is too many")
    vmax = np.minimum(steps.vmax_mps, params.max_speed_mps)
    v0 = params.v_floor_mps if v0_mps is None else v0_mps
    m = params.mass_kg if mass_kg is None else mass_kg
    best = (None, np.inf, np.nan)
    for s in range(0, total, chunk):
        codes = np.arange(s, min(total, s + chunk))
        idx = (codes[:, None] // (L ** np.arange(n)[::-1])[None, :]) % L     # (B, n) level indices
        pw = params.power_levels_w[idx][:, steps.segment_index]
        f = simulate_steps_final(v0, pw, steps.ds_m, steps.dh_m, vmax, m, params.mu, params.cd, params.area_m2,
                                 params.v_floor_mps, params.g_mps2, params.rho_kgm3)
        ok = f.t_s <= t_max_s
        if t_min_s is not None:
            ok &= f.t_s >= t_min_s
        if ok.any():
            j = np.flatnonzero(ok)[np.argmin(f.energy_j[ok])]
            if f.energy_j[j] < best[1]:
                best = (np.asarray(params.power_levels_kw)[idx[j]], float(f.energy_j[j]), float(f.t_s[j]))
    return best[0], best[1] / 3.6e6, best[2]


def tradeoff_curve(route, boundaries_m, params: TrainParams | None = None, t_max_s: float = 15000.0,
                   n_points: int = 24, t_hi_factor: float = 1.2, v0_mps: float | None = None,
                   mass_kg: float | None = None, config: SolverConfig | None = None, progress: bool = True) -> dict:
    """Least energy for arrival targets from the fastest trip (full power) to ``t_hi_factor * t_max``.

    Each point is :func:`solve` for that target (tables shared).  Returns arrays ``target_s``,
    ``arrival_s``, ``energy_kwh``, ``lower_bound_kwh`` and the seconds taken.
    """
    from tqdm.auto import tqdm

    t0 = time.perf_counter()
    problem = Problem(route, boundaries_m, params, v0_mps, mass_kg, config)
    fast = problem.simulate(np.full(problem.n, problem.n_levels - 1))
    targets = np.linspace(fast.arrival_s, t_hi_factor * t_max_s, n_points)
    targets[0] = fast.arrival_s + 1e-6
    out = {"target_s": [], "arrival_s": [], "energy_kwh": [], "lower_bound_kwh": [], "levels_kw": []}
    for T in tqdm(targets, desc="trade-off", disable=None if progress else True):
        r = solve(route, problem.boundaries_m, problem.params, float(T), problem=problem, progress=False)
        out["target_s"].append(float(T))
        out["arrival_s"].append(r.arrival_s)
        out["energy_kwh"].append(r.energy_kwh)
        out["lower_bound_kwh"].append(r.lower_bound_kwh)
        out["levels_kw"].append(r.levels_kw.tolist())
    out["fastest_s"] = fast.arrival_s
    out["seconds"] = time.perf_counter() - t0
    return out


# ---------------------------------------------------------------------------
# command line
# ---------------------------------------------------------------------------

def _cli(args) -> int:
    from .cli import print_json
    from .segmentation import route_or_synthetic, segment

    route = route_or_synthetic()
    seg = segment(route, args.segmentation)
    res = solve(route, seg.boundaries_m, TrainParams(), args.t_max,
                t_min_s=(0.9 * args.t_max if args.window else None))
    out = {"energy_kwh": res.energy_kwh, "arrival_s": res.arrival_s, "levels_kw": res.levels_kw.tolist(),
           "boundaries_m": res.boundaries_m.tolist(), "seconds": res.seconds,
           "lower_bound_kwh": res.lower_bound_kwh, "segmentation": args.segmentation,
           "route": route.name, **{k: res.meta[k] for k in ("labels_max", "labels_total", "lambda_w",
                                                             "incumbent_kwh", "step_evaluations")}}
    if args.plot:
        from .plots.optimal import plot_optimal_trip

        out["figure"] = str(plot_optimal_trip(res, route))
    if args.json:
        print_json(out)
    else:
        print(f"optimum on {route.name} ({args.segmentation}, {res.meta['n_segments']} segments): "
              f"{res.energy_kwh:.2f} kWh, arrival {res.arrival_s:.1f} s (t_max {args.t_max}), "
              f"lower bound {res.lower_bound_kwh:.2f} kWh, {res.seconds:.2f} s")
        print("levels kW:", " ".join(f"{x:.0f}" for x in res.levels_kw))
    return 0


def register_cli(subparsers) -> None:
    p = subparsers.add_parser("optimum", help="least-energy schedule of one level per segment")
    p.add_argument("--segmentation", default="combined",
                   choices=("combined", "fixed", "equal", "slope", "speed"))
    p.add_argument("--t-max", type=float, default=15000.0)
    p.add_argument("--window", action="store_true", help="also arrive no earlier than 0.9 t_max")
    p.add_argument("--plot", action="store_true", help="write figures/optimal_trip.png")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cli)
