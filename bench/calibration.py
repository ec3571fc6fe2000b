"""Benchmark: the thesis grid search (17 x 29 = 493 pairs, both modes) on the default recording.

Target (issue 3): the whole grid in <= 2 s on this machine.  The one-off kernel
compilation (or load from numba's cache) is reported apart as
``kernel_warm_up_seconds``; ``first_grid_seconds`` is the first grid after it and
``grid_seconds`` the median of the repeats.
Last line: JSON.

    .venv/bin/python bench/calibration.py [--repeats 5]
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from trainlib import calibration as C  # noqa: E402
from trainlib.readers import default_route  # noqa: E402

TARGET_S = 2.0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--recording", default=None)
    args = ap.parse_args(argv)
    route = default_route()
    rec = C.load_recording(args.recording, route=route)
    warm_s = C.warm_up_kernels()          # one-off: compile or load the kernels from numba's cache
    t0 = time.perf_counter()
    res = C.grid_search(route, rec, progress=False)
    cold = time.perf_counter() - t0
    runs, resets, accs = [], [], []
    for _ in range(args.repeats):
        r = C.grid_search(route, rec, progress=False)
        runs.append(r.grid_seconds)
        resets.append(r.reset_seconds)
        accs.append(r.accumulated_seconds)
    t0 = time.perf_counter()
    ref = C.refine(route, rec, res, mode="accumulated")
    refine_s = time.perf_counter() - t0
    truth = res.truth()
    at = truth or (res.mu, res.cd)
    se = {m: {k: round(v, 7) for k, v in C.standard_errors(route, rec, *at, mode=m).items()
              if k.startswith("se") or k == "corr"} for m in ("reset", "accumulated")}
    out = {
        "bench": "calibration_grid",
        "n_pairs": int(res.mu_grid.size * res.cd_grid.size),
        "n_segments": res.n_segments, "n_scored": res.n_scored,
        "kernel_warm_up_seconds": round(warm_s, 4),
        "first_grid_seconds": round(cold, 4),
        "grid_seconds": round(statistics.median(runs), 4),
        "grid_seconds_min": round(min(runs), 4), "grid_seconds_max": round(max(runs), 4),
        "reset_seconds": round(statistics.median(resets), 4),
        "accumulated_seconds": round(statistics.median(accs), 4),
        "target_seconds": TARGET_S, "meets_target": statistics.median(runs) <= TARGET_S,
        "mu": res.mu, "cd": res.cd, "rmse_reset_mps": round(res.rmse_reset_mps, 6),
        "rmse_accumulated_mps": round(res.rmse_accumulated_mps, 6),
        "mu_accumulated": res.mu_accumulated, "cd_accumulated": res.cd_accumulated,
        "rmse_accumulated_min_mps": round(res.rmse_accumulated_min_mps, 6),
        "refined_accumulated": {"mu": round(ref.mu, 7), "cd": round(ref.cd, 4),
                                "rmse_mps": round(ref.rmse_mps, 6), "nfev": ref.nfev,
                                "seconds": round(refine_s, 3)},
        "standard_errors_at_truth": se,
        "true_mu": truth[0] if truth else None, "true_cd": truth[1] if truth else None,
        "repeats": args.repeats, "cpus": os.cpu_count(),
        "load_avg_1min": round(os.getloadavg()[0], 2),
    }
    print(f"grid {out['n_pairs']} pairs x {res.n_scored} segments: warm-up {warm_s:.3f} s, first {cold:.3f} s, median "
          f"{out['grid_seconds']:.3f} s (reset {out['reset_seconds']:.3f} s, accumulated "
          f"{out['accumulated_seconds']:.3f} s), target {TARGET_S} s")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
