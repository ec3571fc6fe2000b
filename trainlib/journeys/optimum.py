"""The least-energy control of a journey under its time windows (issue 30, beyond the thesis).

Problem.  A :class:`~trainlib.journeys.course.Course` (nodes s_0 < ... < s_N, a constant grade and
speed limit per step), a :class:`~trainlib.journeys.trains.TrainModel` and a journey: start and end
speeds, stops (v = 0), timing points with time windows [earliest, latest] and speed bounds.  The
control is the step model of the journeys contract: one constant force per step, traction
F_t <= min(F_t_max, P_t_max / v_hi), or braking split into regeneration (first, within
min(F_r_max, P_r_max / v_hi), when ``regen`` and the train has it) and pneumatic force
(<= F_p_max), the acceleration within [-max_decel, max_accel], the speed within the step's limit
(capped by the train's maximum) at both ends.  Minimise the energy drawn from the supply
E = W_t / eta_t - eta_r W_r + P_aux t (ms-eetc's definition; Kouzoupis, Pendharkar, Corman,
Transp. Res. C 2023) so that every window holds.

Method (DP over distance and speed with Lagrangian multipliers for time).

1. *Speed grid.*  Node speeds v_j = j dv (``dv_mps``, default 0.1 m/s) up to the node's cap,
   the lower of the limits of the two steps it joins (train maximum included), **plus the cap
   itself** when it is not on the grid (so the train can cruise exactly at 100 km/h = 27.78 m/s;
   a plain grid would cruise at 27.7 m/s, which costs time).  v = 0 only at stops; the start and
   end nodes hold only the given speeds; a timing point's speed bounds cut its node's grid (its
   lower bound added as a node speed).  Steps longer than ``ds_m`` are split (grade and limit kept).
2. *Force control.*  The decision at node k is the next node's speed.  From (v0, v1) the step
   model gives the net force F = m_e (v1^2 - v0^2) / (2 ds) + R((v0 + v1)/2) + m g grade
   explicitly, hence the control (traction if F >= 0, else regeneration first, then pneumatic),
   its feasibility, its supply energy and its time dt = 2 ds / (v0 + v1).  Only a band of next
   speeds is reachable: v1^2 within v0^2 + 2 ds [a_lo(v0), a_hi(v0)], the bounds from the largest
   traction / braking force at v0 and the acceleration limits (conservative; every candidate is
   then checked exactly), so a pass costs O(N n_v band).
3. *Lagrangian.*  With a time price lambda_k per step (W = J/s) the backward DP
   ``V_k(v) = min_{v'} [E_k(v, v') + lambda_k dt_k(v, v') + V_{k+1}(v')]`` (numba, no Python in the
   loop) and a forward pass give a profile.  One trip with a deadline: lambda constant, T(lambda)
   is non-increasing; a geometric bracket and regula falsi in log(lambda) alternating with bisection
   find the smallest lambda whose trip arrives in time (``lambda_rel_tol``).  A Lagrangian DP reaches
   only the corners of the convex hull of the energy-time trade-off, so its best run may arrive
   early (0.4 s of 1541 s on the VIRM benchmark, 13 s of 15000 s on the freight one); it is then
   spliced with the cheapest late run met by the search (:func:`_splice`: one run up to node k, the
   other after it, the step between them a step of the model, the best k that arrives in time; a
   real run by construction): VIRM 370.28 -> 370.09 kWh arriving at 1541.0 s, freight 3156.13 ->
   3156.02 kWh at 15000.0 s.
   Bounds: with the pure grid DP (``interpolate=False``) V_0 is the exact minimum of E + sum lambda dt
   over every grid profile, so ``max_lambda [V_0(lambda) - lambda t_max]`` over the prices evaluated
   is a valid lower bound of the grid problem (``lower_bound_kwh``; a test checks it against brute
   force).  With the default interpolating DP, V between grid speeds is interpolated, V_0 is no
   minimum over real runs and that value is no bound: ``lower_bound_kwh`` is nan and the value is
   reported as ``meta['dual_value_kwh']`` (it was 0.11 kWh above the result on the VIRM benchmark).
4. *Stops and legs.*  A stop is a node whose only speed is 0, so legs between stops are independent
   given their running times, and one DP pass over the whole course with a price lambda_i on the
   steps of leg i gives every leg's least E_i + lambda_i T_i at once.  When the journey has stops
   and windows only at its stopping points (arrival, dwell, waiting for an earliest departure), each
   leg's lower convex hull of (T, E) is built from such passes (a sweep of common prices, then the
   chord price between known vertices, :func:`_solve_legs`), and the split of time across the legs
   is solved exactly over those points by a label DP over the legs under the cumulative windows
   (:func:`_allocate`: dominance-pruned; dwell and waiting included).  Exact: the allocation over
   the points found, and, with the pure grid DP (``interpolate=False``), each hull is complete, so the
   split is the exact optimum over the legs' hull points (a test checks it against brute force over
   the splits).  Approximate: a leg's running time is one of its hull points (times between two
   vertices are not reached, as for any Lagrangian), and the interpolating DP is only nearly convex
   (points are found by up to ``leg_passes`` passes; 1.7 % above brute force on the tiny test case).
5. *Time windows.*  Each timing point j with a window gets multipliers a_j >= 0 (latest) and
   b_j >= 0 (earliest); the price of time in a step is lambda_k = sum over later points
   (a_j - b_j): piecewise constant over the sections between timing points, the same DP.  The dual
   g(a, b) = V_0 - sum a_j l_j + sum b_j e_j is concave; it is maximised by coordinate ascent
   (exact bisection on one multiplier at a time, last point first, ``window_sweeps`` sweeps).
   Every DP solution met on the way whose times meet every window is a primal candidate; the
   least-energy one is returned, and the best g is the bound.  A stop whose departure point has an
   earliest time (a TTOBench station: arrival window, then departure window) allows waiting: the
   train leaves at max(arrival + dwell, earliest departure).  The journey is cut there into
   *blocks* that are solved in order, each departing when the previous one lets it (its arrival
   bounded by the station's arrival window and by latest departure - dwell).  Exactness: when a
   block arrives before the next block's earliest departure (every TTOBench journey: the arrival
   window closes before the departure window opens) the next block's problem does not depend on
   the earlier one and the split is exact; otherwise the earlier block is solved first (greedy),
   which can be suboptimal, and ``meta['coupled_stations']`` says where (TTOBench journey 01 is
   decoupled: its arrival window at the station closes before the departure window opens).  This
   block path is used when a passing point inside a leg has a window; a journey whose windows are
   all at stops takes the exact leg split of item 4.  Within a block the
   result is the best primal of the dual ascent: optimal for the grid when the gap is zero, and
   within ``gap_kwh`` of it in any case.
6. *Exact mode* (``JourneyConfig(exact=True)``, small instances): label setting over (node, speed)
   with Pareto (time, energy) labels, windows checked on every label, no Lagrangian: the exact
   grid optimum (the tests compare it with brute-force enumeration of every speed sequence).
   Dominance (time <=, energy <=) is exact unless an earliest time at a later passing point can
   be violated by arriving early; then labels are not pruned by dominance.

The result's trajectory is the journeys' ``trajectory_from_speeds`` of the optimal node speeds (a
re-simulation with every limit checked); the reported energies come from it, and the DP's own sum
agrees with it to 1e-9 relative (asserted).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numba
import numpy as np

from ..physics import G_MPS2
from .course import Course
from .trains import TrainModel

J_PER_KWH = 3.6e6


@dataclass(frozen=True)
class JourneyConfig:
    """Discretisation and search settings of :func:`solve_journey` (serialise beside results)."""

    ds_m: float = 50.0
    """Largest node spacing, m: longer course steps are split evenly (grade and limit kept)."""
    dv_mps: float = 0.1
    """Speed-grid spacing, m/s (node caps and speed bounds are added as node speeds)."""
    exact: bool = False
    """Label setting with Pareto (time, energy) labels instead of the Lagrangian DP (small instances)."""
    lambda_rel_tol: float = 1e-5
    """Bisection on a multiplier stops when hi / lo - 1 is below this."""
    time_tol_s: float = 1e-6
    """Slack on every time window, s."""
    window_sweeps: int = 6
    """Coordinate-ascent sweeps over the timing points' multipliers (windows only)."""
    max_search_passes: int = 40
    """DP passes of one multiplier search after its bracket (regula falsi / bisection)."""
    interpolate: bool = True
    """Off-grid next speeds (exact bang, coast, cruise and cap speeds) with V interpolated in speed;
    False: the pure grid DP (every next speed on the grid; exact on the grid, a rigorous dual bound)."""
    grid_candidates: int = 2
    """Interpolating DP: grid speeds offered on each side of the current speed (-1: every reachable one)."""
    leg_sweep: int = 8
    """Journeys with stops: common prices of time that seed each leg's energy-time trade-off."""
    leg_passes: int = 40
    """Journeys with stops: most DP passes after the seeds (a quarter finds the common price meeting the
    deadline, the rest fill each leg's trade-off within a factor 4 of it; each pass serves every leg)."""
    max_labels: int = 2_000_000
    """Exact mode: more labels than this in total raise ValueError (the instance is too large)."""

    def to_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass(frozen=True, eq=False)
