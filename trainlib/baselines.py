"""Baseline strategies: constant power, the cheapest constant power on time, a punctual driver heuristic.

* :func:`constant_power` - the whole trip at one power (thesis Fig. 14: 800 kW, 15540 s, 3453.4 kWh).
* :func:`constant_levels` - every power level of the train (arrival, energy, on time).
* :func:`best_constant_on_time` - the lowest level and the lowest constant power on a fine kW
  grid that arrive by t_max.  The whole fine grid is simulated (in chunks) and the arrival time is
  checked to be non-increasing in power; the exact crossing power is then refined by bisection.
* :func:`punctual_heuristic` - a rule a driver can follow, built on the expected speed of the
  thesis's punctual reward (thesis 3.5): at the start of every segment, with x travelled and t
  elapsed, the expected speed is ``v_exp = clip((L - x) / (t_max - t), v_min, v_max)`` (the speed
  that, held for the rest of the trip, arrives exactly on time; ``v_max`` is the train's maximum
  speed, ``v_exp = v_max`` once late).  The driver picks the *lowest* level whose predicted time
  over the segment (from the current speed, with the same step physics, i.e. the driver's
  experience of the train) does not exceed ``segment length / v_exp``; if no level keeps that
  pace, the highest level.  Behind schedule it pushes, ahead of schedule it eases off.
  A shield keeps it punctual (as ``EnvConfig.shield`` does for the agent): a level after which
  even full power on every later segment would arrive after t_max is never picked; the lowest
  level from which full power to the end is still on time is taken instead.  Full power is
  always such a level while the trip can still be on time, so the heuristic arrives by t_max
  whenever the fastest trip (full power throughout) does.
"""
from __future__ import annotations

import time

import numpy as np

from .physics import KMH, TrainParams, simulate, simulate_trip


def _summary(power_kw, arrival_s, energy_j, t_max_s, v_min=None, floor_m=None) -> dict:
    out = {"power_kw": float(power_kw), "arrival_s": float(arrival_s), "energy_kwh": float(energy_j) / 3.6e6,
           "late_s": float(arrival_s - t_max_s), "on_time": bool(arrival_s <= t_max_s)}
    if v_min is not None:
        out["min_speed_mps"] = float(v_min)
    if floor_m is not None:
        out["floor_m"] = float(floor_m)
    return out


def stalls(summary: dict) -> bool:
    """Whether a trip summary's train stalls: some distance at the speed floor (``floor_m`` > 0).

    The floor (0.1 m/s) is the thesis's numerical device against a zero speed; a schedule that reaches it
    stands on the line, and is no way to drive even when it "arrives" by t_max."""
    return summary.get("floor_m", 0.0) > 0.0


def _floor_m(route, power_w, params: TrainParams, v0_mps, mass_kg) -> np.ndarray:
    """Distance at the speed floor (m) of constant-power trips for each power in ``power_w`` (B,)."""
    steps = route.steps()
    vmax = np.minimum(steps.vmax_mps, params.max_speed_mps)
    m = params.mass_kg if mass_kg is None else mass_kg
    v0 = params.v_floor_mps if v0_mps is None else v0_mps
    p = np.asarray(power_w, float)
    out = np.empty(p.size)
    for s in range(0, p.size, 16):
        pw = np.repeat(p[s:s + 16, None], steps.n_steps, axis=1)
        v = simulate(v0, pw, steps.ds_m, steps.dh_m, vmax, params, mass_kg=m).v_mps[:, 1:]
        out[s:s + 16] = ((v <= params.v_floor_mps * (1.0 + 1e-12)) * steps.ds_m).sum(axis=1)
    return out


def _constant_batch(route, power_w, params: TrainParams, v0_mps, mass_kg, chunk: int = 128):
    """Final state of constant-power trips for each power in ``power_w`` (B,), chunked."""
    steps = route.steps()
    vmax = np.minimum(steps.vmax_mps, params.max_speed_mps)
    m = params.mass_kg if mass_kg is None else mass_kg
    v0 = params.v_floor_mps if v0_mps is None else v0_mps
    p = np.asarray(power_w, float)
    res = [np.empty(p.size) for _ in range(3)]
    for s in range(0, p.size, chunk):
        pw = np.repeat(p[s:s + chunk, None], steps.n_steps, axis=1)
        f = simulate(v0, pw, steps.ds_m, steps.dh_m, vmax, params, mass_kg=m, final=True)
        for r, a in zip(res, (f.t_s, f.energy_j, f.v_min_mps)):
            r[s:s + chunk] = a
    return res


