"""Point-mass energy-balance train physics (thesis 2.2, Eqs. 10-17).

One step of horizontal length ``ds_m`` and height change ``dh_m`` balances

    W_eng = dE_pot + dE_kin + W_fric + W_air                       (Eq. 10)
    P * 2 dS_diag / (v0 + v1) = m g dh + m (v1^2 - v0^2) / 2
                               + mu m g dS_diag
                               + rho C_d A ((v0 + v1) / 2)^2 dS_diag / 2

with ``dS_diag = sqrt(ds^2 + dh^2)`` (Eq. 16) and the average speed
``(v0 + v1) / 2`` (Eqs. 11, 17).  We use the travelled (diagonal) distance
for the engine time, friction and air terms alike.  Multiplied by
``u = v0 + v1`` it is a cubic in ``u``; as a function of ``v1 > 0`` the
residual

    phi(v1) = m g (dh + mu dS_diag) + m (v1^2 - v0^2) / 2
              + k (v0 + v1)^2 - 2 P dS_diag / (v0 + v1),   k = rho C_d A dS_diag / 8

is strictly increasing, so the physical root is unique.  If ``phi(v_floor) >= 0``
the train cannot keep the floor speed and stalls at the floor (0.1 m/s, thesis
2.4).  A root above the step's speed limit is truncated to the limit; the
engine energy still counts as ``P * dt`` with the truncated exit speed (thesis
2.4, "excess power becomes effectively wasted").

Three implementations share this definition:

* :func:`exit_speed` - plain vectorised numpy (bracketed Newton over arrays);
* the compiled batch kernel behind :func:`simulate_steps` (numba, the fast path);
* :mod:`trainlib.reference` - a scipy root solve per step, the thesis's way.

Tests check that all three agree to 1e-6 m/s.

Calling the physics: :func:`simulate` ``(v0, power_w, ds_m, dh_m, vmax_mps, params, *, mass_kg, mu,
cd, final)`` takes the train as one :class:`TrainParams` (``mass_kg``, ``mu``, ``cd`` may replace its
own, per trip); :func:`simulate_trip` and :func:`simulate_batch` run whole routes.  The explicit
array form :func:`simulate_steps` / :func:`simulate_steps_final` (every constant a positional
argument, in the order of :meth:`TrainParams.step_args`) stays for the kernel tests and the
scipy reference.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
from dataclasses import dataclass, field

import numba
import numpy as np

G_MPS2 = 9.81
"""Gravitational acceleration g, thesis Eqs. (12), (14)."""
RHO_AIR_KGM3 = 1.225
"""Air density rho at standard conditions, thesis Eq. (15)."""
KMH = 1.0 / 3.6
"""Multiply km/h by this to get m/s."""

_NEWTON_TOL_MPS = 1e-11
_NEWTON_MAX_ITER = 60


@dataclass(frozen=True)
class TrainParams:
    """Train and simulation parameters (thesis 2.2, 2.4, 3.2, 3.3)."""

    mass_kg: float = 1_750_000.0
    """Train mass m in kg (thesis 3.3)."""
    mu: float = 0.0032
    """Rolling friction coefficient mu (thesis 3.3)."""
    cd: float = 0.8
    """Air drag coefficient C_d (thesis 3.3)."""
    area_m2: float = 12.5
    """Frontal cross-section A in m^2 (thesis 3.3)."""
    power_levels_kw: tuple[float, ...] = tuple(200.0 * i for i in range(9))
    """Engine power levels in kW: 9 equally spaced from 0 to 1600 (thesis 2.4)."""
    v_floor_mps: float = 0.1
    """Speed floor in m/s that keeps Eq. (17) finite (thesis 2.4)."""
    max_speed_kmh: float = 100.0
    """The train's own maximum speed in km/h; caps every route limit (our choice, not in the thesis)."""
    step_m: float = 50.0
    """Simulation step dS in metres (thesis 3.2)."""
    g_mps2: float = G_MPS2
    """Gravitational acceleration in m/s^2."""
    rho_kgm3: float = RHO_AIR_KGM3
    """Air density in kg/m^3."""

    def __post_init__(self) -> None:
        for name in ("mass_kg", "mu", "cd", "area_m2", "v_floor_mps", "max_speed_kmh", "step_m",
                     "g_mps2", "rho_kgm3"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"TrainParams.{name} must be a positive finite number, got {value!r}")
        levels = tuple(float(p) for p in self.power_levels_kw)
        if len(levels) < 2:
            raise ValueError("TrainParams.power_levels_kw needs at least two levels")
        if any(not math.isfinite(p) or p < 0 for p in levels):
            raise ValueError(f"TrainParams.power_levels_kw must be finite and >= 0, got {levels}")
        if any(b <= a for a, b in zip(levels, levels[1:])):
            raise ValueError(f"TrainParams.power_levels_kw must be strictly increasing, got {levels}")
        object.__setattr__(self, "power_levels_kw", levels)

    @property
    def power_levels_w(self) -> np.ndarray:
        """Power levels in W as a float array."""
        return np.asarray(self.power_levels_kw, dtype=float) * 1000.0

    @property
    def n_levels(self) -> int:
        return len(self.power_levels_kw)

    @property
    def max_speed_mps(self) -> float:
        return self.max_speed_kmh * KMH

    def step_args(self, mass_kg=None, mu=None, cd=None) -> tuple:
        """``(mass_kg, mu, cd, area_m2, v_floor_mps, g, rho)``: the train's constants in the order the step
        solvers take them (:func:`simulate_steps`, :func:`trainlib.reference.simulate_steps_ref`).

        ``mass_kg``, ``mu`` and ``cd`` replace the train's own (scalars or (B,) arrays: one per trip).
        """
        return (self.mass_kg if mass_kg is None else mass_kg, self.mu if mu is None else mu,
                self.cd if cd is None else cd, self.area_m2, self.v_floor_mps, self.g_mps2, self.rho_kgm3)

    def replace(self, **changes) -> "TrainParams":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["power_levels_kw"] = list(self.power_levels_kw)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TrainParams":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"TrainParams: unknown field(s) {sorted(unknown)}")
        d = dict(d)
        if "power_levels_kw" in d:
            d["power_levels_kw"] = tuple(d["power_levels_kw"])
        return cls(**d)


