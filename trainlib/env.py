"""Gymnasium environment of the train power-control problem (thesis 2.4, 3.5-3.10).

One environment step is one route segment driven at one of the 9 power levels
(``Discrete(9)``, 0..1600 kW), simulated with the compiled batch physics
(:func:`trainlib.physics.simulate`) on the route's 50 m steps split at the
segment boundaries.  An episode is one trip from a standing start (the 0.1 m/s
floor) to the end of the route; it *terminates* after the last segment and is
never truncated.

Observation (float32 ``Box``), built from the state *before* the segment to be
driven (position S = its start, speed v, elapsed time t, mass m):

* ``state="raw"``: (S [m], v [m/s], t [s]) (thesis 2.4, minimal state);
* ``state="regularised"``: (S / L, v / v_max, t / t_max, m / m_nominal), v_max the
  highest speed limit of the route capped by the train's maximum (thesis 2.4, 3.6, 3.9);

followed by the selected lookahead (slopes divided by 0.004, thesis 3.7):

* ``"discrete"``: mean slopes of M = 4 windows of l = 2000 m beyond S (thesis Fig. 7);
* ``"fractional"``: mean slopes of the three thirds of the upcoming segment and of the
  first third of the segment after it (thesis Fig. 8, 3.8);
* ``"metadata"``: (v_max,1 / v_max, h'_1 / 0.004, dS_1 / dS_ref, v_max,2 / v_max, h'_2 / 0.004,
  dS_2 / dS_ref) of the upcoming segment (1) and the next (2); dS_ref is the longest
  nominal segment (thesis 3.10).  Values past the route end are 0.

(The wrappers of :mod:`trainlib.wrappers` may append features beyond the thesis: the lag
behind the schedule, a one-segment preview of every level.)

Reward, thesis Eq. (33): ``r = c_frac r_base + c_frac r_punish + r_goal`` with
``c_frac = S_segment / S_total``.  The indicators are evaluated once per segment:

* expected speed (thesis 3.5): at the segment start, the speed that runs the rest of
  the trip exactly on time, ``(L - S) / (t_max - t)``, clipped to [v_min, v_max,seg]
  (v_max,seg = the lowest limit inside the segment, capped by the train maximum);
  ``v_max,seg`` also when no time is left.  ``t_expected = S_segment / v_expected``;
* punctual base (Eq. 36): ``max(-1, 0.5 (1 - |1 - t_spent / t_expected|))``;
* energy base (Eq. 37): ``1 - E_spent / (P_max t_max S_segment / S_total)``;
* ``not_on_schedule`` (Eq. 34, -0.2): at the segment end x, the elapsed time lies outside
  the +-10 % band around the constant-speed on-time schedule, i.e. outside
  [0.9, 1.1] * t_max x / L;
* ``already_late`` (-0.4): at the segment end the elapsed time exceeds t_max;
* ``speed_violated`` (-0.4): some exit speed of a 50 m step inside the segment is below
  v_min = 1 m/s (the entry speed is not counted, so a standing start is no violation);
* goal (Eq. 35, +1, not weighted): on the last segment, arrival in [0.9 t_max, t_max].

The options beyond the thesis (``EnvConfig.shield``, ``action_preview``, ``time_slack``,
``energy_scale``; off by default) are Gymnasium wrappers in :mod:`trainlib.wrappers`, composed
by :func:`trainlib.wrappers.make_env` (and the registered id); :class:`TrainPowerEnv` itself
reads only the thesis's fields of its config.  :func:`unavoidable_schedule_punishments` lists
the segments whose schedule-band punishment no schedule avoids.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .physics import FinalState, TrainParams, simulate
from .readers import default_route
from .route import Route, Steps
from .segmentation import Segmentation, SegmentationConfig, lookahead_slopes

ENV_ID = "trainlib/TrainPower-v0"
"""Gymnasium id under which the configured env (:func:`trainlib.wrappers.make_env`) is registered."""
SLOPE_SCALE = 0.004
"""Divisor of every slope in the observation (thesis 3.7)."""

STATES = ("raw", "regularised")
LOOKAHEADS = ("none", "discrete", "fractional", "metadata")
REWARDS = ("punctual", "energy")
SEGMENTATIONS = ("fixed", "equal", "slope", "speed", "combined")

SEGMENTATION_KEYS = {"segmentation": "strategy", "segment_length_m": "length_m", "segment_count": "count",
                     "slope_thresh": "slope_thresh", "max_segment_length_m": "max_length_m"}
"""``[env]`` key of an experiment file (and of config.json) -> :class:`SegmentationConfig` field.

