"""Build the Kybartai -> Paneriai stand-in route folder (deterministic, seeded).

The thesis's company data (434 coordinates, Google elevations, speed zones) is private.
This script builds the closest honest stand-in from public facts copied into
``sources/`` (see ``sources/SOURCES.md``) plus seeded approximations, and fits the one
free terrain parameter so that the thesis's reference trip is reproduced:

* real: station names and coordinates, cited town elevations, tunnel length
  (``sources/stations_kybartai_paneriai.csv``, ``sources/speed_and_line_facts.csv``);
* approximated: 434 points on a smooth curved track through the stations (seeded lateral
  deviation, scaled so the haversine length is 180.45 km; Kaunas -> Kaisiadorys bows north
  of the Kaunas reservoir); raw elevations through the station heights with seeded terrain
  undulation and DEM-like noise; speed zones designed to give 29 limit changes;
* fitted: the undulation amplitude (RMS, metres) so that constant 800 kW from the 0.1 m/s
  floor with mu=0.0032, Cd=0.8, A=12.5 m^2, m=1.75e6 kg, dS=50 m, sigma=1000 m arrives at
  15 540 s (thesis 3.2, 3.11), by ``scipy.optimize.brentq``.

Run with ``.venv/bin/python data/kybartai_paneriai/build_route.py`` from the repo root; it
(re)writes route.json, points.csv, speed_zones.csv, stations.csv and fit.json beside itself.
``build(out_dir, seed=...)`` writes the same files into any folder (used by the tests).
Nothing here reads outside this folder.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.interpolate import PchipInterpolator
from scipy.optimize import brentq

HERE = Path(__file__).resolve().parent
SOURCES_DIR = HERE / "sources"
SOURCE_FILES = ("SOURCES.md", "stations_kybartai_paneriai.csv", "speed_and_line_facts.csv")

EARTH_RADIUS_M = 6_371_000.0
TARGET_LENGTH_M = 180_450.0
"""Route length: the thesis's 30 x 6000 m + 450 m (thesis 3.4)."""


@dataclass(frozen=True)
class BuildConfig:
    """Everything that shapes the stand-in (written to fit.json as "config")."""

    seed: int = 434
    """Seed of numpy.random.default_rng for every draw (lateral deviation, undulation, DEM noise)."""
    n_points: int = 434
    """Number of coordinates, as in the thesis's data set (thesis 2.1)."""
    length_aim_m: float = TARGET_LENGTH_M - 0.02
    """Haversine length aimed at: 2 cm short of 180.45 km, so the 50 m grid ends with a 49.98 m step."""
    guessed_heights_m: tuple[tuple[str, float], ...] = (
        ("Pilviškiai", 60.0), ("Kazlų Rūda", 80.0), ("Garliava", 85.0), ("Paneriai", 140.0))
    """Heights for stations without a published figure: our plausible guesses, not sourced."""
    north_bow_m: float = 6_000.0
    """Kaunas -> Kaisiadorys bows this far north of the chord (north of the Kaunas reservoir); our choice."""
    lateral_modes: int = 3
    """Sine modes of the seeded lateral deviation per section (zero at both stations)."""
    undulation_modes: int = 10
    """Sinusoids in the seeded terrain undulation."""
    undulation_wavelength_m: tuple[float, float] = (6_000.0, 40_000.0)
    """Wavelength range of the undulation (log-uniform); amplitude proportional to wavelength."""
    station_taper_m: float = 2_500.0
    """The undulation fades to 0 at stations: factor 1 - exp(-(d / taper)^2)."""
    dem_noise_sd_m: float = 3.0
    """Point-to-point DEM-like noise (Gaussian sd in m); station points carry none."""
    amplitude_bracket_m: tuple[float, float] = (0.0, 40.0)
    """Search interval of the fitted undulation RMS amplitude in m."""
    tunnel_start_after_kaunas_m: float = 500.0
    """West portal of the Kaunas tunnel this far east of the station along the track (our approximation)."""

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["guessed_heights_m"] = dict(self.guessed_heights_m)
        return d