# ---------------------------------------------------------------------------
# Energy-balance residual and the plain numpy solver
# ---------------------------------------------------------------------------

def energy_residual_j(v0_mps, v1_mps, power_w, ds_m, dh_m, mass_kg, mu, cd, area_m2,
                      g=G_MPS2, rho=RHO_AIR_KGM3):
    """Residual of Eq. (10) in joules: ``dE_pot + dE_kin + W_fric + W_air - W_eng``.

    Zero at the exact exit speed of an untruncated, unstalled step.
    """
    v0, v1 = np.asarray(v0_mps, float), np.asarray(v1_mps, float)
    ds_diag = np.sqrt(np.square(ds_m) + np.square(dh_m))                 # Eq. (16)
    v_bar = 0.5 * (v0 + v1)
    w_eng = power_w * ds_diag / v_bar                                     # Eqs. (11), (17)
    e_pot = mass_kg * g * dh_m                                            # Eq. (12)
    e_kin = 0.5 * mass_kg * (v1 * v1 - v0 * v0)                           # Eq. (13)
    w_fric = mu * mass_kg * g * ds_diag                                   # Eq. (14)
    w_air = 0.5 * rho * cd * area_m2 * v_bar * v_bar * ds_diag            # Eq. (15)
    return e_pot + e_kin + w_fric + w_air - w_eng


def exit_speed_bracket(v0_mps, power_w, ds_m, dh_m, mass_kg, mu, g=G_MPS2):
    """An upper bound on the exit speed, from dropping the air term and using v0 + v1 >= v0.

    ``m v1^2 / 2 <= m v0^2 / 2 + 2 P dS_diag / v0 - m g (dh + mu dS_diag)``.
    """
    v0 = np.asarray(v0_mps, float)
    ds_diag = np.sqrt(np.square(ds_m) + np.square(dh_m))
    arg = v0 * v0 + 4.0 * power_w * ds_diag / (mass_kg * v0) - 2.0 * g * (dh_m + mu * ds_diag)
    return np.sqrt(np.maximum(arg, 0.0)) + 1.0


def exit_speed(v0_mps, power_w, ds_m, dh_m, vmax_mps, mass_kg, mu, cd, area_m2,
               v_floor_mps=0.1, g=G_MPS2, rho=RHO_AIR_KGM3):
    """Exit speed of one step by Eq. (10), vectorised over numpy arrays (plain reference path).

    All arguments broadcast.  Returns the exit speed in m/s after the floor and the
    speed-limit truncation.  A zero-length step returns ``v0`` unchanged.
    """
    v0, p, ds, dh, vmax, m, mu_, cd_, a_ = np.broadcast_arrays(
        *(np.asarray(x, float) for x in (v0_mps, power_w, ds_m, dh_m, vmax_mps, mass_kg, mu, cd, area_m2)))
    ds_diag = np.sqrt(ds * ds + dh * dh)
    k = rho * cd_ * a_ * ds_diag / 8.0
    c0 = m * g * (dh + mu_ * ds_diag) - 0.5 * m * v0 * v0
    two_p_ds = 2.0 * p * ds_diag

    def phi(v1):
        u = v0 + v1
        return c0 + 0.5 * m * v1 * v1 + k * u * u - two_p_ds / u

    def dphi(v1):
        u = v0 + v1
        return m * v1 + 2.0 * k * u + two_p_ds / (u * u)

    lo = np.full(v0.shape, float(v_floor_mps))
    stalled = phi(lo) >= 0.0
    hi = np.maximum(exit_speed_bracket(v0, p, ds, dh, m, mu_, g), lo + 1.0)
    v = np.clip(v0, lo, hi)
    for _ in range(_NEWTON_MAX_ITER):
        f = phi(v)
        neg = f < 0.0
        lo = np.where(neg, v, lo)
        hi = np.where(neg, hi, v)
        step = f / dphi(v)
        v_new = v - step
        outside = (v_new <= lo) | (v_new >= hi)
        v_new = np.where(outside, 0.5 * (lo + hi), v_new)
        done = np.abs(v_new - v) < _NEWTON_TOL_MPS
        v = v_new
        if np.all(done | stalled):
            break
    v = np.where(stalled, v_floor_mps, v)
    v = np.minimum(v, vmax)
    return np.where(ds_diag > 0.0, v, v0)


