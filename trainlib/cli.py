"""Command line: ``python -m trainlib COMMAND ...``.

Every command of the project lives here, and only here: the science modules take plain
values and return results; this module parses the arguments, checks them, calls the
science and prints.  It imports downward only (nothing in trainlib imports it).

``python -m trainlib route [--route PATH] [--sigma M] [--json]`` prints the smoothed route
on its 50 m grid; ``python -m trainlib simulate --power-kw 800 [--route PATH] [--t-max 15000]
[--v0 0.1] [--json] [--plot FILE]`` simulates a constant-power trip (thesis Fig. 14).
Without ``--route`` the commands use the default Kybartai-Paneriai stand-in (data/kybartai_paneriai).
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import pickle
import sys
from pathlib import Path

import numpy as np

# the commands that need torch (train, evaluate, recommend, main, drive, train-general, study) import
# their modules when they run, so the others (route, simulate, segment, ...) start without it
from . import baselines, calibration, optimal, segmentation
from .fileio import atomic_write_text
from .physics import TrainParams, check_t_max, simulate_trip
from .plots import FIGURES_DIR, save
from .readers import default_route, load_route
from .route import DEFAULT_STEP_M


# ---------------------------------------------------------------------------
# argument types and checks shared by the commands
# ---------------------------------------------------------------------------

def _sigma(value: str):
    """--sigma: a positive number of metres, 0/none for no smoothing, or auto."""
    v = value.strip().lower()
    if v == "auto":
        return "auto"
    if v in ("0", "none", "off"):
        return None
    try:
        s = float(v)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--sigma must be metres, 'none' or 'auto', got {value!r}") from None
    if not (math.isfinite(s) and s > 0):
        raise argparse.ArgumentTypeError(f"--sigma must be positive, got {value!r}")
    return s


DS_RANGE_M = (1.0, 1000.0)
"""Accepted grid step dS in m."""
MASS_RANGE_KG = (1.0e4, 2.0e7)
"""Accepted train mass in kg (10 t to 20 000 t)."""


def _ds(value: str) -> float:
    """--ds: a step length in metres within DS_RANGE_M."""
    try:
        v = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--ds must be metres, got {value!r}") from None
    if not (math.isfinite(v) and DS_RANGE_M[0] <= v <= DS_RANGE_M[1]):
        raise argparse.ArgumentTypeError(f"--ds must lie in [{DS_RANGE_M[0]:g}, {DS_RANGE_M[1]:g}] m, got {value!r}")
    return v


def add_route_args(p: argparse.ArgumentParser, sigma: bool = True) -> None:
    """``--route PATH``, ``--srtm DIR`` and (with ``sigma``) ``--sigma``/``--ds`` on a command."""
    p.add_argument("--route", metavar="PATH", default=None,
                   help="route folder, CSV, GPX or TTOBench JSON (default: data/kybartai_paneriai)")
    p.add_argument("--srtm", metavar="DIR", default=None,
                   help="folder of SRTM .hgt tiles filling the heights of a CSV/GPX route without any")
    if sigma:
        p.add_argument("--sigma", metavar="M", type=_sigma, default="auto",
                       help="smoothing sigma in m (thesis Eq. 8); 'none' = linear; default auto "
                            "(1000 m for point samples, none for exact profiles)")
        p.add_argument("--ds", metavar="M", type=_ds, default=DEFAULT_STEP_M,
                       help=f"grid step dS in m, {DS_RANGE_M[0]:g}..{DS_RANGE_M[1]:g} (default 50)")


def load_args_route(args):
    """The route a command's ``--route/--srtm/--sigma/--ds`` name; the default route (or the synthetic
    stand-in if its folder is missing) without ``--route``."""
    sigma, ds = getattr(args, "sigma", "auto"), getattr(args, "ds", DEFAULT_STEP_M)
    if args.route is None and args.srtm is None and sigma == "auto" and ds == DEFAULT_STEP_M:
        return segmentation.route_or_synthetic()
    if args.srtm is not None and not Path(args.srtm).is_dir():
        raise ValueError(f"--srtm {args.srtm}: not a folder")
    return load_route(args.route, sigma_m=sigma, ds_m=ds, srtm_dir=args.srtm)


def _load(args):
    if args.srtm is not None and not Path(args.srtm).is_dir():
        raise ValueError(f"--srtm {args.srtm}: not a folder")
    return load_route(args.route, sigma_m=args.sigma, ds_m=args.ds, srtm_dir=args.srtm)


def check_new_file(path, force: bool = False, what: str = "output") -> Path:
    """An output file path: refuse a folder, and an existing file unless ``force`` (``--force``)."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{what} {path}: is a folder; give a file name")
    if path.exists() and not force:
        raise ValueError(f"{what} {path}: exists; pass --force to overwrite it")
    if path.parent.exists() and not path.parent.is_dir():
        raise ValueError(f"{what} {path}: {path.parent} is not a folder")
    if not path.parent.exists():
        raise ValueError(f"{what} {path}: the folder {path.parent} does not exist")
    return path


def check_mass_kg(mass_kg, what: str = "--mass-kg") -> float:
    """A train mass within MASS_RANGE_KG."""
    lo, hi = MASS_RANGE_KG
    if not (isinstance(mass_kg, (int, float)) and math.isfinite(mass_kg) and lo <= mass_kg <= hi):
        raise ValueError(f"{what} must lie in [{lo:g}, {hi:g}] kg ({lo / 1000:g} to {hi / 1000:g} t), got {mass_kg!r}")
    return float(mass_kg)


def route_summary(route) -> dict:
    """Name, length, sizes and ranges of a built route (JSON-able)."""
    return {
        "name": route.name,
        "source": route.raw.source,
        "length_m": route.length_m,
        "n_points": int(route.raw.distance_m.size),
        "sigma_m": route.sigma_m,
        "ds_m": route.ds_m,
        "n_grid": int(route.x_m.size),
        "elevation_min_m": float(route.elevation_m.min()),
        "elevation_max_m": float(route.elevation_m.max()),
        "max_abs_slope": float(np.abs(route.slope).max()) if route.x_m.size > 1 else 0.0,
        "n_zones": len(route.zones),
        "speed_limit_changes": int(np.count_nonzero(np.diff(route.speed_limit_mps) != 0)),
        "stops_m": [float(s) for s in route.stops_m],
    }


# ---------------------------------------------------------------------------
# route, simulate (thesis 3.1, 3.2)
# ---------------------------------------------------------------------------

def cmd_route(args) -> int:
    """``route``: the smoothed route on its grid."""
    if args.ttobench is not None or args.train is not None:
        return _route_ttobench(args)
    r = _load(args)
    if args.json:
        out = {"name": r.name, "length_m": r.length_m, "sigma_m": r.sigma_m, "ds_m": r.ds_m,
               "x_m": r.x_m.tolist(), "elevation_m": r.elevation_m.tolist(),
               "speed_limit_mps": r.speed_limit_mps.tolist(), "stops_m": [float(s) for s in r.stops_m]}
        print_json(out)
        return 0
    s = route_summary(r)
    print(f"route {s['name']}  ({s['source']})")
    print(f"  length {s['length_m'] / 1000:.3f} km from {s['n_points']} points; grid {s['n_grid']} points "
          f"at dS = {s['ds_m']:g} m; "
          + (f"sigma = {s['sigma_m']:g} m" if s['sigma_m'] else "no smoothing (linear interpolation)"))
    print(f"  smoothed height {s['elevation_min_m']:.1f} .. {s['elevation_max_m']:.1f} m, "
          f"max |slope| {s['max_abs_slope']:.4f}")
    print(f"  {s['n_zones']} speed zones, {s['speed_limit_changes']} limit changes, "
          f"default {r.default_limit_kmh:g} km/h; {len(s['stops_m'])} stops")
    return 0


