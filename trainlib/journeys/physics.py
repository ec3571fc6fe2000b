"""The journey step model: traction, coasting, regenerative and pneumatic braking, with limits.

Step k runs s_k -> s_{k+1} (length ds_k, grade g_k, limit vlim_k capped by the train's max speed)
with one constant control: traction Ft >= 0 or braking B >= 0 (regenerative Fr first, within its
limits when regen is on, pneumatic Fp = B - Fr for the rest). The work balance, resistance at the
mean speed vbar = (v0 + v1) / 2 (the journeys contract; the reference solver's dynamics, ms-eetc =
Kouzoupis, Pendharkar, Corman, Transp. Res. C 2023; trains from TTOBench, Oper. Res. Forum 4:67, 2023):

    0.5 m_e (v1^2 - v0^2) = (Ft - Fr - Fp - R(vbar) - m g g_k) ds_k,     R(v) = r0 + r1 v + r2 v^2   (S1)
    dt_k = 2 ds_k / (v0 + v1),   a_k = (v1^2 - v0^2) / (2 ds_k)                                       (S2)
    Ft <= min(F_t_max, P_t_max / vhi),  Fr <= min(F_r_max, P_r_max / vhi),  Fp <= F_p_max,
    -max_decel <= a_k <= max_accel,  v0, v1 <= vlim_k,   vhi = max(v0, v1)                             (S3)
    E = Ft ds / eta_t - eta_r Fr ds + P_aux dt   (drawn from the supply; pneumatic work reported apart) (S4)
    Ft ds = m g g_k ds + 0.5 m_e (v1^2 - v0^2) + R(vbar) ds + Fr ds + Fp ds   (the balance)           (S5)

Given v0 and the control, (S1) is a quadratic in v1 (:func:`step_exit_speed`); given v0 and v1 the
net force is explicit (:func:`trajectory_from_speeds`). :func:`simulate_controls` runs batches of
control sequences through a compiled kernel (numba), :func:`simulate_controls_reference` the same in a
plain Python loop. :func:`minimum_running_time` is the full-power-then-braking envelope.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np
import pandas as pd

from ..physics import G_MPS2
from .course import Course
from .trains import TrainModel

LIMIT_TOL = 1e-6
"""Tolerance of every limit check (S3): relative, plus the same absolute amount (N, m/s, m/s^2)."""
J_PER_KWH = 3.6e6
_BISECT_ITER = 200
_STOP_TOL = 1e-12
"""(S1) with v1 = 0 short of zero by this fraction of its force terms (rounding) is a stop at the node."""


# ---------------------------------------------------------------------------------------------
# the step (S1)


def step_exit_speed(v0_mps, force_n, ds_m, grade, train: TrainModel):
    """Exit speed v1 of (S1) for an applied force ``force_n`` = Ft - B (vectorised, broadcasts).

    a v1^2 + b v1 + c = 0 with a = m_e / (2 ds) + r2 / 4, b = (r1 + r2 v0) / 2,
    c = r0 + r1 v0 / 2 + r2 v0^2 / 4 + m g grade - force - m_e v0^2 / (2 ds); the root >= 0, taken as
    c / q with q = -(b + sqrt(b^2 - 4 a c)) / 2 (no cancellation). NaN where the train stops inside
    the step (no root >= 0); a residual c within _STOP_TOL of its terms is a stop at the node (v1 = 0).
    """
    v0, f, ds, gr = (np.asarray(x, float) for x in (v0_mps, force_n, ds_m, grade))
    me = train.effective_mass_kg
    a = 0.5 * me / ds + 0.25 * train.r2_n_per_mps2
    b = 0.5 * (train.r1_n_per_mps + train.r2_n_per_mps2 * v0)
    c = (train.r0_n + (0.5 * train.r1_n_per_mps + 0.25 * train.r2_n_per_mps2 * v0) * v0
         + train.mass_kg * G_MPS2 * gr - f - 0.5 * me * v0 * v0 / ds)
    scale = np.abs(f) + 0.5 * me * v0 * v0 / ds + train.r0_n + np.abs(train.mass_kg * G_MPS2 * gr)
    c = np.where((c > 0) & (c <= _STOP_TOL * scale), 0.0, c)      # stops at the node to rounding: v1 = 0
    disc = b * b - 4.0 * a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        q = -0.5 * (b + np.sqrt(disc))
        v1 = np.where(q < 0, c / q, 0.0)
    return np.where((disc >= 0) & (v1 >= 0) & ((c <= 0) | (q < 0)), np.maximum(v1, 0.0), np.nan)


def net_force_n(v0_mps, v1_mps, ds_m, grade, train: TrainModel):
    """Ft - B implied by (S1) for node speeds v0 -> v1 (vectorised)."""
    v0, v1 = np.asarray(v0_mps, float), np.asarray(v1_mps, float)
    vbar = 0.5 * (v0 + v1)
    return (0.5 * train.effective_mass_kg * (v1 * v1 - v0 * v0) / np.asarray(ds_m, float)
            + train.resistance_n(vbar) + train.mass_kg * G_MPS2 * np.asarray(grade, float))


@numba.njit(cache=True)
def _exit_speeds_kernel(v0, force, ds, grade, me, mg, r0, r1, r2, out):
    """(S1) along each trip: out (B, N+1) node speeds, NaN from the step where the train stops."""
    n_batch, n_steps = force.shape
    for i in range(n_batch):
        v = v0[i]
        out[i, 0] = v
        for k in range(n_steps):
            a = 0.5 * me / ds[k] + 0.25 * r2
            b = 0.5 * (r1 + r2 * v)
            c = r0 + (0.5 * r1 + 0.25 * r2 * v) * v + mg * grade[k] - force[i, k] - 0.5 * me * v * v / ds[k]
            scale = abs(force[i, k]) + 0.5 * me * v * v / ds[k] + r0 + abs(mg * grade[k])
            if c > 0.0 and c <= _STOP_TOL * scale:      # stops at the node to rounding: v1 = 0
                c = 0.0
            disc = b * b - 4.0 * a * c
            q = -0.5 * (b + math.sqrt(disc)) if disc >= 0.0 else 0.0
            if not disc >= 0.0 or (c > 0.0 and not q < 0.0):
                v = math.nan
            elif q < 0.0:
                v = c / q
                if v < 0.0:
                    v = math.nan
            else:
                v = 0.0
            out[i, k + 1] = v


# ---------------------------------------------------------------------------------------------
# the trajectory


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A run over a course: one row per node (two at a stop with dwell), see the contract.

    Columns: position_m, time_s, speed_mps, and for the step from the row to the next: limit_mps (capped
    by the train; the last row repeats the last step's), grade, (0 on the last row) traction_force_n, regen_force_n, pneumatic_force_n, accel_mps2, regime
    ("traction", "coast", "brake", "stand"); cumulative up to the row: supply_kwh (S4), wheel_kwh
    (Ft ds), regen_kwh (Fr ds at the wheel), pneumatic_kwh (Fp ds), resistance_kwh (R(vbar) ds),
    potential_kwh (m g g ds), aux_kwh (P_aux t).
    """

    table: pd.DataFrame
    train_name: str = ""
    regen: bool = True
    balance_residual_rel: float = 0.0
    """max over steps of |(S5) residual| / (largest |term| of the step)."""
    violation: str = ""
    """The first limit (S3) broken, "" if none (only :func:`simulate_controls` returns such runs)."""
    meta: dict = field(default_factory=dict)

    def _last(self, col: str) -> float:
        return float(self.table[col].iloc[-1])

    @property
    def feasible(self) -> bool:
        return not self.violation

    @property
    def energy_kwh(self) -> float:
        """Drawn from the supply (S4), kWh."""
        return self._last("supply_kwh")

    @property
    def energy_wheel_kwh(self) -> float:
        """Traction work at the wheel, kWh."""
        return self._last("wheel_kwh")

    @property
    def regen_kwh(self) -> float:
        """Regenerative braking work at the wheel, kWh (eta_r of it returns to the supply)."""
        return self._last("regen_kwh")

    @property
    def braking_kwh(self) -> float:
        """Pneumatic braking work (wasted), kWh."""
        return self._last("pneumatic_kwh")

    @property
    def aux_kwh(self) -> float:
        return self._last("aux_kwh")

    @property
    def arrival_s(self) -> float:
        return self._last("time_s")


