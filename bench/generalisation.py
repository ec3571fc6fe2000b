"""The route-general policy on instances it never saw, against the exact optimum (issue 12).

    python bench/generalisation.py [--policy models/general] [--workers 2] [--generated 50]
                                   [--per-route-run runs/final_shielded] [--csv FILE]

The test suite is fixed (no retraining, nothing chosen on it):

* ``--generated`` routes from :data:`trainlib.generator.TEST_SEEDS` (never used in training or for
  validation), each at a slack s ~ U(0.05, 0.8) and a mass ~ U(0.8, 1.2) x 1750 t drawn from a
  seeded generator;
* the default route (Kybartai-Paneriai stand-in) at t_max = 15 000 s, nominal mass;
* every TTOBench track in data/ttobench/tracks at s = 0.1, 0.3, 0.6 and masses 0.9 / 1.0 / 1.1.

Per instance: the policy's (shielded) energy and arrival, driven as ``python -m trainlib drive`` drives
(what it is told of slack, mass and grades searched before departure, then the trip improved by
rollout with the policy as base and polished by local search, ``trainlib.general.drive_searched``; the
policy as trained beside it, ``policy_*`` and the JSON's ``policy_alone``, the views' pick before the
rollout, ``views_*`` and ``views_only``, and the rollout's trip before the polish, ``rollout_*`` and
``rollout_only``), the exact optimum (``trainlib.optimal``,
default settings), the best on-time constant power and the punctual heuristic; on the default
route also the per-route ``final_shielded`` model if a trained run is found (``make run`` writes
runs/final_shielded).  Last line JSON.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from trainlib.general_training import benchmark_suite, evaluate_instance, gap_summary, load_policy  # noqa: E402

def per_route_model(run_dir: Path) -> dict | None:
    """The per-route final_shielded model on the default route (if a trained run is there)."""
    if not (run_dir / "model.pt").exists():
        return None
    from trainlib.training import evaluate_run, load_run

    ev = evaluate_run(load_run(run_dir))
    return {"run": str(run_dir), "energy_kwh": ev["energy_kwh"], "arrival_s": ev["arrival_s"]}


def run_suite(fn, tasks, workers: int) -> list:
    """``fn`` over the suite's tasks in ``workers`` processes (spawned), with a progress bar."""
    from tqdm.auto import tqdm

    if workers <= 1:
        return [fn(t) for t in tqdm(tasks, desc="suite")]
    import multiprocessing as mp
    import os

    # one thread per worker for the lane kernel and the matrix products: the workers already fill the
    # cores, and threads of their own would wait for each other's time slices (the same bits either way)
    single = {k: "1" for k in ("NUMBA_NUM_THREADS", "OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    before = {k: os.environ.get(k) for k in single}
    os.environ.update(single)
    try:
        with mp.get_context("spawn").Pool(workers) as pool:
            return list(tqdm(pool.imap(fn, tasks), total=len(tasks), desc="suite"))
    finally:
        for k, v in before.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default=None, help="policy folder (default: models/general)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--generated", type=int, default=50)
    ap.add_argument("--per-route-run", default=str(REPO / "runs" / "final_shielded"))
    ap.add_argument("--csv", default=None, help="write the per-instance table here")
    args = ap.parse_args(argv)
    t_all = time.perf_counter()
    load_policy(args.policy)                     # refuse a damaged policy before the suite starts
    tasks = [(g, spec, args.policy) for g, spec in benchmark_suite(args.generated)]
    rows = run_suite(evaluate_instance, tasks, args.workers)
    import pandas as pd

    df = pd.DataFrame(rows)
    if args.csv:
        from trainlib.fileio import atomic_writer

        with atomic_writer(args.csv, "w", newline="") as fh:
            df.to_csv(fh, index=False)
    pd.set_option("display.width", 200)
    print(df[["group", "instance", "length_km", "slack", "mass_t", "energy_kwh", "optimum_kwh", "gap_pct",
              "best_constant_kwh", "heuristic_kwh", "on_time"]].to_string(index=False, float_format=lambda x: f"{x:.2f}"))
    print(df.groupby("group")[["gap_pct", "policy_gap_pct", "views_gap_pct", "rollout_gap_pct", "gap_vs_best_constant_pct",
                               "best_constant_gap_pct",
                               "heuristic_gap_pct"]]
          .describe(percentiles=[0.5, 0.95]).T.to_string(float_format=lambda x: f"{x:.2f}"))
    info_path = Path(args.policy or REPO / "models" / "general") / "training.json"
    train_s = json.loads(info_path.read_text()).get("wall_s")
    worst = df.loc[df["gap_pct"].idxmax()]
    print(f"worst instance: {worst['instance']} (slack {worst['slack']:.2f}, mass {worst['mass_t']:.0f} t): "
          f"{worst['gap_pct']:.2f} % above its optimum")
    prm = per_route_model(Path(args.per_route_run))
    d = df[df.group == "default"].iloc[0]
    if prm is None:
        print(f"default route: general {d['energy_kwh']:.1f} kWh vs optimum {d['optimum_kwh']:.1f} kWh "
              f"({d['gap_pct']:+.2f} %); per-route final_shielded: no trained run at {args.per_route_run} "
              f"(make run writes it)")
    else:
        print(f"default route: general {d['energy_kwh']:.1f} kWh ({d['gap_pct']:+.2f} %), per-route final_shielded "
              f"{prm['energy_kwh']:.1f} kWh ({100 * (prm['energy_kwh'] / d['optimum_kwh'] - 1):+.2f} %), "
              f"optimum {d['optimum_kwh']:.1f} kWh")
    ratio = df["search_ms"] / (1e3 * df["optimum_s"])          # per instance, measured in the same worker
    out = {"n_instances": int(len(df)), "on_time_share": float(df["on_time"].mean()),
           "median_gap_pct": float(df["gap_pct"].median()), "p95_gap_pct": float(df["gap_pct"].quantile(0.95)),
           "max_gap_pct": float(df["gap_pct"].max()),
           "plans_stalling": int((df["floor_m"] > 0).sum()),   # plans that crawl at the speed floor (issue 29)
           "median_gap_vs_best_constant_pct": float(df["gap_vs_best_constant_pct"].median()),
           "share_below_best_constant": float((df["gap_vs_best_constant_pct"] < 0).mean()),
           "decision_ms": float(df["decision_ms"].median()), "network_ms": float(df["network_ms"].median()),
           "search_ms": float(df["search_ms"].median()), "search_ms_max": float(df["search_ms"].max()),
           "policy_alone": {"on_time_share": float(df["policy_on_time"].mean()), **gap_summary(df["policy_gap_pct"])},
           "views_only": gap_summary(df["views_gap_pct"]), "rollout_only": gap_summary(df["rollout_gap_pct"]),
           "optimum_ms": float(1e3 * df["optimum_s"].median()), "optimum_ms_max": float(1e3 * df["optimum_s"].max()),
           "search_over_optimum_time": {"median": float(ratio.median()), "max": float(ratio.max()),
                                        "share_above_1": float((ratio > 1).mean())},
           "train_seconds": train_s, "suite_seconds": round(time.perf_counter() - t_all, 1),
           "default_route_gap_pct": float(d["gap_pct"]),
           "per_route_default_kwh": None if prm is None else prm["energy_kwh"]}
    print(json.dumps(out, allow_nan=False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