# ---------------------------------------------------------------------------
# Compiled batch kernels (the fast path)
# ---------------------------------------------------------------------------
# Per unit mass and multiplied by u = v0 + v1 > 0, the residual phi of the module
# docstring becomes the cubic
#
#     F(u) = ((a u - v0) u + c) u - q,   a = 1/2 + k/m,  c = g (dh + mu dS_diag),  q = 2 P dS_diag / m,
#
# with F'' = 6 a u - 2 v0 > 0 for u > v0 (a > 1/2): F is convex there and has a
# single root u* > v0 + v_floor unless the step stalls (F(v0 + v_floor) >= 0).
# By convexity, Newton's method from any start in the convex region with F' > 0
# lands at or above u* after one step and then decreases monotonically to u*;
# no bracket bookkeeping is needed.  Along a trip the start repeats the previous
# step's speed change, u = 2 v0 + (v0 - v_prev) (on the first step u = 2 v0, i.e.
# v1 = v0, whose Newton step is the linearised step); below v0 + v_floor it is
# raised to v0 + v_floor; if F' <= 0 there, the start is the upper bound of
# :func:`exit_speed_bracket`.  The iteration stops when the predicted
# remaining error F'' d^2 / (2 F') of the last Newton step d is below
# _TOL_U_MPS.  A root above the speed limit is not needed: F(v0 + vmax) <= 0
# means the exit speed truncates to vmax, detected before iterating.
#
# The batch kernel runs blocks of trips ("lanes") in lock-step with a
# branch-free, SIMD-vectorised step: one Halley step from the same start, then
# one Newton step; this certifies all but ~0.3 % of the steps of a real trip.
# Lanes whose result is not certified (predicted error above the tolerance,
# F' <= 0 at the start, a result below v0 + v_floor, or NaN) are redone by the
# scalar solver, so both paths return the same root to ~1e-13 m/s.  Single
# trips and small batches use the scalar solver directly (_serial_kernel).

_TOL_U_MPS = 1e-13
"""Predicted error of u = v0 + v1 after the last Newton step, m/s."""
_MAX_ITER = 200
_LANES_MAX = 64
"""Most trips per block of the lane kernel."""
_CHUNK_STEPS = 256
"""Steps per chunk of the lane kernel (inputs and outputs are staged per chunk)."""
_SERIAL_MAX_BATCH = 1
"""Batches up to this size use the scalar kernel (single trips); larger ones the lane kernel."""
_PARALLEL_MIN_WORK = 1 << 18
"""Trip-steps (B * K) from which the lane kernel runs on several threads (~2 ms of work)."""
_PARALLEL_FULL_FACTOR = 64
"""Full trajectories use the threads only from this many times _PARALLEL_MIN_WORK (~17 M trip-steps).
Writing the (B, K+1) rows out is ~40 % of a full run's CPU time and gains little from threads: on the
shared 2-core machine (load ~4) numba's threaded kernel (``parallel=True``, replaced since by Python
threads, see :func:`_run_threaded`) took 1.5x the wall time of the single-threaded one for the full
run of 256 default-route trips (94 vs 61 us per trip), the end state 1.15x (49 vs 42).
``bench/physics.py`` times both paths on every run (``batch_full_threaded_trip_s``)."""
_FASTMATH = {"contract"}
"""Only FMA contraction (about 10 % faster; results within ~1e-13 m/s of the plain path).  No
reassociation or no-NaN assumptions: the lane kernel relies on NaN comparisons being false."""


@numba.njit(cache=True, error_model="numpy", fastmath=_FASTMATH)
def _solve_u(v0, a, c, q, v_floor, vmax, u_start):
    """Root u = v0 + v1 of F (see above) by Newton from ``u_start`` (at least v0 + v_floor);
    -1.0 if the step stalls; v0 + vmax if v1 >= vmax."""
    uf = v0 + v_floor
    if ((a * uf - v0) * uf + c) * uf - q >= 0.0:
        return -1.0
    ut = v0 + vmax
    if ((a * ut - v0) * ut + c) * ut - q <= 0.0:
        return ut
    u = u_start
    if not u > uf:
        u = uf
    f1 = (3.0 * a * u - 2.0 * v0) * u + c
    if f1 <= 0.0:
        arg = v0 * v0 + 2.0 * q / v0 - 2.0 * c
        vh = math.sqrt(arg if arg > 0.0 else 0.0) + 1.0
        if vh < v_floor + 1.0:
            vh = v_floor + 1.0
        u = v0 + vh
        f1 = (3.0 * a * u - 2.0 * v0) * u + c
    for _ in range(_MAX_ITER):
        d = (((a * u - v0) * u + c) * u - q) / f1
        u -= d
        if d * d * (6.0 * a * (u + abs(d)) - 2.0 * v0) <= 2.0 * _TOL_U_MPS * f1:
            break
        f1 = (3.0 * a * u - 2.0 * v0) * u + c
    return u