def cmd_simulate(args) -> int:
    """``simulate``: a constant-power trip (thesis 3.2, Fig. 14)."""
    base = TrainParams()
    p_max = base.power_levels_kw[-1]
    if not (math.isfinite(args.power_kw) and 0 <= args.power_kw <= p_max):
        raise ValueError(f"--power-kw must lie in [0, {p_max:g}] kW (the train's levels), got {args.power_kw}")
    if not (math.isfinite(args.v0) and 0 < args.v0 <= base.max_speed_mps):
        raise ValueError(f"--v0 must be a speed in (0, {base.max_speed_mps:.4g}] m/s (the train's maximum "
                         f"{base.max_speed_kmh:g} km/h), got {args.v0}")
    check_t_max(args.t_max)
    if args.mass_kg is not None:
        check_mass_kg(args.mass_kg)
    if args.plot:
        check_new_file(args.plot, args.force, "--plot")
    r = _load(args)
    params = TrainParams() if args.mass_kg is None else TrainParams(mass_kg=args.mass_kg)
    trip = simulate_trip(r, args.power_kw * 1000.0, params, v0_mps=args.v0, t_max_s=args.t_max)
    if args.plot:
        from .plots.trip import plot_trip

        save(plot_trip(trip, route=r, t_max_s=args.t_max, title=f"{r.name}: constant {args.power_kw:g} kW (thesis Fig. 14)"),
             args.plot)
    out = {"arrival_s": round(trip.arrival_s, 3), "late_s": round(trip.late_s, 3),
           "energy_kwh": round(trip.energy_kwh, 4), "start_speed_mps": trip.start_speed_mps,
           "power_kw": args.power_kw, "t_max_s": args.t_max, "route": r.name, "length_m": r.length_m,
           "min_speed_mps": round(float(trip.v_mps[1:].min()), 4),
           "max_speed_mps": round(float(trip.v_mps.max()), 4)}
    if args.plot:
        out["plot"] = str(args.plot)
    if trip.floor_m > 0:                     # the train stands or crawls at the speed floor somewhere
        out["floor_m"] = round(trip.floor_m, 1)
    if args.json:
        print_json(out)
        return 0
    state = "late" if out["late_s"] > 0 else "early"
    print(f"{r.name}: constant {args.power_kw:g} kW from {trip.start_speed_mps:g} m/s")
    print(f"  arrival {out['arrival_s']:.1f} s ({abs(out['late_s']):.1f} s {state} for t_max {args.t_max:g} s)")
    print(f"  energy  {out['energy_kwh']:.1f} kWh")
    print(f"  speed   {out['min_speed_mps'] * 3.6:.1f} .. {out['max_speed_mps'] * 3.6:.1f} km/h")
    if trip.floor_m > 0:
        print(f"  stalls  {trip.floor_m / 1000:.1f} km at the {params.v_floor_mps:g} m/s speed floor (not a trip)")
    if args.plot:
        print(f"  figure  {args.plot}")
    return 0


def _add_route_commands(subparsers) -> None:
    """The ``route`` and ``simulate`` subcommands."""
    p = subparsers.add_parser("route", help="print the smoothed route on its grid (thesis 3.1)",
                              description=cmd_route.__doc__)
    add_route_args(p)
    p.add_argument("--json", action="store_true",
                   help='print {"x_m", "elevation_m", "speed_limit_mps", "name", "length_m", ...}')
    _add_route_ttobench_args(p)
    p.set_defaults(func=cmd_route)

    p = subparsers.add_parser("simulate", help="simulate a constant-power trip (thesis 3.2, Fig. 14)",
                              description=cmd_simulate.__doc__)
    p.add_argument("--power-kw", type=float, default=800.0, help="constant engine power in kW (default 800)")
    add_route_args(p)
    p.add_argument("--t-max", type=float, default=15_000.0, help="time target in s (default 15000)")
    p.add_argument("--v0", type=float, default=0.1, help="start speed in m/s (default: the 0.1 m/s floor)")
    p.add_argument("--mass-kg", type=float, default=None, help="train mass in kg (default 1 750 000)")
    p.add_argument("--json", action="store_true",
                   help='print {"arrival_s", "late_s", "energy_kwh", "start_speed_mps", ...}')
    p.add_argument("--plot", metavar="FILE", default=None, help="write the Fig. 14 PNG here")
    p.add_argument("--force", action="store_true", help="overwrite an existing --plot file")
    p.set_defaults(func=cmd_simulate)


# ---------------------------------------------------------------------------
# calibrate (thesis 3.3)
# ---------------------------------------------------------------------------

def _cmd_calibrate(args) -> int:
    if args.save:
        check_new_file(args.save, args.force, "--save")
    if args.figures:
        for name in ("calibration_surface.png", "calibration_reset.png", "calibration_accumulated.png"):
            check_new_file(FIGURES_DIR / name, args.force, "--figures")
    if args.srtm is not None and not Path(args.srtm).is_dir():
        raise ValueError(f"--srtm {args.srtm}: not a folder")
    route = default_route() if args.route is None and args.srtm is None else load_route(args.route, srtm_dir=args.srtm)
    rec = calibration.load_recording(args.recording, route=route)
    res = calibration.grid_search(route, rec, criterion=args.criterion)
    out = res.summary()
    if args.refine:
        ref = calibration.refine(route, rec, (res.mu, res.cd), mode=args.criterion)
        out["refined"] = {"mu": ref.mu, "cd": ref.cd, f"rmse_{args.criterion}_mps": ref.rmse_mps,
                          "nfev": ref.nfev, "success": ref.success}
    if args.save:
        out["saved"] = str(res.save(args.save))
    if args.figures:
        from .plots.calibration import plot_error_surface, plot_speed_comparison

        # the speed figures at the reset-mode optimum, as the thesis's Figs. 15-16 use its optimum
        every = np.arange(rec.n_segments)
        v_reset = calibration.reset_end_speeds(route, rec, res.mu, res.cd, res.params, segments=every)[0]
        v_acc = calibration.accumulated_speeds(route, rec, res.mu, res.cd, res.params)[0][1:]
        out["figures"] = [str(save(plot_error_surface(res), FIGURES_DIR / "calibration_surface.png")),
                          str(save(plot_speed_comparison(route, rec, v_reset, res.mu, res.cd, "reset", res.params),
                                   FIGURES_DIR / "calibration_reset.png")),
                          str(save(plot_speed_comparison(route, rec, v_acc, res.mu, res.cd, "accumulated", res.params),
                                   FIGURES_DIR / "calibration_accumulated.png"))]
    if args.json:
        print_json(out)
    else:
        for k, v in out.items():
            print(f"{k}: {v}")
    if res.on_grid_edge:
        print(f"warning: the best fit lies on the grid's edge ({'; '.join(res.on_grid_edge)}); the true value may "
              f"lie outside the grid, or the recording cannot pin it", file=sys.stderr)
    return 0