DEFAULT_CONFIG = BuildConfig()
SEED = DEFAULT_CONFIG.seed
N_POINTS = DEFAULT_CONFIG.n_points
# Kaisiadorys cites 73 m and 82 m; the sources file uses ~78 m (midpoint, rounded)

# reference trip (thesis 3.2, 3.3, 3.11)
REF_POWER_W = 800e3
REF_SIGMA_M = 1000.0
REF_DS_M = 50.0
REF_T_MAX_S = 15_000.0
REF_ARRIVAL_S = 15_540.0
REF_ENERGY_KWH = 3453.4

DEFAULT_LIMIT_KMH = 90.0
TUNNEL_LENGTH_M = 1285.0
"""Kaunas railway tunnel length (sources/speed_and_line_facts.csv)."""


# ---------------------------------------------------------------------------
# sources
# ---------------------------------------------------------------------------

def read_stations(sources_dir: Path = SOURCES_DIR, cfg: BuildConfig = DEFAULT_CONFIG) -> tuple[list[dict], list[str]]:
    """Located stations in route order, with height and its provenance; and the omitted names."""
    path = Path(sources_dir) / "stations_kybartai_paneriai.csv"
    located, omitted = [], []
    with open(path, newline="", encoding="utf-8") as fh:
        for row_no, row in enumerate(csv.DictReader(fh), start=2):
            name = row["name"].strip()
            if not row["lat"].strip() or not row["lon"].strip():
                omitted.append(name)
                continue
            try:
                lat, lon = float(row["lat"]), float(row["lon"])
            except ValueError as exc:
                raise ValueError(f"{path}: row {row_no}: lat/lon not a number") from exc
            if row["elev_m"].strip():
                h, h_src = float(row["elev_m"]), f"cited ({row['elev_quality']}): {row['elev_source']}"
            elif name in dict(cfg.guessed_heights_m):
                h, h_src = dict(cfg.guessed_heights_m)[name], "guess (no published figure; plausible value)"
            else:
                raise ValueError(f"{path}: row {row_no}: {name} has no elevation and no guess")
            located.append({"name": name, "lat": lat, "lon": lon, "coord_quality": row["coord_quality"],
                            "coord_source": row["coord_source"], "elev_m": h, "elev_source": h_src})
    return located, omitted


# ---------------------------------------------------------------------------
# geometry
# ---------------------------------------------------------------------------

def _haversine_m(lat1, lon1, lat2, lon2):
    p1, p2 = np.radians(lat1), np.radians(lat2)
    dl = np.radians(np.asarray(lon2) - np.asarray(lon1))
    hav = np.sin((p2 - p1) / 2) ** 2 + np.cos(p1) * np.cos(p2) * np.sin(dl / 2) ** 2
    return 2 * EARTH_RADIUS_M * np.arctan2(np.sqrt(hav), np.sqrt(1 - hav))


def along_track_m(lat, lon) -> np.ndarray:
    """Cumulative haversine distance (thesis Eqs. 5-7), as the folder reader computes it."""
    return np.concatenate([[0.0], np.cumsum(_haversine_m(lat[:-1], lon[:-1], lat[1:], lon[1:]))])


def allocate_points(chord_m: np.ndarray, n_interior: int) -> np.ndarray:
    """Interior points per section proportional to chord length (largest remainder)."""
    share = chord_m / chord_m.sum() * n_interior
    n = np.floor(share).astype(int)
    rest = n_interior - n.sum()
    n[np.argsort(-(share - n), kind="stable")[:rest]] += 1
    return n