class JourneyResult:
    """The least-energy control of a journey and its re-simulated trajectory."""

    energy_kwh: float
    """Energy drawn from the supply (traction / eta_t - eta_r regeneration + auxiliaries)."""
    energy_wheel_kwh: float
    """Traction work at the wheel."""
    regen_kwh: float
    """Regenerative braking work at the wheel."""
    braking_kwh: float
    """Pneumatic braking work (wasted)."""
    aux_kwh: float
    """Auxiliary energy (standing included)."""
    arrival_s: float
    """Arrival time at the end."""
    on_time: bool
    """Every time window holds (within ``time_tol_s``)."""
    seconds: float
    """Wall time of the solve."""
    legs: list
    """Per leg between stops: from_m, to_m, departure_s, arrival_s, earliest_s, latest_s, energy_kwh."""
    trajectory: object
    """The re-simulated optimum (``trajectory_from_speeds``)."""
    lower_bound_kwh: float
    """A valid lower bound of the grid problem: the Lagrangian dual with the pure grid DP
    (``interpolate=False``); nan in exact mode (the result is the grid optimum) and in the default
    interpolating mode, whose dual value (``meta['dual_value_kwh']``) is not a bound (V is interpolated)."""
    meta: dict = field(default_factory=dict)
    """Multipliers, DP passes, duality gap, grid sizes, settings."""

    def summary(self) -> dict:
        return {"energy_kwh": self.energy_kwh, "energy_wheel_kwh": self.energy_wheel_kwh,
                "regen_kwh": self.regen_kwh, "braking_kwh": self.braking_kwh, "aux_kwh": self.aux_kwh,
                "arrival_s": self.arrival_s, "on_time": self.on_time, "seconds": self.seconds,
                "lower_bound_kwh": self.lower_bound_kwh, "legs": self.legs, **self.meta}


# ---------------------------------------------------------------------------------------------
# The step model on a grid (numba)

def train_constants(train: TrainModel, regen: bool = True, g_mps2: float = G_MPS2) -> np.ndarray:
    """The train's constants as the kernel's array (m_e, m g, r0, r1, r2, F_t, P_t, F_r, P_r, F_p,
    a_max, d_max, eta_t, eta_r, P_aux); regeneration zeroed when ``regen`` is off."""
    use_regen = bool(regen) and train.max_regen_power_w > 0 and train.max_regen_force_n > 0
    return np.array([train.effective_mass_kg, train.mass_kg * g_mps2, train.r0_n, train.r1_n_per_mps,
                     train.r2_n_per_mps2, train.max_traction_force_n, train.max_traction_power_w,
                     train.max_regen_force_n if use_regen else 0.0,
                     train.max_regen_power_w if use_regen else 0.0, train.max_pneumatic_force_n,
                     train.max_accel_mps2, train.max_decel_mps2, train.eta_traction, train.eta_regen,
                     train.aux_power_w], float)


@numba.njit(cache=True)
def _step(v0, v1, ds, grade, c):
    """(feasible, supply energy J, time s) of one step from v0 to v1 (the contract's step model)."""
    s = v0 + v1
    if s <= 0.0:
        return False, 0.0, 0.0
    acc = (v1 * v1 - v0 * v0) / (2.0 * ds)
    if acc > c[10] or -acc > c[11]:
        return False, 0.0, 0.0
    vbar = 0.5 * s
    f = c[0] * acc + c[2] + (c[3] + c[4] * vbar) * vbar + c[1] * grade
    vhi = max(v0, v1)
    dt = 2.0 * ds / s
    if f >= 0.0:
        if f > min(c[5], c[6] / vhi):
            return False, 0.0, 0.0
        e = f * ds / c[12]
    else:
        b = -f
        fr = min(b, min(c[7], c[8] / vhi))
        if b - fr > c[9]:
            return False, 0.0, 0.0
        e = -c[13] * fr * ds
    return True, e + c[14] * dt, dt


@numba.njit(cache=True)
def _window(v0, ds, grade, c, row, n):
    """Index range [jlo, jhi) of next speeds (sorted ``row[:n]``) that can be feasible from v0."""
    ft = c[5] if v0 <= 0.0 else min(c[5], c[6] / v0)
    a_up = min(c[10], (ft - c[2] - c[1] * grade) / c[0])
    br = (c[7] if v0 <= 0.0 else min(c[7], c[8] / v0)) + c[9]
    r = c[2] + (c[3] + c[4] * v0) * v0
    a_lo = max(-c[11], (-br - r - c[1] * grade) / c[0])
    hi2 = v0 * v0 + 2.0 * ds * a_up
    lo2 = v0 * v0 + 2.0 * ds * a_lo
    if hi2 < 0.0:
        return 0, 0
    jlo = np.searchsorted(row[:n], math.sqrt(max(lo2, 0.0))) - 1
    jhi = np.searchsorted(row[:n], math.sqrt(hi2), side="right") + 1
    return max(jlo, 0), min(jhi, n)


@numba.njit(cache=True)
def _backward(ds, grade, lam, sp, cnt, c, V, choice):
    """V_k(v_i) = min_j [E + lam_k dt + V_{k+1}(v_j)] for every node k and grid speed i."""
    n_steps = ds.size
    V[n_steps, :] = np.inf
    V[n_steps, :cnt[n_steps]] = 0.0
    for k in range(n_steps - 1, -1, -1):
        n1 = cnt[k + 1]
        row = sp[k + 1]
        vn = V[k + 1]
        lk = lam[k]
        V[k, :] = np.inf
        for i in range(cnt[k]):
            v0 = sp[k, i]
            jlo, jhi = _window(v0, ds[k], grade[k], c, row, n1)
            best = np.inf
            bj = -1
            for j in range(jlo, jhi):
                if vn[j] == np.inf:
                    continue
                ok, e, dt = _step(v0, row[j], ds[k], grade[k], c)
                if ok:
                    val = e + lk * dt + vn[j]
                    if val < best:
                        best = val
                        bj = j
            V[k, i] = best
            choice[k, i] = bj


@numba.njit(cache=True)
def _forward(ds, grade, sp, choice, c):
    """Follow the choices from node 0, speed 0: node speed indices, cumulative energy (J), time (s)."""
    n_steps = ds.size
    idx = np.empty(n_steps + 1, np.int64)
    e_cum = np.zeros(n_steps + 1)
    t_cum = np.zeros(n_steps + 1)
    idx[0] = 0
    for k in range(n_steps):
        j = choice[k, idx[k]]
        if j < 0:
            idx[k + 1:] = -1
            return idx, e_cum, t_cum, False
        idx[k + 1] = j
        ok, e, dt = _step(sp[k, idx[k]], sp[k + 1, j], ds[k], grade[k], c)
        e_cum[k + 1] = e_cum[k] + e
        t_cum[k + 1] = t_cum[k] + dt
    return idx, e_cum, t_cum, True


@numba.njit(cache=True)
def _exit_const(v0, force, ds, grade, c):
    """Exit speed of a step entered at v0 under a constant force (N, traction > 0), -1 if it stalls:
    the positive root of m_e (v1^2 - v0^2) / (2 ds) + R((v0 + v1) / 2) + m g grade = force."""
    qa = c[0] / (2.0 * ds) + 0.25 * c[4]
    qb = 0.5 * c[3] + 0.5 * c[4] * v0
    qc = c[2] + 0.5 * c[3] * v0 + 0.25 * c[4] * v0 * v0 - c[0] * v0 * v0 / (2.0 * ds) + c[1] * grade - force
    disc = qb * qb - 4.0 * qa * qc
    if disc < 0.0:
        return -1.0
    r = (-qb + math.sqrt(disc)) / (2.0 * qa)
    return r if r >= 0.0 else -1.0


@numba.njit(cache=True)
def _net_force(v0, v1, ds, grade, c):
    vbar = 0.5 * (v0 + v1)
    return c[0] * (v1 * v1 - v0 * v0) / (2.0 * ds) + c[2] + (c[3] + c[4] * vbar) * vbar + c[1] * grade