def _node_caps(course: Course, train: TrainModel) -> np.ndarray:
    """(N+1,) the highest speed allowed at each node: the lower limit of its adjacent steps."""
    lim = np.minimum(course.limit_mps, train.max_speed_mps)
    return np.minimum(np.append(lim, lim[-1]), np.insert(lim, 0, lim[0]))


def _split_brake(train: TrainModel, brake_n, vhi, regen: bool):
    fr = np.minimum(brake_n, train.regen_limit_n(vhi)) if regen and train.has_regen else np.zeros_like(brake_n)
    return fr, brake_n - fr


def _violations(course, train, v, ft, fr, fp, regen):
    """(B, N) code of the first broken limit per step (0 none), and the messages by code."""
    tol = LIMIT_TOL
    v0, v1 = v[..., :-1], v[..., 1:]
    vhi = np.maximum(v0, v1)
    lim = np.minimum(course.limit_mps, train.max_speed_mps)
    acc = (v1 * v1 - v0 * v0) / (2.0 * course.ds_m)
    fr_lim = train.regen_limit_n(vhi) if regen else 0.0 * vhi
    checks = [~np.isfinite(v1) | ~(v0 + v1 > 0), ft > train.traction_limit_n(vhi) * (1 + tol) + tol,
              fr > fr_lim * (1 + tol) + tol, fp > train.max_pneumatic_force_n * (1 + tol) + tol,
              acc > train.max_accel_mps2 * (1 + tol) + tol, -acc > train.max_decel_mps2 * (1 + tol) + tol,
              vhi > lim * (1 + tol) + tol]
    code = np.zeros(v0.shape, np.int64)
    for i, bad in enumerate(checks[::-1]):
        code = np.where(bad, len(checks) - i, code)
    return code