class Track:
    """Seeded curved track through the stations; ``points(scale)`` gives lat/lon of all points."""

    def __init__(self, stations: list[dict], rng: np.random.Generator, cfg: BuildConfig = DEFAULT_CONFIG):
        self.cfg = cfg
        lat = np.array([s["lat"] for s in stations])
        lon = np.array([s["lon"] for s in stations])
        self.lat0, self.lon0 = lat.mean(), lon.mean()
        self.kx = EARTH_RADIUS_M * np.cos(np.radians(self.lat0)) * np.pi / 180.0
        self.ky = EARTH_RADIUS_M * np.pi / 180.0
        self.e = (lon - self.lon0) * self.kx
        self.n = (lat - self.lat0) * self.ky
        self.st_lat, self.st_lon = lat, lon
        self.names = [s["name"] for s in stations]
        chord = _haversine_m(lat[:-1], lon[:-1], lat[1:], lon[1:])
        self.chord_m = chord
        self.n_int = allocate_points(chord, cfg.n_points - len(stations))
        n_sec = len(stations) - 1
        # seeded mode amplitudes (relative to the chord), decaying with mode number
        k = np.arange(1, cfg.lateral_modes + 1)
        self.modes = rng.normal(0.0, 1.0, (n_sec, cfg.lateral_modes)) / k
        self.bow = np.zeros(n_sec)
        i = self.names.index("Kaunas")
        if self.names[i + 1] != "Kaišiadorys":
            raise ValueError("stations: expected Kaišiadorys right after Kaunas")
        self.bow[i] = cfg.north_bow_m

    def points(self, scale: float):
        """lat, lon (n_points,) and the point index of every station, for a deviation scale."""
        es, ns, idx = [self.e[:1]], [self.n[:1]], [0]
        k = np.arange(1, self.cfg.lateral_modes + 1)
        for s in range(len(self.chord_m)):
            t = np.linspace(0.0, 1.0, self.n_int[s] + 2)[1:]
            de, dn = self.e[s + 1] - self.e[s], self.n[s + 1] - self.n[s]
            length = np.hypot(de, dn)
            nx, ny = -dn / length, de / length                       # left normal (north if eastward)
            off = scale * length * (np.sin(np.pi * np.outer(t, k)) @ self.modes[s])
            # bow: a smooth bump peaking near t = 0.31 (toward Palemonas), sign so it points north
            bow = self.bow[s] * np.sin(np.pi * t ** 0.6) * np.sign(ny if ny != 0 else 1.0)
            off = off + bow
            es.append(self.e[s] + t * de + off * nx)
            ns.append(self.n[s] + t * dn + off * ny)
            idx.append(idx[-1] + self.n_int[s] + 1)
        e, n = np.concatenate(es), np.concatenate(ns)
        lat = self.lat0 + n / self.ky
        lon = self.lon0 + e / self.kx
        idx = np.array(idx)
        lat[idx], lon[idx] = self.st_lat, self.st_lon                  # stations exactly
        return np.round(lat, 6), np.round(lon, 6), idx

    def fit_scale(self) -> float:
        """Deviation scale giving the haversine length ``cfg.length_aim_m`` (brentq)."""
        def excess(scale):
            lat, lon, _ = self.points(scale)
            return along_track_m(lat, lon)[-1] - self.cfg.length_aim_m
        return brentq(excess, 0.0, 0.5, xtol=1e-10)


# ---------------------------------------------------------------------------
# elevation
# ---------------------------------------------------------------------------

