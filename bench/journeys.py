"""Benchmark of the journey optimum (issue 30) against the field's continuous optimum, and the TTOBench table.

Run: ``.venv/bin/python bench/journeys.py`` (targets; last line JSON) or
``.venv/bin/python bench/journeys.py --table [--force]`` (also writes docs/ttobench-results.md and .csv).
Targets: NL_Intercity_VIRM6 on 00_var_speed_limit_100, 1541 s, 1 -> 1 m/s: ms-eetc (2000 intervals)
369.86 kWh; the thesis's freight train on the default route, first to last station, 15000 s, 1 -> 1 m/s,
no regeneration: 3155.56 kWh. Ours within +0.5 % / -0.3 %, each solve <= 2 s (numba compiled first).
"""
from __future__ import annotations

import argparse
import csv
import datetime
import json
import os
import platform
import sys
import time
from pathlib import Path

from tqdm.auto import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from trainlib.journeys import (course_from_route, freight_train, journey_between_stops, load_train,  # noqa: E402
                               minimum_running_time, read_ttobench_journey)
from trainlib.journeys.optimum import JourneyConfig, solve_journey  # noqa: E402
from trainlib import optimal, segmentation  # noqa: E402
from trainlib.physics import TrainParams  # noqa: E402
from trainlib.readers import default_route, read_ttobench_track  # noqa: E402

DATA = ROOT / "data" / "ttobench"
REF_VIRM_KWH = 369.86
REF_FREIGHT_KWH = 3155.56
SCALES = (1.05, 1.2, 1.4)
CSV_COLS = ["track", "train", "case", "from_m", "to_m", "stops", "t_min_s", "t_max_s", "energy_kwh",
            "energy_wheel_kwh", "regen_kwh", "braking_kwh", "arrival_s", "mode", "dp_passes", "seconds", "note"]


def virm_case():
    train = load_train(DATA / "trains" / "NL_Intercity_VIRM6.json")
    course = course_from_route(read_ttobench_track(DATA / "tracks" / "00_var_speed_limit_100.json"))
    return course, train


def freight_case():
    course = course_from_route(default_route())
    course = course.sub(course.stops_m[0], course.stops_m[-1])
    return course, freight_train()


def thesis_model_optimum_kwh() -> float:
    """The thesis's decision structure on the same route and time (9 levels held per segment, the combined
    segmentation's 52 segments, the thesis physics: ``python -m trainlib optimum``), beside the journey optimum."""
    route = default_route()
    return optimal.solve(route, segmentation.segment(route, "combined").boundaries_m, TrainParams(), 15000.0,
                         progress=False).energy_kwh


def targets(out: dict) -> None:
    course, train = virm_case()
    solve_journey(course, train, t_max_s=1541.0, v_start_mps=1.0, v_end_mps=1.0)      # warm-up (compile)
    r = solve_journey(course, train, t_max_s=1541.0, v_start_mps=1.0, v_end_mps=1.0)
    out["virm"] = {"energy_kwh": r.energy_kwh, "ref_kwh": REF_VIRM_KWH,
                   "vs_ref_pct": 100 * (r.energy_kwh / REF_VIRM_KWH - 1), "seconds": r.seconds,
                   "arrival_s": r.arrival_s, "dp_passes": r.meta["dp_passes"],
                   "balance_residual_rel": r.trajectory.balance_residual_rel}
    print("VIRM:", json.dumps(out["virm"]), flush=True)
    course, train = freight_case()
    r = solve_journey(course, train, t_max_s=15000.0, v_start_mps=1.0, v_end_mps=1.0, regen=False)
    out["freight"] = {"energy_kwh": r.energy_kwh, "ref_kwh": REF_FREIGHT_KWH,
                      "vs_ref_pct": 100 * (r.energy_kwh / REF_FREIGHT_KWH - 1), "seconds": r.seconds,
                      "arrival_s": r.arrival_s,
                      "thesis_model_optimum_kwh": thesis_model_optimum_kwh(), "dp_passes": r.meta["dp_passes"],
                      "balance_residual_rel": r.trajectory.balance_residual_rel}
    print("freight:", json.dumps(out["freight"]), flush=True)
    # c) below the minimum running time: infeasible
    t_min = minimum_running_time(course, train, 1.0, 1.0, regen=False).arrival_s
    try:
        solve_journey(course, train, t_max_s=t_min - 1.0, v_start_mps=1.0, v_end_mps=1.0, regen=False)
        out["below_t_min"] = "solved (wrong)"
    except ValueError as exc:
        out["below_t_min"] = str(exc)
    out["targets_met"] = all(-0.3 <= out[k]["vs_ref_pct"] <= 0.5 and out[k]["seconds"] <= 2.0 for k in ("virm", "freight"))


