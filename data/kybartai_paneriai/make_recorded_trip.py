"""Make the SYNTHETIC recorded trip on the default route (deterministic, seeded).

The thesis fits mu and C_d to a private company recording (thesis 2.2, 3.3).  This
script makes a public stand-in whose true parameters are known, so the grid search
of :mod:`trainlib.calibration` can be checked against them:

* points: the default route's 434 raw points (``route.raw.distance_m``);
* true parameters mu = 0.00275, C_d = 0.65 (the thesis publishes 0.0032 / 0.8 and
  hid its fitted values); m = 1.75e6 kg and A = 12.5 m^2 as in the thesis.
  mu lies ON the thesis grid on purpose: one mu grid step (0.00025) changes the
  resistance by ~4.3 kN, which only a C_d change of ~1.4 could offset at 20 m/s, so
  an off-grid mu is absorbed by a large C_d error at every grid point;
* a seeded driver (:class:`DriverConfig` below): power notches
  0..1600 kW held over stretches, easing off near limits; braking with power off
  before slower zones and at six random "signals", as an extra deceleration
  (force m a, simulated as friction mu + a/g) so braking segments do not follow the
  physics at the recorded power; they are flagged ``braking``;
* the true trip runs the batch physics over the route's 50 m steps split at the
  points (``route.steps(boundaries)``), from a standing start (0.1 m/s floor);
* speed-sensor noise: Gaussian, sigma 0.2 m/s, ``numpy.random.default_rng(2026)``;
  a reading that would be negative is 0.

Writes ``recorded_trip.csv`` (distance_m, speed_mps, power_kw, braking) and
``recorded_trip.json`` (metadata with the true values).  Run from the repository:

    .venv/bin/python data/kybartai_paneriai/make_recorded_trip.py

The generator (:func:`synthesize_recording`) lives here, next to the data it makes, and not in
:mod:`trainlib.calibration`, which only fits; the tests import it from this file to make
recordings of known parameters on other routes.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from trainlib.calibration import Recording, recording_steps
from trainlib.physics import KMH, TrainParams, simulate
from trainlib.readers import default_route

HERE = Path(__file__).resolve().parent
TRUE_MU = 0.00275
TRUE_CD = 0.65
SEED = 2026
NOISE_MPS = 0.2


@dataclass(frozen=True)
class DriverConfig:
    """The synthetic driver: power notches held over stretches, braking for slower zones and signals."""

    hold_points: tuple[int, int] = (3, 12)
    """A notch is held for this many recording points (drawn uniformly, inclusive)."""
    target_kmh: tuple[float, float] = (55.0, 85.0)
    """Cruise speed wished for each stretch, drawn uniformly (below the limit)."""
    limit_margin_kmh: float = 4.0
    """The driver stays this far below the speed limit."""
    start_notch: int = 8
    """Notch for the first stretch (a standing start at full power)."""
    lookahead_m: float = 2000.0
    """The driver judges the grade over this distance ahead when picking a notch."""
    adjust_s: float = 300.0
    """The driver picks a notch that would reach the wished speed in about this time."""
    correct_kmh: float = 8.0
    """Inside a stretch the driver steps one notch when the speed is this far off the wish."""
    n_signal_stops: int = 6
    """Braking events for signals, at random places."""
    signal_points: tuple[int, int] = (1, 3)
    """Length of a signal braking event in recording points."""
    signal_slowdown: tuple[float, float] = (0.35, 0.75)
    """A signal event brakes to this fraction of the speed at its start (drawn per event)."""
    brake_decel_mps2: tuple[float, float] = (0.04, 0.12)
    """Extra braking deceleration, drawn per event (m/s^2)."""
    first_event_m: float = 10_000.0
    """No signal braking before this distance."""


def synthesize_recording(route, mu: float, cd: float, *, seed: int = 0, noise_mps: float = 0.2,
                         distance_m=None, params: TrainParams | None = None,
                         driver: DriverConfig | None = None, v0_mps: float | None = None,
                         source: str = "<synthetic>"):
    """A recorded trip with known mu and C_d: a seeded driver, braking stretches, sensor noise.

    The true trip runs the batch physics over the route's steps split at the
    recording points ``distance_m`` (default: the route's raw points).  The driver
    holds power notches (0..max kW) over stretches, re-deciding from the speed;
    before a slower zone and at a few random "signals" it brakes with power off.
    Braking is an extra deceleration ``a`` (a force ``m a`` against the motion,
    simulated as friction ``mu + a / g``), so braking segments are *not*
    consistent with the physics at the recorded power.  The recorded speed is the
    true speed plus Gaussian noise ``noise_mps`` from ``numpy.random.default_rng(seed)``,
    read as 0 when it would be negative (a speed sensor reads no negative speed).

    Returns ``(recording, true_speed_mps, meta)``.
    """
    params = params or TrainParams()
    driver = driver or DriverConfig()
    rng = np.random.default_rng(seed)
    x = np.asarray(route.raw.distance_m if distance_m is None else distance_m, float)
    n = x.size
    if n < 3:
        raise ValueError(f"{source}: need at least three recording points, got {n}")
    levels = np.asarray(params.power_levels_kw, float)
    top = levels.size - 1
    placeholder = Recording(x, np.zeros(n), np.zeros(n), np.zeros(n, bool), source=source)
    rs = recording_steps(route, placeholder, params)
    st = rs.steps
    seg_limit = np.minimum.reduceat(rs.vmax_mps, rs.point_edge[:-1])       # lowest limit of each segment
    seg_len = np.diff(x)
    margin = driver.limit_margin_kmh * KMH

    # signal braking events: start point, length, deceleration, slow-down, drawn once
    candidates = np.flatnonzero(x[:-1] >= driver.first_event_m)
    signal_event = np.full(n - 1, -1)
    event_decel, event_frac = [], []
    if candidates.size and driver.n_signal_stops:
        starts = np.sort(rng.choice(candidates, size=min(driver.n_signal_stops, candidates.size), replace=False))
        for k, s0 in enumerate(starts):
            length = int(rng.integers(driver.signal_points[0], driver.signal_points[1] + 1))
            signal_event[s0:s0 + length] = k
            event_decel.append(float(rng.uniform(*driver.brake_decel_mps2)))
            event_frac.append(float(rng.uniform(*driver.signal_slowdown)))
    event_target = {}

    def new_hold() -> int:
        return int(rng.integers(driver.hold_points[0], driver.hold_points[1] + 1))

    v_true = np.empty(n)
    power_kw = np.zeros(n)
    braking = np.zeros(n, bool)
    decel = np.zeros(n - 1)
    v = params.v_floor_mps if v0_mps is None else float(v0_mps)
    v_true[0] = v
    notch, hold_left = int(driver.start_notch), new_hold()
    target = rng.uniform(*driver.target_kmh) * KMH
    correct = driver.correct_kmh * KMH
    v_prev = v
    for i in range(n - 1):
        nxt_limit = seg_limit[i + 1] if i + 1 < n - 1 else seg_limit[i]
        a_brake = 0.0
        if v > nxt_limit - 0.5 * margin and nxt_limit < seg_limit[i] - 1e-9:
            # slower zone ahead: brake to a little below it over this segment
            vt = max(nxt_limit - margin, 1.0)
            a_brake = float(np.clip((v * v - vt * vt) / (2.0 * seg_len[i]), driver.brake_decel_mps2[0], 0.4))
        elif signal_event[i] >= 0:
            k = int(signal_event[i])
            vt = event_target.setdefault(k, event_frac[k] * v)
            need = (v * v - vt * vt) / (2.0 * seg_len[i])
            if need > 0.01:
                a_brake = float(min(event_decel[k], need))
        if a_brake > 0:
            p_kw = 0.0
            hold_left = 0                     # re-decide after braking
        else:
            if hold_left <= 0:
                # a new stretch: wish a speed, estimate the notch that holds it on the grade ahead
                # and closes the gap in about adjust_s, then err by up to one notch
                target = min(rng.uniform(*driver.target_kmh) * KMH, seg_limit[i] - margin)
                ahead = min(x[-1], x[i] + driver.lookahead_m)
                grade = float(route.slope_between(x[i], ahead)) if ahead > x[i] else 0.0
                force = params.mass_kg * params.g_mps2 * (mu + grade) \
                    + 0.5 * params.rho_kgm3 * cd * params.area_m2 * target * target
                p_need = force * target + 0.5 * params.mass_kg * (target * target - v * v) / driver.adjust_s
                notch = int(np.rint(p_need / (levels[1] * 1000.0))) + int(rng.integers(-1, 2))
                hold_left = new_hold()
            elif v < target - correct:
                notch += 1                     # falling well short of the wish: one notch up
            elif v > target + correct:
                notch -= 1
            notch = int(np.clip(notch, 0, top))
            if v > seg_limit[i] - 0.5 * margin and v >= v_prev and notch > 0:
                notch -= 1                     # close to the limit and gaining: ease off
            if v < 0.5 * target and notch < top - 2:
                notch = top - 2                # never crawl: at least 1200 kW when far too slow
            p_kw = float(levels[notch])
            hold_left -= 1
        sl = slice(int(rs.point_edge[i]), int(rs.point_edge[i + 1]))
        fin = simulate(v, p_kw * 1000.0, st.ds_m[sl], st.dh_m[sl], rs.vmax_mps[sl], params,
                       mu=mu + a_brake / params.g_mps2, cd=cd, final=True)
        v_prev, v = v, float(fin.v_mps[0])
        v_true[i + 1] = v
        power_kw[i] = p_kw
        braking[i] = a_brake > 0
        decel[i] = a_brake
    power_kw[-1] = power_kw[-2]
    noise = rng.normal(0.0, noise_mps, n) if noise_mps > 0 else np.zeros(n)
    v_rec = np.maximum(v_true + noise, 0.0)
    meta = {
        "synthetic": True,
        "true_params": {"mu": float(mu), "cd": float(cd), "mass_kg": params.mass_kg, "area_m2": params.area_m2},
        "seed": int(seed), "noise_mps": float(noise_mps), "n_points": int(n),
        "n_braking_segments": int(braking[:-1].sum()),
        "braking_decel_mps2": {str(int(k)): round(float(decel[k]), 6) for k in np.flatnonzero(braking[:-1])},
        "v0_mps": float(v_true[0]), "driver": dataclasses.asdict(driver),
        "braking_model": "extra deceleration a (m/s^2) simulated as friction mu + a/g, power off",
        "row_convention": "power_kw and braking of row i hold from point i to point i+1; last row unused",
    }
    rec = Recording(x, v_rec, power_kw, braking, source=source, meta=meta)
    return rec, v_true, meta


def make(route=None, seed: int = SEED, noise_mps: float = NOISE_MPS, mu: float = TRUE_MU, cd: float = TRUE_CD,
         source: str = "recorded_trip.csv"):
    """The recording, the true (noise-free) speeds and the metadata, as the files hold them."""
    route = route or default_route()
    rec, v_true, meta = synthesize_recording(route, mu, cd, seed=seed, noise_mps=noise_mps, source=source)
    meta = {
        "description": "SYNTHETIC recorded trip (not measured data): a seeded driver on the default route "
                       "simulated with known mu and C_d, braking stretches and 0.2 m/s speed-sensor noise; "
                       "a public stand-in for the thesis's private company recording (thesis 2.2, 3.3).",
        # the name the shipped JSON has always carried (the function moved here from trainlib.calibration)
        "generator": "data/kybartai_paneriai/make_recorded_trip.py (trainlib.calibration.synthesize_recording)",
        "route": route.name,
        "columns": {"distance_m": "along-track position of the point (m)",
                    "speed_mps": "recorded speed at the point (m/s), true speed + sensor noise",
                    "power_kw": "engine power from this point to the next (kW)",
                    "braking": "true if the driver braked from this point to the next"},
        "thesis_published_params": {"mu": 0.0032, "cd": 0.8},
        **meta,
    }
    return rec, v_true, meta


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(HERE / "recorded_trip.csv"), help="CSV to write (JSON beside it)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    rec, _, meta = make(source=out.name)
    rec.to_csv(out)
    out.with_suffix(".json").write_text(json.dumps(meta, indent=2) + "\n")
    print(json.dumps({"csv": str(out), "n_points": rec.n_points, "n_braking_segments": meta["n_braking_segments"],
                      "true_mu": meta["true_params"]["mu"], "true_cd": meta["true_params"]["cd"]}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