class Terrain:
    """Raw point elevations: PCHIP through station heights + A * undulation + DEM noise."""

    def __init__(self, x_m: np.ndarray, station_idx: np.ndarray, heights_m: np.ndarray,
                 rng: np.random.Generator, cfg: BuildConfig = DEFAULT_CONFIG):
        self.x = x_m
        xs = x_m[station_idx]
        self.base = PchipInterpolator(xs, heights_m)(x_m)
        n_modes = cfg.undulation_modes
        lo, hi = np.log(cfg.undulation_wavelength_m[0]), np.log(cfg.undulation_wavelength_m[1])
        lam = np.exp(rng.uniform(lo, hi, n_modes))
        phase = rng.uniform(0.0, 2 * np.pi, n_modes)
        amp = lam / lam.max() * rng.uniform(0.5, 1.0, n_modes)
        u = np.sin(2 * np.pi * x_m[:, None] / lam[None, :] + phase[None, :]) @ amp
        d = np.abs(x_m[:, None] - xs[None, :]).min(axis=1)
        taper = 1.0 - np.exp(-np.square(d / cfg.station_taper_m))
        u = u * taper
        self.shape = u / np.sqrt(np.mean(u * u))                       # unit RMS
        self.wavelengths_m, self.phases, self.weights = lam, phase, amp
        noise = rng.normal(0.0, cfg.dem_noise_sd_m, x_m.size)
        noise[station_idx] = 0.0
        self.noise = noise

    def raw(self, amplitude_m: float) -> np.ndarray:
        return np.round(self.base + amplitude_m * self.shape + self.noise, 2)


# ---------------------------------------------------------------------------
# speed zones
# ---------------------------------------------------------------------------

def speed_zones(st: dict[str, float], length_m: float, cfg: BuildConfig = DEFAULT_CONFIG) -> list[dict]:
    """Designed speed zones (limits are our choice; no public figures exist, see sources).

    16 zones, one starting at 0 and one ending at the route end, the Kaunas station zone
    adjacent to the tunnel zone: 29 points where the limit changes, as in thesis 3.4.
    """
    k = st["Kaunas"]
    portal = cfg.tunnel_start_after_kaunas_m
    z = [
        (0.0, 2_500.0, 40, "Kybartai border station yard"),
        (st["Vilkaviškis"] - 1_200, st["Vilkaviškis"] + 1_200, 70, "Vilkaviškis station"),
        (st["Pilviškiai"] - 1_000, st["Pilviškiai"] + 1_000, 70, "Pilviškiai station"),
        (st["Kazlų Rūda"] - 1_500, st["Kazlų Rūda"] + 1_500, 60, "Kazlų Rūda junction"),
        (73_500.0, 76_500.0, 50, "curve zone near km 75 (thesis 3.2: speed trimmed near km 75 at 800 kW)"),
        (st["Garliava"] - 1_000, st["Garliava"] + 1_000, 70, "Garliava station"),
        (k - 2_000, k + portal, 50, "Kaunas station"),
        (k + portal, k + portal + TUNNEL_LENGTH_M, 40,
         "Kaunas tunnel (1285 m, single track)"),
        (k + 8_000, k + 9_500, 70, "Palemonas (approximate position)"),
        (k + 20_000, k + 21_500, 80, "Pravieniškės (approximate position)"),
        (st["Kaišiadorys"] - 1_500, st["Kaišiadorys"] + 1_500, 60, "Kaišiadorys junction"),
        (st["Kaišiadorys"] + 12_000, st["Kaišiadorys"] + 13_500, 80, "intermediate stop (approximate)"),
        (st["Vievis"] - 1_000, st["Vievis"] + 1_000, 70, "Vievis station"),
        (st["Lentvaris"] - 5_200, st["Lentvaris"] - 3_800, 80, "Kariotiškės, 4.5 km before Lentvaris"),
        (st["Lentvaris"] - 1_500, st["Lentvaris"] + 1_500, 60, "Lentvaris junction"),
        (st["Paneriai"] - 2_500, length_m, 50, "Paneriai approach and station"),
    ]
    # a zone reaching the end ends at the length rounded up to the mm (within the readers' 1 mm tolerance),
    # so the last grid point stays inside it
    end_mm = np.ceil(length_m * 1000.0) / 1000.0
    return [{"start_m": round(a, 1), "end_m": round(b, 1) if b < length_m else end_mm,
             "limit_kmh": float(v), "note": note} for a, b, v, note in z]


def count_limit_changes(x_m: np.ndarray, limit: np.ndarray) -> int:
    """Number of grid points where the speed limit changes (thesis 3.4, Fig. 17)."""
    return int(np.count_nonzero(np.diff(limit) != 0))