@numba.njit(cache=True)
def _v_traction(v0, ds, grade, c):
    """Largest exit speed under full traction (force and power limits at the step's larger speed,
    the acceleration limit), -1 if the train stalls."""
    f0 = c[5] if v0 <= 0.0 else min(c[5], c[6] / v0)
    v1 = _exit_const(v0, f0, ds, grade, c)
    if v1 < 0.0:
        return -1.0
    if v1 > v0 and c[5] * v1 > c[6]:
        # power-limited: Newton on h(v1) = net(v0, v1) - P / v1 (rising in v1), from the force root
        lo = max(v0, c[6] / c[5])
        hi = v1
        x = v1
        for _ in range(30):
            h = _net_force(v0, x, ds, grade, c) - c[6] / x
            if h > 0.0:
                hi = x
            else:
                lo = x
            dh = c[0] * x / ds + 0.5 * c[3] + 0.5 * c[4] * (v0 + x) + c[6] / (x * x)
            nx = x - h / dh
            if not (lo < nx < hi):
                nx = 0.5 * (lo + hi)
            if abs(nx - x) <= 1e-13 * x:
                x = nx
                break
            x = nx
        step = 1e-14
        for _ in range(12):        # rounding: move inside the power limit by a few ulps
            if _net_force(v0, x, ds, grade, c) <= c[6] / x:
                break
            x -= step * x
            step *= 4.0
        v1 = x if _net_force(v0, x, ds, grade, c) <= c[6] / x else lo
    if c[10] < np.inf:
        v1 = min(v1, math.sqrt(v0 * v0 + 2.0 * ds * c[10]))
    return v1


@numba.njit(cache=True)
def _v_brake(v0, ds, grade, c, pneumatic):
    """Smallest exit speed braking with full regeneration (and full pneumatic force when
    ``pneumatic``), the deceleration limit; -1 if the train stops inside the step."""
    if v0 <= 0.0:
        return -1.0
    fb = min(c[7], c[8] / v0) + (c[9] if pneumatic else 0.0)
    v1 = _exit_const(v0, -fb, ds, grade, c)
    if v1 < 0.0:
        return -1.0
    if v1 > v0 and c[8] > 0.0 and c[8] / v1 < c[7]:   # accelerating downhill while braking: the limit at v1
        lo, hi = v0, v1
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if -_net_force(v0, mid, ds, grade, c) <= min(c[7], c[8] / mid) + (c[9] if pneumatic else 0.0):
                hi = mid
            else:
                lo = mid
        v1 = hi
    if c[11] < np.inf:
        v1 = max(v1, math.sqrt(max(v0 * v0 - 2.0 * ds * c[11], 0.0)))
    return v1


@numba.njit(cache=True)
def _interp(row, vals, n, v):
    """Linear interpolation of vals[:n] over the sorted speeds row[:n] at v (inf outside)."""
    if v < row[0] - 1e-12 or v > row[n - 1] + 1e-12:
        return np.inf
    j = np.searchsorted(row[:n], v)
    if j <= 0:
        return vals[0]
    if j >= n:
        return vals[n - 1]
    x0 = row[j - 1]
    x1 = row[j]
    if v - x0 <= 1e-12:
        return vals[j - 1]
    if x1 - v <= 1e-12:
        return vals[j]
    w = (v - x0) / (x1 - x0)
    a = vals[j - 1]
    b = vals[j]
    if a == np.inf or b == np.inf:
        return np.inf
    return a + w * (b - a)


@numba.njit(cache=True)
def _candidates(v0, k, ds, grade, c, sp, cnt, ce, cdt, cj, cw, cv, pos, write, near):
    """The next-speed candidates from speed v0 at node k: the reachable grid speeds (within
    ``near`` grid points of v0 unless near < 0) and the exact full-traction, coasting,
    regenerative-braking, full-braking, cruising (v1 = v0) and cap speeds.  Written from ``pos``
    when ``write``: supply energy, time, the interpolation (left index, weight) of V_{k+1} and,
    if ``cv`` is not empty, the speed.  Returns the number of candidates."""
    n1 = cnt[k + 1]
    row = sp[k + 1]
    q = pos
    if n1 == 1:
        ok, e, dt = _step(v0, row[0], ds, grade, c)
        if ok:
            if write:
                ce[q] = e
                cdt[q] = dt
                cj[q] = 0
                cw[q] = 0.0
                if cv.size:
                    cv[q] = row[0]
            q += 1
        return q - pos
    jlo, jhi = _window(v0, ds, grade, c, row, n1)
    if near >= 0:
        j0 = np.searchsorted(row[:n1], v0)
        jlo = max(jlo, j0 - near)
        jhi = min(jhi, j0 + near + 1)
    for j in range(jlo, jhi):
        ok, e, dt = _step(v0, row[j], ds, grade, c)
        if ok:
            if write:
                ce[q] = e
                cdt[q] = dt
                cj[q] = j
                cw[q] = 0.0
                if cv.size:
                    cv[q] = row[j]
            q += 1
    cands = np.empty(6)
    cands[0] = _v_traction(v0, ds, grade, c)
    cands[1] = _exit_const(v0, 0.0, ds, grade, c)
    cands[2] = _v_brake(v0, ds, grade, c, False) if c[8] > 0.0 else -1.0
    cands[3] = _v_brake(v0, ds, grade, c, True)
    cands[4] = v0
    cands[5] = row[n1 - 1]
    top = row[n1 - 1]
    for m in range(6):
        v1 = cands[m]
        if v1 <= 0.0:
            continue
        if v1 > top:
            v1 = top
        ok, e, dt = _step(v0, v1, ds, grade, c)
        if not ok:
            v1 = min(v1 * (1.0 - 1e-9) if m == 0 else v1 * (1.0 + 1e-9), top)
            ok, e, dt = _step(v0, v1, ds, grade, c)
            if not ok:
                continue
        if v1 < row[0] - 1e-12:
            continue
        j = np.searchsorted(row[:n1], v1)
        if j <= 0:
            jl, w = 0, 0.0
        elif j >= n1:
            jl, w = n1 - 1, 0.0
        elif v1 - row[j - 1] <= 1e-12:
            jl, w = j - 1, 0.0
        elif row[j] - v1 <= 1e-12:
            jl, w = j, 0.0
        else:
            jl, w = j - 1, (v1 - row[j - 1]) / (row[j] - row[j - 1])
        if w == 0.0 and jl >= jlo and jl < jhi:
            continue            # a grid speed: already a candidate (or infeasible)
        if write:
            ce[q] = e
            cdt[q] = dt
            cj[q] = jl
            cw[q] = w
            if cv.size:
                cv[q] = v1
        q += 1
    return q - pos


@numba.njit(cache=True)
def _candidate_arrays(n):
    """Room for n candidate steps: energy and time (float32), next speed index (int32), weight (float32)."""
    return np.empty(n, np.float32), np.empty(n, np.float32), np.empty(n, np.int32), np.empty(n, np.float32)


@numba.njit(cache=True)
def _build(ds, grade, sp, cnt, c, near):
    """Every grid state's candidates in one flat table (CSR: state s = off[k] + i, rows ptr[s]..ptr[s+1]).
    Energies, times and weights in float32 (the pass is memory-bound; the profile is re-simulated)."""
    n_nodes = ds.size + 1
    off = np.zeros(n_nodes + 1, np.int64)
    for k in range(n_nodes):
        off[k + 1] = off[k] + cnt[k]
    ptr = np.zeros(off[n_nodes - 1] + 1, np.int64)
    dummy_v = np.empty(0)
    if near >= 0:                      # at most 2 near + 1 grid speeds and 6 exact ones per state
        ce, cdt, cj, cw = _candidate_arrays(off[n_nodes - 1] * (2 * near + 7))
        for k in range(n_nodes - 1):
            for i in range(cnt[k]):
                s = off[k] + i
                ptr[s + 1] = ptr[s] + _candidates(sp[k, i], k, ds[k], grade[k], c, sp, cnt, ce, cdt, cj, cw,
                                                  dummy_v, ptr[s], True, near)
        n = ptr[off[n_nodes - 1]]
        return off, ptr, ce[:n].copy(), cdt[:n].copy(), cj[:n].copy(), cw[:n].copy()
    dummy_f = np.empty(0, np.float32)
    dummy_i = np.empty(0, np.int32)
    for k in range(n_nodes - 1):
        for i in range(cnt[k]):
            s = off[k] + i
            ptr[s + 1] = ptr[s] + _candidates(sp[k, i], k, ds[k], grade[k], c, sp, cnt, dummy_f, dummy_f,
                                              dummy_i, dummy_f, dummy_v, 0, False, near)
    n = ptr[off[n_nodes - 1]]
    ce, cdt, cj, cw = _candidate_arrays(n)
    for k in range(n_nodes - 1):
        for i in range(cnt[k]):
            s = off[k] + i
            _candidates(sp[k, i], k, ds[k], grade[k], c, sp, cnt, ce, cdt, cj, cw, dummy_v, ptr[s], True, near)
    return off, ptr, ce, cdt, cj, cw


@numba.njit(cache=True)
def _pass(off, ptr, ce, cdt, cj, cw, cnt, lam, V):
    """One backward pass over the candidate table: V_k(v_i) = min [e + lam_k dt + V_{k+1}(v')]."""
    n_nodes = cnt.size
    V[n_nodes - 1, :] = np.inf
    V[n_nodes - 1, :cnt[n_nodes - 1]] = 0.0
    for k in range(n_nodes - 2, -1, -1):
        vn = V[k + 1]
        lk = lam[k]
        V[k, :] = np.inf
        for i in range(cnt[k]):
            s = off[k] + i
            best = np.inf
            for q in range(ptr[s], ptr[s + 1]):
                j = cj[q]
                a = vn[j]
                if a == np.inf:
                    continue
                w = cw[q]
                if w > 0.0:
                    b = vn[j + 1]
                    if b == np.inf:
                        continue
                    a += w * (b - a)
                val = ce[q] + lk * cdt[q] + a
                if val < best:
                    best = val
            V[k, i] = best


