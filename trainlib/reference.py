"""Reference train physics the thesis's way: a scipy root solve of Eq. (10) per step.

This module is deliberately plain and independent of the fast path in
:mod:`trainlib.physics`: it writes the energy balance term by term from the
thesis (Eqs. 10-17), solves each step with :func:`scipy.optimize.brentq` and
advances a trip with a Python loop.  It exists to check the compiled kernel
(tests require agreement within 1e-6 m/s) and to time it (``bench/physics.py``).

Solver and why
--------------
For a step of horizontal length dS and height change dh the exit speed v1 is
the root of the residual

    r(v1) = m g dh + m (v1^2 - v0^2) / 2 + mu m g dS_diag
            + rho C_d A vbar^2 dS_diag / 2 - P dS_diag / vbar,   vbar = (v0 + v1) / 2

(Eqs. 10-16, ``dS_diag = sqrt(dS^2 + dh^2)``).  Every term but the engine work
grows with v1 and the engine work falls, so r is strictly increasing for
v1 > 0 and has at most one root.  We use Brent's method (``brentq``) because it
is the standard derivative-free bracketing root finder: once a sign change is
known it cannot fail or leave the bracket, which makes it a trustworthy
reference for the safeguarded Newton of the fast path.  The bracket is proven:

* lower end ``v_floor`` (0.1 m/s, thesis 2.4).  If ``r(v_floor) >= 0`` the
  train cannot keep the floor speed over the step: it *stalls* at the floor;
* upper end ``v_hi = sqrt(max(v0^2 + 4 P dS_diag / (m v0) - 2 g (dh + mu dS_diag), 0)) + 1``,
  at least ``v_floor + 1``.  Dropping the (non-negative) air term and using
  ``vbar > v0 / 2`` gives ``r(v1) > m (v1^2 - v_hi'^2) / 2`` with ``v_hi'^2`` the
  argument of the square root, so ``r(v_hi) > 0``.

A root above the step's speed limit is truncated to the limit; the engine
energy still counts as ``P dt`` with ``dt = 2 dS_diag / (v0 + v1)`` from the
truncated exit speed (Eq. 17; thesis 2.4, "excess power becomes effectively
wasted").  A zero-length step leaves the speed unchanged and takes no time.
These rules match :func:`trainlib.physics.exit_speed` exactly.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.optimize import brentq

from .physics import G_MPS2, RHO_AIR_KGM3, StepResult, TrainParams, Trip, step_power_w

XTOL_MPS = 1e-12
"""Absolute tolerance of the Brent solve in m/s."""
RTOL = 4.0 * np.finfo(float).eps
"""Relative tolerance of the Brent solve (scipy's smallest allowed)."""


def residual_j(v1_mps: float, v0_mps: float, power_w: float, ds_m: float, dh_m: float,
               mass_kg: float, mu: float, cd: float, area_m2: float,
               g: float = G_MPS2, rho: float = RHO_AIR_KGM3) -> float:
    """Energy balance of Eq. (10) in joules, ``dE_pot + dE_kin + W_fric + W_air - W_eng``, for scalars."""
    ds_diag = math.hypot(ds_m, dh_m)                                     # Eq. (16)
    v_bar = 0.5 * (v0_mps + v1_mps)                                      # thesis 2.2, average speed
    w_eng = power_w * ds_diag / v_bar                                    # Eqs. (11), (17)
    e_pot = mass_kg * g * dh_m                                           # Eq. (12)
    e_kin = 0.5 * mass_kg * (v1_mps * v1_mps - v0_mps * v0_mps)          # Eq. (13)
    w_fric = mu * mass_kg * g * ds_diag                                  # Eq. (14)
    w_air = 0.5 * rho * cd * area_m2 * v_bar * v_bar * ds_diag           # Eq. (15)
    return e_pot + e_kin + w_fric + w_air - w_eng


def upper_bracket_mps(v0_mps: float, power_w: float, ds_m: float, dh_m: float, mass_kg: float,
                      mu: float, g: float = G_MPS2, v_floor_mps: float = 0.1) -> float:
    """A speed where the residual is provably positive (see the module docstring)."""
    ds_diag = math.hypot(ds_m, dh_m)
    arg = v0_mps * v0_mps + 4.0 * power_w * ds_diag / (mass_kg * v0_mps) - 2.0 * g * (dh_m + mu * ds_diag)
    return max(math.sqrt(max(arg, 0.0)) + 1.0, v_floor_mps + 1.0)


def exit_speed_ref(v0_mps, power_w, ds_m, dh_m, vmax_mps, mass_kg, mu, cd, area_m2,
                   v_floor_mps=0.1, g=G_MPS2, rho=RHO_AIR_KGM3) -> float:
    """Exit speed of one step (scalars) by a Brent root solve of Eq. (10), then floor and truncation."""
    v0, p, ds, dh = float(v0_mps), float(power_w), float(ds_m), float(dh_m)
    args = (v0, p, ds, dh, float(mass_kg), float(mu), float(cd), float(area_m2), float(g), float(rho))
    if math.hypot(ds, dh) <= 0.0:
        return v0
    lo = float(v_floor_mps)
    if residual_j(lo, *args) >= 0.0:
        v1 = lo                                                          # stall at the floor (thesis 2.4)
    else:
        hi = upper_bracket_mps(v0, p, ds, dh, float(mass_kg), float(mu), float(g), lo)
        v1 = brentq(residual_j, lo, hi, args=args, xtol=XTOL_MPS, rtol=RTOL, maxiter=200)
    return min(v1, float(vmax_mps))                                      # truncation at the limit


def simulate_steps_ref(v0_mps, power_w, ds_m, dh_m, vmax_mps, mass_kg, mu, cd, area_m2,
                       v_floor_mps=0.1, g=G_MPS2, rho=RHO_AIR_KGM3) -> StepResult:
    """One trip over K steps, a Python loop of :func:`exit_speed_ref` calls.

    ``power_w``, ``ds_m``, ``dh_m`` and ``vmax_mps`` are scalars or (K,).  Returns a
    :class:`trainlib.physics.StepResult` with arrays of shape (1, K+1): speed,
    cumulative time ``sum 2 dS_diag / (v0 + v1)`` and cumulative engine energy
    ``sum P dt`` (Eq. 17).
    """
    p, ds, dh, vmax = np.broadcast_arrays(*(np.atleast_1d(np.asarray(a, float))
                                           for a in (power_w, ds_m, dh_m, vmax_mps)))
    n = p.size
    v = np.empty(n + 1)
    t = np.zeros(n + 1)
    e = np.zeros(n + 1)
    v[0] = float(v0_mps)
    for j in range(n):
        v1 = exit_speed_ref(v[j], p[j], ds[j], dh[j], vmax[j], mass_kg, mu, cd, area_m2, v_floor_mps, g, rho)
        dt = 2.0 * math.hypot(ds[j], dh[j]) / (v[j] + v1)                # Eq. (17): dS_diag / vbar
        v[j + 1] = v1
        t[j + 1] = t[j] + dt
        e[j + 1] = e[j] + p[j] * dt
    return StepResult(v[None, :], t[None, :], e[None, :])


def simulate_trip_ref(route, power_w, params: TrainParams | None = None, v0_mps: float | None = None,
                      t_max_s: float | None = None, boundaries_m=None) -> Trip:
    """Reference counterpart of :func:`trainlib.physics.simulate_trip` (one schedule, one trip).

    ``power_w`` is a constant, one value per step, or one per segment of ``boundaries_m``.
    """
    params = params or TrainParams()
    steps = route.steps(boundaries_m)
    power = step_power_w(steps, power_w)
    if power.ndim != 1:
        raise ValueError("simulate_trip_ref takes one schedule (a scalar or a 1-D array)")
    v0 = params.v_floor_mps if v0_mps is None else float(v0_mps)
    vmax = np.minimum(steps.vmax_mps, params.max_speed_mps)
    res = simulate_steps_ref(v0, power, steps.ds_m, steps.dh_m, vmax, *params.step_args())
    return Trip(x_m=steps.x_m, v_mps=res.v_mps[0], t_s=res.t_s[0], energy_j=res.energy_j[0],
                power_w=power, speed_limit_mps=vmax, elevation_m=steps.elevation_m,
                t_max_s=t_max_s, start_speed_mps=v0, meta={"solver": "scipy.optimize.brentq"})