def _add_calibrate_command(subparsers) -> None:
    p = subparsers.add_parser("calibrate", help="fit mu and C_d to a recorded trip by the thesis grid search",
                              description=calibration.__doc__.splitlines()[0])
    p.add_argument("--recording", default=None, help=f"recording CSV (default {calibration.DEFAULT_RECORDING})")
    add_route_args(p, sigma=False)
    p.add_argument("--criterion", choices=("reset", "accumulated"), default="reset",
                   help="error that picks the optimum (default: reset, the thesis's Eq. 18)")
    p.add_argument("--refine", action="store_true", help="continue from the grid optimum with scipy")
    p.add_argument("--save", default=None, help="write the result with both error surfaces as JSON")
    p.add_argument("--figures", action="store_true", help="write figures/calibration_*.png")
    p.add_argument("--force", action="store_true", help="overwrite an existing --save file or figures")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_cmd_calibrate)


# ---------------------------------------------------------------------------
# segment (thesis 2.3, 3.4)
# ---------------------------------------------------------------------------

def check_segment_args(route, length_m: float, count: int | None, max_length_m: float,
                       slope_thresh: float) -> None:
    """Range checks of the command-line segmentation settings (a ``ValueError`` naming the option).

    Segment lengths must be at least the route's step dS (and at most the route length for
    ``--length-m``/``--max-length-m`` to matter); ``--count`` at most L / dS segments;
    ``--slope-thresh`` in [0, 0.1] (0 to 100 permil).
    """
    ds, L = route.ds_m, route.length_m
    for name, v in (("--length-m", length_m), ("--max-length-m", max_length_m)):
        if not (math.isfinite(v) and v >= ds):
            raise ValueError(f"{name} must be a finite length >= the route's step dS = {ds:g} m, got {v:g}")
    if count is not None and not (1 <= count <= max(1, int(L // ds))):
        raise ValueError(f"--count must lie in [1, {max(1, int(L // ds))}] (segments of at least dS = {ds:g} m "
                         f"on {L:.1f} m), got {count}")
    if not (math.isfinite(slope_thresh) and 0 <= slope_thresh <= 0.1):
        raise ValueError(f"--slope-thresh must lie in [0, 0.1] (a slope, 0 to 100 permil), got {slope_thresh:g}")


def _cmd_segment(args) -> int:
    if args.noise_seed is not None and args.noise_seed < 0:
        raise ValueError(f"--noise-seed must be a non-negative integer, got {args.noise_seed}")
    if not (math.isfinite(args.sigma_m) and 0 <= args.sigma_m <= 1000):
        raise ValueError(f"--sigma-m (boundary noise) must lie in [0, 1000] m, got {args.sigma_m:g}")
    route = load_args_route(args)
    check_segment_args(route, args.length_m, args.count, args.max_length_m, args.slope_thresh)
    fig_path = None
    if args.plot:
        fig_path = check_new_file(FIGURES_DIR / f"segmentation_{args.strategy}.png", args.force, "--plot")
    seg = segmentation.segment(route, args.strategy, length_m=args.length_m, count=args.count,
                               slope_thresh=args.slope_thresh, max_length_m=args.max_length_m)
    if args.noise_seed is not None:
        seg = seg.with_noise(np.random.default_rng(args.noise_seed), args.sigma_m)
    out = {"route": route.name, "length_m": route.length_m, **seg.to_dict()}
    if args.plot:
        from .plots.segmentation import plot_segmentation

        out["figure"] = str(save(plot_segmentation(seg), fig_path))
    if args.json:
        print_json(out)
    else:
        print(f"{route.name}: {seg.strategy}: {seg.n_segments} segments; counts {seg.counts()}")
        for a, e, s, v in zip(seg.starts_m, seg.ends_m, seg.mean_slope, seg.speed_limit_mps):
            print(f"  {a:10.1f} .. {e:10.1f} m  slope {s:+.5f}  limit {v * 3.6:5.1f} km/h")
    return 0


def _add_segment_command(subparsers) -> None:
    p = subparsers.add_parser("segment", help="cut the route into segments (thesis 2.3, 3.4)")
    add_route_args(p)
    p.add_argument("--strategy", choices=segmentation.STRATEGIES, default="combined")
    p.add_argument("--length-m", type=float, default=segmentation.DEFAULT_LENGTH_M, help="fixed length / equal default")
    p.add_argument("--count", type=int, default=None, help="segments of the equal strategy")
    p.add_argument("--slope-thresh", type=float, default=segmentation.DEFAULT_SLOPE_THRESH)
    p.add_argument("--max-length-m", type=float, default=segmentation.DEFAULT_LENGTH_M)
    p.add_argument("--noise-seed", type=int, default=None, help="add N(0, sigma) boundary noise (Eq. 20)")
    p.add_argument("--sigma-m", type=float, default=segmentation.DEFAULT_SIGMA_SEG_M)
    p.add_argument("--plot", action="store_true", help="write figures/segmentation_<strategy>.png")
    p.add_argument("--force", action="store_true", help="overwrite an existing --plot figure")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_segment)


# ---------------------------------------------------------------------------
# baselines, optimum
# ---------------------------------------------------------------------------

def _cmd_baselines(args) -> int:
    params = TrainParams()
    if args.segmentation not in segmentation.STRATEGIES:
        raise ValueError(f"--segmentation must be one of {', '.join(segmentation.STRATEGIES)}, "
                         f"got {args.segmentation!r}")
    p_max = params.power_levels_kw[-1]
    if not (math.isfinite(args.fine_kw) and 0.001 <= args.fine_kw <= p_max):
        raise ValueError(f"--fine-kw must lie in [0.001, {p_max:g}] kW, got {args.fine_kw:g}")
    check_t_max(args.t_max)
    route = load_args_route(args)
    check_t_max(args.t_max, route, params)
    best = baselines.best_constant_on_time(route, params, args.t_max, fine_kw=args.fine_kw)
    seg = segmentation.segment(route, args.segmentation)
    heur = baselines.punctual_heuristic(route, seg.boundaries_m, params, args.t_max)
    out = {"route": route.name, "t_max_s": args.t_max, "constant_levels": best["levels"],
           "lowest_level_on_time": best["lowest_level"], "lowest_fine_on_time": best["lowest_fine"],
           "crossing_kw": best["crossing_kw"], "fine_kw": best["fine_kw"], "monotone": best["monotone"],
           "stalling_below_kw": best["stalling_below_kw"],
           "heuristic": {"segmentation": args.segmentation, **heur}}
    if args.json:
        print_json(out)
    else:
        for s in best["levels"]:
            stall = (f" but stalls: {s['floor_m'] / 1000:.1f} km at the {params.v_floor_mps:g} m/s floor, not a trip"
                     if s["on_time"] and baselines.stalls(s) else "")
            print(f"{s['power_kw']:6.0f} kW  arrival {s['arrival_s']:9.1f} s  {s['energy_kwh']:8.1f} kWh"
                  f"  {'on time' if s['on_time'] else 'late'}{stall}")
        if best["stalling_below_kw"] is not None:
            print(f"note: every constant power below {best['stalling_below_kw']:g} kW that arrives by t_max stalls "
                  f"at the {params.v_floor_mps:g} m/s floor on the way; they are not counted as on time")
        if best["lowest_fine"] is None:
            print(f"lowest constant on time: none: no power up to {p_max:g} kW arrives by t_max {args.t_max:g} s")
        else:
            print(f"lowest constant on time: {best['lowest_fine']} (crossing {best['crossing_kw']} kW)")
        print(f"heuristic: arrival {heur['arrival_s']:.1f} s, {heur['energy_kwh']:.1f} kWh"
              + (f"; stalls: {heur['floor_m'] / 1000:.1f} km at the {params.v_floor_mps:g} m/s floor, not a trip"
                 if baselines.stalls(heur) else ""))
    return 0


def _add_baselines_command(subparsers) -> None:
    p = subparsers.add_parser("baselines", help="constant-power and heuristic baselines")
    add_route_args(p)
    p.add_argument("--t-max", type=float, default=15000.0)
    p.add_argument("--fine-kw", type=float, default=1.0)
    p.add_argument("--segmentation", default="combined")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_baselines)


def _cmd_optimum(args) -> int:
    check_t_max(args.t_max)
    route = load_args_route(args)
    seg = segmentation.segment(route, args.segmentation)
    check_t_max(args.t_max, route, TrainParams(), boundaries_m=seg.boundaries_m)
    if args.plot:
        check_new_file(FIGURES_DIR / "optimal_trip.png", args.force, "--plot")
    res = optimal.solve(route, seg.boundaries_m, TrainParams(), args.t_max,
                        t_min_s=(0.9 * args.t_max if args.window else None), allow_stall=args.allow_stall)
    out = {"energy_kwh": res.energy_kwh, "arrival_s": res.arrival_s, "levels_kw": res.levels_kw.tolist(),
           "boundaries_m": res.boundaries_m.tolist(), "seconds": res.seconds,
           "lower_bound_kwh": res.lower_bound_kwh, "segmentation": args.segmentation,
           "route": route.name, **{k: res.meta[k] for k in ("labels_max", "labels_total", "lambda_w",
                                                             "incumbent_kwh", "step_evaluations")}}
    if args.allow_stall:
        out["floor_m"] = res.meta["floor_m"]
    if args.plot:
        from .plots.optimal import plot_optimal_trip

        out["figure"] = str(save(plot_optimal_trip(res, route), FIGURES_DIR / "optimal_trip.png"))
    if args.json:
        print_json(out)
    else:
        print(f"optimum on {route.name} ({args.segmentation}, {res.meta['n_segments']} segments): "
              f"{res.energy_kwh:.2f} kWh, arrival {res.arrival_s:.1f} s (t_max {args.t_max}), "
              f"lower bound {res.lower_bound_kwh:.2f} kWh, {res.seconds:.2f} s")
        print("levels kW:", " ".join(f"{x:.0f}" for x in res.levels_kw))
        if res.meta["floor_m"] > 0:
            print(f"stalls: {res.meta['floor_m'] / 1000:.1f} km at the speed floor (accepted by --allow-stall)")
    return 0


def _add_optimum_command(subparsers) -> None:
    p = subparsers.add_parser("optimum", help="least-energy schedule of one level per segment")
    add_route_args(p)
    p.add_argument("--segmentation", default="combined",
                   choices=("combined", "fixed", "equal", "slope", "speed"))
    p.add_argument("--t-max", type=float, default=15000.0)
    p.add_argument("--window", action="store_true", help="also arrive no earlier than 0.9 t_max")
    p.add_argument("--allow-stall", action="store_true",
                   help="accept a schedule that stalls at the 0.1 m/s speed floor as a trip (default: refused)")
    p.add_argument("--plot", action="store_true", help="write figures/optimal_trip.png")
    p.add_argument("--force", action="store_true", help="overwrite an existing --plot figure")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_optimum)


