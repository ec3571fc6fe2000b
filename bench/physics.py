"""Physics speed benchmark (issue 2): scipy reference vs the compiled trainlib kernel.

Times, in one process on the default route (thesis reference trip settings):

* the scipy reference (:mod:`trainlib.reference`, a Brent solve per step) for one trip
  at 800 kW from the 0.1 m/s floor;
* trainlib's :func:`trainlib.physics.simulate_trip` for the same trip (median of many
  repeats, after a warm-up call so JIT compilation is excluded);
* trainlib for a batch of 256 trips at different constant powers, per trip: the end state
  (:func:`trainlib.physics.simulate_steps_final`, ``batch_trip_s``, the form searches over
  many schedules use) and the full v/t/energy trajectories
  (:func:`trainlib.physics.simulate_batch`, ``batch_full_trip_s``).  Full trajectories of 256
  trips are 22 MB of output; the time merely to allocate and write that much memory is
  printed too (``full_output_write_floor_trip_s``), as it bounds the full-trajectory speed.
  Full trajectories run single-threaded unless the batch is huge
  (``physics._PARALLEL_FULL_FACTOR``); the same batch forced onto the threaded lane kernel is
  timed too (``batch_full_threaded_trip_s``), to keep that choice checked.

Reference and trainlib timings are interleaved over several rounds (medians), so that a
change of machine load during the run affects both alike.  The last printed line is JSON.
Targets: speedup_single >= 50, speedup_batch >= 1000.
Run: ``.venv/bin/python bench/physics.py [--rounds N]``.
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
    from trainlib.readers import DEFAULT_ROUTE_DIR, default_route

    if (DEFAULT_ROUTE_DIR / "route.json").exists():
        return default_route(), "default"
    print(f"NOTE: default route data not found at {DEFAULT_ROUTE_DIR}; "
          f"using a SYNTHETIC 180.45 km route instead")
    return synthetic_route(), "synthetic"


def timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5,
                    help="rounds; each times the reference once, then ours (medians over all rounds)")
    ap.add_argument("--repeats", type=int, default=40, help="single-trip repeats per round")
    ap.add_argument("--batch-repeats", type=int, default=3, help="batch repeats per round")
    ap.add_argument("--batch", type=int, default=256, help="trips in the batch")
    args = ap.parse_args(argv)

    route, kind = load_bench_route()
    params = TrainParams()
    steps = route.steps()
    n_steps = steps.n_steps
    vmax = np.minimum(steps.vmax_mps, params.max_speed_mps)
    print(f"route: {route.name} ({kind}), {route.length_m / 1000:.2f} km, {n_steps} steps of "
          f"{route.ds_m:g} m; lane-kernel threads: {physics._num_threads()}, cpus: {os.cpu_count()}, "
          f"load average: {os.getloadavg()[0]:.1f}")

    powers = np.linspace(100e3, 1600e3, args.batch)                      # B different constant powers
    sched = np.repeat(powers[:, None], n_steps, axis=1)

    def run_single():
        return simulate_trip(route, 800e3, params)

    def run_batch_final():
        return simulate_steps_final(params.v_floor_mps, sched, steps.ds_m, steps.dh_m, vmax, params.mass_kg,
                                    params.mu, params.cd, params.area_m2, params.v_floor_mps)

    def run_batch_full():
        return simulate_batch(route, sched, params)

    def run_batch_full_threaded():                                       # the same, forced onto the threads
        factor = physics._PARALLEL_FULL_FACTOR
        physics._PARALLEL_FULL_FACTOR = 1
        try:
            return simulate_batch(route, sched, params)
        finally:
            physics._PARALLEL_FULL_FACTOR = factor

    def run_write_floor():                                               # memory floor of full trajectories
        for _ in range(3):
            np.empty((args.batch, n_steps + 1)).fill(1.0)

    # warm-up: JIT compilation (or cache load) is excluded from the timings
    trip, fin, full, full_thr = run_single(), run_batch_final(), run_batch_full(), run_batch_full_threaded()
    t_ref, t_single, t_final, t_full, t_full_thr, t_floor = [], [], [], [], [], []
    ref_trip = None
    for _ in range(args.rounds):                                         # interleaved against load drift
        t0 = time.perf_counter()
        ref_trip = reference.simulate_trip_ref(route, 800e3, params)
        t_ref.append(time.perf_counter() - t0)
        t_single += [timed(run_single) for _ in range(args.repeats)]
        t_final += [timed(run_batch_final) / args.batch for _ in range(args.batch_repeats)]
        t_full += [timed(run_batch_full) / args.batch for _ in range(args.batch_repeats)]
        t_full_thr += [timed(run_batch_full_threaded) / args.batch for _ in range(args.batch_repeats)]
        t_floor.append(timed(run_write_floor) / args.batch)
    ref_s, single_s = statistics.median(t_ref), statistics.median(t_single)
    final_s, full_s, floor_s = statistics.median(t_final), statistics.median(t_full), statistics.median(t_floor)
    full_thr_s = statistics.median(t_full_thr)

    dv = float(np.max(np.abs(trip.v_mps - ref_trip.v_mps)))
    print(f"reference (scipy brentq per step), 800 kW from {params.v_floor_mps} m/s: {ref_s * 1e3:.1f} ms per trip "
          f"(median of {args.rounds}); arrival {ref_trip.arrival_s:.1f} s, {ref_trip.energy_kwh:.1f} kWh")
    print(f"trainlib simulate_trip: {single_s * 1e6:.1f} us per trip (median of {len(t_single)}); "
          f"max |v - v_ref| = {dv:.2e} m/s")
    print(f"trainlib simulate_steps_final, {args.batch} trips at {powers[0] / 1e3:.0f}..{powers[-1] / 1e3:.0f} kW "
          f"(end state): {final_s * 1e6:.2f} us per trip ({final_s / n_steps * 1e9:.2f} ns per step)")
    print(f"trainlib simulate_batch, same {args.batch} trips (full v, t, energy trajectories): "
          f"{full_s * 1e6:.2f} us per trip ({full_s / n_steps * 1e9:.2f} ns per step); merely allocating and "
          f"writing three ({args.batch}, {n_steps + 1}) float arrays costs {floor_s * 1e6:.2f} us per trip here")
    print(f"  the same on the threaded lane kernel ({physics._num_threads()} threads): "
          f"{full_thr_s * 1e6:.2f} us per trip")

    np.testing.assert_array_equal(fin.t_s, full.t_s[:, -1])
    for a, b in ((full.v_mps, full_thr.v_mps), (full.t_s, full_thr.t_s), (full.energy_j, full_thr.energy_j)):
        np.testing.assert_array_equal(a, b)
    dv_batch = 0.0
    for b in (0, int(np.argmin(np.abs(powers - 800e3))), args.batch - 1):
        r = reference.simulate_trip_ref(route, float(powers[b]), params)
        dv_batch = max(dv_batch, float(np.max(np.abs(full.v_mps[b] - r.v_mps))),
                       abs(float(fin.v_mps[b]) - float(r.v_mps[-1])))
    print(f"batch rows {powers[0] / 1e3:.0f}, 800, {powers[-1] / 1e3:.0f} kW vs reference: "
          f"max |v - v_ref| = {dv_batch:.2e} m/s")

    out = {
        "route": kind,
        "n_steps": n_steps,
        "batch": args.batch,
        "ref_trip_s": ref_s,
        "single_trip_s": single_s,
        "batch_trip_s": final_s,
        "batch_mode": "end state (simulate_steps_final)",
        "batch_full_trip_s": full_s,
        "batch_full_threaded_trip_s": full_thr_s,
        "full_output_write_floor_trip_s": floor_s,
        "speedup_single": ref_s / single_s,
        "speedup_batch": ref_s / final_s,
        "speedup_batch_full": ref_s / full_s,
        "max_abs_dv_mps": max(dv, dv_batch),
        "load_average_1min": os.getloadavg()[0],
        "targets": {"speedup_single": 50, "speedup_batch": 1000},
    }
    print(f"speedup single {out['speedup_single']:.0f}x (target 50); batch end state {out['speedup_batch']:.0f}x "
          f"(target 1000); batch full trajectories {out['speedup_batch_full']:.0f}x")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
