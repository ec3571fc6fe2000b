"""The advice a driver would follow: a trajectory as a short table of sections (issue 30, item 5).

:func:`driver_advice` turns a :class:`trainlib.journeys.physics.Trajectory` (one row per node, one
control per step) into one row per *section*: a run of consecutive steps in one regime, with

* ``regime``: ``traction``, ``coast``, ``brake`` or ``stand`` (at a stop);
* ``power_kw``: for traction the section's mean power at the wheel (traction work / time); for
  braking minus the mean braking power (regenerative + pneumatic); 0 for coast and stand rows;
* ``regen_kw`` / ``pneumatic_kw``: the mean regenerative and pneumatic braking power of a braking
  section (work / time), 0 otherwise;
* ``advice``: the row as a driver reads it (``power 1200 kW``, ``hold 87 km/h (400 kW)``, ``coast``,
  ``brake: regen 800 kW + pneumatic 0 kW``, ``stand 60 s``);
* ``start_km``, ``end_km``, ``speed_start_kmh``, ``speed_end_kmh``, ``time_start_s``, ``time_end_s``:
  where the section starts and ends, and the trajectory's speed and time there (its node values,
  not re-computed);
* ``energy_kwh`` (drawn from the supply, ``traction / eta_t - eta_r regeneration + auxiliaries``),
  ``wheel_kwh``, ``regen_kwh``, ``pneumatic_kwh`` over the section: differences of the trajectory's
  cumulative columns, so the sections' energies sum to the trip's exactly (up to float addition).

How the steps become sections (a presentation of the same trajectory: its speeds, times and energies
are not changed, only grouped):

1. *Coasting.*  A moving step whose traction power and braking power (regenerative + pneumatic) are both
   below ``coast_fraction`` (default :data:`COAST_FRACTION` = 2 %) of the train's maximum traction power
   is coasting, whatever the sign of its tiny force: the exact optimum is a DP over a speed grid, and
   where the continuous optimum coasts its steps chatter between slivers of traction and braking
   (~0 W). Otherwise a step is traction or braking, by which power is above the threshold. A step
   that brakes to a standstill is braking however low its power (at low speed a firm force is little
   power: a heavy train may coast nearly to the stop and brake only its last metres).
2. *Runs.*  Consecutive steps of one regime are one section; traction is split where a step's power
   moves away from the section's mean by more than ``step_fraction`` (default
   :data:`POWER_STEP_FRACTION` = 10 %) of the maximum power (a driver holds a notch within +-10 % of the
   train's range). Neighbouring sections of one regime are joined again when their mean powers are
   within the step, or, for traction, when together they hold one speed (node speeds within
   ``hold_kmh``, :data:`HOLD_KMH`: on a grade the power that holds a speed changes, the driver holds
   the speed); such a row reads ``hold 87 km/h (400 kW)``.
3. *Short sections.*  A section shorter than ``min_length_m`` (default :data:`MIN_SECTION_M` = 200 m),
   shortest first, is merged into the neighbour nearest in regime (brake < coast < traction; ties: the
   nearer mean power, then the longer neighbour), and equal neighbours are joined again (2). Stand rows
   are never merged, and a section that starts or ends at standstill (a departure, the braking into a
   stop) only into a neighbour of its own regime, so every stop keeps its braking row. A merged row's
   ``regime`` is the one covering most of its distance; its energies are differences of the
   trajectory's cumulative columns over the whole row (so they still add up exactly), its powers its
   work over its whole time, so a row may hold a little of another regime (e.g. a coast row with
   a short burst of traction: its ``energy_kwh`` says so).

On St. Gallen-Wil (journey 01 relaxed, KISS, 29.6 km) that gives 16 rows instead of 287 (one per
regime change of the raw steps). A step's power is its work over its time, ``F ds / dt`` =
``F (v0 + v1) / 2`` (the contract's step model: constant force over the step).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

POWER_STEP_FRACTION = 0.1
"""Traction sections are split where the step power differs from the section's mean power by more than
this fraction of the train's maximum traction power."""
COAST_FRACTION = 0.02
"""A step whose traction power and braking power (regenerative + pneumatic) are both below this fraction of
the train's maximum traction power is coasting (the exact optimum's speed grid leaves such slivers where the
continuous optimum coasts)."""
HOLD_KMH = 2.0
"""A traction section whose speed stays within a band this wide (km/h, highest - lowest node speed) holds
the speed: it reads ``hold 87 km/h (400 kW)``, and neighbouring traction sections that hold one speed
together are one row whatever their power (on a grade the power that holds a speed changes)."""
MIN_SECTION_M = 200.0
"""Sections shorter than this (m) are merged into a neighbour (stand rows excepted)."""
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