# ---------------------------------------------------------------------------
# train, evaluate, recommend (thesis 3.6-3.11)
# ---------------------------------------------------------------------------

def _mass_kg(args) -> float | None:
    if getattr(args, "mass_t", None) is None:
        return None
    return check_mass_kg(float(args.mass_t) * 1000.0, "--mass-t (x 1000 kg)")


def apply_overrides(cfg: training.TrainConfig, args) -> training.TrainConfig:
    """``--episodes --seed --route --srtm --t-max --mass-t`` of ``train``/``main`` applied to a config."""
    from . import training

    changes = {}
    if getattr(args, "episodes", None) is not None:
        if args.episodes < 1:
            raise ValueError(f"--episodes must be a positive integer, got {args.episodes}")
        changes["episodes"] = args.episodes
    if getattr(args, "seed", None) is not None:
        if not (0 <= args.seed < 2 ** 32):
            raise ValueError(f"--seed must be an integer in [0, 2^32), got {args.seed}")
        changes["seed"] = args.seed
    if getattr(args, "route", None) is not None:
        changes["route"] = str(Path(args.route).resolve())
    if getattr(args, "srtm", None) is not None:
        if not Path(args.srtm).is_dir():
            raise ValueError(f"--srtm {args.srtm}: not a folder")
        changes["route_srtm_dir"] = str(Path(args.srtm).resolve())
    if getattr(args, "t_max", None) is not None:
        changes["env"] = cfg.env.replace(t_max_s=check_t_max(args.t_max))
    mass = _mass_kg(args)
    if mass is not None:
        changes["params"] = cfg.params.replace(mass_kg=mass)
    return cfg.replace(**changes) if changes else cfg


def _cmd_train(args) -> int:
    from . import training

    if args.resume and args.overwrite:
        raise ValueError("--resume and --overwrite exclude each other")
    cfg = apply_overrides(training.load_config(args.config), args)
    if cfg.episodes < cfg.eval_every:
        raise ValueError(f"--episodes {cfg.episodes} gives no evaluation: {args.config} evaluates every "
                         f"{cfg.eval_every} episodes (eval_every); train at least {cfg.eval_every}")
    out = Path(args.out) if args.out else training.RUNS_DIR / cfg.name
    args.run_dir_ = out                      # for the Ctrl-C message (main)
    summary = training.train(cfg, out, resume=args.resume, reference_dir=args.reference, overwrite=args.overwrite,
                             figures=not args.no_figures)
    if args.json:
        print_json(summary)
    else:
        e = summary["eval"]
        print(f"{cfg.name}: {summary['episodes']} episodes in {summary['wall_s']:.0f} s; selected episode "
              f"{summary['selected_episode']} (R = {summary['selected_eval_reward']:.3f}): arrival "
              f"{e['arrival_s']:.0f} s, {e['energy_kwh']:.1f} kWh -> {out}")
    return 0


def _cmd_evaluate(args) -> int:
    from . import training

    res = training.evaluate_run(training.load_run(args.run_dir), _mass_kg(args))
    if args.json:
        print_json(res)
    else:
        print(f"reward {res['reward']:.4f}, arrival {res['arrival_s']:.0f} s (t_max {res['t_max_s']:.0f}), "
              f"energy {res['energy_kwh']:.1f} kWh, punishments {res['punishments']}, in window {res['in_window']}")
    return 0


def _cmd_recommend(args) -> int:
    from . import training

    mass = _mass_kg(args)
    if args.csv:
        check_new_file(args.csv, args.force, "--csv")
        target = Path(args.csv).resolve()
        run_dir = Path(args.run_dir).resolve()
        if target.parent == run_dir and target.name in training.RUN_FILES[:-2] + (training._LOCK,):
            raise ValueError(f"--csv {args.csv}: is one of the run's own files; write the table elsewhere")
    rec = training.recommend(training.load_run(args.run_dir), mass, with_optimum=not args.no_optimum)
    if args.csv:
        training.write_recommendation_csv(rec, args.csv)
    if args.json:
        print_json(rec)
    else:
        print(training.format_recommendation(rec))
    return 0