@numba.njit(cache=True)
def _forward_interp(ds, grade, lam, sp, cnt, c, V, near):
    """The greedy profile on the interpolated cost-to-go from the start speed (exact off-grid
    speeds, the same candidates as the table): node speeds, cumulative energy (J) and time (s)."""
    n_steps = ds.size
    v = np.zeros(n_steps + 1)
    e_cum = np.zeros(n_steps + 1)
    t_cum = np.zeros(n_steps + 1)
    v[0] = sp[0, 0]
    m = sp.shape[1] + 8
    ce = np.empty(m)
    cdt = np.empty(m)
    cj = np.empty(m, np.int32)
    cw = np.empty(m)
    cv = np.empty(m)
    for k in range(n_steps):
        n = _candidates(v[k], k, ds[k], grade[k], c, sp, cnt, ce, cdt, cj, cw, cv, 0, True, near)
        vn = V[k + 1]
        best = np.inf
        bq = -1
        for q in range(n):
            a = vn[cj[q]]
            if a == np.inf:
                continue
            if cw[q] > 0.0:
                b = vn[cj[q] + 1]
                if b == np.inf:
                    continue
                a += cw[q] * (b - a)
            val = ce[q] + lam[k] * cdt[q] + a
            if val < best:
                best = val
                bq = q
        if bq < 0:
            return v, e_cum, t_cum, False
        v[k + 1] = cv[bq]
        e_cum[k + 1] = e_cum[k] + ce[bq]
        t_cum[k + 1] = t_cum[k] + cdt[bq]
    return v, e_cum, t_cum, True


# ---------------------------------------------------------------------------------------------
# Problem set-up: nodes, speed grids, timing points


@dataclass
class _Point:
    k: int                     # node index
    earliest: float            # -inf when free
    latest: float              # +inf when free
    wait: bool = False         # a departure at a stop: leave at max(t + dwell, earliest)
    dwell: float = 0.0         # standing time added at this node before its window is checked
    label: str = ""


def refine_course(course: Course, ds_m: float) -> Course:
    """The course with every step longer than ``ds_m`` split evenly (grade and limit kept)."""
    ds = course.ds_m
    if np.all(ds <= ds_m * (1 + 1e-9)):
        return course
    n = np.maximum(1, np.ceil(ds / ds_m - 1e-9).astype(int))
    x = [course.position_m[:1]]
    for a, b, m in zip(course.position_m[:-1], course.position_m[1:], n):
        x.append(np.linspace(a, b, m + 1)[1:])
    x = np.concatenate(x)
    k = np.repeat(np.arange(ds.size), n)
    h = np.interp(x, course.position_m, course.height_m)
    return Course(course.name, x, course.grade[k], course.limit_mps[k], course.stops_m, course.source, height_m=h)


def node_caps_mps(course: Course, train: TrainModel) -> np.ndarray:
    """Largest speed at each node: the lower limit of the steps it joins, capped by the train."""
    lim = np.minimum(course.limit_mps, train.max_speed_mps)
    return np.minimum(np.concatenate([lim[:1], lim]), np.concatenate([lim, lim[-1:]]))


def _grid(cap, dv, lo=None, hi=None):
    top = cap if hi is None else min(cap, hi)
    n = int(math.floor(top / dv + 1e-9))
    v = dv * np.arange(1, n + 1)
    if top - (v[-1] if v.size else 0.0) > 1e-9:
        v = np.append(v, top)
    if lo is not None and lo > 0:
        v = v[v >= lo - 1e-12]
        if v.size == 0 or v[0] - lo > 1e-9:
            v = np.concatenate([[lo], v]) if lo <= top + 1e-12 else v
    return v


def _speed_table(course, train, dv, v_start, v_end, stop_nodes, bounds, envelope=None):
    """(N+1, W) sorted node speeds (padded with +inf) and their counts; ``envelope`` (N+1,): the fastest
    run's node speeds, an upper bound of every feasible profile, used as the node's top speed (so the
    braking curves are node speeds: an exact braking candidate is not lost to an infeasible neighbour)."""
    caps = node_caps_mps(course, train)
    if envelope is not None:
        caps = np.minimum(caps, envelope)
    n_nodes = course.position_m.size
    special = {k: np.array([0.0]) for k in stop_nodes}
    special.update({k: _grid(caps[k], dv, *bounds[k]) for k in bounds if 0 < k < n_nodes - 1 and k not in stop_nodes})
    special[0], special[n_nodes - 1] = np.array([float(v_start)]), np.array([float(v_end)])
    for k, name in ((0, "start"), (n_nodes - 1, "end")):
        if special[k][0] > caps[k] + 1e-9:
            raise ValueError(f"the {name} speed {special[k][0]} m/s is above the limit {caps[k]:.4f} m/s there")
    # every other node: dv, 2 dv, ... up to its cap, and the cap itself when off the grid (as _grid)
    n = np.floor(caps / dv + 1e-9).astype(np.int64)
    extra = caps - np.where(n > 0, dv * n, 0.0) > 1e-9
    cnt = n + extra
    for k, r in special.items():
        cnt[k] = r.size
    w = int(cnt.max())
    j = np.arange(w)
    sp = np.where(j[None, :] < n[:, None], dv * (j[None, :] + 1), np.inf)
    rows = np.flatnonzero(extra)
    sp[rows, n[rows]] = caps[rows]
    for k, r in special.items():
        sp[k] = np.inf
        sp[k, :r.size] = r
    return sp, cnt


def _journey_points(course, journey, t_max_s, dwell_default=0.0):
    """Timing points as (node, window, waiting) records; stop nodes; speed bounds per node."""
    x = course.position_m
    a, b = x[0], x[-1]

    def node(pos, what):
        k = int(np.argmin(np.abs(x - pos)))
        if abs(x[k] - pos) > 1e-6:
            raise ValueError(f"{what} at {pos} m is not a node of the course {course.name} "
                             f"(build it with course_from_route(..., extra_nodes_m=[...]))")
        return k

    pts: list[_Point] = []
    stops: set[int] = set()
    bounds: dict[int, tuple] = {}
    if journey is not None:
        tps = list(journey.points)
        for i, tp in enumerate(tps):
            k = node(tp.position_m, f"timing point {i}")
            e = -math.inf if tp.earliest_s is None else float(tp.earliest_s)
            l = math.inf if tp.latest_s is None else float(tp.latest_s)
            is_stop = tp.max_speed_mps == 0 and tp.min_speed_mps in (None, 0)
            if is_stop and 0 < k < x.size - 1:
                stops.add(k)
            elif not is_stop and 0 < k < x.size - 1:
                lo, hi = bounds.get(k, (None, None))
                if tp.min_speed_mps is not None:
                    lo = tp.min_speed_mps if lo is None else max(lo, tp.min_speed_mps)
                if tp.max_speed_mps is not None:
                    hi = tp.max_speed_mps if hi is None else min(hi, tp.max_speed_mps)
                bounds[k] = (lo, hi)
            # the second of two stopping points at one node is the departure: waiting allowed
            depart = is_stop and i > 0 and pts and pts[-1].k == k
            dwell = float(getattr(tp, "dwell_s", 0.0) or 0.0)
            if i == 0:
                # the journey starts at its first point: departure at its earliest time (0 if free)
                pts.append(_Point(k, e, l, wait=True, label="start"))
            else:
                pts.append(_Point(k, e, l, wait=bool(depart), dwell=dwell if depart else 0.0,
                                  label="depart" if depart else ("stop" if is_stop else "pass")))
        if pts[0].k != 0 or pts[-1].k != x.size - 1:
            raise ValueError(f"the journey {journey.name} runs from {journey.points[0].position_m} to "
                             f"{journey.points[-1].position_m} m but the course from {a} to {b} m "
                             "(pass course.sub(first, last))")
        if t_max_s is not None:
            pts[-1].latest = min(pts[-1].latest, float(t_max_s))
    else:
        pts = [_Point(0, 0.0, 0.0, wait=True, label="start"),
               _Point(x.size - 1, -math.inf, math.inf if t_max_s is None else float(t_max_s), label="end")]
    if not math.isfinite(pts[0].earliest):
        pts[0].earliest = 0.0
    return pts, stops, bounds


# ---------------------------------------------------------------------------------------------
# One block (between waiting points): Lagrangian DP with coordinate ascent on the windows