_LIMIT_NAMES = {1: "stops inside the step or stands (v0 + v1 = 0)", 2: "traction force above min(F_t_max, P_t_max / v)",
                3: "regenerative force above min(F_r_max, P_r_max / v)", 4: "pneumatic force above F_p_max",
                5: "acceleration above max_accel", 6: "deceleration above max_decel", 7: "speed above the limit"}


def _violation_text(course, code_row, v, ft, fr, fp) -> str:
    bad = np.flatnonzero(code_row)
    if not bad.size:
        return ""
    k = int(bad[0])
    x = course.position_m
    return (f"step {k} ({x[k]:.1f}-{x[k + 1]:.1f} m): {_LIMIT_NAMES[int(code_row[k])]} (v0 {v[k]:.4f}, v1 "
            f"{v[k + 1]:.4f} m/s, Ft {ft[k]:.1f} N, Fr {fr[k]:.1f} N, Fp {fp[k]:.1f} N)")


def _frame(course, train, v, ft, fr, fp, dwell):
    """The Trajectory table of node speeds v (N+1,) and step forces (N,), with dwell (N+1,) at stops."""
    ds, gr = course.ds_m, course.grade
    v0, v1 = v[:-1], v[1:]
    with np.errstate(divide="ignore", invalid="ignore"):
        dt = 2.0 * ds / (v0 + v1)
    terms = {"wheel": ft * ds, "regen": fr * ds, "pneumatic": fp * ds,
             "resistance": train.resistance_n(0.5 * (v0 + v1)) * ds, "potential": train.mass_kg * G_MPS2 * gr * ds}
    kin = 0.5 * train.effective_mass_kg * (v1 * v1 - v0 * v0)
    resid = terms["wheel"] - (terms["potential"] + kin + terms["resistance"] + terms["regen"] + terms["pneumatic"])
    scale = np.max(np.abs(np.stack(list(terms.values()) + [kin])), axis=0)
    balance = float(np.max(np.abs(resid) / np.where(scale > 0, scale, 1.0))) if ds.size else 0.0
    supply = terms["wheel"] / train.eta_traction - train.eta_regen * terms["regen"] + train.aux_power_w * dt
    regime = np.where(ft > 0, "traction", np.where(fr + fp > 0, "brake", "coast"))
    lim = np.minimum(course.limit_mps, train.max_speed_mps)
    step = {"time_s": dt, "supply": supply, "aux": train.aux_power_w * dt, **terms}
    cols = {"position_m": course.position_m, "speed_mps": v,
            "limit_mps": np.append(lim, lim[-1]),
            "grade": np.append(gr, 0.0), "traction_force_n": np.append(ft, 0.0), "regen_force_n": np.append(fr, 0.0),
            "pneumatic_force_n": np.append(fp, 0.0), "accel_mps2": np.append(kin / (train.effective_mass_kg * ds), 0.0),
            "regime": np.append(regime, "stand" if v[-1] == 0 else "coast")}
    for name, per_step in step.items():
        cols[name] = np.concatenate([[0.0], np.cumsum(per_step)])
    tab = pd.DataFrame(cols)
    waits = np.flatnonzero(np.asarray(dwell) > 0)
    if waits.size:                                   # a 'stand' row at each stop with dwell, times shifted
        rows = np.sort(np.concatenate([np.arange(v.size), waits]))
        tab = tab.iloc[rows].reset_index(drop=True)
        first = np.concatenate([[True], rows[1:] != rows[:-1]])
        stand = np.flatnonzero(first & np.isin(rows, waits) & np.append(rows[1:] == rows[:-1], False))
        extra = np.zeros(len(tab))
        extra[stand + 1] = np.asarray(dwell)[rows[stand]]
        extra = np.cumsum(extra)
        tab["time_s"] += extra
        tab["aux"] += train.aux_power_w * extra
        tab["supply"] += train.aux_power_w * extra
        for c in ("traction_force_n", "regen_force_n", "pneumatic_force_n", "accel_mps2"):
            tab.loc[stand, c] = 0.0
        tab.loc[stand, "regime"] = "stand"
    for name in ("supply", "wheel", "regen", "pneumatic", "resistance", "potential", "aux"):
        tab[f"{name}_kwh"] = tab.pop(name) / J_PER_KWH
    return tab, balance


