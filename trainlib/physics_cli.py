"""Commands ``route`` and ``simulate`` (thesis 3.1, 3.2).

``python -m trainlib route [--route PATH] [--sigma M] [--json]`` prints the smoothed route
on its 50 m grid; ``python -m trainlib simulate --power-kw 800 [--route PATH] [--t-max 15000]
[--v0 0.1] [--json] [--plot FILE]`` simulates a constant-power trip (thesis Fig. 14).
Without ``--route`` both use the default Kybartai-Paneriai stand-in (data/kybartai_paneriai).
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from .physics import TrainParams, simulate_trip
from .route import DEFAULT_STEP_M, load_route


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


_add_route_args = add_route_args


def load_args_route(args):
    """The route a command's ``--route/--srtm/--sigma/--ds`` name; the default route (or the synthetic
    stand-in if its folder is missing) without ``--route``."""
    sigma, ds = getattr(args, "sigma", "auto"), getattr(args, "ds", DEFAULT_STEP_M)
    if args.route is None and args.srtm is None and sigma == "auto" and ds == DEFAULT_STEP_M:
        from .segmentation import route_or_synthetic

        return route_or_synthetic()
    if args.srtm is not None and not Path(args.srtm).is_dir():
        raise ValueError(f"--srtm {args.srtm}: not a folder")
    return load_route(args.route, sigma_m=sigma, ds_m=ds, srtm_dir=args.srtm)


def _load(args):
    if args.srtm is not None and not Path(args.srtm).is_dir():
        raise ValueError(f"--srtm {args.srtm}: not a folder")
    return load_route(args.route, sigma_m=args.sigma, ds_m=args.ds, srtm_dir=args.srtm)


def check_t_max(t_max_s: float, route=None, params: TrainParams | None = None, mass_kg: float | None = None,
                boundaries_m=None, what: str = "--t-max") -> float:
    """t_max must be positive and finite and (with a route) not below the fastest trip: full power throughout."""
    if not (isinstance(t_max_s, (int, float)) and math.isfinite(t_max_s) and t_max_s > 0):
        raise ValueError(f"{what} must be a positive finite number of seconds, got {t_max_s!r}")
    if route is not None:
        params = params or TrainParams()
        fast = simulate_trip(route, params.power_levels_w[-1], params, t_max_s=t_max_s, mass_kg=mass_kg,
                             boundaries_m=boundaries_m)
        if fast.arrival_s > t_max_s:
            raise ValueError(f"{what} {t_max_s:g} s is below the fastest trip on {route.name}: full power "
                             f"({params.power_levels_kw[-1]:g} kW) throughout arrives at {fast.arrival_s:.1f} s; "
                             f"no schedule can be on time")
    return float(t_max_s)


def check_new_file(path, force: bool = False, what: str = "output") -> Path:
    """An output file path: refuse a folder, and an existing file unless ``force`` (``--force``)."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{what} {path}: is a folder; give a file name")
    if path.exists() and not force:
        raise ValueError(f"{what} {path}: exists; pass --force to overwrite it")
    if path.parent.exists() and not path.parent.is_dir():
        raise ValueError(f"{what} {path}: {path.parent} is not a folder")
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


def cmd_route(args) -> int:
    """``route``: the smoothed route on its grid."""
    from .cli import print_json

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
    from .cli import print_json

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
        import matplotlib.pyplot as plt

        fig = plot_trip(trip, route=r, path=args.plot, t_max_s=args.t_max,
                        title=f"{r.name}: constant {args.power_kw:g} kW (thesis Fig. 14)")
        plt.close(fig)
    out = {"arrival_s": round(trip.arrival_s, 3), "late_s": round(trip.late_s, 3),
           "energy_kwh": round(trip.energy_kwh, 4), "start_speed_mps": trip.start_speed_mps,
           "power_kw": args.power_kw, "t_max_s": args.t_max, "route": r.name, "length_m": r.length_m,
           "min_speed_mps": round(float(trip.v_mps[1:].min()), 4),
           "max_speed_mps": round(float(trip.v_mps.max()), 4)}
    if args.plot:
        out["plot"] = str(args.plot)
    if args.json:
        print_json(out)
        return 0
    state = "late" if out["late_s"] > 0 else "early"
    print(f"{r.name}: constant {args.power_kw:g} kW from {trip.start_speed_mps:g} m/s")
    print(f"  arrival {out['arrival_s']:.1f} s ({abs(out['late_s']):.1f} s {state} for t_max {args.t_max:g} s)")
    print(f"  energy  {out['energy_kwh']:.1f} kWh")
    print(f"  speed   {out['min_speed_mps'] * 3.6:.1f} .. {out['max_speed_mps'] * 3.6:.1f} km/h")
    if args.plot:
        print(f"  figure  {args.plot}")
    return 0


def register_cli(subparsers) -> None:
    """Add the ``route`` and ``simulate`` subcommands."""
    p = subparsers.add_parser("route", help="print the smoothed route on its grid (thesis 3.1)",
                              description=cmd_route.__doc__)
    _add_route_args(p)
    p.add_argument("--json", action="store_true",
                   help='print {"x_m", "elevation_m", "speed_limit_mps", "name", "length_m", ...}')
    p.set_defaults(func=cmd_route)

    p = subparsers.add_parser("simulate", help="simulate a constant-power trip (thesis 3.2, Fig. 14)",
                              description=cmd_simulate.__doc__)
    p.add_argument("--power-kw", type=float, default=800.0, help="constant engine power in kW (default 800)")
    _add_route_args(p)
    p.add_argument("--t-max", type=float, default=15_000.0, help="time target in s (default 15000)")
    p.add_argument("--v0", type=float, default=0.1, help="start speed in m/s (default: the 0.1 m/s floor)")
    p.add_argument("--mass-kg", type=float, default=None, help="train mass in kg (default 1 750 000)")
    p.add_argument("--json", action="store_true",
                   help='print {"arrival_s", "late_s", "energy_kwh", "start_speed_mps", ...}')
    p.add_argument("--plot", metavar="FILE", default=None, help="write the Fig. 14 PNG here")
    p.add_argument("--force", action="store_true", help="overwrite an existing --plot file")
    p.set_defaults(func=cmd_simulate)