class _Block:
    """A part of the journey between waiting points: one DP over its nodes, windows on its points."""

    def __init__(self, ds, grade, sp, cnt, c, pts, t0, offsets, interpolate=True, near=2):
        self.ds, self.grade, self.sp, self.cnt, self.c = ds, grade, sp, cnt, c
        self.pts = pts                   # constraint points inside the block (k relative to block start)
        self.t0 = t0                     # departure time of the block
        self.off = np.asarray(offsets, float)  # fixed standing time before each point's check (dwells), s
        self.interpolate = interpolate
        self.near = near
        self.table = None
        n = ds.size + 1
        self.V = np.empty((n, sp.shape[1]))
        self.choice = None if interpolate else np.full((n, sp.shape[1]), -1, np.int64)
        self.passes = 0

    def lam_steps(self, a, b):
        lam = np.zeros(self.ds.size)
        for p, aj, bj in zip(self.pts, a, b):
            lam[:p.k] += aj - bj
        return lam

    def run_lam(self, lam):
        """One backward pass and the forward profile at step prices ``lam`` (N,): (speed, e_cum J,
        t_cum s from the block's start, V_0 J) or None when no profile is feasible."""
        if self.interpolate:
            if self.table is None:
                self.table = _build(self.ds, self.grade, self.sp, self.cnt, self.c, self.near)
            _pass(*self.table, self.cnt, lam, self.V)
        else:
            _backward(self.ds, self.grade, lam, self.sp, self.cnt, self.c, self.V, self.choice)
        self.passes += 1
        if not math.isfinite(self.V[0, 0]):
            return None
        if self.interpolate:
            speed, e_cum, t_cum, ok = _forward_interp(self.ds, self.grade, lam, self.sp, self.cnt, self.c,
                                                      self.V, self.near)
        else:
            idx, e_cum, t_cum, ok = _forward(self.ds, self.grade, self.sp, self.choice, self.c)
            speed = self.sp[np.arange(idx.size), idx]
        return (speed, e_cum, t_cum, float(self.V[0, 0])) if ok else None

    def run(self, a, b):
        """:meth:`run_lam` at the step prices of window multipliers ``a`` (latest) and ``b`` (earliest), with
        the times at the timing points and the dual value: a dict, or None when no profile is feasible."""
        r = self.run_lam(self.lam_steps(a, b))
        if r is None:
            return None
        speed, e_cum, t_cum, v0 = r
        base = self.t0 + self.off
        t_pts = base + t_cum[[p.k for p in self.pts]]
        lo = np.array([p.earliest for p in self.pts])
        hi = np.array([p.latest for p in self.pts])
        dual = v0 - sum(aj * (h - o) for aj, h, o in zip(a, hi, base) if aj > 0) \
            + sum(bj * (l - o) for bj, l, o in zip(b, lo, base) if bj > 0)
        return dict(speed=speed, e_cum=e_cum, t_cum=t_cum, t_pts=t_pts, energy_j=e_cum[-1], dual_j=dual,
                    lo=lo, hi=hi)


def _search_price(f, x, t, lo_b, hi_b, sole, cfg, lam_scale):
    """A time price x at which the DP's time t = f(x) (falling in x) lies in [lo_b, hi_b], starting from
    (x, t); ``sole``: the only price (a deadline: the least price that meets it is wanted).  A geometric
    bracket (steps of 3 from 0.1 x ``lam_scale``), then regula falsi in log(x) alternating with bisection
    (the bracket at least halves every two passes; t(x) is a fine staircase on real courses, so the
    secant lands close) to ``lambda_rel_tol``.  Returns the price meeting the window, or None."""
    tol = cfg.time_tol_s
    too_early = sole and t < hi_b - tol and x > 0        # a deadline met with time to spare: a lower price
    if lo_b - tol <= t <= hi_b + tol and not too_early:
        return x
    late = t > hi_b + tol or too_early
    target = hi_b if late else lo_b
    x_ok, x_bad = (x, None) if too_early and t <= hi_b + tol else (None, x)
    up = late and x_ok is None           # the price must rise (or fall) to meet the window

    def good(t):
        return (t <= target + tol) if late else (t >= target - tol)

    for _ in range(60):
        x0 = x_bad if x_ok is None else x_ok
        if up:
            x = 0.1 * lam_scale if x0 <= 0.0 else 3.0 * x0
        else:
            x = x0 - 3.0 * max(abs(x0), 0.1 * lam_scale) if x0 <= 0.0 else x0 / 3.0
        if good(f(x)):
            x_ok = x
            if x_bad is not None:
                break
        else:
            x_bad = x
            if x_ok is not None:
                break
    else:
        return None
    t_ok, t_bad = f(x_ok), f(x_bad)
    it = 0
    while abs(x_ok - x_bad) > cfg.lambda_rel_tol * max(abs(x_ok), lam_scale * 1e-3) and it < cfg.max_search_passes:
        it += 1
        mid = 0.5 * (x_ok + x_bad)
        if it % 2 and t_bad != t_ok and x_ok > 0 and x_bad > 0:
            sec = x_ok * (x_bad / x_ok) ** ((target - t_ok) / (t_bad - t_ok))
            lo_x, hi_x = min(x_ok, x_bad), max(x_ok, x_bad)
            if lo_x + 1e-3 * (hi_x - lo_x) < sec < hi_x - 1e-3 * (hi_x - lo_x):
                mid = sec
        t = f(mid)
        if good(t):
            x_ok, t_ok = mid, t
        else:
            x_bad, t_bad = mid, t
    return x_ok


@numba.njit(cache=True)
def _splice(ds, grade, c, va, ea, ta, vb, eb, tb, t_lim):
    """The least-energy switch between two profiles (node speeds v, cumulative energy e and time t):
    b on nodes 0..k and a from node k+1 (order 0), or a then b (order 1), the step k between them one
    step of the model (feasible by :func:`_step`); only switches arriving by ``t_lim``.  Both parts are
    real runs, so the spliced profile is one.  Returns (energy J, time s, k, order); k = -1: none."""
    n = ds.size
    best_e, best_t, bk, bo = np.inf, 0.0, -1, -1
    for order in range(2):
        for k in range(n):
            if order == 0:
                ok, e, dt = _step(vb[k], va[k + 1], ds[k], grade[k], c)
                te, tt = eb[k] + e + ea[n] - ea[k + 1], tb[k] + dt + ta[n] - ta[k + 1]
            else:
                ok, e, dt = _step(va[k], vb[k + 1], ds[k], grade[k], c)
                te, tt = ea[k] + e + eb[n] - eb[k + 1], ta[k] + dt + tb[n] - tb[k + 1]
            if ok and tt <= t_lim and te < best_e:
                best_e, best_t, bk, bo = te, tt, k, order
    return best_e, best_t, bk, bo


def _splice_deadline(blk, best, memo):
    """A one-point block (a deadline) whose best run arrives early: splice it with the cheapest late run
    met by the search (the one arriving soonest after the deadline), if that saves energy."""
    a = best["primal"]
    late = [r for r in memo.values() if r is not None and r["t_pts"][0] > r["hi"][0] and r["energy_j"] < a["energy_j"]]
    if not late or blk.pts[0].k != blk.ds.size:
        return
    b = min(late, key=lambda r: r["t_pts"][0])
    base = a["t_pts"][0] - a["t_cum"][-1]
    e, t, k, order = _splice(blk.ds, blk.grade, blk.c, a["speed"], a["e_cum"], a["t_cum"], b["speed"], b["e_cum"],
                             b["t_cum"], a["hi"][0] - base)
    if k >= 0 and e < a["energy_j"]:
        p, q = (b, a) if order == 0 else (a, b)
        best["primal"] = dict(a, speed=np.concatenate([p["speed"][:k + 1], q["speed"][k + 1:]]), energy_j=e,
                              t_pts=np.array([base + t]))
        best["spliced_at_node"] = int(k)