@dataclass(frozen=True)
class _Steps:
    """A trajectory's node arrays and its steps' regimes as the driver sees them (the steps below share it)."""
    regime: np.ndarray          # (N,) per step: traction, coast, brake or stand
    x: np.ndarray               # (N + 1,) node position (m)
    t: np.ndarray               # (N + 1,) node time (s)
    v: np.ndarray               # (N + 1,) node speed (m/s)
    cum: dict                   # cumulative supply_kwh, wheel_kwh, regen_kwh, pneumatic_kwh per node
    dist: dict                  # per regime, the cumulative distance (m) of its steps per node
    hold_kmh: float


def _check_inputs(table: pd.DataFrame, **params: float) -> np.ndarray:
    """Refuse a trajectory of fewer than two nodes, bad thresholds or unknown regimes; the steps' regimes (N,)."""
    if len(table) < 2:
        raise ValueError(f"driver_advice: a trajectory needs at least two nodes, got {len(table)}")
    for name, value in params.items():
        zero_ok = name == "min_length_m"
        if not (isinstance(value, (int, float)) and math.isfinite(value) and (value > 0 or zero_ok and value == 0)):
            raise ValueError(f"driver_advice: {name} must be a {'number >= 0' if zero_ok else 'positive number'}, "
                             f"got {value!r}")
    regime = table["regime"].to_numpy(object)[:-1]
    unknown = sorted(set(regime) - set(REGIMES))
    if unknown:
        raise ValueError(f"driver_advice: unknown regime(s) {unknown}; expected one of {REGIMES}")
    return regime


def _classify_steps(regime: np.ndarray, p_t: np.ndarray, p_b: np.ndarray, v_end: np.ndarray,
                    coast_w: float) -> np.ndarray:
    """Step 1: each moving step's regime as the driver sees it (tiny traction or braking is coasting;
    a step braking to a standstill is braking however gently). ``p_b``: regenerative + pneumatic power."""
    regime = regime.copy()
    moving = regime != "stand"
    regime[moving & (p_t < coast_w) & (p_b < coast_w)] = "coast"
    regime[moving & (p_t >= coast_w)] = "traction"
    regime[moving & (p_t < coast_w) & (p_b >= coast_w)] = "brake"
    regime[moving & (v_end == 0) & (p_b > 0)] = "brake"  # stopping takes the brake, however gently
    return regime


def _group_runs(regime: np.ndarray, p_t: np.ndarray, dt: np.ndarray, step_w: float) -> list[int]:
    """Step 2: the sections' node bounds (section i runs node bounds[i] -> bounds[i + 1]): a new section
    where the regime changes, or where traction's step power leaves the section's mean by more than step_w."""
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
    return starts + [regime.size]


def _label(s: _Steps, a: int, b: int) -> str:
    """The regime of the section from node a to node b: stand, else the one covering most of its distance."""
    if s.regime[a] == "stand":
        return "stand"
    return max(("traction", "coast", "brake"), key=lambda r: s.dist[r][b] - s.dist[r][a])


def _power_w(s: _Steps, a: int, b: int) -> float:
    """The mean traction power at the wheel (W) from node a to node b (wheel work / time)."""
    span = s.t[b] - s.t[a]
    return (s.cum["wheel_kwh"][b] - s.cum["wheel_kwh"][a]) * _KWH / span if span > 0 else 0.0


def _held(s: _Steps, a: int, b: int) -> bool:
    """Whether the section from node a to node b is traction holding the speed within ``hold_kmh``."""
    return _label(s, a, b) == "traction" and float(np.ptp(s.v[a:b + 1])) * 3.6 <= s.hold_kmh