The files keep the flat keys they always had, so every saved run's config.json stays readable
and byte for byte what it was; in memory the five knobs are one ``SegmentationConfig``."""


@dataclass(frozen=True)
class EnvConfig:
    """Environment settings of one experiment (thesis 3.5-3.10); the ``[env]`` table of a config file."""

    t_max_s: float = 15000.0
    """Time target t_max of the trip in seconds (thesis 3.3)."""
    state: str = "regularised"
    """State encoding: "raw" (S, v, t) or "regularised" (S/L, v/v_max, t/t_max, m/m_nom) (thesis 2.4)."""
    lookahead: str = "none"
    """Route lookahead appended to the state: "none", "discrete", "fractional" or "metadata" (thesis 2.4)."""
    lookahead_points: int = 4
    """M, number of discrete lookahead windows (thesis 3.7)."""
    lookahead_spacing_m: float = 2000.0
    """l, length of each discrete lookahead window in metres (thesis 3.7)."""
    reward: str = "punctual"
    """Base reward: "punctual" (Eq. 36) or "energy" (Eq. 37)."""
    v_min_mps: float = 1.0
    """Self-imposed minimum speed v_min whose violation is punished (thesis 2.4, Eq. 34)."""
    schedule_tolerance: float = 0.1
    """Relative half-width of the schedule band around the constant-speed on-time trip (thesis 3.6)."""
    early_fraction: float = 0.9
    """Arrival must not be before this fraction of t_max to earn the goal reward (Eq. 35)."""
    segmentation: SegmentationConfig = SegmentationConfig(strategy="fixed")
    """How the route is cut (thesis 2.3, 3.4): a :class:`trainlib.segmentation.SegmentationConfig`
    (a strategy name alone is accepted as shorthand); in files the flat keys of :data:`SEGMENTATION_KEYS`."""
    boundary_noise_m: float = 0.0
    """Standard deviation sigma_seg of the Gaussian noise on interior boundaries per episode, m (Eq. 20)."""
    mass_sigma: float = 0.0
    """Relative standard deviation sigma_m of the train mass, m ~ m N(1, sigma_m) per episode (thesis 3.9)."""
    time_slack: bool = False
    """Beyond the thesis (wrapper :class:`trainlib.wrappers.TimeSlack`): append (t - t_max S / L) / t_max."""
    action_preview: bool = False
    """Beyond the thesis (wrapper :class:`trainlib.wrappers.ActionPreview`): append, for each power level, the
    simulated outcome of the upcoming segment: (v_exit / v_max, (t + t_segment) / t_max, E_segment / E_max,segment,
    v_lowest / v_max)."""
    shield: bool = False
    """Beyond the thesis (wrapper :class:`trainlib.wrappers.TimeTargetShield`; constraints in the dynamics, as
    Shang et al., thesis 1.6): a level from which even full power on every later segment cannot arrive by t_max
    is replaced by the lowest level that still can."""
    energy_scale: float = 1.0
    """Beyond the thesis (wrapper :class:`trainlib.wrappers.EnergyScale`, energy reward only): k in
    r_base = 1 - k E_spent / E_max,segment (Eq. 37 has k = 1)."""

    def __post_init__(self) -> None:
        if isinstance(self.segmentation, str):
            if self.segmentation not in SEGMENTATIONS:
                raise ValueError(f"EnvConfig.segmentation must be one of {SEGMENTATIONS}, got {self.segmentation!r}")
            object.__setattr__(self, "segmentation", SegmentationConfig(strategy=self.segmentation))
        if not isinstance(self.segmentation, SegmentationConfig):
            raise ValueError(f"EnvConfig.segmentation must be a SegmentationConfig, got {self.segmentation!r}")
        for name, allowed in (("state", STATES), ("lookahead", LOOKAHEADS), ("reward", REWARDS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"EnvConfig.{name} must be one of {allowed}, got {getattr(self, name)!r}")
        for name in ("t_max_s", "lookahead_spacing_m", "v_min_mps", "energy_scale"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"EnvConfig.{name} must be a positive number, got {v!r}")
        for name in ("boundary_noise_m", "mass_sigma", "schedule_tolerance"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"EnvConfig.{name} must be a number >= 0, got {v!r}")
        if not (0 < self.early_fraction <= 1):
            raise ValueError(f"EnvConfig.early_fraction must lie in (0, 1], got {self.early_fraction!r}")
        if self.mass_sigma >= 0.25:
            raise ValueError(f"EnvConfig.mass_sigma must be < 0.25 so that masses stay positive, "
                             f"got {self.mass_sigma!r}")
        for name in ("time_slack", "action_preview", "shield"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"EnvConfig.{name} must be true or false, got {getattr(self, name)!r}")
        if not (isinstance(self.lookahead_points, int) and self.lookahead_points >= 1):
            raise ValueError(f"EnvConfig.lookahead_points must be a positive integer, got {self.lookahead_points!r}")

    def replace(self, **changes) -> "EnvConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """The file form: the flat ``[env]`` keys in field order (the segmentation as :data:`SEGMENTATION_KEYS`)."""
        out = {}
        for f in dataclasses.fields(self):
            if f.name == "segmentation":
                seg = self.segmentation
                out.update((key, getattr(seg, attr)) for key, attr in SEGMENTATION_KEYS.items())
            else:
                out[f.name] = getattr(self, f.name)
        return out

    @classmethod
    def file_keys(cls) -> tuple[str, ...]:
        """The keys of the file form, in :meth:`to_dict` order."""
        out = []
        for f in dataclasses.fields(cls):
            out += list(SEGMENTATION_KEYS) if f.name == "segmentation" else [f.name]
        return tuple(out)

    @classmethod
    def from_dict(cls, d: dict, source: str = "config") -> "EnvConfig":
        """From the file form (:meth:`to_dict`); an unknown key raises ValueError naming source and ``env.key``."""
        known = cls.file_keys()
        for key in d:
            if key not in known:
                raise ValueError(f"{source}: unknown key 'env.{key}' (known: {sorted(known)})")
        names = set(known) - set(SEGMENTATION_KEYS)
        seg = {attr: d[key] for key, attr in SEGMENTATION_KEYS.items() if key in d}
        try:
            segmentation = SegmentationConfig(**{"strategy": "fixed", **seg})
        except (TypeError, ValueError) as exc:
            bad = next((key for key, attr in SEGMENTATION_KEYS.items() if key in d and f" {attr} " in f" {exc} "),
                       "segmentation")
            raise ValueError(f"{source}: env.{bad}: {exc}") from None
        return cls(segmentation=segmentation, **{k: v for k, v in d.items() if k in names})


@dataclass
class Episode:
    """State of one trip: the episode's draws (boundaries, mass), its cached route arrays, and where the train is.

    Arrays per segment j have shape (n,); ``steps`` are the route's 50 m steps split at ``boundaries_m``.
    """

    boundaries_m: np.ndarray
    """Segment edges of this episode (with boundary noise, if on), (n+1,)."""
    steps: Steps
    vmax_mps: np.ndarray
    """Speed cap of every step: the step's limit, capped by the train maximum."""
    lengths_m: np.ndarray
    seg_vmax_mps: np.ndarray
    """Lowest cap inside each segment."""
    seg_slope: np.ndarray
    thirds: np.ndarray
    """Mean slopes of the three thirds of each segment, (n, 3)."""
    mass_kg: float
    segment: int = 0
    """Index of the segment to be driven next (n: the trip is over)."""
    v_mps: float = 0.0
    t_s: float = 0.0
    energy_j: float = 0.0
    outcomes: tuple | None = None
    """(segment, speed, time) and :meth:`TrainPowerEnv.level_outcomes` there, once computed."""