def _solve_block(blk: _Block, cfg: JourneyConfig, lam_scale: float):
    """Prices of time per group of sections, each group's price searched so that its last point meets
    its window (Gauss-Seidel sweeps, groups split where an inner point's window is missed).

    Returns (best, point multipliers mu, ok): ``best`` holds the least-energy DP solution met that
    meets every window ("primal") and the best dual value ("dual") over every evaluation, with
    g = V_0 - sum_j mu_j B_j (B_j the latest time where mu_j > 0, the earliest where mu_j < 0)."""
    m = len(blk.pts)
    tol = cfg.time_tol_s
    best = {"primal": None, "dual": -math.inf}
    ends = [m - 1]                      # the last point of each group
    lam = np.zeros(m)                   # price of time of the group ending at each point (0 elsewhere)
    memo = {}

    def point_mult():
        mu = np.zeros(m)
        for gi, j in enumerate(ends):
            mu[j] = lam[j] - (lam[ends[gi + 1]] if gi + 1 < len(ends) else 0.0)
        return mu

    def evaluate():
        mu = point_mult()
        key = tuple(mu.tolist())
        if key in memo:                  # the same prices: the same DP solution (no pass)
            return memo[key]
        r = memo[key] = blk.run(np.maximum(mu, 0.0), np.maximum(-mu, 0.0))
        if r is None:
            return None
        if all((mu[j] <= 0 or math.isfinite(r["hi"][j])) and (mu[j] >= 0 or math.isfinite(r["lo"][j]))
               for j in range(m)):
            best["dual"] = max(best["dual"], r["dual_j"])
        if np.all(r["t_pts"] <= r["hi"] + tol) and np.all(r["t_pts"] >= r["lo"] - tol):
            if best["primal"] is None or r["energy_j"] < best["primal"]["energy_j"]:
                best["primal"] = r
        return r

    def search(j):
        def f(val):
            lam[j] = val
            r = evaluate()
            return math.nan if r is None else r["t_pts"][j]

        r = evaluate()
        x = _search_price(f, lam[j], r["t_pts"][j], r["lo"][j], r["hi"][j], j == m - 1 and len(ends) == 1,
                          cfg, lam_scale)
        if x is not None:
            lam[j] = x
        return x is not None

    if evaluate() is None:
        raise ValueError("no speed profile on the grid meets the limits and stops of this journey")
    for _ in range(max(1, cfg.window_sweeps)):
        for j in list(ends):
            if not search(j):
                return best, point_mult(), False
        r = evaluate()
        bad = [j for j in range(m) if j not in ends and not (r["lo"][j] - tol <= r["t_pts"][j] <= r["hi"][j] + tol)]
        if not bad:
            if best["primal"] is not None:
                break
            continue
        j = bad[0]                       # split the group at the first missed point
        gi = next(i for i, e in enumerate(ends) if e > j)
        lam[j] = lam[ends[gi]]
        ends.insert(gi, j)
    if m == 1 and best["primal"] is not None and math.isfinite(blk.pts[0].latest):
        _splice_deadline(blk, best, memo)
    return best, point_mult(), True


# ---------------------------------------------------------------------------------------------
# Exact mode: label setting with Pareto (time, energy) labels


def _pareto(t, e):
    """Indices of the labels not dominated (t <=, e <=) by another (ties: the first kept)."""
    order = np.lexsort((e, t))
    keep = []
    best_e = math.inf
    for q in order:
        if best_e == math.inf or e[q] < best_e - 1e-12 * max(1.0, abs(best_e)):
            keep.append(q)
            best_e = e[q]
    return np.array(keep, np.int64)


def _solve_exact(ds, grade, sp, cnt, c, points, cfg, min_dwell):
    """Every grid speed profile's (time, energy) through the nodes, Pareto-pruned per (node, speed),
    every window checked on every label; the least-energy profile meeting all windows."""
    n_nodes = ds.size + 1
    tol = cfg.time_tol_s
    by_node: dict[int, list] = {}
    for p in points[1:]:
        by_node.setdefault(p.k, []).append(p)
    # dominance would be wrong if an earliest time at a later passing point could be missed by being early
    prune = not any(math.isfinite(p.earliest) and not p.wait for p in points[1:])
    t0 = max(points[0].earliest, 0.0)
    labels = [(np.array([t0]), np.array([0.0]), np.array([-1]), np.array([-1]))]   # node 0: speed index 0
    store = [labels[0]]
    total = 1
    for k in range(n_nodes - 1):
        T, E, _, I = store[k]
        nt, ne, npar, ni = [], [], [], []
        for q in range(T.size):
            v0 = sp[k, I[q] if k else 0]
            for j in range(cnt[k + 1]):
                ok, e, dt = _step(v0, sp[k + 1, j], ds[k], grade[k], c)
                if ok:
                    nt.append(T[q] + dt)
                    ne.append(E[q] + e)
                    npar.append(q)
                    ni.append(j)
        nt, ne, npar, ni = (np.array(x) for x in (nt, ne, npar, ni))
        if nt.size == 0:
            raise ValueError("no speed profile on the grid meets the limits and stops of this journey")
        ok = np.ones(nt.size, bool)
        for p in by_node.get(k + 1, []):          # arrival, then departure (waiting) at a station
            if p.wait:
                nt = np.maximum(nt + min_dwell, p.earliest) if math.isfinite(p.earliest) else nt + min_dwell
            ok &= (nt <= p.latest + tol) & (nt >= p.earliest - tol)
        nt, ne, npar, ni = nt[ok], ne[ok], npar[ok], ni[ok]
        if prune:
            keep = []
            for j in np.unique(ni):
                sel = np.flatnonzero(ni == j)
                keep.extend(sel[_pareto(nt[sel], ne[sel])])
            keep = np.sort(np.array(keep, np.int64))
            nt, ne, npar, ni = nt[keep], ne[keep], npar[keep], ni[keep]
        total += nt.size
        if total > cfg.max_labels:
            raise ValueError(f"exact mode: more than {cfg.max_labels} labels; use the Lagrangian mode (exact=False)")
        store.append((nt, ne, npar, ni))
    T, E, _, _ = store[-1]
    if T.size == 0:
        raise ValueError("no speed profile on the grid meets every time window of this journey")
    q = int(np.argmin(E))
    idx = np.empty(n_nodes, np.int64)
    for k in range(n_nodes - 1, 0, -1):
        idx[k] = store[k][3][q]
        q = store[k][2][q]
    idx[0] = 0
    return sp[np.arange(n_nodes), idx]


# ---------------------------------------------------------------------------------------------
# The solve


# ---------------------------------------------------------------------------------------------
# Legs between stops: each leg's energy-time trade-off, then the exact split of the time


def _stop_groups(pts, stop_nodes):
    """Point indices per stopping node (start, stations, end), in order: [[arrival(, departure)], ...]."""
    groups: list[list[int]] = []
    for i, p in enumerate(pts):
        if i == 0 or i == len(pts) - 1 or p.k in stop_nodes:
            if groups and pts[groups[-1][-1]].k == p.k:
                groups[-1].append(i)
            else:
                groups.append([i])
    return groups


def _leave(pts, group, t_arr, min_dwell, tol):
    """Departure time from a stop group reached at ``t_arr`` (dwell, then waiting for an earliest
    departure), or None when a window of the group is missed."""
    p = pts[group[0]]
    if not (p.earliest - tol <= t_arr <= p.latest + tol):
        return None
    if len(group) == 1:
        return t_arr
    q = pts[group[-1]]
    dep = t_arr + min_dwell
    if q.wait:
        dep = max(dep, q.earliest)
    return dep if q.earliest - tol <= dep <= q.latest + tol else None


def _allocate(cands, pts, groups, min_dwell, tol):
    """The least-energy choice of one (time, energy) candidate per leg meeting every stop window.

    Labels (time, energy, choices) leg after leg, the departure from each stop by :func:`_leave`;
    pruned by dominance (time <=, energy <=), which is exact because an earlier arrival can always
    wait or is never refused (no stop window here has an earliest arrival that waiting cannot cure:
    when one has, labels are kept unpruned).  Returns (energy, choices) or None."""
    prune = all(not math.isfinite(pts[g[0]].earliest) for g in groups[1:])
    labels = [(max(pts[0].earliest, 0.0), 0.0, ())]
    for i, leg in enumerate(cands):
        new = []
        for t, e, ch in labels:
            for q, (dt, de, _) in enumerate(leg):
                dep = _leave(pts, groups[i + 1], t + dt, min_dwell, tol) if i + 1 < len(groups) - 1 else \
                    (t + dt if pts[groups[-1][0]].earliest - tol <= t + dt <= pts[groups[-1][0]].latest + tol else None)
                if dep is not None:
                    new.append((dep, e + de, ch + (q,)))
        if prune and new:
            new.sort(key=lambda x: (x[0], x[1]))
            kept, best_e = [], math.inf
            for lab in new:
                if lab[1] < best_e - 1e-9:
                    kept.append(lab)
                    best_e = lab[1]
            new = kept
        labels = new
        if not labels:
            return None
    t, e, ch = min(labels, key=lambda x: x[1])
    return e, ch


def _common_price(found, run, budget, n_leg, passes):
    """The least common price (of those tried, then by bisection in log(lam), ``passes`` at most) whose
    legs' total running time fits ``budget``."""
    total = {x: sum(f[x][0] for f in found) for x in found[0]}
    ok = [x for x in total if total[x] <= budget]
    late = [x for x in total if total[x] > budget and (not ok or x < min(ok))]
    x_ok, x_bad = (min(ok) if ok else max(total)), (max(late) if late else 0.0)
    for _ in range(passes):
        if x_bad <= 0.0 or x_ok / x_bad < 1.0 + 1e-3:
            break
        x = math.sqrt(x_ok * x_bad)
        run([x] * n_leg)
        x_ok, x_bad = (x, x_bad) if sum(f[x][0] for f in found) <= budget else (x_ok, x)
    return x_ok