@numba.njit(cache=True, error_model="numpy", fastmath=_FASTMATH)
def _serial_kernel(v0, power, ds, dh, vmax, mass, mu, cd, area, v_floor, g, rho, full,
                   out_v, out_t, out_e, fin_v, fin_t, fin_e, fin_vmin):
    """One trip after the other, scalar solver; inputs (1 or B, K); ``full`` fills out_* (B, K+1)."""
    n_batch = v0.shape[0]
    n_steps = power.shape[1]
    for b in range(n_batch):
        rp = b if power.shape[0] > 1 else 0
        rs = b if ds.shape[0] > 1 else 0
        rh = b if dh.shape[0] > 1 else 0
        rv = b if vmax.shape[0] > 1 else 0
        inv_m = 1.0 / mass[b]
        air = 0.125 * rho * cd[b] * area[b] * inv_m
        mu_b = mu[b]
        v = v0[b]
        v_prev = v
        t = 0.0
        e = 0.0
        vmin = v
        if full:
            out_v[b, 0] = v
            out_t[b, 0] = 0.0
            out_e[b, 0] = 0.0
        for j in range(n_steps):
            p = power[rp, j]
            dh_j = dh[rh, j]
            ds_j = ds[rs, j]
            dsd = math.sqrt(ds_j * ds_j + dh_j * dh_j)                   # Eq. (16)
            if dsd > 0.0:
                vm = vmax[rv, j]
                # start: the previous step's speed change repeated (u = 2 v + (v - v_prev))
                u = _solve_u(v, 0.5 + air * dsd, g * (dh_j + mu_b * dsd), 2.0 * p * dsd * inv_m, v_floor, vm,
                             3.0 * v - v_prev)
                v1 = v_floor if u < 0.0 else u - v
                if v1 > vm:
                    v1 = vm
                dt = 2.0 * dsd / (v + v1)                                # Eq. (17)
                v_prev = v
                v = v1
                t += dt
                e += p * dt
                if v < vmin:
                    vmin = v
            if full:
                out_v[b, j + 1] = v
                out_t[b, j + 1] = t
                out_e[b, j + 1] = e
        fin_v[b] = v
        fin_t[b] = t
        fin_e[b] = e
        fin_vmin[b] = vmin


@numba.njit(cache=True, error_model="numpy", fastmath=_FASTMATH)
def _lane_block(blk, lanes, v0, power, ds, dh, vmax, mass, mu, cd, area, v_floor, g, rho, full,
                out_v, out_t, out_e, fin_v, fin_t, fin_e, fin_vmin):
    """Block ``blk`` of ``lanes`` trips in lock-step, SIMD over the trips of the block."""
    n_batch = v0.shape[0]
    n_steps = power.shape[1]
    ch = _CHUNK_STEPS
    shared_dsd = ds.shape[0] == 1 and dh.shape[0] == 1
    b0 = blk * lanes
    nl = min(lanes, n_batch - b0)
    v_cur = np.empty(nl)
    v_prev = np.empty(nl)
    t_cur = np.zeros(nl)
    e_cur = np.zeros(nl)
    v_new = np.empty(nl)
    t_new = np.empty(nl)
    e_new = np.empty(nl)
    inv_m = np.empty(nl)
    air = np.empty(nl)
    mu_l = np.empty(nl)
    vmin = np.empty(nl)
    redo = np.zeros(nl)
    c_pw = np.empty((ch, nl))
    c_dh = np.empty((ch, nl))
    c_dsd = np.empty((ch, nl))
    c_vm = np.empty((ch, nl))
    c_v = np.empty((ch, nl))
    c_t = np.empty((ch, nl))
    c_e = np.empty((ch, nl))
    for l in range(nl):
        b = b0 + l
        v_cur[l] = v0[b]
        v_prev[l] = v0[b]
        vmin[l] = v0[b]
        inv_m[l] = 1.0 / mass[b]
        air[l] = 0.125 * rho * cd[b] * area[b] * inv_m[l]
        mu_l[l] = mu[b]
        if full:
            out_v[b, 0] = v0[b]
            out_t[b, 0] = 0.0
            out_e[b, 0] = 0.0
    for j0 in range(0, n_steps, ch):
        nc = min(ch, n_steps - j0)
        # stage the chunk's inputs as (step, lane): shared rows broadcast along the lanes,
        # per-trip rows read contiguously trip by trip
        if shared_dsd:
            for jj in range(nc):
                x = ds[0, j0 + jj]
                y = dh[0, j0 + jj]
                s = math.sqrt(x * x + y * y)                         # Eq. (16)
                for l in range(nl):
                    c_dsd[jj, l] = s
                    c_dh[jj, l] = y
        else:
            for l in range(nl):
                rs = b0 + l if ds.shape[0] > 1 else 0
                rh = b0 + l if dh.shape[0] > 1 else 0
                for jj in range(nc):
                    x = ds[rs, j0 + jj]
                    y = dh[rh, j0 + jj]
                    c_dh[jj, l] = y
                    c_dsd[jj, l] = math.sqrt(x * x + y * y)
        if power.shape[0] == 1:
            for jj in range(nc):
                x = power[0, j0 + jj]
                for l in range(nl):
                    c_pw[jj, l] = x
        else:
            for l in range(nl):
                for jj in range(nc):
                    c_pw[jj, l] = power[b0 + l, j0 + jj]
        if vmax.shape[0] == 1:
            for jj in range(nc):
                x = vmax[0, j0 + jj]
                for l in range(nl):
                    c_vm[jj, l] = x
        else:
            for l in range(nl):
                for jj in range(nc):
                    c_vm[jj, l] = vmax[b0 + l, j0 + jj]
        for jj in range(nc):
            # branch-free step of all lanes (SIMD-vectorised by LLVM)
            for l in range(nl):
                v = v_cur[l]
                dsd = c_dsd[jj, l]
                p = c_pw[jj, l]
                vm = c_vm[jj, l]
                a = 0.5 + air[l] * dsd
                c = g * (c_dh[jj, l] + mu_l[l] * dsd)
                q = 2.0 * p * dsd * inv_m[l]
                uf = v + v_floor
                stall = ((a * uf - v) * uf + c) * uf - q >= 0.0
                ut = v + vm
                trunc = ((a * ut - v) * ut + c) * ut - q <= 0.0
                u = 3.0 * v - v_prev[l]                  # repeat the previous step's speed change
                u = u if u > uf else uf
                f = ((a * u - v) * u + c) * u - q
                f1 = (3.0 * a * u - 2.0 * v) * u + c
                good = f1 > 0.0
                u -= 2.0 * f * f1 / (2.0 * f1 * f1 - f * (6.0 * a * u - 2.0 * v))   # one Halley step
                f1 = (3.0 * a * u - 2.0 * v) * u + c
                d = (((a * u - v) * u + c) * u - q) / f1                        # one Newton step
                u -= d
                conv = good & (u > uf) & (d * d * (6.0 * a * (u + abs(d)) - 2.0 * v)
                                          <= 2.0 * _TOL_U_MPS * f1)
                v1 = v_floor if stall else (vm if trunc else u - v)
                v1 = v1 if v1 < vm else vm
                v1 = v1 if dsd > 0.0 else v
                redo[l] = 0.0 if (stall | trunc | conv | (dsd <= 0.0)) else 1.0
                dt = 2.0 * dsd / (v + v1)                                    # Eq. (17)
                t = t_cur[l] + dt
                e = e_cur[l] + p * dt
                v_new[l] = v1
                t_new[l] = t
                e_new[l] = e
                c_v[jj, l] = v1
                c_t[jj, l] = t
                c_e[jj, l] = e
            # lanes the fixed iteration did not certify: the scalar solver (rare)
            for l in range(nl):
                if redo[l] != 0.0:
                    v = v_cur[l]
                    dsd = c_dsd[jj, l]
                    p = c_pw[jj, l]
                    vm = c_vm[jj, l]
                    u = _solve_u(v, 0.5 + air[l] * dsd, g * (c_dh[jj, l] + mu_l[l] * dsd),
                                 2.0 * p * dsd * inv_m[l], v_floor, vm, 2.0 * v)
                    v1 = v_floor if u < 0.0 else u - v
                    if v1 > vm:
                        v1 = vm
                    dt = 2.0 * dsd / (v + v1)
                    v_new[l] = v1
                    t_new[l] = t_cur[l] + dt
                    e_new[l] = e_cur[l] + p * dt
                    c_v[jj, l] = v1
                    c_t[jj, l] = t_new[l]
                    c_e[jj, l] = e_new[l]
            if not full:
                for l in range(nl):
                    x = v_new[l]
                    vmin[l] = x if x < vmin[l] else vmin[l]
            v_prev, v_cur, v_new = v_cur, v_new, v_prev
            t_cur, t_new = t_new, t_cur
            e_cur, e_new = e_new, e_cur
        if full:                                     # write the chunk out, each trip's row contiguously
            for l in range(nl):
                b = b0 + l
                m = vmin[l]
                for jj in range(nc):
                    x = c_v[jj, l]
                    if x < m:
                        m = x
                    out_v[b, j0 + jj + 1] = x
                    out_t[b, j0 + jj + 1] = c_t[jj, l]
                    out_e[b, j0 + jj + 1] = c_e[jj, l]
                vmin[l] = m
    for l in range(nl):
        b = b0 + l
        fin_v[b] = v_cur[l]
        fin_t[b] = t_cur[l]
        fin_e[b] = e_cur[l]
        fin_vmin[b] = vmin[l]


