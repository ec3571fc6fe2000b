"""Benchmark and report for segmentation, baselines and the exact optimum on the default route.

Run: ``.venv/bin/python bench/optimal.py [--quick]``.  Prints progress lines, writes the figures
(segmentation_*.png, optimal_trip.png, energy_time_curve.png) and ends with one JSON line.
Targets (issue 4): the optimum with the combined segmentation in <= 10 s, the whole trade-off
curve in <= 60 s (timed after a warm-up that compiles the numba kernels).

Scaling (issue 29, fault 8): ``--scaling`` (or ``--scaling-only``) times the optimum on generated routes of
100, 500, 1000 and 5000 km (``trainlib.generator.generate_route(seed, length_km=L)``, the combined
segmentation, nominal mass, t_max = 1.3 x the full-power trip) and reports the growth exponent, the
least-squares slope of log(time) against log(length).  Targets: exponent <= 1.1, 5000 km in <= 60 s.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from trainlib.baselines import best_constant_on_time, punctual_heuristic  # noqa: E402
from trainlib.optimal import Problem, SolverConfig, solve, tradeoff_curve  # noqa: E402
from trainlib.physics import TrainParams  # noqa: E402
from trainlib.segmentation import STRATEGIES, route_or_synthetic, segment  # noqa: E402

REFINED = SolverConfig(n_speed=961, bucket_speed_mps=0.02, bucket_time_s=0.5)
SCALING_LENGTHS_KM = (100.0, 500.0, 1000.0, 5000.0)
SCALING_SEED = 7
SCALING_SLACK = 0.3


def scaling(lengths_km, seed: int = SCALING_SEED) -> dict:
    """The optimum's wall time on generated routes of the given lengths, and its growth exponent."""
    from trainlib.generator import generate_route, make_instance

    params = TrainParams()
    warm = generate_route(seed, length_km=20.0)
    solve(warm, segment(warm, "combined").boundaries_m, params, make_instance(warm, SCALING_SLACK).t_max_s,
          progress=False)                                    # compile / load the kernels
    rows = []
    for L in lengths_km:
        route = generate_route(seed, length_km=L)
        inst = make_instance(route, SCALING_SLACK, 1.0, params)
        b = segment(route, "combined").boundaries_m
        t0 = time.perf_counter()
        res = solve(route, b, params, inst.t_max_s, progress=True)
        sec = time.perf_counter() - t0
        rows.append({"length_km": float(L), "n_segments": int(b.size - 1), "seconds": sec,
                     "lagrange_seconds": res.meta["lagrange_seconds"], "labels_max": res.meta["labels_max"],
                     "labels_total": res.meta["labels_total"], "improve_rounds": res.meta["improve_rounds"],
                     "energy_kwh": res.energy_kwh, "t_max_s": inst.t_max_s, "arrival_s": res.arrival_s})
        print(f"scaling: {L:g} km, {b.size - 1} segments: {sec:.1f} s ({res.meta['labels_total']} labels, "
              f"{res.meta['improve_rounds']} repair rounds)", flush=True)
    x = np.log([r["length_km"] for r in rows])
    y = np.log([r["seconds"] for r in rows])
    slope = float(np.polyfit(x, y, 1)[0]) if len(rows) > 1 else float("nan")
    longest = max(rows, key=lambda r: r["length_km"])
    return {"seed": seed, "slack": SCALING_SLACK, "rows": rows, "exponent": slope,
            "targets": {"exponent_le_1_1": slope <= 1.1,
                        "longest_le_60s": longest["seconds"] <= 60.0 if longest["length_km"] >= 5000 else None}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--t-max", type=float, default=15000.0)
    ap.add_argument("--quick", action="store_true", help="skip the refinement run and use 12 curve points")
    ap.add_argument("--no-plots", action="store_true")
    ap.add_argument("--scaling", action="store_true", help="also time 100-5000 km generated routes")
    ap.add_argument("--scaling-only", action="store_true", help="only the scaling measurement")
    ap.add_argument("--lengths-km", type=float, nargs="+", default=list(SCALING_LENGTHS_KM))
    ap.add_argument("--seed", type=int, default=SCALING_SEED, help="generator seed of the scaling routes")
    args = ap.parse_args(argv)
    if args.scaling_only:
        out = {"scaling": scaling(args.lengths_km, args.seed)}
        print(json.dumps(out, default=float))
        return 0
    out = {}
    params = TrainParams()
    route = route_or_synthetic()
    out["route"] = route.name
    out["length_m"] = route.length_m

    # warm-up: compile / load the kernels on a tiny instance
    t0 = time.perf_counter()
    from trainlib.route import RawRoute, build_route
    xs = np.arange(0, 12001, 100.0)
    warm = build_route(RawRoute("warm", "bench", xs, 50 + 5 * np.sin(xs / 2000.0)), sigma_m=300)
    solve(warm, np.linspace(0, 12000, 4), params, 2000.0, progress=False)
    out["warmup_s"] = time.perf_counter() - t0

    segs = {}
    for s in STRATEGIES:
        g = segment(route, s)
        segs[s] = g
        out[f"segments_{s}"] = g.counts()
        print(f"segmentation {s}: {g.counts()}", flush=True)

    t0 = time.perf_counter()
    best = best_constant_on_time(route, params, args.t_max, fine_kw=1.0)
    out["baselines_seconds"] = time.perf_counter() - t0
    const800 = next(s for s in best["levels"] if s["power_kw"] == 800.0)
    out["constant_800kw"] = const800
    out["lowest_level_on_time"] = best["lowest_level"]
    out["lowest_fine_on_time"] = best["lowest_fine"]
    out["crossing_kw"] = best["crossing_kw"]
    print(f"800 kW: {const800}", flush=True)
    print(f"lowest level on time: {best['lowest_level']}", flush=True)
    print(f"lowest 1-kW power on time: {best['lowest_fine']} (crossing {best['crossing_kw']:.2f} kW)", flush=True)
    comb = segs["combined"]
    heur = punctual_heuristic(route, comb.boundaries_m, params, args.t_max)
    out["heuristic"] = {k: heur[k] for k in ("arrival_s", "energy_kwh", "on_time", "seconds")}
    print(f"heuristic: {out['heuristic']}", flush=True)

    # the optimum (timed from scratch: tables + Lagrange + search + re-simulation)
    t0 = time.perf_counter()
    res = solve(route, comb.boundaries_m, params, args.t_max, progress=False)
    out["optimum_seconds"] = time.perf_counter() - t0
    out["optimum"] = {"energy_kwh": res.energy_kwh, "arrival_s": res.arrival_s,
                      "lower_bound_kwh": res.lower_bound_kwh, "n_segments": res.meta["n_segments"],
                      "incumbent_kwh": res.meta["incumbent_kwh"], "labels_max": res.meta["labels_max"],
                      "labels_total": res.meta["labels_total"], "lagrange_seconds": res.meta["lagrange_seconds"],
                      "coarsen_max": res.meta["coarsen_max"],
                      "levels_kw": res.levels_kw.tolist()}
    out["optimum_vs_800kw_pct"] = 100.0 * (1 - res.energy_kwh / const800["energy_kwh"])
    if best["lowest_fine"]:
        out["optimum_vs_best_constant_on_time_pct"] = 100.0 * (1 - res.energy_kwh / best["lowest_fine"]["energy_kwh"])
    out["optimum_vs_heuristic_pct"] = 100.0 * (1 - res.energy_kwh / heur["energy_kwh"])
    print(f"optimum: {res.energy_kwh:.3f} kWh, arrival {res.arrival_s:.2f} s, lower bound "
          f"{res.lower_bound_kwh:.3f} kWh, {out['optimum_seconds']:.2f} s", flush=True)

    # the thesis's size: 61 segments (equal lengths) with 9 levels
    t0 = time.perf_counter()
    r61 = solve(route, segment(route, "equal", count=61).boundaries_m, params, args.t_max, progress=False)
    out["optimum_61_equal"] = {"energy_kwh": r61.energy_kwh, "arrival_s": r61.arrival_s,
                               "lower_bound_kwh": r61.lower_bound_kwh, "seconds": time.perf_counter() - t0,
                               "coarsen_max": r61.meta["coarsen_max"]}
    print(f"optimum, 61 equal segments: {out['optimum_61_equal']}", flush=True)

    # window option: not before 0.9 t_max
    rw = solve(route, comb.boundaries_m, params, args.t_max, t_min_s=0.9 * args.t_max, progress=False)
    out["optimum_window"] = {"energy_kwh": rw.energy_kwh, "arrival_s": rw.arrival_s, "seconds": rw.seconds}

    # refinement: finer speed grid and merge buckets
    if not args.quick:
        t0 = time.perf_counter()
        rf = solve(route, comb.boundaries_m, params, args.t_max, config=REFINED, progress=False)
        out["refined"] = {"energy_kwh": rf.energy_kwh, "arrival_s": rf.arrival_s,
                          "lower_bound_kwh": rf.lower_bound_kwh, "seconds": time.perf_counter() - t0,
                          "config": REFINED.to_dict()}
        out["refinement_change_pct"] = 100.0 * abs(rf.energy_kwh - res.energy_kwh) / res.energy_kwh
        print(f"refined: {out['refined']}", flush=True)

    # trade-off curve
    t0 = time.perf_counter()
    curve = tradeoff_curve(route, comb.boundaries_m, params, args.t_max, n_points=12 if args.quick else 24,
                           progress=False)
    out["curve_seconds"] = time.perf_counter() - t0
    gaps = np.asarray(curve["energy_kwh"]) - np.asarray(curve["lower_bound_kwh"])
    out["curve"] = {"target_s": curve["target_s"], "energy_kwh": curve["energy_kwh"],
                    "arrival_s": curve["arrival_s"], "lower_bound_kwh": curve["lower_bound_kwh"],
                    "fastest_s": curve["fastest_s"]}
    out["curve_max_gap_pct_after_first"] = float(np.max(gaps[1:] / np.asarray(curve["energy_kwh"])[1:]) * 100)
    print(f"curve: {len(curve['target_s'])} points in {out['curve_seconds']:.2f} s", flush=True)

    if not args.no_plots:
        from trainlib.plots import FIGURES_DIR, save
        from trainlib.plots.optimal import plot_energy_time, plot_optimal_trip
        from trainlib.plots.segmentation import plot_segmentation

        figs = [str(save(plot_segmentation(segs[s]), FIGURES_DIR / f"segmentation_{s}.png"))
                for s in ("speed", "slope", "combined", "fixed")]
        figs.append(str(save(plot_optimal_trip(res, route), FIGURES_DIR / "optimal_trip.png")))
        figs.append(str(save(plot_energy_time(curve, best["levels"], heur, args.t_max,
                                              {"arrival_s": res.arrival_s, "energy_kwh": res.energy_kwh}),
                             FIGURES_DIR / "energy_time_curve.png")))
        out["figures"] = figs
    if args.scaling:
        out["scaling"] = scaling(args.lengths_km, args.seed)
    out["targets"] = {"optimum_le_10s": out["optimum_seconds"] <= 10.0,
                      "optimum_61_le_10s": out["optimum_61_equal"]["seconds"] <= 10.0,
                      "curve_le_60s": out["curve_seconds"] <= 60.0}
    print(json.dumps(out, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