def _fill_hulls(found, run, centre, hi, passes, convex):
    """Fill each leg's (T, E) trade-off between known points with prices within a factor 4 of ``centre``:
    per pass and leg, the widest gap in time (below the leg's usable time ``hi``) and its chord price
    lam* = (E_B - E_A) / (T_A - T_B); a point below the chord is a new vertex.  ``convex`` (the pure
    grid DP, an exact minimum of E + lam T): no point below proves an edge; otherwise both halves stay
    queued while their prices differ (the interpolating DP is only nearly convex)."""
    lo_c, hi_c = centre / 4.0, 4.0 * centre
    queues = []
    for f in found:
        lams = sorted(f)
        queues.append([(lams[j], lams[j + 1]) for j in range(len(lams) - 1)])
    for _ in range(passes):
        prices, asked = [], []
        for i, f in enumerate(found):
            q = [(la, lb) for la, lb in queues[i] if abs(f[la][0] - f[lb][0]) > 1e-6
                 and min(f[la][0], f[lb][0]) < hi[i] + 1e-6 and lb >= lo_c and la <= hi_c]
            q.sort(key=lambda ab: abs(f[ab[0]][0] - f[ab[1]][0]))
            queues[i] = q[:-1]
            if not q:
                prices.append(centre)
                asked.append(None)
                continue
            la, lb = q[-1]
            (ta, ea, _), (tb, eb, _) = f[la], f[lb]
            x = (eb - ea) / (ta - tb)
            if not la < x < lb:
                x = math.sqrt(la * lb) if la > 0 else 0.5 * lb
            prices.append(float(x))
            asked.append((la, lb))
        if all(a is None for a in asked):
            break
        run(prices)
        for i, (ab, x) in enumerate(zip(asked, prices)):
            if ab is None:
                continue
            (ta, ea, _), (tc, ec, _) = found[i][ab[0]], found[i][x]
            if not convex or ec + x * tc < ea + x * ta - 1e-12 * (abs(ea) + abs(x * ta)):
                queues[i] += [(la, lb) for la, lb in ((ab[0], x), (x, ab[1])) if lb > la * (1 + 1e-9) + 1e-12]