def _same(s: _Steps, bounds: list[int], i: int, step_w: float) -> bool:
    """Whether sections i and i + 1 read as one: one regime (not stand) and, for traction, mean powers
    within step_w or one held speed together."""
    (a, b), c = bounds[i:i + 2], bounds[i + 2]
    la, lb = _label(s, a, b), _label(s, b, c)
    return la == lb != "stand" and (la != "traction" or abs(_power_w(s, a, b) - _power_w(s, b, c)) <= step_w
                                    or _held(s, a, c))


def _join(s: _Steps, bounds: list[int], step_w: float) -> None:
    """Step 2 (join / hold): merge, in place, every pair of neighbouring sections that read as one."""
    i = 0
    while i < len(bounds) - 2:
        if _same(s, bounds, i, step_w):
            del bounds[i + 1]
            i = max(i - 1, 0)
        else:
            i += 1


def _neighbours(s: _Steps, bounds: list[int], i: int) -> list[int]:
    """The sections a short section i may merge into: its non-stand neighbours, only those of its own
    regime if it starts or ends at standstill."""
    n = len(bounds) - 1
    a, b = bounds[i], bounds[i + 1]
    out = [j for j in (i - 1, i + 1) if 0 <= j < n and _label(s, bounds[j], bounds[j + 1]) != "stand"]
    if s.v[a] == 0 or s.v[b] == 0:                       # starting or stopping: only into its own regime
        out = [j for j in out if _label(s, bounds[j], bounds[j + 1]) == _label(s, a, b)]
    return out


_LEVEL = {"brake": -1, "coast": 0, "traction": 1}


def _merge_short(s: _Steps, bounds: list[int], min_length_m: float, step_w: float) -> None:
    """Step 3: merge, in place, sections shorter than min_length_m (shortest first) into the neighbour
    nearest in regime (brake < coast < traction), then in power, then the longer one; join again after each."""
    x = s.x
    while min_length_m > 0:
        n = len(bounds) - 1
        short = [(x[bounds[i + 1]] - x[bounds[i]], i) for i in range(n)
                 if x[bounds[i + 1]] - x[bounds[i]] < min_length_m and _label(s, bounds[i], bounds[i + 1]) != "stand"
                 and _neighbours(s, bounds, i)]
        if not short:
            break
        _, i = min(short)
        me = _LEVEL[_label(s, bounds[i], bounds[i + 1])]
        cand = _neighbours(s, bounds, i)
        j = min(cand, key=lambda j: (abs(_LEVEL[_label(s, bounds[j], bounds[j + 1])] - me),
                                     abs(_power_w(s, bounds[j], bounds[j + 1]) - _power_w(s, bounds[i], bounds[i + 1])),
                                     -(x[bounds[j + 1]] - x[bounds[j]])))
        del bounds[max(i, j)]                            # the boundary between i and j goes
        _join(s, bounds, step_w)


def _advice_row(s: _Steps, a: int, b: int) -> dict:
    """Step 4: the table row of the section from node a to node b (energies: cumulative differences)."""
    x, t, v, cum = s.x, s.t, s.v, s.cum
    reg = _label(s, a, b)
    span = t[b] - t[a]
    mean = (lambda kwh: kwh * _KWH / span if span > 0 else 0.0)
    wheel, regen, pn = (cum[c][b] - cum[c][a] for c in ("wheel_kwh", "regen_kwh", "pneumatic_kwh"))
    regen_kw = mean(regen) / 1000.0 if reg == "brake" else 0.0
    pn_kw = mean(pn) / 1000.0 if reg == "brake" else 0.0
    if reg == "traction":
        power_kw = mean(wheel) / 1000.0
        text = (f"hold {(v[a] + v[b]) * 1.8:.0f} km/h ({power_kw:.0f} kW)" if _held(s, a, b)
                else f"power {power_kw:.0f} kW")
    elif reg == "brake":
        power_kw = -(regen_kw + pn_kw)
        text = f"brake: regen {regen_kw:.0f} kW + pneumatic {pn_kw:.0f} kW"
    elif reg == "stand":
        power_kw = 0.0
        text = f"stand {span:.0f} s"
    else:
        power_kw = 0.0
        text = "coast"
    return {"start_km": x[a] / 1000.0, "end_km": x[b] / 1000.0, "regime": reg, "advice": text,
            "power_kw": power_kw, "regen_kw": regen_kw, "pneumatic_kw": pn_kw,
            "speed_start_kmh": v[a] * 3.6, "speed_end_kmh": v[b] * 3.6,
            "time_start_s": t[a], "time_end_s": t[b],
            "energy_kwh": cum["supply_kwh"][b] - cum["supply_kwh"][a],
            "wheel_kwh": wheel, "regen_kwh": regen, "pneumatic_kwh": pn}