def _dwell_array(course: Course, v, dwell_s) -> np.ndarray:
    out = np.zeros(course.position_m.size)
    if dwell_s is None:
        return out
    if isinstance(dwell_s, dict):
        for x, d in dwell_s.items():
            out[course.node_index(float(x))] += float(d)
    else:
        out = np.asarray(dwell_s, float).copy()
        if out.shape != (course.position_m.size,):
            raise ValueError(f"dwell_s: expected ({course.position_m.size},) seconds per node, got {out.shape}")
    bad = np.flatnonzero(~np.isfinite(out) | (out < 0) | ((out > 0) & (np.asarray(v) != 0)))
    if bad.size:
        raise ValueError(f"dwell_s: node {bad[0]} ({course.position_m[bad[0]]:.1f} m): a dwell must be >= 0 "
                         f"and only where the train stands (v = 0), got {out[bad[0]]} s at {v[bad[0]]} m/s")
    return out


def trajectory_from_speeds(course: Course, train: TrainModel, speed_mps, *, regen: bool = True,
                           dwell_s=None) -> Trajectory:
    """The controls implied by node speeds (N+1,), every limit (S3) checked (ValueError naming the step).

    Net force from (S1) (:func:`net_force_n`): positive -> traction, negative -> braking, regenerative
    first within min(F_r_max, P_r_max / vhi) when ``regen``, pneumatic for the rest. ``dwell_s``: None,
    ``{position_m: seconds}`` or (N+1,) seconds, only at nodes with v = 0 (a 'stand' row each).
    """
    v = np.asarray(speed_mps, float)
    if v.shape != course.position_m.shape:
        raise ValueError(f"speed_mps: expected {course.position_m.shape} node speeds, got {v.shape}")
    if not np.all(np.isfinite(v) & (v >= 0)):
        raise ValueError(f"speed_mps: node {np.flatnonzero(~(np.isfinite(v) & (v >= 0)))[0]}: speed must be finite, >= 0")
    f = net_force_n(v[:-1], v[1:], course.ds_m, course.grade, train)
    ft, brake = np.maximum(f, 0.0), np.maximum(-f, 0.0)
    fr, fp = _split_brake(train, brake, np.maximum(v[:-1], v[1:]), regen)
    code = _violations(course, train, v, ft, fr, fp, regen)
    if code.any():
        raise ValueError(f"course {course.name}, train {train.name}: " + _violation_text(course, code, v, ft, fr, fp))
    tab, balance = _frame(course, train, v, ft, fr, fp, _dwell_array(course, v, dwell_s))
    return Trajectory(tab, train.name, regen, balance)