def _solve_legs(blk, pts, groups, min_dwell, cfg, lam_scale):
    """Every leg's energy-time trade-off from DP passes with one price of time per leg, then the exact split.

    The course is one DP (v = 0 at the stops), so a pass with price lam_i on the steps of leg i gives
    every leg's least E_i + lam_i T_i at once (legs are independent given their running times).  Common
    prices (0 and ``leg_sweep`` geometric ones, 1e-3 to 1e2 x 0.2 P_max) seed each leg's trade-off; the
    common price meeting the deadline is found (:func:`_common_price`, a quarter of ``leg_passes``) and
    each leg's lower convex hull of (T, E) is filled around it (:func:`_fill_hulls`).  Every point is a
    real run; the split over them is exact (:func:`_allocate`) and never worse than the common price's.
    Returns (speed, energy J, dual J over the common prices (a bound of the grid problem with
    ``interpolate=False``), meta) or None."""
    bounds = [(pts[g0[-1]].k, pts[g1[0]].k) for g0, g1 in zip(groups[:-1], groups[1:])]
    n_leg = len(bounds)
    found = [dict() for _ in bounds]          # per leg: price -> (time, energy, speeds)
    dual = [-math.inf]
    budget = pts[groups[-1][0]].latest - max(pts[0].earliest, 0.0) - min_dwell * sum(len(g) > 1 for g in groups[1:-1])

    def run(prices):
        lam = np.zeros(blk.ds.size)
        for (a, b), x in zip(bounds, prices):
            lam[a:b] = x
        r = blk.run_lam(lam)
        if r is None:
            return False
        speed, e_cum, t_cum, v0 = r
        for i, ((a, b), x) in enumerate(zip(bounds, prices)):
            found[i].setdefault(x, (t_cum[b] - t_cum[a], e_cum[b] - e_cum[a], speed[a:b + 1].copy()))
        if len(set(prices)) == 1 and math.isfinite(budget):
            dual[0] = max(dual[0], v0 - prices[0] * budget)
        return True

    for x in np.concatenate([[0.0], lam_scale * np.geomspace(1e-3, 1e2, cfg.leg_sweep)]):
        if not run([float(x)] * n_leg):
            raise ValueError("no speed profile on the grid meets the limits and stops of this journey")
    t_fast = [min(v[0] for v in f.values()) for f in found]
    hi = [budget - sum(t_fast) + t for t in t_fast] if math.isfinite(budget) else [math.inf] * n_leg
    centre = _common_price(found, run, budget, n_leg, cfg.leg_passes // 4)
    _fill_hulls(found, run, centre, hi, cfg.leg_passes - cfg.leg_passes // 4, not blk.interpolate)
    cands = [[f[x] for x in sorted(f)] for f in found]
    res = _allocate(cands, pts, groups, min_dwell, cfg.time_tol_s)
    if res is None:
        return None
    speed = np.zeros(blk.ds.size + 1)
    for (a, b), f, q in zip(bounds, cands, res[1]):
        speed[a:b + 1] = f[q][2]
    prices = [sorted(f)[q] for f, q in zip(found, res[1])]
    return speed, res[0], dual[0], {"leg_prices_w": prices, "leg_points": [len(f) for f in found]}


def _node_times(course, speed, points, min_dwell):
    """Times at the nodes and standing time per node (dwell + waiting) for a profile through the points."""
    x = course.position_m
    dt = 2.0 * course.ds_m / (speed[:-1] + speed[1:])
    t_run = np.concatenate([[0.0], np.cumsum(dt)])
    stand = np.zeros(x.size)
    t_at = {}
    extra = max(points[0].earliest, 0.0)
    for i, p in enumerate(points):
        if i == 0:
            t_at[i] = extra
            continue
        t = t_run[p.k] + extra
        if p.wait or (i > 0 and points[i - 1].k == p.k and p.label == "depart"):
            dep = t + min_dwell
            if math.isfinite(p.earliest):
                dep = max(dep, p.earliest)
            stand[p.k] += dep - t
            extra += dep - t
            t = dep
        t_at[i] = t
    return t_at, stand


def _prepare(course, train, journey, t_max_s, v_start_mps, v_end_mps, use_regen, cfg):
    """Input checks, the refined course, the timing points, and the fastest run (JA's envelope): a
    deadline below it or windows it cannot meet are refused in one line.  Returns
    (course, pts, stop_nodes, bounds, min_dwell, t_min, v_env)."""
    from .physics import minimum_running_time

    if not (cfg.ds_m > 0 and cfg.dv_mps > 0):
        raise ValueError(f"JourneyConfig: ds_m and dv_mps must be positive, got {cfg.ds_m}, {cfg.dv_mps}")
    if journey is None and t_max_s is None:
        raise ValueError("solve_journey: give a journey or t_max_s")
    if t_max_s is not None and not (math.isfinite(t_max_s) and t_max_s > 0):
        raise ValueError(f"t_max_s must be a positive number of seconds, got {t_max_s}")
    course = refine_course(course, cfg.ds_m)
    pts, stop_nodes, bounds = _journey_points(course, journey, t_max_s)
    min_dwell = float(getattr(journey, "min_dwell_s", 0.0) or 0.0) if journey is not None else 0.0
    for i, p in enumerate(pts):       # waiting only where a departure window has an earliest time
        if i > 0 and p.label == "depart":
            p.wait = math.isfinite(p.earliest)
            p.dwell = min_dwell
    stops_m = tuple(course.position_m[sorted(stop_nodes)])
    fastest = minimum_running_time(course, train, v_start_mps, v_end_mps, stops_m, regen=use_regen)
    t_min = fastest.arrival_s + min_dwell * sum(1 for p in pts[1:] if p.label == "depart")
    if journey is None or all(not math.isfinite(p.latest) for p in pts[1:-1]):
        t_lim = pts[-1].latest
        if math.isfinite(t_lim) and t_lim < t_min - 1e-9 and all(not p.wait for p in pts[1:]):
            raise ValueError(f"t_max {t_lim:g} s is below the minimum running time {t_min:.3f} s")
    v_env = fastest.table["speed_mps"].to_numpy()
    if v_env.size == course.position_m.size:      # the envelope is the fastest between any two nodes
        t_env = np.concatenate([[0.0], np.cumsum(2.0 * course.ds_m / (v_env[:-1] + v_env[1:]))])
        for i, p in enumerate(pts):
            for q in pts[i + 1:]:
                need = t_env[q.k] - t_env[p.k]
                if math.isfinite(p.earliest) and math.isfinite(q.latest) and p.earliest + need > q.latest + 1e-6:
                    raise ValueError(f"the windows cannot be met: from {course.position_m[p.k]:.1f} m (earliest "
                                     f"{p.earliest:g} s) to {course.position_m[q.k]:.1f} m (latest {q.latest:g} s) "
                                     f"the fastest run takes {need:.1f} s, the windows leave "
                                     f"{q.latest - p.earliest:g} s")
    else:
        v_env = None
    return course, pts, stop_nodes, bounds, min_dwell, t_min, v_env


def _solve_blocks(course, sp, cnt, c, pts, min_dwell, cfg, lam_scale, t_min):
    """The journey cut into blocks at departures that may wait, solved in order (module docstring, item 5).
    Returns (speed, DP energy J, summed dual J, meta)."""
    cuts = [0] + [i for i, p in enumerate(pts) if i > 0 and p.wait]
    speed = np.zeros(course.position_m.size)
    dp_energy, lower, t_dep = 0.0, 0.0, max(pts[0].earliest, 0.0)
    meta = {"mode": "lagrangian", "multipliers_w": [], "dp_passes": 0, "coupled_stations": []}
    ends = cuts[1:] + [len(pts)]
    for bi, (ci, ce_) in enumerate(zip(cuts, ends)):
        k0 = pts[ci].k
        inner = list(pts[ci + 1:ce_])
        k1 = inner[-1].k if inner else k0
        nxt = pts[ce_] if ce_ < len(pts) else None
        if nxt is not None and inner:          # the station's latest departure bounds the arrival
            inner[-1] = _Point(inner[-1].k, inner[-1].earliest, min(inner[-1].latest, nxt.latest - min_dwell),
                               label=inner[-1].label)
        rel = [_Point(p.k - k0, p.earliest, p.latest, label=p.label) for p in inner]
        offsets = np.cumsum([min_dwell if p.label == "depart" else 0.0 for p in inner]).tolist()
        args = (course.ds_m[k0:k1].copy(), course.grade[k0:k1].copy(), sp[k0:k1 + 1].copy(), cnt[k0:k1 + 1].copy(),
                c, rel, t_dep, offsets)
        blk = _Block(*args, interpolate=cfg.interpolate, near=cfg.grid_candidates)
        best, mu, ok = _solve_block(blk, cfg, lam_scale)
        meta["dp_passes"] += blk.passes
        if best["primal"] is None and cfg.interpolate and cfg.grid_candidates >= 0:
            # the narrow band of grid next speeds missed every window: again with every reachable one
            blk = _Block(*args, interpolate=True, near=-1)
            best, mu, ok = _solve_block(blk, cfg, lam_scale)
            meta["dp_passes"] += blk.passes
            meta.setdefault("full_band_blocks", []).append(bi)
        if best["primal"] is None:
            where = f" (block {bi} from {course.position_m[k0]:.1f} m)" if len(cuts) > 1 else ""
            raise ValueError(f"no speed profile on the grid meets every time window of this journey{where}; "
                             f"the minimum running time is {t_min:.3f} s")
        r = best["primal"]
        if "spliced_at_node" in best:
            meta.setdefault("spliced_at_node", []).append(k0 + best["spliced_at_node"])
        speed[k0:k1 + 1] = r["speed"]
        dp_energy += r["energy_j"]
        lower += best["dual"]
        meta["multipliers_w"].append(mu.tolist())
        arr = float(r["t_pts"][-1])
        if nxt is not None:
            if math.isfinite(nxt.earliest) and arr + min_dwell > nxt.earliest:
                meta["coupled_stations"].append(float(course.position_m[k1]))
            t_dep = max(arr + min_dwell, nxt.earliest if math.isfinite(nxt.earliest) else -math.inf)
    return speed, dp_energy, lower, meta


def _leg_records(course, traj, pts, groups, t_at):
    """Per leg between stopping points: from/to, departure, arrival, the arrival window, supply energy."""
    pos = traj.table["position_m"].to_numpy()
    supply = traj.table["supply_kwh"].to_numpy()
    legs = []
    for g0, g1 in zip(groups[:-1], groups[1:]):
        i0, i1 = g0[-1], g1[0]
        x0, x1 = course.position_m[pts[i0].k], course.position_m[pts[i1].k]
        e0 = supply[np.flatnonzero(np.abs(pos - x0) < 1e-9)[-1]]
        e1 = supply[np.flatnonzero(np.abs(pos - x1) < 1e-9)[0]]
        legs.append({"from_m": float(x0), "to_m": float(x1), "departure_s": float(t_at[i0]),
                     "arrival_s": float(t_at[i1]),
                     "earliest_s": None if not math.isfinite(pts[i1].earliest) else float(pts[i1].earliest),
                     "latest_s": None if not math.isfinite(pts[i1].latest) else float(pts[i1].latest),
                     "energy_kwh": float(e1 - e0)})
    return legs


def solve_journey(course: Course, train: TrainModel, journey=None, *, t_max_s=None, v_start_mps=0.0,
                  v_end_mps=0.0, regen=True, config: JourneyConfig = JourneyConfig(), progress=False) -> JourneyResult:
    """The least-energy control of a journey (see the module docstring for the method).

    ``journey``: a :class:`~trainlib.journeys.journey.Journey` whose first and last points are the
    course's first and last nodes and whose timing points are nodes; or None: one trip over the
    whole course arriving by ``t_max_s`` (intermediate stops passed).  ``v_start_mps`` /
    ``v_end_mps``: the speeds at the first and last node.  ``regen``: regenerative braking on (when
    the train has it).  Raises ValueError (one line) when t_max is below the minimum running time,
    when no grid profile meets the windows, or on bad input.
    """
    from .physics import trajectory_from_speeds

    t_start = time.perf_counter()
    cfg = config
    use_regen = bool(regen) and train.has_regen
    course, pts, stop_nodes, bounds, min_dwell, t_min, v_env = _prepare(course, train, journey, t_max_s, v_start_mps,
                                                                        v_end_mps, use_regen, cfg)
    env = v_env if (cfg.interpolate and not cfg.exact) else None
    sp, cnt = _speed_table(course, train, cfg.dv_mps, v_start_mps, v_end_mps, stop_nodes, bounds, env)
    c = train_constants(train, use_regen)
    lam_scale = 0.2 * train.max_traction_power_w
    groups = _stop_groups(pts, stop_nodes)
    in_groups = {i for g in groups for i in g}
    dp_energy, lower = None, math.nan
    if cfg.exact:
        speed = _solve_exact(course.ds_m, course.grade, sp, cnt, c, pts, cfg, min_dwell)
        meta = {"mode": "exact", "multipliers_w": []}
    elif len(groups) > 2 and not any(math.isfinite(p.earliest) or math.isfinite(p.latest)
                                     for i, p in enumerate(pts) if i not in in_groups):
        blk = _Block(course.ds_m, course.grade, sp, cnt, c, [], 0.0, [], interpolate=cfg.interpolate,
                     near=cfg.grid_candidates)
        res = _solve_legs(blk, pts, groups, min_dwell, cfg, lam_scale)
        if res is None:
            raise ValueError(f"no speed profile on the grid meets every stop window of this journey; the minimum "
                             f"running time is {t_min:.3f} s")
        speed, dp_energy, lower, meta = res
        meta.update(mode="legs", dp_passes=blk.passes, coupled_stations=[])
    else:
        speed, dp_energy, lower, meta = _solve_blocks(course, sp, cnt, c, pts, min_dwell, cfg, lam_scale, t_min)
    lower /= J_PER_KWH
    t_at, stand = _node_times(course, speed, pts, min_dwell)
    traj = trajectory_from_speeds(course, train, speed, regen=use_regen, dwell_s=np.where(speed == 0, stand, 0.0))
    aux_stand_j = train.aux_power_w * float(stand.sum())
    if dp_energy is not None:
        rel = abs(traj.energy_kwh * J_PER_KWH - aux_stand_j - dp_energy) / max(abs(dp_energy), 1.0)
        if rel > 1e-9:
            raise AssertionError(f"DP energy {dp_energy} J and the re-simulated trajectory disagree ({rel:.2e})")
        meta["dp_vs_trajectory_rel"] = rel
        meta["dual_value_kwh"] = float(lower)
        meta["gap_kwh"] = traj.energy_kwh - aux_stand_j / J_PER_KWH - lower
        if cfg.interpolate:       # V interpolated in speed is no minimum over real runs: not a bound
            meta["lower_bound_note"] = ("no bound: the interpolating DP's dual value (dual_value_kwh) is not a "
                                        "minimum over real runs; JourneyConfig(interpolate=False) gives one")
            lower = math.nan
    tol = cfg.time_tol_s
    on_time = all(p.earliest - tol <= t_at[i] <= p.latest + tol for i, p in enumerate(pts) if i > 0)
    meta.update({"t_min_s": float(t_min), "n_nodes": int(course.position_m.size),
                 "n_speeds": int(sp.shape[1]), "regen": use_regen, "config": cfg.to_dict(),
                 "balance_residual_rel": float(traj.balance_residual_rel)})
    return JourneyResult(energy_kwh=traj.energy_kwh, energy_wheel_kwh=traj.energy_wheel_kwh, regen_kwh=traj.regen_kwh,
                         braking_kwh=traj.braking_kwh, aux_kwh=traj.aux_kwh, arrival_s=traj.arrival_s,
                         on_time=bool(on_time), seconds=time.perf_counter() - t_start,
                         legs=_leg_records(course, traj, pts, groups, t_at), trajectory=traj,
                         lower_bound_kwh=float(lower), meta=meta)


__all__ = ["JourneyConfig", "JourneyResult", "node_caps_mps", "refine_course", "solve_journey", "train_constants"]