class TrainPowerEnv(gym.Env):
    """One trip over a segmented route; one action (power level) per segment (thesis 2.4).

    The thesis's environment only: of ``config`` it reads the thesis's fields; the options beyond
    the thesis are wrappers (:func:`trainlib.wrappers.make_env` composes them from the config).
    ``route``: a :class:`trainlib.route.Route` (default: the default route).
    ``boundaries_m``: nominal segment edges (n+1,), 0 .. L; default from
    ``config.segmentation`` via :mod:`trainlib.segmentation`.
    ``reset(options={"mass_kg": m, "noise": False})`` fixes the mass and switches the
    boundary noise off for one episode (evaluation at the nominal train).
    """

    metadata = {"render_modes": []}

    def __init__(self, route: Route | None = None, config: EnvConfig | None = None,
                 params: TrainParams | None = None, boundaries_m=None):
        super().__init__()
        self.route = route = route if route is not None else default_route()
        self.config = config = config or EnvConfig()
        self.params = params = params or TrainParams()
        if boundaries_m is None:
            self.segmentation = config.segmentation.segment(route)
        else:
            b = route.check_boundaries(boundaries_m)
            self.segmentation = Segmentation(route, "given", b, ("fixed",) * (b.size - 2))
        self.nominal_boundaries_m = self.segmentation.boundaries_m
        self.n_segments = int(self.nominal_boundaries_m.size - 1)
        self.length_m = route.length_m
        self.power_levels_w = params.power_levels_w
        self.p_max_w = float(self.power_levels_w.max())
        self.e_max_j = self.p_max_w * config.t_max_s                         # thesis 3.5, E_max = P_max t_max
        self.v_cap_mps = float(min(route.step_speed_limit_mps.max(), params.max_speed_mps))
        self.length_ref_m = float(np.diff(self.nominal_boundaries_m).max())
        self._steps_cache: dict[bytes, tuple] = {}
        self.action_space = spaces.Discrete(params.n_levels)
        self.observation_space = self._observation_space()
        self.obs_dim = int(self.observation_space.shape[0])
        """Length of the thesis's observation (a wrapped env: ``observation_space.shape[0]``)."""
        self.episode: Episode | None = None

    def _observation_space(self) -> spaces.Box:
        cfg = self.config
        n_look = {"none": 0, "discrete": cfg.lookahead_points, "fractional": 4, "metadata": 6}[cfg.lookahead]
        if cfg.state == "raw":
            low, high = [0.0, 0.0, 0.0], [self.length_m, self.v_cap_mps, np.inf]
        else:
            low, high = [0.0, 0.0, 0.0, 0.0], [1.0, 1.0, np.inf, np.inf]
        if cfg.lookahead == "metadata":
            low += [0.0, -np.inf, 0.0] * 2
            high += [1.0, np.inf, np.inf] * 2
        else:
            low += [-np.inf] * n_look
            high += [np.inf] * n_look
        return box(low, high)

    # -- per boundary set ---------------------------------------------------------------------------------
    def _segments(self, seg: Segmentation) -> tuple:
        """Steps and per-segment arrays (speed caps, lengths, segment caps, slopes, thirds) of a segmentation, cached."""
        boundaries_m = seg.boundaries_m
        key = boundaries_m.tobytes()
        hit = self._steps_cache.get(key)
        if hit is not None:
            return hit
        steps = self.route.steps(boundaries_m)
        vmax = np.minimum(steps.vmax_mps, self.params.max_speed_mps)
        lengths = np.diff(boundaries_m)
        seg_vmax = np.minimum.reduceat(vmax, steps.segment_edges[:-1])
        hit = (steps, vmax, lengths, seg_vmax, seg.mean_slope, seg.third_slopes)
        if len(self._steps_cache) > 64:   # noisy boundaries: a new set every episode
            self._steps_cache.clear()
        self._steps_cache[key] = hit
        return hit

    # -- gymnasium API -----------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"mass_kg", "noise"}
        if unknown:
            raise ValueError(f"TrainPowerEnv.reset: unknown option(s) {sorted(unknown)}")
        # the episode's draws, in this order: boundary noise, then mass (the order of a trained history)
        seg = self.segmentation
        if bool(options.get("noise", True)) and self.config.boundary_noise_m > 0:
            seg = seg.with_noise(self.np_random, self.config.boundary_noise_m)        # thesis Eq. (20)
        if options.get("mass_kg") is not None:
            mass = float(options["mass_kg"])
            if not (math.isfinite(mass) and mass > 0):
                raise ValueError(f"TrainPowerEnv.reset: mass_kg must be positive, got {mass!r}")
        elif self.config.mass_sigma > 0:
            mass = self.params.mass_kg * float(self.np_random.normal(1.0, self.config.mass_sigma))  # thesis 3.9
        else:
            mass = self.params.mass_kg
        self.episode = Episode(seg.boundaries_m, *self._segments(seg), mass_kg=mass,
                               v_mps=float(self.params.v_floor_mps))
        return self._obs(), {"mass_kg": mass, "n_segments": self.n_segments,
                             "boundaries_m": seg.boundaries_m.copy()}

    def final_states(self, v0_mps, power_w, sl: slice) -> FinalState:
        """End states of a batch of trips over the episode's steps ``sl`` (for the wrappers' look-aheads)."""
        ep = self.episode
        return simulate(v0_mps, power_w, ep.steps.ds_m[sl], ep.steps.dh_m[sl], ep.vmax_mps[sl], self.params,
                        mass_kg=ep.mass_kg, final=True)

    def level_outcomes(self) -> FinalState:
        """End states of driving the upcoming segment at each of the L levels from the train's state (B = L).

        Computed once per state: the action preview shows it and the time-target shield's shortcut
        reads the chosen level's row, so a step simulates the segment's levels once, not twice.
        """
        ep = self.episode
        key = (ep.segment, ep.v_mps, ep.t_s)
        if ep.outcomes is None or ep.outcomes[0] != key:
            levels = self.power_levels_w
            sl = ep.steps.segment(ep.segment)
            f = self.final_states(np.full(levels.size, ep.v_mps), np.repeat(levels[:, None], sl.stop - sl.start, axis=1),
                                  sl)
            ep.outcomes = (key, f)
        return ep.outcomes[1]

    def position_m(self) -> float:
        """Start S of the segment to be driven next (the route end once the trip is over)."""
        ep = self.episode
        return float(ep.boundaries_m[min(ep.segment, self.n_segments)])

    def _obs(self) -> np.ndarray:
        ep, cfg = self.episode, self.config
        i = ep.segment
        x = self.position_m()
        if cfg.state == "raw":
            head = [x, ep.v_mps, ep.t_s]
        else:
            head = [x / self.length_m, ep.v_mps / self.v_cap_mps, ep.t_s / cfg.t_max_s, ep.mass_kg / self.params.mass_kg]
        if cfg.lookahead == "none":
            tail = []
        elif cfg.lookahead == "discrete":
            tail = list(np.asarray(lookahead_slopes(self.route, x, cfg.lookahead_points, cfg.lookahead_spacing_m),
                                   float) / SLOPE_SCALE)
        elif cfg.lookahead == "fractional":
            tail = [0.0] * 4
            if i < self.n_segments:
                tail[:3] = list(ep.thirds[i] / SLOPE_SCALE)
            if i + 1 < self.n_segments:
                tail[3] = ep.thirds[i + 1][0] / SLOPE_SCALE
        else:
            tail = []
            for j in (i, i + 1):
                if j < self.n_segments:
                    tail += [ep.seg_vmax_mps[j] / self.v_cap_mps, ep.seg_slope[j] / SLOPE_SCALE,
                             ep.lengths_m[j] / self.length_ref_m]
                else:
                    tail += [0.0, 0.0, 0.0]
        return np.asarray(head + tail, dtype=np.float32)

    def expected_speed_mps(self, x_m: float, t_s: float, vmax_mps: float) -> float:
        """Speed that runs the rest of the trip on time, clipped to [v_min, v_max] (thesis 3.5)."""
        left_s = self.config.t_max_s - t_s
        if left_s <= 0:
            return float(vmax_mps)
        return float(np.clip((self.length_m - x_m) / left_s, self.config.v_min_mps, vmax_mps))

    def check_action(self, action) -> None:
        """Raise unless ``action`` may be stepped now (an episode running, ``action`` in the space)."""
        if self.episode is None:
            raise RuntimeError("call reset() before step()")
        if self.episode.segment >= self.n_segments:
            raise RuntimeError("episode is over; call reset()")
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} is not in {self.action_space}")

    def step(self, action):
        self.check_action(action)
        ep, cfg = self.episode, self.config
        i = ep.segment
        sl = ep.steps.segment(i)
        level = int(action)
        power_w = float(self.power_levels_w[level])
        # a batch of one runs the serial kernel (physics._SERIAL_MAX_BATCH): no thread-pool wake-up
        res = simulate(ep.v_mps, power_w, ep.steps.ds_m[sl], ep.steps.dh_m[sl], ep.vmax_mps[sl], self.params,
                       mass_kg=ep.mass_kg)
        v_exit = res.v_mps[0]
        seg_time_s = float(res.t_s[0, -1])
        seg_energy_j = float(res.energy_j[0, -1])
        x0 = float(ep.boundaries_m[i])
        x1 = float(ep.boundaries_m[i + 1])
        seg_len = x1 - x0
        c_frac = seg_len / self.length_m                                      # thesis Eq. (33)

        v_exp = self.expected_speed_mps(x0, ep.t_s, float(ep.seg_vmax_mps[i]))
        t_exp = seg_len / v_exp
        if cfg.reward == "punctual":
            r_base = max(-1.0, 0.5 * (1.0 - abs(1.0 - seg_time_s / t_exp)))     # thesis Eq. (36)
        else:
            r_base = energy_base_reward(seg_energy_j, self.e_max_j, c_frac)     # thesis Eq. (37)

        t1 = ep.t_s + seg_time_s
        t_sched = cfg.t_max_s * x1 / self.length_m
        not_on_schedule = not ((1.0 - cfg.schedule_tolerance) * t_sched <= t1 <= (1.0 + cfg.schedule_tolerance) * t_sched)
        already_late = t1 > cfg.t_max_s
        speed_violated = bool(v_exit[1:].min() < cfg.v_min_mps) if v_exit.size > 1 else False
        r_punish = -0.2 * not_on_schedule - 0.4 * already_late - 0.4 * speed_violated   # thesis Eq. (34)
        terminated = i + 1 == self.n_segments
        target_time_achieved = bool(terminated and arrived_in_window(t1, cfg))
        r_goal = 1.0 * target_time_achieved                                    # thesis Eq. (35)
        reward = total_reward(c_frac, r_base, float(r_punish), r_goal)         # thesis Eq. (33)

        ep.v_mps = float(v_exit[-1])
        ep.t_s = t1
        ep.energy_j += seg_energy_j
        ep.segment = i + 1
        info = {
            "segment": i, "power_kw": power_w / 1000.0, "position_m": x1, "time_s": t1, "speed_mps": ep.v_mps,
            "energy_j": ep.energy_j, "segment_energy_j": seg_energy_j, "segment_time_s": seg_time_s,
            "min_speed_mps": float(v_exit[1:].min()) if v_exit.size > 1 else ep.v_mps,
            "expected_speed_mps": v_exp, "expected_time_s": t_exp, "c_frac": c_frac,
            "r_base": r_base, "r_punish": float(r_punish), "r_goal": r_goal,
            "not_on_schedule": bool(not_on_schedule), "already_late": bool(already_late),
            "speed_violated": speed_violated, "target_time_achieved": target_time_achieved,
            "mass_kg": ep.mass_kg, "action_driven": level, "shielded": False,
        }
        return self._obs(), float(reward), bool(terminated), False, info