def _check_controls(course, traction_n, brake_n):
    ft = np.atleast_2d(np.asarray(traction_n, float))
    b = np.atleast_2d(np.asarray(brake_n, float))
    if ft.shape != b.shape or ft.shape[1] != course.n_steps:
        raise ValueError(f"traction_n and brake_n: expected (B, {course.n_steps}) forces, got {ft.shape} and {b.shape}")
    bad = ~np.isfinite(ft) | ~np.isfinite(b) | (ft < 0) | (b < 0) | ((ft > 0) & (b > 0))
    if bad.any():
        i, k = np.argwhere(bad)[0]
        raise ValueError(f"controls: trip {i}, step {k}: traction {ft[i, k]} N and braking {b[i, k]} N must be finite, "
                         f">= 0 and not both positive")
    return ft, b


def simulate_speeds(course: Course, train: TrainModel, v0_mps, traction_n, brake_n) -> np.ndarray:
    """(B, N+1) node speeds of (B, N) controls by (S1), the compiled kernel only (no tables, no checks
    of the limits (S3): :func:`simulate_controls` adds them); NaN from the step where a trip stops."""
    ft, b = _check_controls(course, traction_n, brake_n)
    v0 = np.broadcast_to(np.asarray(v0_mps, float), (ft.shape[0],)).copy()
    v = np.empty((ft.shape[0], course.n_steps + 1))
    _exit_speeds_kernel(v0, np.ascontiguousarray(ft - b), course.ds_m, course.grade, train.effective_mass_kg,
                        train.mass_kg * G_MPS2, train.r0_n, train.r1_n_per_mps, train.r2_n_per_mps2, v)
    return v


def simulate_controls(course: Course, train: TrainModel, v0_mps, traction_n, brake_n, *, regen: bool = True):
    """Run control sequences ((N,) or (B, N) traction and braking forces, N) from ``v0_mps`` (scalar or (B,)).

    The compiled kernel solves (S1) step after step; the split, the energies and the limit checks are
    vectorised. Returns a Trajectory for (N,) controls, a list of B for (B, N). A run that breaks a limit
    (S3) is returned with ``violation`` naming the first step (``feasible`` False); after a stop inside a
    step its speeds are NaN.
    """
    one = np.ndim(traction_n) == 1
    ft, b = _check_controls(course, traction_n, brake_n)
    v = simulate_speeds(course, train, v0_mps, ft, b)
    vhi = np.maximum(v[:, :-1], v[:, 1:])
    fr, fp = _split_brake(train, b, np.nan_to_num(vhi), regen)
    code = _violations(course, train, v, ft, fr, fp, regen)
    out = []
    for i in range(ft.shape[0]):
        tab, balance = _frame(course, train, v[i], ft[i], fr[i], fp[i], np.zeros(v.shape[1]))
        out.append(Trajectory(tab, train.name, regen, balance, _violation_text(course, code[i], v[i], ft[i], fr[i], fp[i])))
    return out[0] if one else out


