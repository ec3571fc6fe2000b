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
* a seeded driver (:class:`trainlib.calibration.DriverConfig`): power notches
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
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

HERE = Path(__file__).resolve().parent
TRUE_MU = 0.00275
TRUE_CD = 0.65
SEED = 2026
NOISE_MPS = 0.2


def make(route=None, seed: int = SEED, noise_mps: float = NOISE_MPS, mu: float = TRUE_MU, cd: float = TRUE_CD,
         source: str = "recorded_trip.csv"):
    """The recording, the true (noise-free) speeds and the metadata, as the files hold them."""
    from trainlib.calibration import synthesize_recording
    from trainlib.route import default_route

    route = route or default_route()
    rec, v_true, meta = synthesize_recording(route, mu, cd, seed=seed, noise_mps=noise_mps, source=source)
    meta = {
        "description": "SYNTHETIC recorded trip (not measured data): a seeded driver on the default route "
                       "simulated with known mu and C_d, braking stretches and 0.2 m/s speed-sensor noise; "
                       "a public stand-in for the thesis's private company recording (thesis 2.2, 3.3).",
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