# ---------------------------------------------------------------------------
# route objects and the fit
# ---------------------------------------------------------------------------

def _trainlib():
    try:
        import trainlib  # noqa: F401
    except ImportError:  # run as a script from a checkout without the package installed
        sys.path.insert(0, str(HERE.parents[1]))
    from trainlib import physics, route
    return physics, route


def make_raw(name, source, lat, lon, elevation_m, zones, stops_m):
    """A RawRoute exactly as the folder reader would build it from the written files."""
    _, route = _trainlib()
    return route.RawRoute(
        name=name, source=str(source), distance_m=route.along_track_m(lat, lon),
        elevation_m=np.asarray(elevation_m, float), lat_deg=np.asarray(lat), lon_deg=np.asarray(lon),
        zones=tuple(route.SpeedZone(z["start_m"], z["end_m"], z["limit_kmh"]) for z in zones),
        default_limit_kmh=DEFAULT_LIMIT_KMH, stops_m=tuple(stops_m), needs_smoothing=True)


def reference_trip(raw):
    """The thesis's reference trip (3.2, 3.11) on a raw route."""
    physics, route = _trainlib()
    r = route.build_route(raw, sigma_m=REF_SIGMA_M, ds_m=REF_DS_M)
    params = physics.TrainParams(mass_kg=1.75e6, mu=0.0032, cd=0.8, area_m2=12.5, step_m=REF_DS_M)
    return physics.simulate_trip(r, REF_POWER_W, params, v0_mps=None, t_max_s=REF_T_MAX_S), r


def generate(seed: int | None = None, sources_dir: Path = SOURCES_DIR, fit: bool = True,
             amplitude_m: float | None = None, config: BuildConfig | None = None) -> dict:
    """Everything the folder holds, in memory: points, stations, zones and the fit record.

    ``seed`` overrides ``config.seed``; ``amplitude_m`` skips the fit.
    """
    cfg = config or DEFAULT_CONFIG
    if seed is not None:
        cfg = dataclasses.replace(cfg, seed=int(seed))
    seed = cfg.seed
    stations, omitted = read_stations(sources_dir, cfg)
    rng = np.random.default_rng(seed)
    track = Track(stations, rng, cfg)
    scale = track.fit_scale()
    lat, lon, idx = track.points(scale)
    x = along_track_m(lat, lon)
    heights = np.array([s["elev_m"] for s in stations])
    terrain = Terrain(x, idx, heights, rng, cfg)
    st_x = {s["name"]: float(x[i]) for s, i in zip(stations, idx)}
    zones = speed_zones(st_x, float(x[-1]), cfg)
    stops = [float(x[i]) for i in idx]

    def arrival(a):
        trip, _ = reference_trip(make_raw("fit", "build_route.py", lat, lon, terrain.raw(a), zones, stops))
        return trip.arrival_s

    if amplitude_m is None:
        if not fit:
            raise ValueError("generate: give amplitude_m or fit=True")
        lo, hi = cfg.amplitude_bracket_m
        t_lo, t_hi = arrival(lo), arrival(hi)
        if not (t_lo < REF_ARRIVAL_S < t_hi):
            raise ValueError(f"fit: arrival {t_lo:.0f}..{t_hi:.0f} s over amplitude {lo}..{hi} m "
                             f"does not bracket {REF_ARRIVAL_S} s")
        amplitude_m = brentq(lambda a: arrival(a) - REF_ARRIVAL_S, lo, hi, xtol=1e-6)
        amplitude_m = round(amplitude_m, 4)
    elev = terrain.raw(amplitude_m)
    raw = make_raw("Kybartai-Paneriai (stand-in)", "build_route.py", lat, lon, elev, zones, stops)
    trip, route_ = reference_trip(raw)
    return {"stations": stations, "omitted": omitted, "lat": lat, "lon": lon, "x_m": x,
            "station_idx": idx, "elevation_m": elev, "zones": zones, "scale": scale,
            "amplitude_m": amplitude_m, "terrain": terrain, "trip": trip, "route": route_, "seed": seed,
            "track": track, "config": cfg}