def box(low, high) -> spaces.Box:
    """A float32 Box of the bounds; infinite bounds become the largest float32 ("unbounded", no infinities)."""
    big = float(np.finfo(np.float32).max)
    low = np.clip(np.array(low, float), -big, big).astype(np.float32)
    high = np.clip(np.array(high, float), -big, big).astype(np.float32)
    return spaces.Box(low, high, dtype=np.float32)


def energy_base_reward(segment_energy_j: float, e_max_j: float, c_frac: float, scale: float = 1.0) -> float:
    """``1 - k E_spent / (E_max S_segment / S_total)``, thesis Eq. (37) at k = 1 (k: ``EnergyScale`` wrapper)."""
    return 1.0 - scale * segment_energy_j / (e_max_j * c_frac)


def total_reward(c_frac: float, r_base: float, r_punish: float, r_goal: float) -> float:
    """``c_frac r_base + c_frac r_punish + r_goal``, thesis Eq. (33)."""
    return c_frac * r_base + c_frac * r_punish + r_goal


def arrived_in_window(arrival_s: float, config: EnvConfig) -> bool:
    """Arrival inside [early_fraction t_max, t_max]: the goal of Eq. (35) (thesis 3.5, 3.11)."""
    return bool(config.early_fraction * config.t_max_s <= arrival_s <= config.t_max_s)