def _add_training_commands(subparsers) -> None:
    p = subparsers.add_parser("train", help="train a DQN agent from a TOML experiment config")
    p.add_argument("config", help="configs/*.toml")
    p.add_argument("--episodes", type=int, default=None, help="override the number of episodes")
    p.add_argument("--seed", type=int, default=None, help="override the seed (0 <= seed < 2^32)")
    add_route_args(p, sigma=False)
    p.add_argument("--t-max", type=float, default=None, help="override the time target env.t_max_s in s")
    p.add_argument("--mass-t", type=float, default=None, help="override the nominal train mass in tonnes")
    p.add_argument("--out", default=None, help="run directory (default runs/<name>)")
    p.add_argument("--resume", action="store_true", help="continue from the run directory's checkpoint")
    p.add_argument("--overwrite", action="store_true", help="replace the run the directory already holds")
    p.add_argument("--reference", default=None, help="run directory whose curves are overlaid")
    p.add_argument("--no-figures", action="store_true", help="write no figures/ into the run directory")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_train)

    p = subparsers.add_parser("evaluate", help="greedy trip of a trained run's selected model")
    p.add_argument("run_dir")
    p.add_argument("--mass-t", type=float, default=None, help="train mass in tonnes (default nominal)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_evaluate)

    p = subparsers.add_parser("recommend", help="per-segment power advice of a trained run, beside the optimum")
    p.add_argument("run_dir")
    p.add_argument("--mass-t", type=float, default=None, help="train mass in tonnes (default nominal)")
    p.add_argument("--csv", default=None, help="write the table to this CSV file (a new file, or --force)")
    p.add_argument("--force", action="store_true", help="overwrite an existing --csv file")
    p.add_argument("--no-optimum", action="store_true", help="skip the exact optimum")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_recommend)


# ---------------------------------------------------------------------------
# main (make run)
# ---------------------------------------------------------------------------

def _cmd_main(args) -> int:
    from . import main_job

    if args.episodes is not None and args.episodes < 1:
        raise ValueError(f"--episodes must be a positive integer, got {args.episodes}")
    if args.seed is not None and not (0 <= args.seed < 2 ** 32):
        raise ValueError(f"--seed must be an integer in [0, 2^32), got {args.seed}")
    cmp = main_job.main_job(args.episodes, args.out, figures_dir=args.figures, seed=args.seed,
                            from_run=args.from_run, config=args.config, resume=args.resume,
                            overwrite=args.overwrite)
    if args.json:
        print_json(cmp)
    else:
        for key in ("constant_800kw", "best_constant_on_time", "optimum"):
            d = cmp.get(key, {})
            if "energy_kwh" in d:
                print(f"{key:>22}: {d['energy_kwh']:8.1f} kWh, arrival {d['arrival_s']:7.0f} s; "
                      f"model saves {d.get('model_saving_pct', float('nan')):+.2f} %")
            elif "error" in d:
                print(f"{key:>22}: not available ({d['error']})")
        m = cmp["model"]
        print(f"{'model':>22}: {m['energy_kwh']:8.1f} kWh, arrival {m['arrival_s']:7.0f} s, "
              f"punishments {m['punishments']}, in window {m['in_window']}; total {cmp['wall_s']:.0f} s")
        if not m["in_window"]:
            print("note: the model does not arrive inside [0.9 t_max, t_max]; its energy savings are not "
                  "comparable (train longer, e.g. the default 5000 episodes)")
    return 0


def _add_main_command(subparsers) -> None:
    p = subparsers.add_parser("main", help="train the final model on the default route and compare it (make run)")
    p.add_argument("--episodes", type=int, default=None, help="episodes (default 5000; e.g. 300 for a demo)")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--config", default=None, help="experiment file (default configs/final_shielded.toml)")
    p.add_argument("--out", default=None, help="run directory (default runs/main)")
    p.add_argument("--figures", default=None, help="figure folder (default figures/)")
    p.add_argument("--from-run", default=None, help="skip training: compare this finished run directory "
                   "(read only; output into --out, default runs/main_from_<name>)")
    p.add_argument("--resume", action="store_true", help="continue the run folder's checkpoint (after a kill)")
    p.add_argument("--overwrite", action="store_true", help="replace the run the folder already holds")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_main)


# ---------------------------------------------------------------------------
# drive, train-general (the route-general policy)
# ---------------------------------------------------------------------------

def _cmd_drive(args) -> int:
    import torch
    from . import general_training

    torch.set_num_threads(1)                 # a batch of one: no thread-pool wake-ups per decision
    if args.csv is not None:                 # refuse a bad --csv before the work, write it after all of it
        check_new_file(args.csv, args.force, "--csv")
    out = general_training.plan_drive(args.policy, args.route, t_max_s=args.t_max, mass_t=args.mass_t,
                                      from_km=args.from_km, speed_kmh=args.speed_kmh, elapsed_s=args.elapsed_s,
                                      search=not args.no_search, rollout=args.rollout, polish=args.polish)
    table = general_training.format_drive(out)
    line = None
    if args.json:
        line = json.dumps({k: out[k] for k in ("energy_kwh", "arrival_s", "on_time", "optimum_energy_kwh", "gap_pct",
                                               "gap_kwh", "gap_reason", "floor_m",
                                               "levels_kw", "boundaries_m", "decision_ms", "feasible",
                                               "slack_scale", "mass_scale", "grade_scale", "search_ms",
                                               "views_energy_kwh", "rollout_steps", "rollout_energy_kwh",
                                               "polish_moves", "policy_energy_kwh")},
                          allow_nan=False)
    if args.csv is not None:
        import pandas as pd

        from .fileio import atomic_writer

        with atomic_writer(check_new_file(args.csv, args.force, "--csv"), "w", newline="") as fh:
            pd.DataFrame(out["segments"]).to_csv(fh, index=False)
    if args.json:
        print(table, file=sys.stderr)
        print(line)
    else:
        print(table)
    return 0


def _cmd_train_general(args) -> int:
    from . import general_training

    cfg = general_training.load_config(args.config)
    if args.seed is not None:
        cfg = dataclasses.replace(cfg, seed=int(args.seed))
    out = Path(args.out) if args.out else general_training.REPO_DIR / "runs" / cfg.name
    if (out / "policy.pt").exists() and not args.overwrite:
        raise ValueError(f"{out}: a policy is already there (pass --overwrite to replace it)")
    res = general_training.train_general(cfg, None, progress=True)
    general_training.save_policy(res["policy"], out, cfg, {k: v for k, v in res.items() if k != "policy"},
                                 overwrite=args.overwrite)
    print(json.dumps({k: res[k] for k in ("selected_round", "selected_val_mean_gap_pct", "labels", "env_steps",
                                          "expert_calls", "wall_s")} | {"out": str(out)}, allow_nan=False))
    return 0


def _add_general_commands(subparsers) -> None:
    p = subparsers.add_parser("drive", help="advice of the route-general policy for any route, beside the exact optimum")
    p.add_argument("--policy", default=None, help="policy folder (default: the shipped models/general)")
    p.add_argument("--route", default=None, help="route CSV, GPX, TTOBench JSON or folder (default: the default route)")
    p.add_argument("--t-max", type=float, default=None, help="time target in seconds")
    p.add_argument("--mass-t", type=float, default=None, help="train mass in tonnes (default 1750)")
    p.add_argument("--from-km", type=float, default=0.0, help="replan from this position (km)")
    p.add_argument("--speed-kmh", type=float, default=None, help="speed at --from-km (km/h)")
    p.add_argument("--elapsed-s", type=float, default=None, help="time already elapsed at --from-km (s)")
    p.add_argument("--no-search", action="store_true",
                   help="drive the policy as trained (no search of what it is told before departure)")
    p.add_argument("--rollout", default=None,
                   help="improve the trips of this many of the cheapest views by rollout (default 3; 0: none)")
    p.add_argument("--polish", default=None,
                   help="polish this many of the rollout's cheapest trips by local search (default 3; 0: none)")
    p.add_argument("--json", action="store_true", help="last line JSON (the table goes to stderr)")
    p.add_argument("--csv", default=None, help="write the per-segment advice to this CSV")
    p.add_argument("--force", action="store_true", help="overwrite --csv")
    p.set_defaults(func=_cmd_drive)
    q = subparsers.add_parser("train-general", help="train the route-general policy (DAgger on the exact optimum)")
    q.add_argument("config", help="TOML file, e.g. configs/general.toml")
    q.add_argument("--out", default=None, help="policy folder to write (default runs/NAME)")
    q.add_argument("--seed", type=int, default=None)
    q.add_argument("--overwrite", action="store_true", help="replace a policy already in --out")
    q.set_defaults(func=_cmd_train_general)