@numba.njit(cache=True, error_model="numpy", fastmath=_FASTMATH, nogil=True)
def _lanes_kernel(v0, power, ds, dh, vmax, mass, mu, cd, area, v_floor, g, rho, lanes, full, blk_start, blk_stop,
                  out_v, out_t, out_e, fin_v, fin_t, fin_e, fin_vmin):
    """Blocks ``blk_start <= blk < blk_stop`` of ``lanes`` trips, one after the other, without the GIL
    (so that Python threads can run disjoint block ranges at once)."""
    for blk in range(blk_start, blk_stop):
        _lane_block(blk, lanes, v0, power, ds, dh, vmax, mass, mu, cd, area, v_floor, g, rho, full,
                    out_v, out_t, out_e, fin_v, fin_t, fin_e, fin_vmin)


_POOL: list = []
"""The lazily started thread pool of the threaded lane path (one per process; a forked child,
which inherits the pool but not its threads, starts its own)."""
os.register_at_fork(after_in_child=_POOL.clear)


def _num_threads() -> int:
    """Threads of the lane path: numba's setting (``NUMBA_NUM_THREADS``, default: the CPU count)."""
    return int(numba.config.NUMBA_NUM_THREADS)


def _run_threaded(n_blocks: int, threads: int, call) -> None:
    """``call(start, stop)`` on ``threads`` contiguous block ranges at once (the kernel drops the GIL).

    Python threads instead of numba's ``parallel=True``: the same machine code runs on every
    thread, so there is no second, parallel compilation of the kernel per process (~12 s cold)."""
    if not _POOL:
        from concurrent.futures import ThreadPoolExecutor
        _POOL.append(ThreadPoolExecutor(max_workers=threads, thread_name_prefix="trainlib-lanes"))
    edges = np.linspace(0, n_blocks, threads + 1).round().astype(np.int64)
    jobs = [_POOL[0].submit(call, int(a), int(b)) for a, b in zip(edges[:-1], edges[1:]) if b > a]
    for job in jobs:
        job.result()