def fit_record(g: dict) -> dict:
    """fit.json: what was fitted, to what, and what came out."""
    trip, r = g["trip"], g["route"]
    sl = np.abs(r.slope)
    x = g["x_m"]
    names = [s["name"] for s in g["stations"]]
    st_x = dict(zip(names, x[g["station_idx"]].tolist()))
    limit = r.speed_limit_mps
    cfg = g["config"]
    return {
        "seed": g["seed"],
        "config": cfg.to_dict(),
        "n_points": int(x.size),
        "length_m": round(float(x[-1]), 3),
        "length_target_m": TARGET_LENGTH_M,
        "length_fit": {"parameter": "lateral_deviation_scale", "value": round(g["scale"], 8),
                       "method": "scipy.optimize.brentq on haversine length of the written (rounded) points",
                       "length_aim_m": cfg.length_aim_m,
                       "north_bow_kaunas_kaisiadorys_m": cfg.north_bow_m},
        "terrain_fit": {
            "parameter": "undulation_rms_m",
            "value": g["amplitude_m"],
            "bracket_m": list(cfg.amplitude_bracket_m),
            "method": "scipy.optimize.brentq on arrival_s(undulation_rms_m) - 15540",
            "wavelengths_m": np.round(g["terrain"].wavelengths_m, 1).tolist(),
            "dem_noise_sd_m": cfg.dem_noise_sd_m,
            "station_taper_m": cfg.station_taper_m,
        },
        "reference_trip": {
            "power_kw": REF_POWER_W / 1e3, "mu": 0.0032, "cd": 0.8, "area_m2": 12.5, "mass_kg": 1.75e6,
            "ds_m": REF_DS_M, "sigma_m": REF_SIGMA_M, "t_max_s": REF_T_MAX_S,
            "start_speed_mps": trip.start_speed_mps,
            "start_speed_choice": "the 0.1 m/s floor (a standing start); the thesis does not state it",
            "target_arrival_s": REF_ARRIVAL_S, "achieved_arrival_s": round(trip.arrival_s, 3),
            "target_energy_kwh": REF_ENERGY_KWH, "achieved_energy_kwh": round(trip.energy_kwh, 3),
            "achieved_late_s": round(trip.late_s, 3),
            "rel_error_arrival": round(trip.arrival_s / REF_ARRIVAL_S - 1, 6),
            "rel_error_energy": round(trip.energy_kwh / REF_ENERGY_KWH - 1, 6),
            "min_speed_after_start_mps": round(float(trip.v_mps[20:].min()), 3),
            "max_speed_mps": round(float(trip.v_mps.max()), 3),
            "steps_at_speed_limit": int(np.count_nonzero(np.isclose(trip.v_mps[1:], trip.speed_limit_mps))),
        },
        "smoothed_slope_sigma_1000": {
            "abs_max": round(float(sl.max()), 5),
            "abs_p95": round(float(np.quantile(sl, 0.95)), 5),
            "share_below_0.01": round(float(np.mean(sl < 0.01)), 4),
        },
        "raw_point_slope_abs_p95": round(float(np.quantile(np.abs(np.diff(g["elevation_m"]) / np.diff(x)), 0.95)), 5),
        "elevation_range_m": [round(float(g["elevation_m"].min()), 2), round(float(g["elevation_m"].max()), 2)],
        "speed_limit_changes": count_limit_changes(r.x_m, limit),
        "station_chainage_m": {k: round(v, 1) for k, v in st_x.items()},
        "checks_against_published": {
            "kybartai_lentvaris_m": round(st_x["Lentvaris"], 1),
            "kybartai_lentvaris_published_m": 173_000.0,
            "kaunas_paneriai_m": round(st_x["Paneriai"] - st_x["Kaunas"], 1),
            "vilnius_kaunas_published_m": 104_000.0,
            "note": "Vilnius-Kaunas includes about 8 km Vilnius-Paneriai that the route does not have",
        },
        "omitted_stations": g["omitted"],
    }