# ---------------------------------------------------------------------------
# study, study-report (Optuna)
# ---------------------------------------------------------------------------

def _cmd_study(args) -> int:
    from . import study

    if args.seeds is not None:
        spec = study.seed_study_spec(args.config, args.seeds, episodes=args.episodes, name=args.name)
    else:
        if args.episodes is not None:
            raise ValueError("--episodes goes with --seeds (a study file sets its own budget)")
        spec = study.load_study_file(args.config, name=args.name)
    summary = study.run_study(spec, trials=args.trials, workers=args.workers, storage=args.storage, root=args.dir)
    if args.json:
        print_json(summary)
    else:
        best = (f"best trial {summary['best_number']}: {summary['best_value']:.3f} % above the optimum, "
                f"{json.dumps(summary['best_params'], default=float)}" if summary["best_number"] is not None
                else "no completed trial")
        print(f"study {summary['name']}: {summary['trials']} trials ({summary['complete']} complete, "
              f"{summary['pruned']} pruned, {summary['failed']} failed, {summary['retried']} re-queued after a "
              f"dead worker) in {summary['wall_s']:.0f} s with {args.workers} worker(s); {best}")
    return 0


def _cmd_study_report(args) -> int:
    from . import study

    import pandas as pd

    res = study.report(args.name, storage=args.storage, root=args.dir, out=args.out, figures_dir=args.figures,
                       force=args.force)
    if args.json:
        print_json({"summary": res["summary"], "best": res["best"], "figures": res["figures"],
                    "table": json.loads(res["table"].reset_index().to_json(orient="records"))})
        return 0
    s = res["summary"]
    with pd.option_context("display.max_columns", None, "display.width", 200, "display.max_colwidth", 60):
        print(res["table"].to_string(float_format=lambda x: f"{x:.4g}"))
    print(f"\n{s['trials']} trials: {s['complete']} complete, {s['pruned']} pruned, {s['failed']} failed, "
          f"{s['retried']} re-queued, {s['running']} running, {s['waiting']} waiting")
    if res["best"]:
        b = res["best"]
        print(f"best trial {b['trial']}: {b['value']:.3f} % -> {b['path']} "
              f"(python -m trainlib train {b['path']})")
    for path in res["figures"]["written"]:
        print(f"figure {path}")
    for name, why in res["figures"]["skipped"].items():
        print(f"figure {name}: not drawn ({why})")
    return 0


def _add_study_commands(subparsers) -> None:
    p = subparsers.add_parser("study", help="run or continue an Optuna hyper-parameter (or seed) study",
                              description="Run a study file (configs/studies/*.toml) with W worker processes; the "
                                          "same name continues the study. --storage postgresql://... shares it "
                                          "between machines. With --seeds, CONFIG is a training config and the "
                                          "study trains it once per seed.")
    p.add_argument("config", help="study file (configs/studies/*.toml), or a training config with --seeds")
    p.add_argument("--trials", type=int, default=None, help="finished trials the study should hold (default: the file's)")
    p.add_argument("--workers", type=int, default=1, help="worker processes on this machine (at most 4 per CPU; the "
                                                           "trial budget holds exactly with any number)")
    p.add_argument("--storage", default=None, help="database URL (postgresql://USER@HOST:PORT/DB); "
                                                  "default: journal file runs/studies/NAME/journal.log")
    p.add_argument("--name", default=None, help="study name, a folder name: letters, digits, '_', '-', '.' (default: "
                                                "the file's name key or stem)")
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="seed study of a training config")
    p.add_argument("--episodes", type=int, default=None, help="with --seeds: override the config's episodes")
    p.add_argument("--dir", default=None, help="root of the study folders (default runs/studies)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_study)

    p = subparsers.add_parser("study-report", help="trials table, best configuration (TOML) and figures of a study")
    p.add_argument("name", help="study name")
    p.add_argument("--storage", default=None, help="database URL of a study run with --storage")
    p.add_argument("--dir", default=None, help="root of the study folders (default runs/studies)")
    p.add_argument("--out", default=None, help="best configuration TOML (default runs/studies/NAME/best.toml)")
    p.add_argument("--figures", default=None, help="folder for the figures (default figures/)")
    p.add_argument("--force", action="store_true", help="overwrite an existing best TOML with other content")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_study_report)


# ---------------------------------------------------------------------------
# journey, route --ttobench (issue 30: real journeys with stops, braking and timing points)
# ---------------------------------------------------------------------------

TTOBENCH_TRACKS_DIR = Path(__file__).resolve().parent.parent / "data" / "ttobench" / "tracks"
"""Where ``journey --journey FILE`` without ``--track`` looks for the track the journey names."""


def _add_route_ttobench_args(p) -> None:
    """``route``'s ``--ttobench FILE`` / ``--train SPEC`` / ``--force``."""
    p.add_argument("--ttobench", metavar="FILE", default=None,
                   help="write the route (or with --train the train) as a TTOBench JSON file, for other solvers")
    p.add_argument("--train", metavar="SPEC", default=None,
                   help="with --ttobench: write this train instead of the route ('freight' = the thesis's train, "
                        "or a TTOBench train file)")
    p.add_argument("--force", action="store_true", help="overwrite an existing --ttobench file")


def _route_ttobench(args) -> int:
    """``route --ttobench FILE [--train SPEC]``: the route or a train as a TTOBench document."""
    from .journeys.export import route_to_ttobench, ttobench_json_text

    if args.ttobench is None:
        raise ValueError("--train goes with --ttobench FILE (it writes the train as a TTOBench train)")
    if args.json:
        raise ValueError("--json and --ttobench: give one of them (--ttobench writes a file)")
    if args.train is not None and args.route is not None:
        raise ValueError("--train with --route: write the train and the route in two calls")
    out = check_new_file(args.ttobench, args.force, "--ttobench")
    if args.train is not None:
        from .journeys import load_train, train_to_ttobench

        train = load_train(args.train)
        doc, what = train_to_ttobench(train), f"train {train.name}"
    else:
        r = _load(args)
        doc = route_to_ttobench(r)
        what = (f"track {doc['metadata']['id']}: {len(doc['stops']['values'])} stops, "
                f"{len(doc['speed limits']['values'])} speed limits, {len(doc['gradients']['values'])} gradients")
    atomic_write_text(out, ttobench_json_text(doc))
    print(f"wrote {what} to {out}")
    return 0


def _speed_arg(value, what: str) -> float:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
        raise ValueError(f"{what} must be a speed >= 0 m/s, got {value!r}")
    return float(value)