PUNISHMENTS = ("not_on_schedule", "already_late", "speed_violated")
"""The punishment flags of a step's info (Eq. 34)."""


def punishment_count(infos) -> int:
    """Number of punishments (every flag of :data:`PUNISHMENTS` that is set) over a trip's step infos."""
    return int(sum(int(info[k]) for info in infos for k in PUNISHMENTS))


@dataclass(frozen=True, eq=False)
class Rollout:
    """One episode driven by :func:`rollout`: the reward, the actions chosen, and every step's info."""

    reward: float
    """Sum of the step rewards (thesis Eq. 33, as the env, wrappers included, paid them)."""
    actions: list
    """The chosen level of every segment (the shield may have driven another: ``infos[i]["action_driven"]``)."""
    infos: list
    in_window: bool
    """Arrival inside [early_fraction t_max, t_max] (:func:`arrived_in_window`)."""

    @property
    def arrival_s(self) -> float:
        return float(self.infos[-1]["time_s"])

    @property
    def energy_kwh(self) -> float:
        return float(self.infos[-1]["energy_j"]) / 3.6e6

    @property
    def levels_kw(self) -> list[float]:
        return [float(i["power_kw"]) for i in self.infos]

    def count(self, flag: str) -> int:
        """Number of segments whose info has ``flag`` set (e.g. "not_on_schedule")."""
        return int(sum(i[flag] for i in self.infos))

    @property
    def punishments(self) -> int:
        """All punishments of the trip (:func:`punishment_count`)."""
        return punishment_count(self.infos)

    def summary(self) -> dict:
        """The greedy evaluation's numbers (a run's ``summary.json`` "eval"), JSON-able."""
        return {"reward": self.reward, "energy_kwh": self.energy_kwh, "arrival_s": self.arrival_s,
                "actions": list(self.actions), "levels_kw": self.levels_kw,
                **{k: self.count(k) for k in PUNISHMENTS},
                "target_time_achieved": bool(self.infos[-1]["target_time_achieved"])}

    def reward_terms(self) -> dict:
        """The reward split into the terms of Eq. (33) (``base`` = sum c_frac r_base, ``punish``, ``goal``,
        ``total``), the punishment counts, arrival, energy, levels and the infos."""
        return {"total": float(self.reward),
                "base": float(sum(i["c_frac"] * i["r_base"] for i in self.infos)),
                "punish": float(sum(i["c_frac"] * i["r_punish"] for i in self.infos)),
                "goal": float(sum(i["r_goal"] for i in self.infos)),
                **{k: self.count(k) for k in PUNISHMENTS},
                "arrival_s": self.arrival_s, "energy_kwh": self.energy_kwh, "levels_kw": self.levels_kw,
                "infos": self.infos}