def simulate_controls_reference(course: Course, train: TrainModel, v0_mps, traction_n, brake_n, *, regen=True):
    """:func:`simulate_controls` in a plain Python loop: (S1) solved per step by scipy's brentq on the
    residual 0.5 m_e (v1^2 - v0^2) - (F - R(vbar) - m g g) ds (increasing in v1), the split per step."""
    from scipy.optimize import brentq

    one = np.ndim(traction_n) == 1
    ft_all, b_all = _check_controls(course, traction_n, brake_n)
    v0_all = np.broadcast_to(np.asarray(v0_mps, float), (ft_all.shape[0],))
    me, mg, out = train.effective_mass_kg, train.mass_kg * G_MPS2, []
    for ft, b, v0 in zip(ft_all, b_all, v0_all):
        v, fr, fp = [float(v0)], [], []
        for k in range(course.n_steps):
            ds, f, u = float(course.ds_m[k]), float(ft[k] - b[k]), v[-1]

            def phi(v1):
                return 0.5 * me * (v1 * v1 - u * u) - (f - float(train.resistance_n(0.5 * (u + v1))) - mg * course.grade[k]) * ds

            hi = math.sqrt(u * u + 2.0 * ds * max(f - train.r0_n - mg * course.grade[k], 0.0) / me) + 1.0
            tol = _STOP_TOL * (abs(f) + 0.5 * me * u * u / ds + train.r0_n + abs(mg * course.grade[k])) * ds
            p0 = phi(0.0) if math.isfinite(u) else math.nan
            v1 = math.nan if not p0 <= tol else 0.0 if p0 >= 0 else brentq(phi, 0.0, hi, xtol=1e-14, rtol=1e-15)
            vhi = max(u, v1) if math.isfinite(v1) else 0.0
            r = min(float(b[k]), float(train.regen_limit_n(vhi))) if regen and train.has_regen else 0.0
            v.append(v1), fr.append(r), fp.append(float(b[k]) - r)
        v, fr, fp = np.array(v), np.array(fr), np.array(fp)
        code = _violations(course, train, v, ft, fr, fp, regen)
        tab, balance = _frame(course, train, v, ft, fr, fp, np.zeros(v.size))
        out.append(Trajectory(tab, train.name, regen, balance, _violation_text(course, code, v, ft, fr, fp)))
    return out[0] if one else out


# ---------------------------------------------------------------------------------------------
# the minimum running time: full power, then the braking curves


@numba.njit(cache=True)
def _fnet(v0, v1, ds, mg_grade, me, r0, r1, r2):
    vb = 0.5 * (v0 + v1)
    return 0.5 * me * (v1 * v1 - v0 * v0) / ds + r0 + (r1 + r2 * vb) * vb + mg_grade


@numba.njit(cache=True)
def _flim(fmax, pmax, v):
    return fmax if v <= 0.0 else min(fmax, pmax / v)


@numba.njit(cache=True)
def _drive_ok(v0, v1, ds, mgg, c):
    """Forward: v0 -> v1 needs a net force within the traction limit (S3) and a <= max_accel."""
    me, r0, r1, r2, ftm, ptm, amax = c[0], c[1], c[2], c[3], c[4], c[5], c[6]
    return (_fnet(v0, v1, ds, mgg, me, r0, r1, r2) <= _flim(ftm, ptm, max(v0, v1))
            and (v1 * v1 - v0 * v0) / (2.0 * ds) <= amax)


@numba.njit(cache=True)
def _brake_ok(v0, v1, ds, mgg, c):
    """Backward: v0 -> v1 needs a braking force within regen + pneumatic (S3) and a >= -max_decel."""
    me, r0, r1, r2, frm, prm, fpm, dmax = c[0], c[1], c[2], c[3], c[7], c[8], c[9], c[10]
    cap = fpm + (_flim(frm, prm, max(v0, v1)) if frm > 0.0 and prm > 0.0 else 0.0)
    return -_fnet(v0, v1, ds, mgg, me, r0, r1, r2) <= cap and (v0 * v0 - v1 * v1) / (2.0 * ds) <= dmax