def constant_power(route, power_kw: float, params: TrainParams | None = None, t_max_s: float = 15000.0,
                   mass_kg: float | None = None, v0_mps: float | None = None) -> dict:
    """Summary of the trip at constant ``power_kw`` from a standing start (thesis Fig. 14)."""
    params = params or TrainParams()
    if not (np.isfinite(power_kw) and power_kw >= 0):
        raise ValueError(f"constant_power: power_kw must be >= 0, got {power_kw}")
    trip = simulate_trip(route, power_kw * 1000.0, params, v0_mps, t_max_s, mass_kg=mass_kg)
    return _summary(power_kw, trip.arrival_s, trip.energy_j[-1], t_max_s, trip.v_min_mps, trip.floor_m)


def constant_levels(route, params: TrainParams | None = None, t_max_s: float = 15000.0,
                    mass_kg: float | None = None, v0_mps: float | None = None) -> list[dict]:
    """:func:`constant_power` at every power level of ``params`` (one batch), each with its ``floor_m``."""
    params = params or TrainParams()
    t, e, vmin = _constant_batch(route, params.power_levels_w, params, v0_mps, mass_kg)
    fl = _floor_m(route, params.power_levels_w, params, v0_mps, mass_kg)
    return [_summary(p, ti, ei, t_max_s, vi, f) for p, ti, ei, vi, f in zip(params.power_levels_kw, t, e, vmin, fl)]


def best_constant_on_time(route, params: TrainParams | None = None, t_max_s: float = 15000.0,
                          mass_kg: float | None = None, fine_kw: float = 1.0, v0_mps: float | None = None,
                          tol_kw: float = 0.01) -> dict:
    """Lowest constant level, and lowest constant power on a ``fine_kw`` grid, arriving by t_max.

    Returns ``{"levels": [...], "lowest_level": summary | None, "lowest_fine": summary | None,
    "crossing_kw": power where the arrival equals t_max (bisection to ``tol_kw``) | None,
    "monotone": bool, "fine_kw": step}``.  ``monotone`` reports whether the arrival time is
    non-increasing over the whole fine grid (a ``ValueError`` is raised if it is not, since then
    "the lowest power on time" would not be a threshold).  A power whose trip stalls (:func:`stalls`) is
    not "on time" here: the lowest level and power are the lowest that arrive by t_max without stalling
    (``stalling_below_kw``: the power below which every on-time trip stalls, None if none does).
    """
    params = params or TrainParams()
    if not (np.isfinite(fine_kw) and fine_kw > 0):
        raise ValueError(f"best_constant_on_time: fine_kw must be positive, got {fine_kw}")
    levels = constant_levels(route, params, t_max_s, mass_kg, v0_mps)
    on = [s for s in levels if s["on_time"] and not stalls(s)]
    p_max = params.power_levels_kw[-1]
    grid = np.arange(0.0, p_max + 0.5 * fine_kw, fine_kw)
    grid = grid[grid > 0]
    t, e, vmin = _constant_batch(route, grid * 1000.0, params, v0_mps, mass_kg)
    monotone = bool(np.all(np.diff(t) <= 1e-9 * t[1:]))
    if not monotone:
        k = int(np.flatnonzero(np.diff(t) > 1e-9 * t[1:])[0])
        raise ValueError(f"best_constant_on_time: arrival time rises from {grid[k]} kW to {grid[k + 1]} kW; "
                         "no power threshold exists")
    ok = np.flatnonzero(t <= t_max_s)
    out = {"levels": levels, "lowest_level": on[0] if on else None, "fine_kw": float(fine_kw),
           "monotone": monotone, "lowest_fine": None, "crossing_kw": None, "stalling_below_kw": None}
    stall_j = None
    if ok.size and _floor_m(route, [grid[ok[0]] * 1000.0], params, v0_mps, mass_kg)[0] > 0:
        moving = ok[_floor_m(route, grid[ok] * 1000.0, params, v0_mps, mass_kg) == 0]
        stall_j = int(ok[0])
        out["stalling_below_kw"] = float(grid[moving[0]]) if moving.size else float(grid[ok[-1]])
        ok = moving
    if ok.size:
        j = int(ok[0])
        out["lowest_fine"] = _summary(grid[j], t[j], e[j], t_max_s, vmin[j], 0.0 if stall_j is not None else None)
        lo, hi = (grid[j - 1] if j > 0 else 0.0), grid[j]
        while hi - lo > tol_kw:                     # arrival decreases with power (checked above)
            mid = 0.5 * (lo + hi)
            tm = _constant_batch(route, [mid * 1000.0], params, v0_mps, mass_kg)[0][0]
            if stall_j is not None:                 # the crossing of "on time without stalling"
                ok_mid = tm <= t_max_s and _floor_m(route, [mid * 1000.0], params, v0_mps, mass_kg)[0] == 0
            else:
                ok_mid = tm <= t_max_s
            lo, hi = (lo, mid) if ok_mid else (mid, hi)
        out["crossing_kw"] = float(hi)
        out["crossing"] = constant_power(route, hi, params, t_max_s, mass_kg, v0_mps)
    return out