def rollout(env, policy, mass_kg: float | None = None) -> Rollout:
    """Drive one trip through ``env`` (wrapped or not) at ``mass_kg`` (default nominal), boundary noise off.

    ``policy``: a callable ``obs -> action`` (e.g. a greedy Q-network), or a sequence of actions,
    one per segment.  The one episode loop of the project: training's evaluation, ``evaluate``,
    ``recommend``, the notebooks and the benchmarks drive trips with it.
    """
    base = env.unwrapped
    if not callable(policy):
        actions = [int(a) for a in np.asarray(policy).ravel()]
        if len(actions) != base.n_segments:
            raise ValueError(f"rollout: {len(actions)} actions for {base.n_segments} segments")
        fixed = iter(actions)
        policy = lambda obs: next(fixed)                               # noqa: E731
    obs, _ = env.reset(options={"mass_kg": base.params.mass_kg if mass_kg is None else mass_kg, "noise": False})
    total, infos, chosen = 0.0, [], []
    done = False
    while not done:
        a = policy(obs)
        obs, r, done, _, info = env.step(a)
        total += r
        infos.append(info)
        chosen.append(a)
    return Rollout(total, chosen, infos, arrived_in_window(infos[-1]["time_s"], base.config))


def unavoidable_schedule_punishments(env, mass_kg: float | None = None) -> list[int]:
    """Segments whose ``not_on_schedule`` punishment no schedule can avoid (beyond the thesis).

    Full power is the fastest schedule at every boundary (the step map rises with power and with
    the entry speed), so where even full power from the start ends segment i after
    (1 + tolerance) t_max x_{i+1} / L, every schedule does.  On the default route the standing
    start makes the first segment (0-2.5 km) such a case.  Nominal boundaries; ``mass_kg``
    defaults to the nominal mass.  ``env``: a :class:`TrainPowerEnv`, wrapped or not.
    """
    env = env.unwrapped
    p, cfg = env.params, env.config
    b = env.nominal_boundaries_m
    steps, vmax = env._segments(env.segmentation)[:2]                  # the env's cached nominal steps
    m = p.mass_kg if mass_kg is None else float(mass_kg)
    full = simulate(p.v_floor_mps, np.full((1, steps.ds_m.size), env.p_max_w), steps.ds_m, steps.dh_m, vmax, p,
                    mass_kg=m)
    t_end = full.t_s[0, steps.segment_edges[1:]]                        # elapsed time at each segment end
    late = t_end > (1.0 + cfg.schedule_tolerance) * cfg.t_max_s * b[1:] / env.length_m
    return [int(i) for i in np.flatnonzero(late)]


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="trainlib.wrappers:make_env")
