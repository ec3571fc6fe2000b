"""Generated freight lines and problem instances (beyond the thesis: its limitation 3).

The thesis trains and tests on one route.  A policy meant for *any* route is trained on a
distribution of routes and tested on routes it has never seen; this module makes both.

A generated route is a sequence of *stretches* (level, climb or dip), each 1-12 km long with a
constant target slope, smoothed by a Gaussian of ``smooth_sigma_m`` (the same kind of smoothing as
thesis Eqs. 8-9, here applied to the slope so that the profile has no kinks) and integrated into
heights.  The slope never exceeds ``max_slope`` (1.7 %, the steepest of the TTOBench tracks in
``data/ttobench``).  Speed-limit zones of 40-80 km/h (steps of 10) lie below the 90 km/h line
limit, 0-8 of them, 0.5-8 km long, never overlapping.  The result is an ordinary
:class:`trainlib.route.Route` on the thesis's 50 m grid, so every function of the library takes it.
These are the defaults (and the ranges of the benchmark's generated test routes); a
:class:`GeneratorConfig` can widen them: a line limit drawn per route (``line_limits_kmh``), zones
that touch each other (``zone_gap_km = 0``), a grade trend over the whole line (``trend_slope``),
steeper and shorter routes.  configs/general.toml
trains on a mixture (:class:`InstanceDistribution` ``wide`` / ``p_wide``); configs/general_hilly.toml
adds a third family (``hilly`` / ``p_hilly``).

An :class:`Instance` is (route, train mass, time target).  The time target is a *slack* over the
fastest possible trip (full power throughout from the standing start):
``t_max = T_full (1 + s)``.  On the default route 15 000 s is s = 0.54; the TTOBench tracks under
notebook 13's convention (t_max = T(800 kW) / 1.036) span s = 0.08-0.79.

Every draw comes from ``numpy.random.default_rng(seed)``: the same seed gives the same route.
Seed ranges keep the sets apart: :data:`TRAIN_SEEDS`, :data:`VALIDATION_SEEDS` and
:data:`TEST_SEEDS` never overlap (the default route and the TTOBench tracks are never generated).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from .physics import TrainParams, simulate
from .route import DEFAULT_LIMIT_KMH, RawRoute, Route, SpeedZone, build_route

TRAIN_SEEDS = range(0, 1_000_000)
"""Route seeds for training."""
VALIDATION_SEEDS = range(1_000_000, 1_100_000)
"""Route seeds for choosing settings (never trained on, never the test suite)."""
TEST_SEEDS = range(2_000_000, 2_100_000)
"""Route seeds of the generalisation benchmark (never used in training or for choices)."""


@dataclass(frozen=True)
class GeneratorConfig:
    """Ranges of the generated routes (documented, and checked by the tests)."""

    length_km: tuple[float, float] = (20.0, 200.0)
    """Route length range, uniform, km."""
    stretch_km: tuple[float, float] = (1.0, 12.0)
    """Length range of one level/climb/dip stretch, uniform, km."""
    p_level: float = 0.35
    """Probability that a stretch is level (|slope| <= level_slope)."""
    level_slope: float = 0.001
    """Largest |slope| of a level stretch (0.1 %)."""
    max_slope: float = 0.017
    """Largest |slope| anywhere (1.7 %, the steepest TTOBench track in data/)."""
    smooth_sigma_m: float = 400.0
    """Gaussian smoothing of the slope profile, m."""
    trend_slope: float = 0.0
    """If > 0, each route draws a grade trend uniformly in [-trend_slope, trend_slope] that is added to
    every stretch's slope (the sum bounded by ``max_slope``): a line that descends or climbs steadily
    over its whole length, as lines between a valley and a plateau do, with its climbs, dips and
    level stretches relative to that trend.  0 (the default): no trend, and no draw for it."""
    zones: tuple[int, int] = (0, 8)
    """Number of speed-limit zones, uniform over the integers in the range (both ends included)."""
    zone_km: tuple[float, float] = (0.5, 8.0)
    """Length range of one speed-limit zone, km."""
    zone_gap_km: float = 1.0
    """Least distance between two zones, and between a zone and either end of the route, km (0: zones
    may touch each other, as on lines whose limit changes every few hundred metres)."""
    zone_limits_kmh: tuple[float, ...] = (40.0, 50.0, 60.0, 70.0, 80.0)
    """Limits a zone may have, km/h (all below the line limit)."""
    line_limit_kmh: float = DEFAULT_LIMIT_KMH
    """Line speed limit outside the zones (90 km/h, thesis 3.1)."""
    line_limits_kmh: tuple[float, ...] = ()
    """If not empty, each route's line limit is drawn from these instead (uniformly; a zone limit is
    then drawn among those below the route's line limit).  Empty: every route has ``line_limit_kmh``."""
    ds_m: float = 50.0
    """Simulation step of the route grid, m (thesis 3.2)."""

    def __post_init__(self) -> None:
        for name in ("length_km", "stretch_km", "zone_km", "zones"):
            lo, hi = getattr(self, name)
            if not (0 <= lo <= hi):
                raise ValueError(f"GeneratorConfig.{name}: need 0 <= low <= high, got {(lo, hi)}")
        if not (math.isfinite(self.zone_gap_km) and self.zone_gap_km >= 0):
            raise ValueError(f"GeneratorConfig.zone_gap_km must be >= 0, got {self.zone_gap_km!r}")
        if self.length_km[0] <= 0 or self.stretch_km[0] <= 0 or self.zone_km[0] <= 0:
            raise ValueError("GeneratorConfig: lengths must be positive")
        if not 0 < self.max_slope < 0.1:
            raise ValueError(f"GeneratorConfig.max_slope must lie in (0, 0.1), got {self.max_slope}")
        if not (math.isfinite(self.trend_slope) and 0.0 <= self.trend_slope <= self.max_slope):
            raise ValueError(f"GeneratorConfig.trend_slope must lie in [0, max_slope], got {self.trend_slope!r}")
        if any(not 0 < v < self.line_limit_kmh for v in self.zone_limits_kmh) and not self.line_limits_kmh:
            raise ValueError("GeneratorConfig.zone_limits_kmh must lie below the line limit")
        if self.line_limits_kmh and not (min(self.zone_limits_kmh) > 0
                                         and min(self.line_limits_kmh) > min(self.zone_limits_kmh)):
            raise ValueError("GeneratorConfig.line_limits_kmh: every line limit must lie above the lowest zone limit")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _gaussian_smooth(values: np.ndarray, sigma_samples: float) -> np.ndarray:
    """Normalised Gaussian smoothing of a sampled signal (edges: the kernel is renormalised)."""
    if sigma_samples <= 0:
        return values.copy()
    half = int(math.ceil(4 * sigma_samples))
    k = np.exp(-0.5 * (np.arange(-half, half + 1) / sigma_samples) ** 2)
    n = values.size                    # the centred part of the full convolution ("same" when the kernel is
    num = np.convolve(values, k, mode="full")[half:half + n]          # shorter; correct on short routes too)
    den = np.convolve(np.ones_like(values), k, mode="full")[half:half + n]
    return num / den