def _fmt(v: float, nd: int) -> str:
    return f"{v:.{nd}f}"


def write(g: dict, out_dir: Path) -> None:
    """Write route.json, points.csv, speed_zones.csv, stations.csv, fit.json and sources/."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    src = out / "sources"
    if src.resolve() != SOURCES_DIR.resolve():
        src.mkdir(exist_ok=True)
        for f in SOURCE_FILES:
            shutil.copyfile(SOURCES_DIR / f, src / f)
    with open(out / "points.csv", "w", newline="", encoding="utf-8") as fh:
        fh.write("lat,lon,elevation_m\n")
        for a, b, h in zip(g["lat"], g["lon"], g["elevation_m"]):
            fh.write(f"{_fmt(a, 6)},{_fmt(b, 6)},{_fmt(h, 2)}\n")
    with open(out / "speed_zones.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(["start_m", "end_m", "limit_kmh", "note"])
        for z in g["zones"]:
            w.writerow([_fmt(z["start_m"], 1), _fmt(z["end_m"], 3), _fmt(z["limit_kmh"], 1), z["note"]])
    with open(out / "stations.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(["name", "lat", "lon", "distance_m", "point_index", "coord_quality", "elev_m",
                    "elev_source", "coord_source"])
        for s, i in zip(g["stations"], g["station_idx"]):
            w.writerow([s["name"], _fmt(s["lat"], 6), _fmt(s["lon"], 6), _fmt(g["x_m"][i], 3), int(i),
                        s["coord_quality"], _fmt(s["elev_m"], 1), s["elev_source"], s["coord_source"]])
    rec = fit_record(g)
    with open(out / "fit.json", "w", encoding="utf-8") as fh:
        json.dump(rec, fh, indent=2, ensure_ascii=False)
        fh.write("\n")
    route_json = {
        "name": "Kybartai-Paneriai (stand-in)",
        "points": "points.csv",
        "speed_zones": "speed_zones.csv",
        "stations": "stations.csv",
        "default_limit_kmh": DEFAULT_LIMIT_KMH,
        "sigma_m": REF_SIGMA_M,
        "description": (
            "Public stand-in for the thesis's private Kybartai-Paneriai data: real station coordinates "
            "and cited town heights (sources/), a seeded curved track of 434 points scaled to 180.45 km, "
            "seeded terrain undulation (RMS {a:.2f} m, fitted so constant 800 kW from 0.1 m/s arrives at "
            "{t:.0f} s vs the thesis's 15540 s) plus {n} m DEM-like noise, and designed speed zones with "
            "29 limit changes. Built by build_route.py (seed {s}); see fit.json and data/README.md."
        ).format(a=g["amplitude_m"], t=g["trip"].arrival_s, n=g["config"].dem_noise_sd_m, s=g["seed"]),
        "fit": "fit.json",
    }
    with open(out / "route.json", "w", encoding="utf-8") as fh:
        json.dump(route_json, fh, indent=2, ensure_ascii=False)
        fh.write("\n")


def build(out_dir=HERE, seed: int = SEED, amplitude_m: float | None = None,
          config: BuildConfig | None = None) -> dict:
    """Generate (and fit unless ``amplitude_m`` is given) and write the folder; returns fit.json's dict."""
    g = generate(seed=seed, amplitude_m=amplitude_m, config=config)
    write(g, Path(out_dir))
    return fit_record(g)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=HERE, help="output folder (default: beside this script)")
    p.add_argument("--seed", type=int, default=SEED)
    args = p.parse_args(argv)
    rec = build(args.out, seed=args.seed)
    print(json.dumps({k: rec[k] for k in ("length_m", "terrain_fit", "reference_trip", "speed_limit_changes",
                                         "smoothed_slope_sigma_1000")}, ensure_ascii=False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