def _track_id(route_or_raw) -> str:
    raw = getattr(route_or_raw, "raw", route_or_raw)
    meta = raw.meta.get("metadata") if raw.meta.get("format") == "ttobench" else None
    return str((meta or {}).get("id") or raw.name)


def journey_problem(args):
    """The course, train, journey and trip bounds a ``journey`` command poses (``ValueError`` naming the
    option for bad input): returns a dict with ``course`` (the part of the track the trip runs),
    ``train``, ``journey``, ``v_start_mps``, ``v_end_mps``, ``track`` (its id) and ``min_time``
    (:func:`trainlib.journeys.physics.minimum_running_time` of the trip, stopping where the journey stops)."""
    from .journeys import course_from_route, load_train
    from .journeys.journey import journey_between_stops, read_ttobench_journey
    from .journeys.physics import minimum_running_time
    from .readers import read_route

    v0 = _speed_arg(args.start_speed_mps, "--start-speed-mps")
    v1 = _speed_arg(args.end_speed_mps, "--end-speed-mps")
    if not (math.isfinite(args.dwell_s) and args.dwell_s >= 0):
        raise ValueError(f"--dwell-s must be a number of seconds >= 0, got {args.dwell_s!r}")
    if args.dwell_s > 0 and not args.stop_at_stations:
        raise ValueError("--dwell-s goes with --stop-at-stations (the time standing at each intermediate stop)")
    if args.journey is not None and (args.from_stop is not None or args.to_stop is not None or args.stop_at_stations):
        raise ValueError("--journey FILE sets the stops and windows: leave out --from-stop/--to-stop/--stop-at-stations")
    if args.journey is not None and args.t_max is not None:
        raise ValueError("--t-max and --journey: the journey file sets the times; give one of them")
    journey = read_ttobench_journey(args.journey) if args.journey is not None else None
    named = (journey.track or None) if journey is not None else None
    track_path = args.track
    if track_path is None and named is not None:
        track_path = TTOBENCH_TRACKS_DIR / f"{named}.json"
        if not track_path.is_file():
            raise ValueError(f"{args.journey}: field 'metadata.associated track': {named!r} is not in "
                             f"{TTOBENCH_TRACKS_DIR}; give its file with --track")
    route = default_route() if track_path is None else read_route(track_path)
    track = _track_id(route)
    if named is not None and named != track:
        raise ValueError(f"{args.journey}: field 'metadata.associated track': the journey runs on {named!r}, "
                         f"the track given is {track!r}")
    train = load_train(args.train)
    course = course_from_route(route, extra_nodes_m=[] if journey is None else [pt.position_m for pt in journey.points])
    stops = course.stops_m
    if journey is not None:
        a, b = journey.start_m, journey.end_m
        if not (course.position_m[0] - 1e-6 <= a < b <= course.position_m[-1] + 1e-6):
            raise ValueError(f"{args.journey}: the journey runs {a:g}-{b:g} m, outside the track {track} "
                             f"(0-{course.position_m[-1]:g} m)")
        stopping = list(journey.stops_m)
    else:
        if args.t_max is None:
            raise ValueError("give --t-max T (seconds for the trip) or --journey FILE")
        if len(stops) < 2:
            raise ValueError(f"{track}: the track has {len(stops)} stop(s); a trip needs two")
        i = 0 if args.from_stop is None else args.from_stop
        j = len(stops) - 1 if args.to_stop is None else args.to_stop
        for opt, k in (("--from-stop", i), ("--to-stop", j)):
            if not 0 <= k < len(stops):
                raise ValueError(f"{opt} {k}: {track} has stops 0..{len(stops) - 1} (at "
                                 f"{', '.join(f'{s:g}' for s in stops)} m)")
        if j <= i:
            raise ValueError(f"--to-stop {j} must come after --from-stop {i}")
        if not (math.isfinite(args.t_max) and args.t_max > 0):
            raise ValueError(f"--t-max must be a positive number of seconds, got {args.t_max!r}")
        journey = journey_between_stops(stops, i, j, args.t_max, stop_at_intermediate=args.stop_at_stations,
                                        dwell_s=args.dwell_s, name=f"{track} stop {i} to stop {j}")
        a, b = stops[i], stops[j]
        stopping = list(stops[i:j + 1]) if args.stop_at_stations else [a, b]
    trip = course.sub(a, b)
    vmax = min(float(trip.limit_mps[0]), train.max_speed_mps), min(float(trip.limit_mps[-1]), train.max_speed_mps)
    for opt, v, lim, where in (("--start-speed-mps", v0, vmax[0], a), ("--end-speed-mps", v1, vmax[1], b)):
        if v > lim:
            raise ValueError(f"{opt} {v:g} exceeds the limit {lim:.4g} m/s at {where:g} m (track and train)")
    inner = tuple(s for s in stopping if a < s < b)
    min_time = minimum_running_time(trip, train, v_start_mps=v0, v_end_mps=v1, stops_m=inner, regen=args.regen)
    if args.t_max is not None:
        need = min_time.arrival_s + args.dwell_s * (len(inner) if args.stop_at_stations else 0)
        if args.t_max < need:
            raise ValueError(f"--t-max {args.t_max:g} s is below the minimum running time {need:.1f} s of "
                             f"{train.name} from {a:g} m to {b:g} m" + (" (dwell included)" if inner else ""))
    return {"course": trip, "train": train, "journey": journey, "v_start_mps": v0, "v_end_mps": v1,
            "track": track, "min_time": min_time}


def _cmd_journey(args) -> int:
    """``journey``: the least-energy driving of a real journey (stops, braking, regeneration, windows)."""
    import pandas as pd

    from .journeys.advice import driver_advice

    if args.csv:
        check_new_file(args.csv, args.force, "--csv")
    if args.plot:
        check_new_file(args.plot, args.force, "--plot")
    prob = journey_problem(args)
    from .journeys.optimum import solve_journey
    res = solve_journey(prob["course"], prob["train"], prob["journey"], v_start_mps=prob["v_start_mps"],
                        v_end_mps=prob["v_end_mps"], regen=args.regen, progress=not args.json)
    advice = driver_advice(res.trajectory, prob["train"].max_traction_power_w)
    out = dict(res.summary())
    if not math.isfinite(out["lower_bound_kwh"]):          # no bound from this solve (see lower_bound_note): null
        out["lower_bound_kwh"] = None
    out.update({"min_running_time_s": prob["min_time"].arrival_s, "train": prob["train"].name,
                "track": prob["track"], "regen": bool(args.regen), "advice_rows": int(len(advice))})
    if args.csv:
        out["csv"] = str(atomic_write_text(args.csv, advice.to_csv(index=False)))
    if args.plot:
        from .plots.journey import plot_journey

        fig = plot_journey(res, journey=prob["journey"], min_time=prob["min_time"],
                           max_power_w=prob["train"].max_traction_power_w)
        out["plot"] = str(save(fig, args.plot, bbox_inches="tight"))
    if args.json:
        print_json(out)
        return 0
    print(f"{prob['journey'].name or prob['track']}: {prob['train'].name} on {prob['track']}, "
          f"{prob['course'].position_m[0] / 1000:.3f} .. {prob['course'].position_m[-1] / 1000:.3f} km"
          f"{'' if args.regen else ', regeneration off'}")
    print(f"  energy   {out['energy_kwh']:.2f} kWh from the supply ({out['energy_wheel_kwh']:.2f} kWh traction at "
          f"the wheel, {out['regen_kwh']:.2f} kWh regenerated, {out['braking_kwh']:.2f} kWh pneumatic braking, "
          f"{out['aux_kwh']:.2f} kWh auxiliaries)" + ("" if out["lower_bound_kwh"] is None else
                                                   f"; lower bound {out['lower_bound_kwh']:.2f} kWh"))
    print(f"  arrival  {out['arrival_s']:.1f} s ({'on time' if out['on_time'] else 'NOT on time'}); minimum "
          f"running time {out['min_running_time_s']:.1f} s; solved in {out['seconds']:.2f} s")
    legs = pd.DataFrame(out["legs"])
    with pd.option_context("display.max_columns", None, "display.width", 200, "display.max_rows", 500):
        print("\nlegs\n" + legs.to_string(index=False, float_format=lambda x: f"{x:.1f}"))
        print("\ndriver advice\n" + advice[["start_km", "end_km", "advice", "speed_end_kmh", "time_end_s",
                                            "energy_kwh"]].to_string(index=False, float_format=lambda x: f"{x:.2f}"))
    for key in ("csv", "plot"):
        if key in out:
            print(f"{key} {out[key]}")
    return 0