def result_fields(r) -> dict:
    """The CSV fields of a JourneyResult (energies kWh, the solve's mode and DP passes, seconds)."""
    assert r.trajectory.balance_residual_rel < 1e-6 and r.on_time
    return dict(energy_kwh=r.energy_kwh, energy_wheel_kwh=r.energy_wheel_kwh, regen_kwh=r.regen_kwh,
                braking_kwh=r.braking_kwh, arrival_s=r.arrival_s, mode=r.meta["mode"],
                dp_passes=r.meta.get("dp_passes", ""), seconds=r.seconds, note="")


def relaxed_journey_01(journey):
    """St. Gallen-Wil journey 01 without the earliest time at 20000 m: OUR relaxation (not TTOBench's); as
    published no TTOBench train meets it (>= 1200 s at 20000 m and <= 1450 s at the end leave 250 s for 9.6 km)."""
    from dataclasses import replace
    pts = tuple(replace(p, earliest_s=None) if p.position_m == 20000.0 else p for p in journey.points)
    assert pts != journey.points
    return replace(journey, name=journey.name + " without the earliest time at 20000 m (our relaxation)", points=pts)


def table(force: bool) -> dict:
    md, csv_path = ROOT / "docs" / "ttobench-results.md", ROOT / "docs" / "ttobench-results.csv"
    if (md.exists() or csv_path.exists()) and not force:
        raise SystemExit(f"{md} or {csv_path} exists; pass --force to overwrite")
    tracks = sorted((DATA / "tracks").glob("*.json"))
    trains = sorted((DATA / "trains").glob("*.json"))
    rows, cannot = [], []
    jobs = [(t, tr) for t in tracks for tr in trains]
    for tpath, trpath in tqdm(jobs, desc="track x train"):
        raw = read_ttobench_track(tpath)
        train = load_train(trpath)
        course = course_from_route(raw)
        stops = course.stops_m
        course = course.sub(stops[0], stops[-1])
        inner = stops[1:-1]
        try:
            t_min = minimum_running_time(course, train, 0.0, 0.0, inner).arrival_s
        except ValueError as exc:
            cannot.append((raw.name, train.name, str(exc)))
            continue
        for scale in SCALES:
            jr = journey_between_stops(stops, 0, len(stops) - 1, scale * t_min, stop_at_intermediate=True)
            row = {"track": raw.name, "train": train.name, "case": f"{scale:g} x t_min", "from_m": stops[0],
                   "to_m": stops[-1], "stops": len(stops), "t_min_s": t_min, "t_max_s": scale * t_min}
            try:
                row.update(result_fields(solve_journey(course, train, jr)))
            except ValueError as exc:
                row.update(note=str(exc))
            rows.append(row)
    # the St. Gallen-Wil journey 01
    jpath = DATA / "journeys" / "CH_StGallen_Wil_Journey_01.json"
    journey = read_ttobench_journey(jpath)
    raw = read_ttobench_track(DATA / "tracks" / "CH_StGallen_Wil.json")
    jc = course_from_route(raw, extra_nodes_m=[p.position_m for p in journey.points]).sub(journey.start_m, journey.end_m)
    for jn in (journey, relaxed_journey_01(journey)):
        for trpath in trains:
            train = load_train(trpath)
            row = {"track": raw.name, "train": train.name, "case": jn.name, "from_m": jn.start_m,
                   "to_m": jn.end_m, "stops": len(jn.stops_m), "t_max_s": jn.points[-1].latest_s}
            try:
                row.update(result_fields(solve_journey(jc, train, jn)))
            except ValueError as exc:
                row.update(note=str(exc))
            rows.append(row)
    with open(csv_path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_COLS)
        w.writeheader()
        for row in rows:
            w.writerow({k: row.get(k, "") for k in CSV_COLS})
    solved = [r for r in rows if r.get("energy_kwh") is not None]
    lines = ["# TTOBench reference results (trainlib journey optimum)", "",
             "TTOBench (Kouzoupis et al., 2023) publishes tracks, trains and journeys but no results. This table is",
             "trainlib's least-energy control (`trainlib.journeys.optimum.solve_journey`, default JourneyConfig: 50 m",
             "nodes, 0.1 m/s speed grid) for every TTOBench track x train, from the first stop to the last, stopping",
             "(0 s dwell) at every intermediate stop, arriving by 1.05, 1.2 and 1.4 x the minimum running time",
             "(the full-power-then-braking envelope), plus the St. Gallen-Wil journey 01 as published (no train can",
             "meet it: the note says why) and OUR relaxation of it (the earliest time at 20000 m dropped; not",
             "TTOBench's). Energies in kWh: from the",
             "supply (traction / eta_t - eta_r x regeneration), traction at the wheel, regeneration at the wheel,",
             "pneumatic braking (wasted). Rows with a note could not be solved (the note says why). Mode: 'legs' =",
             "the exact split of the time across the legs (optimum.py item 4), 'lagrangian' = one price of time",
             "(one leg) or prices per section (windows at passing points). Solve times are wall seconds on a",
             "shared 2-core machine (other jobs running).", "",
             f"Reproduce: `.venv/bin/python bench/journeys.py --table --force`. Machine: {platform.platform()}, "
             f"{platform.processor() or platform.machine()}, Python {platform.python_version()}; "
             f"date {datetime.date.today().isoformat()}. The CSV beside this file has every column.", "",
             f"{len(solved)} solved rows of {len(rows)}.", ""]
    if cannot:
        lines += ["Track x train pairs that cannot run:", ""]
        lines += [f"- {a} x {b}: {why}" for a, b, why in cannot] + [""]
    lines += ["| track | train | case | t_max s | supply kWh | wheel kWh | regen kWh | pneumatic kWh | arrival s | mode | solve s | note |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        f = (lambda k: "" if r.get(k) in (None, "") else f"{r[k]:.2f}")
        lines.append(f"| {r['track']} | {r['train']} | {r['case']} | {f('t_max_s')} | {f('energy_kwh')} | "
                     f"{f('energy_wheel_kwh')} | {f('regen_kwh')} | {f('braking_kwh')} | {f('arrival_s')} | "
                     f"{r.get('mode', '')} | {f('seconds')} | {r.get('note', '')} |")
    md.write_text("\n".join(lines) + "\n")
    return {"table_rows": len(rows), "table_solved": len(solved), "cannot_run": len(cannot)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--table", action="store_true", help="also write docs/ttobench-results.md and .csv")
    ap.add_argument("--force", action="store_true", help="overwrite the table files")
    args = ap.parse_args(argv)
    out: dict = {}
    t0 = time.perf_counter()
    targets(out)
    if args.table:
        out.update(table(args.force))
    out["wall_s"] = time.perf_counter() - t0
    out["load_average_1_5_15"] = [round(x, 2) for x in os.getloadavg()]   # the machine is shared
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
