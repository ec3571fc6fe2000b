"""The advice a driver would follow: a trajectory as a short table of sections (issue 30, item 5).

:func:`driver_advice` turns a :class:`trainlib.journeys.physics.Trajectory` (one row per node, one
control per step) into one row per *section*: a run of consecutive steps in one regime, with

* ``regime``: ``traction``, ``coast``, ``brake`` or ``stand`` (at a stop);
* ``power_kw``: for traction the section's mean power at the wheel (traction work / time); for
  braking minus the mean braking power (regenerative + pneumatic); 0 when coasting or standing;
* ``regen_kw`` / ``pneumatic_kw``: the mean regenerative and pneumatic braking power of a braking
  section (work / time), 0 otherwise;
* ``advice``: the row as a driver reads it (``power 1200 kW``, ``coast``, ``brake: regen 800 kW +
  pneumatic 0 kW``, ``stand 60 s``);
* ``start_km``, ``end_km``, ``speed_start_kmh``, ``speed_end_kmh``, ``time_start_s``, ``time_end_s``:
  where the section starts and ends, and the trajectory's speed and time there (its node values,
  not re-computed);
* ``energy_kwh`` (drawn from the supply, ``traction / eta_t - eta_r regeneration + auxiliaries``),
  ``wheel_kwh``, ``regen_kwh``, ``pneumatic_kwh`` over the section: differences of the trajectory's
  cumulative columns, so the sections' energies sum to the trip's exactly (up to float addition).

Traction is split where its power moves away from the section's mean by more than ``power_step_w``
(default :data:`POWER_STEP_FRACTION` = 10 % of the train's maximum traction power, or of the highest
step power in the trajectory when no maximum is given): a driver holds a notch, so a section is a
power level held within +-10 % of the train's range. On a 50 km trip that gives a few dozen rows
instead of one per 50 m step. A step's power is its traction work over its time, ``F_t ds / dt`` =
``F_t (v0 + v1) / 2`` (the contract's step model: constant force over the step).
"""
from __future__ import annotations

import math

import numpy as np
import pandas as pd

POWER_STEP_FRACTION = 0.1
"""Traction sections are split where the step power differs from the section's mean power by more than
this fraction of the train's maximum traction power."""
REGIMES = ("traction", "coast", "brake", "stand")
"""The regimes a trajectory's steps are in (its ``regime`` column)."""
COLUMNS = ("start_km", "end_km", "regime", "advice", "power_kw", "regen_kw", "pneumatic_kw", "speed_start_kmh",
           "speed_end_kmh", "time_start_s", "time_end_s", "energy_kwh", "wheel_kwh", "regen_kwh", "pneumatic_kwh")
"""The columns of :func:`driver_advice`'s table, in order."""

_KWH = 3.6e6