def slope_profile(rng: np.random.Generator, n_steps: int, config: GeneratorConfig) -> np.ndarray:
    """Per-step slopes (n_steps,) of level, climb and dip stretches around the route's trend (0 unless
    ``config.trend_slope``), smoothed and bounded."""
    ds = config.ds_m
    trend = rng.uniform(-config.trend_slope, config.trend_slope) if config.trend_slope > 0 else 0.0
    raw = np.empty(n_steps)
    i = 0
    while i < n_steps:
        n = max(1, int(round(rng.uniform(*config.stretch_km) * 1000.0 / ds)))
        if rng.random() < config.p_level:
            s = rng.uniform(-config.level_slope, config.level_slope)
        else:
            # climbs and dips of either sign; steeper ones rarer (|s| = max U^2.5, mean max / 3.5)
            s = math.copysign(config.max_slope * rng.random() ** 2.5, rng.random() - 0.5)
        raw[i:i + n] = min(max(s + trend, -config.max_slope), config.max_slope)
        i += n
    sm = _gaussian_smooth(raw, config.smooth_sigma_m / ds)
    peak = float(np.abs(sm).max())
    if peak > config.max_slope:                       # smoothing never raises a peak; guard all the same
        sm *= config.max_slope / peak
    return sm


def speed_zones(rng: np.random.Generator, length_m: float, config: GeneratorConfig,
                line_limit_kmh: float | None = None) -> tuple[SpeedZone, ...]:
    """0-8 non-overlapping zones of 40-80 km/h, away from each other and from the ends by at least
    ``zone_gap_km`` (1 km; limits below ``line_limit_kmh``, default ``config.line_limit_kmh``)."""
    line = config.line_limit_kmh if line_limit_kmh is None else line_limit_kmh
    limits = tuple(v for v in config.zone_limits_kmh if v < line)
    n = int(rng.integers(config.zones[0], config.zones[1] + 1))
    gap = 1000.0 * config.zone_gap_km
    zones: list[SpeedZone] = []
    for _ in range(n):
        for _try in range(20):                        # a few tries to place a zone that does not overlap
            zl = rng.uniform(*config.zone_km) * 1000.0
            if zl >= length_m - 2 * gap:
                break
            a = rng.uniform(gap, length_m - zl - gap)
            b = a + zl
            if all(b + gap <= z.start_m or a >= z.end_m + gap for z in zones):
                zones.append(SpeedZone(float(round(a, 1)), float(round(b, 1)),
                                       float(rng.choice(limits))))
                break
    return tuple(sorted(zones, key=lambda z: z.start_m))