def punctual_heuristic(route, boundaries_m, params: TrainParams | None = None, t_max_s: float = 15000.0,
                       v0_mps: float | None = None, mass_kg: float | None = None,
                       v_min_mps: float = 1.0, shield: bool = True) -> dict:
    """The expected-speed driver rule of the module doc; one level per segment of ``boundaries_m``.

    Returns the re-simulated trip summary with ``levels_kw``, ``expected_speed_mps`` and
    ``shielded`` (True where the shield raised the level) per segment.  ``shield=False`` is the
    bare expected-speed rule, which can be late on hilly tracks.
    """
    params = params or TrainParams()
    steps = route.steps(boundaries_m)
    vmax = np.minimum(steps.vmax_mps, params.max_speed_mps)
    m = params.mass_kg if mass_kg is None else mass_kg
    levels_w = params.power_levels_w
    L = route.length_m
    v = params.v_floor_mps if v0_mps is None else float(v0_mps)
    t = 0.0
    chosen, v_exp_all, shielded = [], [], []
    t0 = time.perf_counter()
    for i in range(steps.n_segments):
        sl = steps.segment(i)
        x = steps.boundaries_m[i]
        seg_len = steps.boundaries_m[i + 1] - x
        v_exp = params.max_speed_mps if t >= t_max_s else (L - x) / (t_max_s - t)
        v_exp = float(np.clip(v_exp, v_min_mps, params.max_speed_mps))
        f = simulate(np.full(levels_w.size, v), np.repeat(levels_w[:, None], sl.stop - sl.start, 1),
                     steps.ds_m[sl], steps.dh_m[sl], vmax[sl], params, mass_kg=m, final=True)
        keep = np.flatnonzero(f.t_s <= seg_len / v_exp)
        k = int(keep[0]) if keep.size else levels_w.size - 1
        raised = False
        if shield and k < levels_w.size - 1:
            rest = slice(sl.stop, steps.n_steps)
            if rest.stop > rest.start:                # full power from each level's end state to the end
                n_rest = rest.stop - rest.start
                full = simulate(np.asarray(f.v_mps, float), np.full((levels_w.size, n_rest), levels_w[-1]),
                                steps.ds_m[rest], steps.dh_m[rest], vmax[rest], params, mass_kg=m, final=True)
                t_end = t + f.t_s + full.t_s
            else:
                t_end = t + f.t_s
            if t_end[k] > t_max_s:
                ok = np.flatnonzero(t_end[k:] <= t_max_s)
                k, raised = (k + int(ok[0]) if ok.size else levels_w.size - 1), True
        chosen.append(k)
        shielded.append(raised)
        v_exp_all.append(v_exp)
        v, t = float(f.v_mps[k]), t + float(f.t_s[k])
    levels_kw = np.asarray(params.power_levels_kw)[chosen]
    trip = simulate_trip(route, levels_kw * 1000.0, params, v0_mps, t_max_s, boundaries_m=steps.boundaries_m,
                         mass_kg=mass_kg)
    out = _summary(float(np.mean(levels_kw)), trip.arrival_s, trip.energy_j[-1], t_max_s, trip.v_min_mps,
                   trip.floor_m)
    out.pop("power_kw")
    out.update(levels_kw=levels_kw.tolist(), expected_speed_mps=v_exp_all,
               seconds=time.perf_counter() - t0, n_segments=steps.n_segments)
    out["shielded"] = shielded
    return out


__all__ = ["constant_power", "constant_levels", "best_constant_on_time", "punctual_heuristic", "stalls", "KMH"]
