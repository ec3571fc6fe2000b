"""Physics speed benchmark (issue 2): scipy reference vs the compiled trainlib kernel.

Times, in one process on the default route (thesis reference trip settings):

* the scipy reference (:mod:`trainlib.reference`, a Brent solve per step) for one trip
  at 800 kW from the 0.1 m/s floor;
* trainlib's :func:`trainlib.physics.simulate_trip` for the same trip (median of many
  repeats, after a warm-up call so JIT compilation is excluded);
* trainlib's :func:`trainlib.physics.simulate_batch` for 256 trips at different constant
  powers (full trajectories), reported per trip; and, for information,
  :func:`trainlib.physics.simulate_steps_final` (end state only) for the same batch.

The last printed line is JSON.  Targets: speedup_single >= 50, speedup_batch >= 1000.
Run: ``.venv/bin/python bench/physics.py [--repeats N] [--ref-repeats N]``.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from trainlib import physics, reference  # noqa: E402
from trainlib.physics import TrainParams, simulate_batch, simulate_steps_final, simulate_trip  # noqa: E402


def synthetic_route(length_m: float = 180_450.0, n_points: int = 434, seed: int = 0):
    """A stand-in route of the thesis's length: smooth random terrain with a few speed zones."""
    from trainlib.route import RawRoute, SpeedZone, build_route

    rng = np.random.default_rng(seed)
    x = np.linspace(0.0, length_m, n_points)
    terrain = np.cumsum(rng.normal(0.0, 2.0, n_points))
    h = 60.0 + terrain - np.linspace(0.0, terrain[-1], n_points) + rng.normal(0.0, 1.5, n_points)
    zones = (SpeedZone(0.0, 3000.0, 40.0), SpeedZone(80_000.0, 86_000.0, 60.0),
             SpeedZone(length_m - 3000.0, length_m, 40.0))
    raw = RawRoute("synthetic", "bench/physics.py synthetic", x, h, zones=zones)
    return build_route(raw, sigma_m=1000.0, ds_m=50.0)


def load_bench_route():
    """The default route, or a synthetic 180.45 km one (with a message) if its data are missing."""
    from trainlib.route import DEFAULT_ROUTE_DIR, default_route

    if (DEFAULT_ROUTE_DIR / "route.json").exists():
        return default_route(), "default"
    print(f"NOTE: default route data not found at {DEFAULT_ROUTE_DIR}; "
          f"using a SYNTHETIC 180.45 km route instead")
    return synthetic_route(), "synthetic"


def median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=200, help="repeats of the single trip (median)")
    ap.add_argument("--batch-repeats", type=int, default=15, help="repeats of the batch (median)")
    ap.add_argument("--ref-repeats", type=int, default=3, help="repeats of the reference trip (median)")
    ap.add_argument("--batch", type=int, default=256, help="trips in the batch")
    args = ap.parse_args(argv)

    route, kind = load_bench_route()
    params = TrainParams()
    n_steps = route.steps().n_steps
    print(f"route: {route.name} ({kind}), {route.length_m / 1000:.2f} km, {n_steps} steps of "
          f"{route.ds_m:g} m; numba threads: {physics.numba.get_num_threads()}, cpus: {os.cpu_count()}")

    # scipy reference, one trip at 800 kW from the floor
    ref_trip = None

    def run_ref():
        nonlocal ref_trip
        ref_trip = reference.simulate_trip_ref(route, 800e3, params)

    ref_s = median_time(run_ref, args.ref_repeats)
    print(f"reference (scipy brentq per step): {ref_s * 1e3:.1f} ms per trip "
          f"(median of {args.ref_repeats}); arrival {ref_trip.arrival_s:.1f} s, {ref_trip.energy_kwh:.1f} kWh")

    # trainlib single trip
    trip = simulate_trip(route, 800e3, params)                           # warm-up / JIT compile
    single_s = median_time(lambda: simulate_trip(route, 800e3, params), args.repeats)
    dv = float(np.max(np.abs(trip.v_mps - ref_trip.v_mps)))
    print(f"trainlib simulate_trip: {single_s * 1e6:.1f} us per trip (median of {args.repeats}); "
          f"{single_s / n_steps * 1e9:.1f} ns per step; max |v - v_ref| = {dv:.2e} m/s")

    # trainlib batch of B trips at different constant powers (full trajectories)
    powers = np.linspace(100e3, 1600e3, args.batch)
    sched = np.repeat(powers[:, None], n_steps, axis=1)
    res = simulate_batch(route, sched, params)                           # warm-up
    batch_s = median_time(lambda: simulate_batch(route, sched, params), args.batch_repeats) / args.batch
    row = int(np.argmin(np.abs(powers - 800e3)))
    print(f"trainlib simulate_batch ({args.batch} trips, full trajectories): {batch_s * 1e6:.2f} us per trip "
          f"(median of {args.batch_repeats}); {batch_s / n_steps * 1e9:.2f} ns per step")

    # end state only
    steps = route.steps()
    vmax = np.minimum(steps.vmax_mps, params.max_speed_mps)

    def run_final():
        return simulate_steps_final(params.v_floor_mps, sched, steps.ds_m, steps.dh_m, vmax, params.mass_kg,
                                    params.mu, params.cd, params.area_m2, params.v_floor_mps)

    fin = run_final()
    final_s = median_time(run_final, args.batch_repeats) / args.batch
    print(f"trainlib simulate_steps_final ({args.batch} trips, end state): {final_s * 1e6:.2f} us per trip")
    assert np.allclose(fin.t_s, res.t_s[:, -1], rtol=0, atol=1e-9)

    # check a few batch rows against the reference too
    dv_batch = 0.0
    for b in (0, row, args.batch - 1):
        r = reference.simulate_trip_ref(route, float(powers[b]), params)
        dv_batch = max(dv_batch, float(np.max(np.abs(res.v_mps[b] - r.v_mps))))
    print(f"batch rows vs reference: max |v - v_ref| = {dv_batch:.2e} m/s")

    out = {
        "route": kind,
        "n_steps": n_steps,
        "ref_trip_s": ref_s,
        "single_trip_s": single_s,
        "batch_trip_s": batch_s,
        "batch_final_trip_s": final_s,
        "speedup_single": ref_s / single_s,
        "speedup_batch": ref_s / batch_s,
        "speedup_batch_final": ref_s / final_s,
        "max_abs_dv_mps": max(dv, dv_batch),
        "targets": {"speedup_single": 50, "speedup_batch": 1000},
    }
    print(f"speedup single {out['speedup_single']:.0f}x (target 50), batch {out['speedup_batch']:.0f}x "
          f"(target 1000), batch end-state {out['speedup_batch_final']:.0f}x")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