def generate_route(seed: int, config: GeneratorConfig | None = None, length_km: float | None = None) -> Route:
    """One generated freight line (module doc); deterministic per ``seed``."""
    config = config or GeneratorConfig()
    if not (isinstance(seed, (int, np.integer)) and seed >= 0):
        raise ValueError(f"generate_route: seed must be an integer >= 0, got {seed!r}")
    rng = np.random.default_rng([int(seed), 20261216])
    length_m = 1000.0 * (rng.uniform(*config.length_km) if length_km is None else float(length_km))
    length_m = round(length_m / config.ds_m) * config.ds_m
    n_steps = int(round(length_m / config.ds_m))
    slopes = slope_profile(rng, n_steps, config)
    x = np.arange(n_steps + 1) * config.ds_m
    h = 100.0 + rng.uniform(0.0, 200.0) + np.concatenate([[0.0], np.cumsum(slopes * config.ds_m)])
    if h.min() < 0.0:                     # a long net descent: lifted to stay above sea level (dh unchanged)
        h += 100.0 - h.min()
    line = float(rng.choice(config.line_limits_kmh)) if config.line_limits_kmh else config.line_limit_kmh
    zones = speed_zones(rng, length_m, config, line)
    raw = RawRoute(name=f"generated-{seed}", source=f"trainlib.generator (seed {seed})", distance_m=x,
                   elevation_m=h, zones=zones, default_limit_kmh=line,
                   needs_smoothing=False, meta={"generator_seed": int(seed), "generator": config.to_dict()})
    return build_route(raw, sigma_m=None, ds_m=config.ds_m)


def full_power_time_s(route: Route, params: TrainParams | None = None, mass_kg: float | None = None,
                      v0_mps: float | None = None) -> float:
    """T_full: the fastest trip's time, full power throughout from the start speed (the floor)."""
    p = params or TrainParams()
    steps = route.steps()
    vmax = np.minimum(steps.vmax_mps, p.max_speed_mps)
    f = simulate(p.v_floor_mps if v0_mps is None else v0_mps, np.full((1, steps.n_steps), p.power_levels_w[-1]),
                 steps.ds_m, steps.dh_m, vmax, p, mass_kg=mass_kg, final=True)
    return float(f.t_s[0])