def _add_journey_command(subparsers) -> None:
    p = subparsers.add_parser("journey", help="least-energy driving of a real journey: stops, braking, "
                                              "regeneration, timing points (TTOBench)",
                              description=_cmd_journey.__doc__)
    p.add_argument("--track", metavar="FILE", default=None,
                   help="TTOBench track or any route file (default: the journey's associated track in "
                        "data/ttobench/tracks, else the default route)")
    p.add_argument("--train", metavar="FILE", default="freight",
                   help="TTOBench train file or 'freight' (the thesis's train; default)")
    p.add_argument("--from-stop", type=int, default=None, help="index of the first stop of the trip (default 0)")
    p.add_argument("--to-stop", type=int, default=None, help="index of the last stop of the trip (default: the last)")
    p.add_argument("--stop-at-stations", action="store_true", help="stop at every stop between the two")
    p.add_argument("--dwell-s", type=float, default=0.0, help="with --stop-at-stations: standing time at each (s)")
    p.add_argument("--t-max", type=float, default=None, help="arrive by this many seconds after departure")
    p.add_argument("--journey", metavar="FILE", default=None, help="TTOBench journey file (timing points, stops)")
    p.add_argument("--start-speed-mps", type=float, default=0.0, help="speed at the start (default 0: standstill)")
    p.add_argument("--end-speed-mps", type=float, default=0.0, help="speed at the end (default 0: standstill)")
    p.add_argument("--regen", action=argparse.BooleanOptionalAction, default=True,
                   help="regenerative braking where the train has it (default on)")
    p.add_argument("--json", action="store_true", help="print one JSON line (energy_kwh, legs, ...)")
    p.add_argument("--csv", metavar="FILE", default=None, help="write the driver advice table (CSV)")
    p.add_argument("--plot", metavar="FILE", default=None, help="write the speed profile figure (PNG)")
    p.add_argument("--force", action="store_true", help="overwrite existing --csv/--plot files")
    p.set_defaults(func=_cmd_journey)


# ---------------------------------------------------------------------------
# parser, output, main
# ---------------------------------------------------------------------------

_COMMANDS = (_add_route_commands, _add_calibrate_command, _add_segment_command, _add_baselines_command,
             _add_optimum_command, _add_training_commands, _add_main_command, _add_general_commands,
             _add_study_commands, _add_journey_command)
"""The subcommand groups, in the order they appear in --help."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="trainlib", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for add in _COMMANDS:
        add(sub)
    return parser


def _non_finite_key(obj, where="$"):
    """Path of the first NaN/Infinity inside a JSON-able object, or None."""
    if isinstance(obj, float):
        return None if math.isfinite(obj) else where
    if isinstance(obj, dict):
        items = obj.items()
    elif isinstance(obj, (list, tuple)):
        items = enumerate(obj)
    else:
        try:
            return None if math.isfinite(float(obj)) else where      # numpy scalars
        except (TypeError, ValueError):
            return None
    for k, v in items:
        bad = _non_finite_key(v, f"{where}.{k}" if isinstance(k, str) else f"{where}[{k}]")
        if bad:
            return bad
    return None


def print_json(obj) -> None:
    """Strict JSON (no NaN/Infinity): a non-finite number is an error naming its key."""
    try:
        text = json.dumps(obj, indent=None, default=float, allow_nan=False)
    except ValueError:
        raise ValueError(f"the result holds a non-finite number at {_non_finite_key(obj)}; "
                         f"refusing to print it as JSON") from None
    sys.stdout.write(text + "\n")


def _interrupted(args, argv) -> str:
    """The one line a Ctrl-C prints: what was kept (every file is written atomically: nothing partial)."""
    import shlex

    command = getattr(args, "command", None)
    if command in ("train", "main"):
        out = getattr(args, "run_dir_", None)
        if out is None and command == "main":
            out = Path(args.out) if args.out else Path(__file__).resolve().parents[1] / "runs" / "main"
        if out is not None and (Path(out) / "checkpoint.pt").exists():
            again = [a for a in argv if a != "--overwrite"] + ([] if "--resume" in argv else ["--resume"])
            return (f"interrupted: kept the last checkpoint {Path(out) / 'checkpoint.pt'}; continue with: "
                    f"python -m trainlib {shlex.join(again)}")
        return "interrupted before the first checkpoint: nothing kept, nothing partial written"
    if command == "drive" and getattr(args, "csv", None):
        return f"interrupted: nothing written (--csv {args.csv} is written only once the advice is complete)"
    return "interrupted: nothing partial written (trainlib writes every file atomically)"


def main(argv=None) -> int:
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(argv)
    try:
        result = args.func(args)
    except KeyboardInterrupt:                # Ctrl-C: one line, exit 130 (128 + SIGINT)
        print(_interrupted(args, argv), file=sys.stderr)
        return 130
    except UnicodeEncodeError as exc:
        if _is_stdout_encoding(exc.encoding):
            bad = exc.object[exc.start:exc.end]
            print(f"error: the standard output (encoding {sys.stdout.encoding}) cannot print {ascii(bad)} "
                  f"(U+{ord(bad[0]):04X}) of the result; set PYTHONIOENCODING=utf-8 or redirect it to a file "
                  f"with that encoding", file=sys.stderr)
        else:
            print(f"error: UnicodeEncodeError: {_one_line(exc)}", file=sys.stderr)
        return 2
    except ValueError as exc:  # bad input: one clear line, no traceback
        print(f"error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except OSError as exc:  # unreadable, missing, a folder where a file belongs, ...
        what = exc.strerror or _one_line(exc) or type(exc).__name__
        names = " -> ".join(str(f) for f in (exc.filename, exc.filename2) if f is not None)
        print(f"error: {names + ': ' if names else ''}{what}", file=sys.stderr)
        return 2
    except (csv.Error, UnicodeError, EOFError, pickle.UnpicklingError) as exc:
        # csv limits, binary files, truncated torch/pickle files (readers name the file themselves where they can)
        print(f"error: {type(exc).__name__}: {_one_line(exc)}", file=sys.stderr)
        return 2
    return int(result or 0)


def _is_stdout_encoding(encoding) -> bool:
    import codecs

    try:
        return codecs.lookup(encoding).name == codecs.lookup(sys.stdout.encoding or "utf-8").name
    except (LookupError, TypeError):
        return False


def _one_line(exc) -> str:
    text = " ".join(str(exc).split())
    return text if len(text) <= 400 else text[:397] + "..."


if __name__ == "__main__":
    raise SystemExit(main())