def _scale_w(trajectory, max_power_w: float | None, p_t: np.ndarray) -> float:
    """The power the thresholds are fractions of (W): ``max_power_w``, else the trajectory's ``train``'s
    maximum traction power, else its highest step traction power (at least 1 W)."""
    if max_power_w is None:
        train = getattr(trajectory, "train", None)
        max_power_w = getattr(train, "max_traction_power_w", None) or float(p_t.max(initial=0.0))
    return max(float(max_power_w), 1.0)


def step_regimes(trajectory, max_power_w: float | None = None, *,
                 coast_fraction: float = COAST_FRACTION) -> np.ndarray:
    """Per step (N,), its regime as the driver's table sees it (step 1 of the module docstring): a moving
    step is coasting where its traction and braking power are both below ``coast_fraction`` of
    ``max_power_w`` (default as in :func:`driver_advice`), braking where its braking power reaches it or
    it brakes to a standstill, else traction; stand steps stay stand."""
    table = trajectory.table if hasattr(trajectory, "table") else trajectory
    regime = _check_inputs(table, coast_fraction=coast_fraction)
    _, p_t, p_r, p_p = _step_power_w(table)
    coast_w = coast_fraction * _scale_w(trajectory, max_power_w, p_t)
    return _classify_steps(regime, p_t, p_r + p_p, table["speed_mps"].to_numpy(float)[1:], coast_w)


def driver_advice(trajectory, max_power_w: float | None = None, *,
                  step_fraction: float = POWER_STEP_FRACTION, coast_fraction: float = COAST_FRACTION,
                  min_length_m: float = MIN_SECTION_M, hold_kmh: float = HOLD_KMH) -> pd.DataFrame:
    """The driver's table of a trajectory (see the module docstring): one row per section, columns
    :data:`COLUMNS`, covering the trip from its first node to its last without gaps.

    ``max_power_w``: the train's maximum traction power (default: the trajectory's ``train`` if it has
    one, else its highest step power); traction splits at ``step_fraction`` of it, and a step whose
    traction and braking power are both below ``coast_fraction`` of it is coasting. Traction sections
    that hold one speed within ``hold_kmh`` are one row; sections shorter than ``min_length_m`` are merged
    into a neighbour (``min_length_m=0``: none). The steps are in the module docstring.
    """
    table = trajectory.table if hasattr(trajectory, "table") else trajectory
    regime = _check_inputs(table, step_fraction=step_fraction, coast_fraction=coast_fraction,
                           min_length_m=min_length_m, hold_kmh=hold_kmh)
    dt, p_t, p_r, p_p = _step_power_w(table)
    scale_w = _scale_w(trajectory, max_power_w, p_t)
    step_w, coast_w = step_fraction * scale_w, coast_fraction * scale_w
    v = table["speed_mps"].to_numpy(float)
    regime = _classify_steps(regime, p_t, p_r + p_p, v[1:], coast_w)
    x = table["position_m"].to_numpy(float)
    ds = np.diff(x)
    s = _Steps(regime=regime, x=x, t=table["time_s"].to_numpy(float), v=v,
               cum={c: table[c].to_numpy(float) for c in ("supply_kwh", "wheel_kwh", "regen_kwh", "pneumatic_kwh")},
               dist={r: np.concatenate([[0.0], np.cumsum(np.where(regime == r, ds, 0.0))]) for r in REGIMES},
               hold_kmh=hold_kmh)
    bounds = _group_runs(regime, p_t, dt, step_w)
    _join(s, bounds, step_w)
    _merge_short(s, bounds, min_length_m, step_w)
    rows = [_advice_row(s, a, b) for a, b in zip(bounds[:-1], bounds[1:])]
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


__all__ = ["driver_advice", "energy_breakdown", "step_regimes",
           "POWER_STEP_FRACTION", "COAST_FRACTION", "HOLD_KMH", "MIN_SECTION_M",
           "COLUMNS", "REGIMES"]