def _step_power_w(table: pd.DataFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per step (N,): time, traction, regenerative and pneumatic mean power (work / time, W)."""
    x = table["position_m"].to_numpy(float)
    t = table["time_s"].to_numpy(float)
    ds, dt = np.diff(x), np.diff(t)
    with np.errstate(divide="ignore", invalid="ignore"):
        def power(col):
            f = table[col].to_numpy(float)[:-1]
            return np.where(dt > 0, f * ds / np.where(dt > 0, dt, 1.0), 0.0)

        return dt, power("traction_force_n"), power("regen_force_n"), power("pneumatic_force_n")


def driver_advice(trajectory, max_power_w: float | None = None, *,
                  step_fraction: float = POWER_STEP_FRACTION) -> pd.DataFrame:
    """The driver's table of a trajectory (see the module docstring): one row per section, columns
    :data:`COLUMNS`, covering the trip from its first node to its last without gaps.

    ``max_power_w``: the train's maximum traction power (default: the trajectory's ``train`` if it has
    one, else its highest step power); traction splits at ``step_fraction`` of it.
    """
    table = trajectory.table if hasattr(trajectory, "table") else trajectory
    if len(table) < 2:
        raise ValueError(f"driver_advice: a trajectory needs at least two nodes, got {len(table)}")
    if not (isinstance(step_fraction, (int, float)) and math.isfinite(step_fraction) and step_fraction > 0):
        raise ValueError(f"driver_advice: step_fraction must be a positive number, got {step_fraction!r}")
    regime = table["regime"].to_numpy(object)[:-1]
    unknown = sorted(set(regime) - set(REGIMES))
    if unknown:
        raise ValueError(f"driver_advice: unknown regime(s) {unknown}; expected one of {REGIMES}")
    dt, p_t, p_r, p_p = _step_power_w(table)
    if max_power_w is None:
        train = getattr(trajectory, "train", None)
        max_power_w = getattr(train, "max_traction_power_w", None) or float(p_t.max(initial=0.0))
    step_w = step_fraction * max(float(max_power_w), 1.0)

    # sections: a new one where the regime changes, or traction's power leaves the band
    starts = [0]
    work, time = 0.0, 0.0
    for k in range(regime.size):
        new = k > 0 and regime[k] != regime[k - 1]
        if not new and k > 0 and regime[k] == "traction" and time > 0 and abs(p_t[k] - work / time) > step_w:
            new = True
        if new:
            starts.append(k)
            work, time = 0.0, 0.0
        work += p_t[k] * dt[k]
        time += dt[k]
    starts = np.asarray(starts)
    ends = np.append(starts[1:], regime.size)           # node index where each section ends

    x = table["position_m"].to_numpy(float)
    t = table["time_s"].to_numpy(float)
    v = table["speed_mps"].to_numpy(float)
    cum = {c: table[c].to_numpy(float) for c in ("supply_kwh", "wheel_kwh", "regen_kwh", "pneumatic_kwh")}
    rows = []
    for a, b in zip(starts, ends):
        reg = regime[a]
        span = t[b] - t[a]
        mean = (lambda kwh: kwh * _KWH / span if span > 0 else 0.0)
        wheel, regen, pn = (cum[c][b] - cum[c][a] for c in ("wheel_kwh", "regen_kwh", "pneumatic_kwh"))
        regen_kw = mean(regen) / 1000.0 if reg == "brake" else 0.0
        pn_kw = mean(pn) / 1000.0 if reg == "brake" else 0.0
        if reg == "traction":
            power_kw = mean(wheel) / 1000.0
            text = f"power {power_kw:.0f} kW"
        elif reg == "brake":
            power_kw = -(regen_kw + pn_kw)
            text = f"brake: regen {regen_kw:.0f} kW + pneumatic {pn_kw:.0f} kW"
        elif reg == "stand":
            power_kw = 0.0
            text = f"stand {span:.0f} s"
        else:
            power_kw = 0.0
            text = "coast"
        rows.append({"start_km": x[a] / 1000.0, "end_km": x[b] / 1000.0, "regime": reg, "advice": text,
                     "power_kw": power_kw, "regen_kw": regen_kw, "pneumatic_kw": pn_kw,
                     "speed_start_kmh": v[a] * 3.6, "speed_end_kmh": v[b] * 3.6,
                     "time_start_s": t[a], "time_end_s": t[b],
                     "energy_kwh": cum["supply_kwh"][b] - cum["supply_kwh"][a],
                     "wheel_kwh": wheel, "regen_kwh": regen, "pneumatic_kwh": pn})
    return pd.DataFrame(rows, columns=list(COLUMNS))




def energy_breakdown(trajectory) -> dict:
    """Where the energy of a trajectory goes, in kWh, from its cumulative columns (no train needed).

    Per step the supply draw (S4) is ``W_t / eta_t + P_aux dt`` on traction steps and
    ``-eta_r W_r + P_aux dt`` on braking steps, so summing ``supply - aux`` over the traction steps
    gives the traction drawn (``traction_supply_kwh``) and over the braking steps minus the
    regenerated energy returned to the supply (``regen_returned_kwh``). With the wheel-side terms of
    the balance (S5), ``W_t = potential + kinetic + resistance + W_r + W_p``:

    * ``traction_losses_kwh`` = traction drawn - traction at the wheel (``W_t (1 / eta_t - 1)``);
    * ``regen_losses_kwh`` = regenerated at the wheel - returned (``(1 - eta_r) W_r``);
    * ``resistance_kwh``, ``pneumatic_kwh`` (braking work wasted), ``aux_kwh``;
    * ``height_speed_kwh`` = potential + kinetic change (the rest of the wheel's traction work;
      negative on a trip that ends lower or slower than it started);
    * ``supply_kwh`` = traction drawn - regenerated returned + auxiliaries (= ``trajectory.energy_kwh``).
    """
    table = trajectory.table if hasattr(trajectory, "table") else trajectory
    regime = table["regime"].to_numpy(object)[:-1]
    d = {c: np.diff(table[c].to_numpy(float)) for c in ("supply_kwh", "aux_kwh", "wheel_kwh", "regen_kwh",
                                                          "pneumatic_kwh", "resistance_kwh", "potential_kwh")}
    net = d["supply_kwh"] - d["aux_kwh"]
    traction = float(net[regime == "traction"].sum())
    returned = -float(net[regime == "brake"].sum())
    wheel, regen, pn, res, pot = (float(d[c].sum()) for c in ("wheel_kwh", "regen_kwh", "pneumatic_kwh",
                                                             "resistance_kwh", "potential_kwh"))
    aux = float(d["aux_kwh"].sum())
    return {"supply_kwh": traction - returned + aux, "traction_supply_kwh": traction, "traction_wheel_kwh": wheel,
            "traction_losses_kwh": traction - wheel, "regen_wheel_kwh": regen, "regen_returned_kwh": returned,
            "regen_losses_kwh": regen - returned, "pneumatic_kwh": pn, "resistance_kwh": res, "aux_kwh": aux,
            "potential_kwh": pot, "height_speed_kwh": wheel - res - regen - pn}


__all__ = ["driver_advice", "energy_breakdown", "POWER_STEP_FRACTION", "COLUMNS", "REGIMES"]