@numba.njit(cache=True)
def _envelope_kernel(ds, mgg, cap, c, fwd, bwd):
    """fwd: the largest exit speed step by step from fwd[0] (bisection on the monotone _drive_ok);
    bwd: the largest entry speed from which the train can brake to bwd[k+1]. Returns -1 if feasible,
    else the step where the train cannot climb (forward) or cannot hold back (backward, as -2 - k)."""
    n = ds.size
    for k in range(n):
        v0, hi = fwd[k], cap[k + 1]
        if _drive_ok(v0, hi, ds[k], mgg[k], c):
            fwd[k + 1] = hi
            continue
        lo = 0.0
        if not _drive_ok(v0, lo, ds[k], mgg[k], c):
            return k
        for _ in range(_BISECT_ITER):
            mid = 0.5 * (lo + hi)
            if _drive_ok(v0, mid, ds[k], mgg[k], c):
                lo = mid
            else:
                hi = mid
            if hi - lo <= 1e-13 * hi:
                break
        fwd[k + 1] = lo
        if v0 + lo <= 0.0:
            return k
    for k in range(n - 1, -1, -1):
        v1, hi = bwd[k + 1], cap[k]
        if _brake_ok(hi, v1, ds[k], mgg[k], c):
            bwd[k] = hi
            continue
        lo = 0.0
        if not _brake_ok(lo, v1, ds[k], mgg[k], c):
            return -2 - k
        for _ in range(_BISECT_ITER):
            mid = 0.5 * (lo + hi)
            if _brake_ok(mid, v1, ds[k], mgg[k], c):
                lo = mid
            else:
                hi = mid
            if hi - lo <= 1e-13 * hi:
                break
        bwd[k] = lo
    return -1


def envelope_speeds(course: Course, train: TrainModel, v_start_mps=0.0, v_end_mps=0.0, stops_m=(), *,
                    regen: bool = True) -> np.ndarray:
    """(N+1,) node speeds of the fastest run: min(forward at maximum traction, backward at maximum braking).

    Forward: each step's largest exit speed v1 whose required net force (S1) is within
    min(F_t_max, P_t_max / max(v0, v1)) and a <= max_accel, capped by the node's limit (the train holds
    it there). Backward from the end speed, every stop (v = 0) and every limit drop: each step's largest
    entry speed from which regenerative (when ``regen``) plus pneumatic braking within (S3) and max_decel
    reach the next node's speed. Both solved exactly by bisection on the monotone feasibility test.
    """
    cap = _node_caps(course, train)
    for x in stops_m:
        cap[course.node_index(float(x))] = 0.0
    for name, v in (("v_start_mps", v_start_mps), ("v_end_mps", v_end_mps)):
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be finite and >= 0, got {v}")
    if v_start_mps > cap[0] * (1 + LIMIT_TOL) or v_end_mps > cap[-1] * (1 + LIMIT_TOL):
        raise ValueError(f"v_start_mps {v_start_mps} / v_end_mps {v_end_mps} above the limit {cap[0]:.3f} / {cap[-1]:.3f} m/s")
    cap[0], cap[-1] = min(cap[0], v_start_mps), min(cap[-1], v_end_mps)
    fwd, bwd = cap.copy(), cap.copy()
    t = train if regen else train.without_regen()
    c = np.array([t.effective_mass_kg, t.r0_n, t.r1_n_per_mps, t.r2_n_per_mps2, t.max_traction_force_n,
                  t.max_traction_power_w, t.max_accel_mps2, t.max_regen_force_n, t.max_regen_power_w,
                  t.max_pneumatic_force_n, t.max_decel_mps2])
    status = _envelope_kernel(course.ds_m, t.mass_kg * G_MPS2 * course.grade, cap, c, fwd, bwd)
    if status != -1:
        k = status if status >= 0 else -2 - status
        what = "cannot move on (traction below resistance + grade)" if status >= 0 else \
            "cannot brake within its limits to the next node's speed"
        raise ValueError(f"course {course.name}, train {train.name}: step {k} ({course.position_m[k]:.1f}-"
                         f"{course.position_m[k + 1]:.1f} m, grade {course.grade[k] * 1000:.2f} permil): the train {what}")
    return np.minimum(fwd, bwd)


def minimum_running_time(course: Course, train: TrainModel, v_start_mps: float = 0.0, v_end_mps: float = 0.0,
                         stops_m=(), *, regen: bool = True) -> Trajectory:
    """The fastest run (full power, then braking curves) as a Trajectory; its arrival_s is the minimum
    running time of the course from ``v_start_mps`` to ``v_end_mps`` stopping (v = 0) at ``stops_m``."""
    v = envelope_speeds(course, train, v_start_mps, v_end_mps, stops_m, regen=regen)
    return trajectory_from_speeds(course, train, v, regen=regen)