def _lane_width(n_batch: int, threads: int) -> int:
    """Trips per block: enough blocks for every thread, at most _LANES_MAX trips each."""
    return int(min(_LANES_MAX, max(1, -(-n_batch // max(1, threads)))))


def _call_kernel(args, v_floor, g, rho, full, out, fin):
    """Dispatch: scalar kernel for tiny batches; lane kernel, threaded only for big batches.

    Handing work to threads costs little on an idle machine but up to a scheduler time slice
    (~10 ms) when the cores are busy with other processes, so only work of at least
    _PARALLEL_MIN_WORK trip-steps (times _PARALLEL_FULL_FACTOR for full trajectories) uses
    the threads.  Blocks are independent, so every path gives the same bits.
    """
    n_batch, n_steps = args[0].shape[0], args[1].shape[1]
    threads = _num_threads()
    min_work = _PARALLEL_MIN_WORK * (_PARALLEL_FULL_FACTOR if full else 1)
    if n_batch <= _SERIAL_MAX_BATCH:
        _serial_kernel(*args, v_floor, g, rho, full, *out, *fin)
        return
    threaded = threads > 1 and n_batch * n_steps >= min_work and n_batch >= 2 * threads
    lanes = _lane_width(n_batch, threads if threaded else 1)
    n_blocks = -(-n_batch // lanes)

    def call(start, stop):
        _lanes_kernel(*args, v_floor, g, rho, lanes, full, start, stop, *out, *fin)

    if threaded:
        _run_threaded(n_blocks, threads, call)
    else:
        call(0, n_blocks)


def _simulate_kernel(v0, power, ds, dh, vmax, mass, mu, cd, area, v_floor, g, rho, out_v, out_t, out_e):
    """Fill out_v, out_t, out_e (B, K+1) for inputs from :func:`_prepare` (serial or lane kernel)."""
    fin = tuple(np.empty(v0.shape[0]) for _ in range(4))
    _call_kernel((v0, power, ds, dh, vmax, mass, mu, cd, area), v_floor, g, rho, True,
                 (out_v, out_t, out_e), fin)


def _simulate_final_kernel(v0, power, ds, dh, vmax, mass, mu, cd, area, v_floor, g, rho,
                           out_v, out_t, out_e, out_vmin):
    """Fill the end state (B,) for inputs from :func:`_prepare` (serial or lane kernel)."""
    dummy = np.empty((1, 1))
    _call_kernel((v0, power, ds, dh, vmax, mass, mu, cd, area), v_floor, g, rho, False,
                 (dummy, dummy, dummy), (out_v, out_t, out_e, out_vmin))


@dataclass(frozen=True, eq=False)
class StepResult:
    """Trajectories of a batch over K steps: arrays of shape (B, K+1), cumulative from 0."""

    v_mps: np.ndarray
    t_s: np.ndarray
    energy_j: np.ndarray


@dataclass(frozen=True, eq=False)
class FinalState:
    """End state of a batch after K steps: arrays of shape (B,)."""

    v_mps: np.ndarray
    t_s: np.ndarray
    energy_j: np.ndarray
    v_min_mps: np.ndarray
    """Lowest speed reached over the steps (exit speeds and the start speed)."""


def _c_writable(a: np.ndarray, shape) -> np.ndarray:
    """``a`` broadcast to ``shape`` as a C-contiguous, writable float array (one compiled kernel type)."""
    if a.shape != tuple(shape):
        a = np.broadcast_to(a, shape)
    a = np.ascontiguousarray(a, dtype=float)
    return a if a.flags.writeable else a.copy()


def _prepare(v0_mps, power_w, ds_m, dh_m, vmax_mps, mass_kg, mu, cd, area_m2):
    """Validate and shape the inputs: v0 and train parameters (B,); power (B, K) (callers read B and
    K from it); ds, dh and vmax (1, K) when shared by all trips (not copied B times) or (B, K).

    Called for every kernel run (the environments make several a step), so it does the checks of
    :func:`numpy.broadcast_shapes` and ``min`` by hand on the few arrays it is given.
    """
    power = np.asarray(power_w, float)
    ds = np.asarray(ds_m, float)
    dh = np.asarray(dh_m, float)
    vmax = np.asarray(vmax_mps, float)
    v0 = np.asarray(v0_mps, float)
    per = [np.asarray(x, float) for x in (mass_kg, mu, cd, area_m2)]
    steps_in = (power, ds, dh, vmax)
    n_steps = max(a.shape[-1] if a.ndim else 1 for a in steps_in)
    # the batch size B: every per-trip input (B,) or scalar, every (B, K) input's rows, 1 or B
    sizes = set()
    for a in (v0, *per):
        if a.ndim > 1:
            raise ValueError(f"batch arrays must be 1-D (B,), got shape {a.shape}")
        if a.ndim == 1 and a.shape[0] != 1:
            sizes.add(a.shape[0])
    for a in steps_in:
        if a.ndim > 2:
            raise ValueError(f"batch arrays must be 1-D (B,), got shape {a.shape[:-1]}")
        if a.ndim == 2 and a.shape[0] != 1:
            sizes.add(a.shape[0])
    if len(sizes) > 1:
        raise ValueError(f"batch sizes {sorted(sizes)} do not broadcast to one batch (B,)")
    n_batch = sizes.pop() if sizes else 1
    full = (n_batch, n_steps)

    def vec(a):
        if a.shape == (n_batch,):
            return a if a.flags.c_contiguous and a.flags.writeable else a.copy()
        return np.full(n_batch, a.reshape(-1)[0])             # a scalar or (1,): one value for every trip

    def mat(a, name, shared_ok=True):
        if a.ndim < 2:
            a = a.reshape(1, -1)
        rows = 1 if shared_ok and a.shape[0] == 1 else n_batch
        try:
            return _c_writable(a, (rows, n_steps))
        except ValueError as exc:
            raise ValueError(f"{name} of shape {a.shape} does not broadcast to (B, K) = {full}") from exc

    out = (vec(v0), mat(power, "power_w", shared_ok=False), mat(ds, "ds_m"), mat(dh, "dh_m"), mat(vmax, "vmax_mps"),
           *(vec(p) for p in per))
    if out[0].size and not (out[0].min() > 0 and np.isfinite(out[0].max())):
        raise ValueError("start speed v0_mps must be positive and finite")
    lows = {}
    for name, arr in zip(("power_w", "ds_m", "dh_m", "vmax_mps", "mass_kg", "mu", "cd", "area_m2"), out[1:]):
        lows[name] = arr.min() if arr.size else 0.0                      # one pass; NaN propagates
        if lows[name] != lows[name]:
            raise ValueError(f"{name} contains NaN")
    if lows["power_w"] < 0 or lows["ds_m"] < 0 or (out[4].size and lows["vmax_mps"] <= 0):
        raise ValueError("power_w and ds_m must be >= 0 and vmax_mps > 0")
    return out


def simulate_steps(v0_mps, power_w, ds_m, dh_m, vmax_mps, mass_kg, mu, cd, area_m2,
                   v_floor_mps=0.1, g=G_MPS2, rho=RHO_AIR_KGM3) -> StepResult:
    """Advance a batch of B trips through K steps in lock-step (compiled fast path).

    ``v0_mps`` and the train parameters are scalars or (B,); ``power_w``, ``ds_m``,
    ``dh_m`` and ``vmax_mps`` are (K,) shared by all trips or (B, K).  Zero-length
    steps are no-ops, so ragged batches can be padded with ``ds_m = 0``.
    Returns cumulative time (s) and engine energy (J, Eq. 17) along every trip.
    """
    args = _prepare(v0_mps, power_w, ds_m, dh_m, vmax_mps, mass_kg, mu, cd, area_m2)
    n_batch, n_steps = args[1].shape
    out_v = np.empty((n_batch, n_steps + 1))
    out_t = np.empty_like(out_v)
    out_e = np.empty_like(out_v)
    _simulate_kernel(*args, float(v_floor_mps), float(g), float(rho), out_v, out_t, out_e)
    return StepResult(out_v, out_t, out_e)


def simulate_steps_final(v0_mps, power_w, ds_m, dh_m, vmax_mps, mass_kg, mu, cd, area_m2,
                         v_floor_mps=0.1, g=G_MPS2, rho=RHO_AIR_KGM3) -> FinalState:
    """Like :func:`simulate_steps` but keeps only the end state (less memory for big batches)."""
    args = _prepare(v0_mps, power_w, ds_m, dh_m, vmax_mps, mass_kg, mu, cd, area_m2)
    n_batch = args[1].shape[0]
    out = [np.empty(n_batch) for _ in range(4)]
    _simulate_final_kernel(*args, float(v_floor_mps), float(g), float(rho), *out)
    return FinalState(*out)


def simulate(v0_mps, power_w, ds_m, dh_m, vmax_mps, params: TrainParams, *, mass_kg=None, mu=None, cd=None,
             final: bool = False) -> StepResult | FinalState:
    """Advance a batch of trips of the train ``params`` through K steps (the compiled kernels, Eqs. 10-17).

    The one entry of the science modules: ``v0_mps`` is a scalar or (B,); ``power_w`` (K,) or (B, K);
    ``ds_m``, ``dh_m`` and ``vmax_mps`` (K,) shared by all trips or (B, K) (e.g. a segment's slice of
    ``route.steps(...)`` and the limits capped at ``params.max_speed_mps``).  ``mass_kg``, ``mu`` and
    ``cd`` replace the train's own, as scalars or one per trip (B,) (a mass study, a calibration grid).
    Returns the trajectories (:class:`StepResult`), or with ``final`` only the end state
    (:class:`FinalState`, less memory).  :func:`simulate_steps` / :func:`simulate_steps_final` are the
    same kernels with every constant passed explicitly (what the tests compare with the scipy reference).
    """
    run = simulate_steps_final if final else simulate_steps
    return run(v0_mps, power_w, ds_m, dh_m, vmax_mps, *params.step_args(mass_kg, mu, cd))


def balancing_speed_flat_mps(power_w, mass_kg, mu, cd, area_m2, g=G_MPS2, rho=RHO_AIR_KGM3):
    """Steady speed on level track: ``P = (mu m g + rho C_d A v^2 / 2) v`` (analytic, Cardano).

    The depressed cubic ``v^3 + p v - q = 0`` with p, q > 0 has one real root.
    """
    a = 0.5 * rho * cd * area_m2
    p = mu * mass_kg * g / a
    q = np.asarray(power_w, float) / a
    disc = np.sqrt(q * q / 4.0 + p ** 3 / 27.0)
    return np.cbrt(q / 2.0 + disc) + np.cbrt(q / 2.0 - disc)


# ---------------------------------------------------------------------------
# Trips on a route
# ---------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Trip:
    """One simulated trip: per point (K+1,) and per step (K,) arrays."""

    x_m: np.ndarray
    v_mps: np.ndarray
    t_s: np.ndarray
    energy_j: np.ndarray
    power_w: np.ndarray
    """Engine power on each step (K,)."""
    speed_limit_mps: np.ndarray
    """Speed limit applied on each step (K,), the train's maximum included."""
    elevation_m: np.ndarray
    t_max_s: float | None = None
    start_speed_mps: float = 0.1
    meta: dict = field(default_factory=dict)
    v_floor_mps: float = 0.1
    """The simulation's speed floor (``TrainParams.v_floor_mps``): a step that cannot move the train ends at it."""

    @property
    def floor_m(self) -> float:
        """Distance over steps that end at the speed floor: the train stalls there (the floor is the thesis's
        numerical device against a zero speed, not a way to drive; 0 for a trip that never stalls)."""
        at_floor = self.v_mps[1:] <= self.v_floor_mps * (1.0 + 1e-12)
        return float(np.diff(self.x_m)[at_floor].sum()) if at_floor.any() else 0.0

    @property
    def arrival_s(self) -> float:
        return float(self.t_s[-1])

    @property
    def energy_kwh(self) -> float:
        return float(self.energy_j[-1]) / 3.6e6

    @property
    def late_s(self) -> float | None:
        return None if self.t_max_s is None else self.arrival_s - self.t_max_s

    @property
    def v_min_mps(self) -> float:
        return float(self.v_mps.min())

    def summary(self) -> dict:
        """JSON-able summary: arrival s, lateness s, energy kWh, start speed."""
        out = {
            "arrival_s": round(self.arrival_s, 3),
            "late_s": None if self.t_max_s is None else round(self.late_s, 3),
            "energy_kwh": round(self.energy_kwh, 4),
            "start_speed_mps": self.start_speed_mps,
            "end_speed_mps": round(float(self.v_mps[-1]), 4),
            "min_speed_mps": round(self.v_min_mps, 4),
            "length_m": float(self.x_m[-1] - self.x_m[0]),
            "floor_m": round(self.floor_m, 3),
        }
        out.update(self.meta)
        return out

    def to_json(self) -> str:
        return json.dumps(self.summary())


def step_power_w(steps, schedule_w) -> np.ndarray:
    """Per-step power from a scalar, a per-step array (K,), or per-segment levels.

    ``steps`` is a :class:`trainlib.route.Steps`; per-segment levels need as many
    entries as ``steps`` has segments.
    """
    sched = np.asarray(schedule_w, float)
    if sched.ndim == 0:
        return np.full(steps.n_steps, float(sched))
    if sched.shape[-1] == steps.n_steps:
        return sched
    if sched.shape[-1] == steps.n_segments:
        return sched[..., steps.segment_index]
    raise ValueError(f"power schedule has {sched.shape[-1]} entries; expected 1, {steps.n_steps} "
                     f"(steps) or {steps.n_segments} (segments)")


def simulate_trip(route, schedule_w, params: TrainParams | None = None, v0_mps: float | None = None,
                  t_max_s: float | None = None, boundaries_m=None, mass_kg: float | None = None) -> Trip:
    """Simulate one trip over ``route`` at a power schedule in W.

    ``schedule_w``: a constant, one value per route step, or one per segment of
    ``boundaries_m`` (segment edges including 0 and the route length).
    ``v0_mps`` defaults to the floor speed (a standing start).
    """
    params = params or TrainParams()
    steps = route.steps(boundaries_m)
    power = step_power_w(steps, schedule_w)
    if power.ndim != 1:
        raise ValueError("simulate_trip takes one schedule; use simulate_batch for many")
    v0 = params.v_floor_mps if v0_mps is None else float(v0_mps)
    vmax = np.minimum(steps.vmax_mps, params.max_speed_mps)
    res = simulate(v0, power, steps.ds_m, steps.dh_m, vmax, params, mass_kg=mass_kg)
    return Trip(x_m=steps.x_m, v_mps=res.v_mps[0], t_s=res.t_s[0], energy_j=res.energy_j[0],
                power_w=power, speed_limit_mps=vmax, elevation_m=steps.elevation_m,
                t_max_s=t_max_s, start_speed_mps=v0, v_floor_mps=params.v_floor_mps)


def simulate_batch(route, schedules_w, params: TrainParams | None = None, v0_mps=None,
                   boundaries_m=None, mass_kg=None) -> StepResult:
    """Simulate B trips in lock-step: ``schedules_w`` is (B, K) per step or (B, n) per segment.

    ``mass_kg`` may be (B,) for trips of different masses.  Returns a :class:`StepResult`.
    """
    params = params or TrainParams()
    steps = route.steps(boundaries_m)
    power = np.atleast_2d(step_power_w(steps, schedules_w))
    v0 = params.v_floor_mps if v0_mps is None else v0_mps
    vmax = np.minimum(steps.vmax_mps, params.max_speed_mps)
    return simulate(v0, power, steps.ds_m, steps.dh_m, vmax, params, mass_kg=mass_kg)


def check_t_max(t_max_s: float, route=None, params: TrainParams | None = None, mass_kg: float | None = None,
                boundaries_m=None, what: str = "--t-max") -> float:
    """t_max must be positive and finite and (with a route) not below the fastest trip: full power throughout.

    A ``ValueError`` naming ``what`` (the option or config field) otherwise; returns ``t_max_s`` as a float.
    """
    if not (isinstance(t_max_s, (int, float)) and math.isfinite(t_max_s) and t_max_s > 0):
        raise ValueError(f"{what} must be a positive finite number of seconds, got {t_max_s!r}")
    if route is not None:
        params = params or TrainParams()
        fast = simulate_trip(route, params.power_levels_w[-1], params, t_max_s=t_max_s, mass_kg=mass_kg,
                             boundaries_m=boundaries_m)
        if fast.arrival_s > t_max_s:
            raise ValueError(f"{what} {t_max_s:g} s is below the fastest trip on {route.name}: full power "
                             f"({params.power_levels_kw[-1]:g} kW) throughout arrives at {fast.arrival_s:.1f} s; "
                             f"no schedule can be on time")
    return float(t_max_s)