@dataclass(frozen=True, eq=False)
class Instance:
    """One problem: a route, a train mass and a time target (t_max = T_full (1 + slack))."""

    route: Route
    mass_kg: float
    t_max_s: float
    slack: float
    label: str = ""

    def to_dict(self) -> dict:
        return {"route": self.route.name, "length_km": self.route.length_m / 1000.0, "mass_kg": self.mass_kg,
                "t_max_s": self.t_max_s, "slack": self.slack, "label": self.label}


def make_instance(route: Route, slack: float, mass_factor: float = 1.0, params: TrainParams | None = None,
                  label: str = "") -> Instance:
    """The instance of ``route`` at mass ``mass_factor`` x nominal with t_max = T_full (1 + slack)."""
    p = params or TrainParams()
    if not (math.isfinite(slack) and slack >= 0):
        raise ValueError(f"make_instance: slack must be >= 0, got {slack!r}")
    if not (math.isfinite(mass_factor) and 0.5 <= mass_factor <= 2.0):
        raise ValueError(f"make_instance: mass_factor must lie in [0.5, 2], got {mass_factor!r}")
    m = p.mass_kg * float(mass_factor)
    t_full = full_power_time_s(route, p, m)
    return Instance(route, m, round(t_full * (1.0 + slack), 1), float(slack), label or route.name)


@dataclass(frozen=True)
class InstanceDistribution:
    """How training (and validation) instances are drawn: generated route, mass and slack."""

    slack: tuple[float, float] = (0.05, 0.8)
    """Time-target slack s over the full-power trip, uniform."""
    mass_factor: tuple[float, float] = (0.8, 1.2)
    """Train mass as a multiple of the nominal 1750 t, uniform."""
    generator: GeneratorConfig = GeneratorConfig()
    """Route ranges."""
    wide: GeneratorConfig | None = None
    """A second set of route ranges (e.g. faster lines, steeper and shorter routes), or None."""
    p_wide: float = 0.0
    """Share of the routes drawn from ``wide`` (0: every route from ``generator``)."""
    hilly: GeneratorConfig | None = None
    """A third set of route ranges (e.g. short hilly lines whose grade and limit change every few hundred
    metres), or None."""
    p_hilly: float = 0.0
    """Share of the routes drawn from ``hilly`` (0: none, and the draws are those without it); the
    routes left after ``p_wide`` and ``p_hilly`` come from ``generator``."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.p_wide <= 1.0 or (self.p_wide > 0 and self.wide is None):
            raise ValueError(f"InstanceDistribution.p_wide must lie in [0, 1] and needs ``wide``, got {self.p_wide!r}")
        if not 0.0 <= self.p_hilly <= 1.0 - self.p_wide or (self.p_hilly > 0 and self.hilly is None):
            raise ValueError(f"InstanceDistribution.p_hilly must lie in [0, 1 - p_wide] and needs ``hilly``, "
                             f"got {self.p_hilly!r}")


def draw_instance(rng: np.random.Generator, seeds: range, dist: InstanceDistribution | None = None,
                  params: TrainParams | None = None) -> Instance:
    """A random instance: a route seed from ``seeds``, a mass and a slack from ``dist``."""
    dist = dist or InstanceDistribution()
    seed = int(rng.integers(seeds.start, seeds.stop))
    gen = dist.generator
    if dist.p_wide > 0 or dist.p_hilly > 0:           # one uniform draw picks the family
        u = rng.random()
        gen = dist.wide if u < dist.p_wide else dist.hilly if u < dist.p_wide + dist.p_hilly else gen
    route = generate_route(seed, gen)
    return make_instance(route, float(rng.uniform(*dist.slack)), float(rng.uniform(*dist.mass_factor)), params)


def route_statistics(route: Route) -> dict:
    """Length, largest |slope|, climb and zone count of a route (for the generator's figures and tests)."""
    s = route.slope
    dh = np.diff(route.elevation_m)
    return {"name": route.name, "length_km": route.length_m / 1000.0, "max_abs_slope": float(np.abs(s).max()),
            "mean_abs_slope": float(np.abs(s).mean()), "climb_m": float(dh[dh > 0].sum()),
            "zones": len(route.zones), "min_limit_kmh": float(route.step_speed_limit_mps.min() * 3.6)}
