"""The route-general policy on instances it never saw, against the exact optimum (issue 12).

    python bench/generalisation.py [--policy models/general] [--workers 2] [--generated 50]
                                   [--per-route-run runs/final_shielded] [--csv FILE]

The test suite is fixed (no retraining, nothing chosen on it):

* ``--generated`` routes from :data:`trainlib.generator.TEST_SEEDS` (never used in training or for
  validation), each at a slack s ~ U(0.05, 0.8) and a mass ~ U(0.8, 1.2) x 1750 t drawn from a
  seeded generator;
* the default route (Kybartai-Paneriai stand-in) at t_max = 15 000 s, nominal mass;
* every TTOBench track in data/ttobench/tracks at s = 0.1, 0.3, 0.6 and masses 0.9 / 1.0 / 1.1.

Per instance: the policy's (shielded) energy and arrival, the exact optimum (``trainlib.optimal``,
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

from trainlib import baselines, generator, optimal  # noqa: E402
from trainlib.general import Course, drive  # noqa: E402
from trainlib.general_training import load_policy  # noqa: E402
from trainlib.physics import TrainParams  # noqa: E402
from trainlib.route import default_route, load_route  # noqa: E402

TRACKS = REPO / "data" / "ttobench" / "tracks"


def suite(n_generated: int, params: TrainParams) -> list[tuple[str, object]]:
    """(group, instance-maker) pairs; instances are built in the workers."""
    rng = np.random.default_rng(20261216)
    items = []
    for k in range(n_generated):
        s, m = float(rng.uniform(0.05, 0.8)), float(rng.uniform(0.8, 1.2))
        items.append(("generated", ("gen", generator.TEST_SEEDS.start + k, s, m)))
    items.append(("default", ("default", None, None, 1.0)))
    for path in sorted(TRACKS.glob("*.json")):
        for s in (0.1, 0.3, 0.6):
            for m in (0.9, 1.0, 1.1):
                items.append(("ttobench", ("track", str(path), s, m)))
    return items


def build(spec, params: TrainParams):
    kind, ref, s, m = spec
    if kind == "gen":
        return generator.make_instance(generator.generate_route(ref), s, m, params)
    if kind == "default":
        r = default_route()
        return generator.Instance(r, params.mass_kg, 15000.0, 15000.0 / generator.full_power_time_s(r, params) - 1.0,
                                  "default route")
    return generator.make_instance(load_route(ref), s, m, params, label=Path(ref).stem)


_POLICY = None


def evaluate(task) -> dict:
    global _POLICY
    import torch

    torch.set_num_threads(1)
    group, spec, policy_dir = task
    if _POLICY is None:
        _POLICY = load_policy(policy_dir)
    params = _POLICY.config.params
    inst = build(spec, params)
    course = Course.from_instance(inst, params)
    t0 = time.perf_counter()
    res = drive(_POLICY, course)
    t_drive = time.perf_counter() - t0
    t0 = time.perf_counter()
    opt = optimal.solve(inst.route, course.boundaries_m, params, inst.t_max_s, mass_kg=inst.mass_kg, progress=False)
    t_opt = time.perf_counter() - t0
    best = baselines.best_constant_on_time(inst.route, params, inst.t_max_s, mass_kg=inst.mass_kg)["lowest_fine"]
    heur = baselines.punctual_heuristic(inst.route, course.boundaries_m, params, inst.t_max_s, mass_kg=inst.mass_kg)
    best_e = best["energy_kwh"] if best else math.nan
    return {"group": group, "instance": inst.label, "length_km": inst.route.length_m / 1000.0, "slack": inst.slack,
            "mass_t": inst.mass_kg / 1000.0, "t_max_s": inst.t_max_s, "n_segments": course.n,
            "energy_kwh": res["energy_kwh"], "arrival_s": res["arrival_s"], "on_time": bool(res["on_time"]),
            "shielded": res["shielded"], "optimum_kwh": opt.energy_kwh, "optimum_arrival_s": opt.arrival_s,
            "gap_pct": 100.0 * (res["energy_kwh"] / opt.energy_kwh - 1.0),
            "best_constant_kw": best["power_kw"] if best else None, "best_constant_kwh": best_e,
            "gap_vs_best_constant_pct": 100.0 * (res["energy_kwh"] / best_e - 1.0),
            "best_constant_gap_pct": 100.0 * (best_e / opt.energy_kwh - 1.0),
            "heuristic_kwh": heur["energy_kwh"], "heuristic_on_time": bool(heur["arrival_s"] <= inst.t_max_s),
            "heuristic_gap_pct": 100.0 * (heur["energy_kwh"] / opt.energy_kwh - 1.0),
            "decision_ms": res["observe_ms"] + res["network_ms"], "network_ms": res["network_ms"],
            "drive_s": t_drive, "optimum_s": t_opt}


def per_route_model(run_dir: Path) -> dict | None:
    """The per-route final_shielded model on the default route (if a trained run is there)."""
    if not (run_dir / "model.pt").exists():
        return None
    from trainlib.training import evaluate_run, load_run

    ev = evaluate_run(load_run(run_dir))
    return {"run": str(run_dir), "energy_kwh": ev["energy_kwh"], "arrival_s": ev["arrival_s"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default=None, help="policy folder (default: models/general)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--generated", type=int, default=50)
    ap.add_argument("--per-route-run", default=str(REPO / "runs" / "final_shielded"))
    ap.add_argument("--csv", default=None, help="write the per-instance table here")
    args = ap.parse_args(argv)
    from tqdm.auto import tqdm

    t_all = time.perf_counter()
    policy = load_policy(args.policy)
    params = policy.config.params
    tasks = [(g, spec, args.policy) for g, spec in suite(args.generated, params)]
    if args.workers > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(args.workers) as pool:
            rows = list(tqdm(pool.imap(evaluate, tasks), total=len(tasks), desc="suite"))
    else:
        rows = [evaluate(t) for t in tqdm(tasks, desc="suite")]
    import pandas as pd

    df = pd.DataFrame(rows)
    if args.csv:
        df.to_csv(args.csv, index=False)
    pd.set_option("display.width", 200)
    print(df[["group", "instance", "length_km", "slack", "mass_t", "energy_kwh", "optimum_kwh", "gap_pct",
              "best_constant_kwh", "heuristic_kwh", "on_time"]].to_string(index=False, float_format=lambda x: f"{x:.2f}"))
    print(df.groupby("group")[["gap_pct", "gap_vs_best_constant_pct", "best_constant_gap_pct", "heuristic_gap_pct"]]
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
    out = {"n_instances": int(len(df)), "on_time_share": float(df["on_time"].mean()),
           "median_gap_pct": float(df["gap_pct"].median()), "p95_gap_pct": float(df["gap_pct"].quantile(0.95)),
           "max_gap_pct": float(df["gap_pct"].max()),
           "median_gap_vs_best_constant_pct": float(df["gap_vs_best_constant_pct"].median()),
           "share_below_best_constant": float((df["gap_vs_best_constant_pct"] < 0).mean()),
           "decision_ms": float(df["decision_ms"].median()), "network_ms": float(df["network_ms"].median()),
           "train_seconds": train_s, "suite_seconds": round(time.perf_counter() - t_all, 1),
           "default_route_gap_pct": float(d["gap_pct"]),
           "per_route_default_kwh": None if prm is None else prm["energy_kwh"]}
    print(json.dumps(out, allow_nan=False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
