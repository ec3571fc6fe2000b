"""Gymnasium environment of the train power-control problem (thesis 2.4, 3.5-3.10).

One environment step is one route segment driven at one of the 9 power levels
(``Discrete(9)``, 0..1600 kW), simulated with the compiled batch physics
(:func:`trainlib.physics.simulate_steps`) on the route's 50 m steps split at the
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

and, only with ``time_slack=True`` (beyond the thesis), ``(t - t_max S / L) / t_max``; only with
``action_preview=True`` (beyond the thesis), for each of the L levels the outcome of driving the
upcoming segment at it, simulated with the episode's mass and boundaries: exit speeds / v_max,
(t + segment time) / t_max, segment energy / E_max,segment (the energy term of Eq. 37) and the
lowest speed / v_max (4 L values, grouped by quantity).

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

Beyond the thesis, off by default: ``energy_scale`` k weighs the energy base,
``1 - k E_spent / E_max,segment``; ``shield=True`` puts the time target into the dynamics, as
Shang et al. do for their constraints (thesis 1.6): if the chosen level could not arrive by t_max
even with full power on every later segment (checked by simulating it, in one batch for all
levels), the lowest level that still can is driven instead (``info["action_driven"]``,
``info["shielded"]``).  The agent keeps its own choice in its replay memory; to it the shield is
part of the environment.  :func:`unavoidable_schedule_punishments` lists the segments whose
schedule-band punishment no schedule avoids.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .physics import TrainParams, simulate_steps
from .route import Route

ENV_ID = "trainlib/TrainPower-v0"
"""Gymnasium id under which :class:`TrainPowerEnv` is registered."""
SLOPE_SCALE = 0.004
"""Divisor of every slope in the observation (thesis 3.7)."""

STATES = ("raw", "regularised")
LOOKAHEADS = ("none", "discrete", "fractional", "metadata")
REWARDS = ("punctual", "energy")
SEGMENTATIONS = ("fixed", "equal", "slope", "speed", "combined")


@dataclass(frozen=True)
class EnvConfig:
    """Environment settings of one experiment (thesis 3.5-3.10)."""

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
    segmentation: str = "fixed"
    """Segmentation strategy passed to trainlib.segmentation.segment (thesis 2.3, 3.4)."""
    segment_length_m: float = 6000.0
    """Segment length for "fixed" (and the target length for "equal") in metres (thesis 3.6)."""
    segment_count: int | None = None
    """Number of segments for "equal"; None derives it from segment_length_m (thesis 3.7)."""
    slope_thresh: float = 0.002
    """Slope toleration threshold h'_thresh of slope segmentation (thesis 3.4)."""
    max_segment_length_m: float = 6000.0
    """Maximum segment length dS_max of the combined segmentation (thesis 3.4)."""
    boundary_noise_m: float = 0.0
    """Standard deviation sigma_seg of the Gaussian noise on interior boundaries per episode, m (Eq. 20)."""
    mass_sigma: float = 0.0
    """Relative standard deviation sigma_m of the train mass, m ~ m N(1, sigma_m) per episode (thesis 3.9)."""
    time_slack: bool = False
    """Beyond the thesis: append (t - t_max S / L) / t_max, the lag behind the on-time schedule, to the state."""
    action_preview: bool = False
    """Beyond the thesis: append, for each power level, the simulated outcome of driving the upcoming
    segment at it: (v_exit / v_max, (t + t_segment) / t_max, E_segment / E_max,segment, v_lowest / v_max)."""
    shield: bool = False
    """Beyond the thesis (constraints in the dynamics, as Shang et al., thesis 1.6): a level from which even full
    power on every later segment cannot arrive by t_max is replaced by the lowest level that still can."""
    energy_scale: float = 1.0
    """Beyond the thesis: k in r_base = 1 - k E_spent / E_max,segment (Eq. 37 has k = 1); weighs energy against goal and punishments."""

    def __post_init__(self) -> None:
        for name, allowed in (("state", STATES), ("lookahead", LOOKAHEADS), ("reward", REWARDS),
                              ("segmentation", SEGMENTATIONS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"EnvConfig.{name} must be one of {allowed}, got {getattr(self, name)!r}")
        for name in ("t_max_s", "lookahead_spacing_m", "v_min_mps", "segment_length_m", "max_segment_length_m",
                     "energy_scale"):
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
        if self.segment_count is not None and not (isinstance(self.segment_count, int) and self.segment_count >= 1):
            raise ValueError(f"EnvConfig.segment_count must be a positive integer or None, got {self.segment_count!r}")

    def replace(self, **changes) -> "EnvConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def nominal_segmentation(route: Route, config: EnvConfig):
    """The nominal :class:`trainlib.segmentation.Segmentation` of ``route`` by the configured strategy."""
    from . import segmentation

    kwargs = dict(length_m=config.segment_length_m, slope_thresh=config.slope_thresh,
                  max_length_m=config.max_segment_length_m)
    if config.segmentation == "equal":
        kwargs["count"] = config.segment_count
    return segmentation.segment(route, config.segmentation, **kwargs)


class TrainPowerEnv(gym.Env):
    """One trip over a segmented route; one action (power level) per segment (thesis 2.4).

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
        if route is None:
            from .route import default_route
            route = default_route()
        self.route = route
        self.config = config = config or EnvConfig()
        self.params = params = params or TrainParams()
        from .segmentation import Segmentation

        if boundaries_m is None:
            self.segmentation = nominal_segmentation(route, config)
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
        n_state = 3 if config.state == "raw" else 4
        n_look = {"none": 0, "discrete": config.lookahead_points, "fractional": 4, "metadata": 6}[config.lookahead]
        if config.state == "raw":
            low = [0.0, 0.0, 0.0]
            high = [self.length_m, self.v_cap_mps, np.inf]
        else:
            low = [0.0, 0.0, 0.0, 0.0]
            high = [1.0, 1.0, np.inf, np.inf]
        if config.lookahead == "metadata":
            low += [0.0, -np.inf, 0.0] * 2
            high += [1.0, np.inf, np.inf] * 2
        else:
            low += [-np.inf] * n_look
            high += [np.inf] * n_look
        n_extra = (1 if config.time_slack else 0) + (4 * params.n_levels if config.action_preview else 0)
        low += [-np.inf] * n_extra
        high += [np.inf] * n_extra
        big = float(np.finfo(np.float32).max)        # "unbounded" without infinities in the Box
        low = np.clip(np.array(low, float), -big, big).astype(np.float32)
        high = np.clip(np.array(high, float), -big, big).astype(np.float32)
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        self.obs_dim = n_state + n_look + n_extra
        self._episode = None

    # -- per boundary set ---------------------------------------------------------------------------------
    def _segments(self, seg) -> tuple:
        """Steps and per-segment arrays (lengths, speed caps, slopes, thirds) of a segmentation, cached."""
        boundaries_m = seg.boundaries_m
        key = boundaries_m.tobytes()
        hit = self._steps_cache.get(key)
        if hit is not None:
            return hit
        steps = self.route.steps(boundaries_m)
        vmax = np.minimum(steps.vmax_mps, self.params.max_speed_mps)
        edges = steps.segment_edges
        lengths = np.diff(boundaries_m)
        seg_vmax = np.minimum.reduceat(vmax, edges[:-1])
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
        noise = bool(options.get("noise", True))
        seg = self.segmentation
        if noise and self.config.boundary_noise_m > 0:
            seg = seg.with_noise(self.np_random, self.config.boundary_noise_m)        # thesis Eq. (20)
        b = seg.boundaries_m
        if options.get("mass_kg") is not None:
            mass = float(options["mass_kg"])
            if not (math.isfinite(mass) and mass > 0):
                raise ValueError(f"TrainPowerEnv.reset: mass_kg must be positive, got {mass!r}")
        elif self.config.mass_sigma > 0:
            mass = self.params.mass_kg * float(self.np_random.normal(1.0, self.config.mass_sigma))  # thesis 3.9
        else:
            mass = self.params.mass_kg
        steps, vmax, lengths, seg_vmax, seg_slope, thirds = self._segments(seg)
        self._episode = dict(boundaries_m=b, steps=steps, vmax=vmax, lengths=lengths, seg_vmax=seg_vmax,
                             seg_slope=seg_slope, thirds=thirds, mass_kg=mass)
        if self.config.shield:
            self._episode["t_fast_floor_s"] = self._full_power_times_from_floor()
        self._i = 0
        self._v = float(self.params.v_floor_mps)
        self._t = 0.0
        self._e = 0.0
        return self._obs(), {"mass_kg": mass, "n_segments": self.n_segments, "boundaries_m": b.copy()}

    # -- the shield and the preview (beyond the thesis) -----------------------------------------------------
    def _final(self, v0_mps, power_w, sl: slice):
        """End states (:class:`trainlib.physics.FinalState`) of a batch over the episode's steps ``sl``."""
        from .physics import simulate_steps_final

        ep, p = self._episode, self.params
        steps = ep["steps"]
        return simulate_steps_final(v0_mps, power_w, steps.ds_m[sl], steps.dh_m[sl], ep["vmax"][sl], ep["mass_kg"],
                                    p.mu, p.cd, p.area_m2, p.v_floor_mps, p.g_mps2, p.rho_kgm3)

    def _full_power_times_from_floor(self) -> np.ndarray:
        """(n+1,) full-power time from each boundary to the end, entering at the floor speed.

        An upper bound on the full-power time from any faster entry (a faster entry is a faster
        trip); used only as a shortcut before the exact check in :meth:`_shielded_level`.
        """
        steps, n = self._episode["steps"], self.n_segments
        out = np.zeros(n + 1)
        for j in range(n):
            start = steps.segment(j).start
            out[j] = float(self._final(self.params.v_floor_mps, np.full((1, steps.ds_m.size - start), self.p_max_w),
                                       slice(start, None)).t_s[0])
        return out

    def _shielded_level(self, action: int) -> int:
        """The level actually driven: ``action`` unless it makes arrival by t_max impossible (module doc)."""
        ep, t_max = self._episode, self.config.t_max_s
        i, steps = self._i, ep["steps"]
        sl = steps.segment(i)
        L = self.power_levels_w.size
        # shortcut: the chosen level, then full power from the floor speed, is already in time
        f = self._final(self._v, np.full((1, sl.stop - sl.start), self.power_levels_w[action]), sl)
        if self._t + float(f.t_s[0]) + ep["t_fast_floor_s"][i + 1] <= t_max - 1.0:
            return action
        # exact: every level on this segment followed by full power to the end, one batch
        pw = np.full((L, steps.ds_m.size - sl.start), self.p_max_w)
        pw[:, : sl.stop - sl.start] = self.power_levels_w[:, None]
        f = self._final(np.full(L, self._v), pw, slice(sl.start, None))
        ok = np.flatnonzero(self._t + f.t_s <= t_max)
        ok = ok[ok >= action]
        return int(ok[0]) if ok.size else L - 1

    def _obs(self) -> np.ndarray:
        ep, cfg = self._episode, self.config
        i = self._i
        b = ep["boundaries_m"]
        x = float(b[min(i, self.n_segments)])
        if cfg.state == "raw":
            head = [x, self._v, self._t]
        else:
            head = [x / self.length_m, self._v / self.v_cap_mps, self._t / cfg.t_max_s,
                    ep["mass_kg"] / self.params.mass_kg]
        if cfg.lookahead == "none":
            tail = []
        elif cfg.lookahead == "discrete":
            tail = list(self._discrete_lookahead(x) / SLOPE_SCALE)
        elif cfg.lookahead == "fractional":
            tail = [0.0] * 4
            if i < self.n_segments:
                tail[:3] = list(ep["thirds"][i] / SLOPE_SCALE)
            if i + 1 < self.n_segments:
                tail[3] = ep["thirds"][i + 1][0] / SLOPE_SCALE
        else:
            tail = []
            for j in (i, i + 1):
                if j < self.n_segments:
                    tail += [ep["seg_vmax"][j] / self.v_cap_mps, ep["seg_slope"][j] / SLOPE_SCALE,
                             ep["lengths"][j] / self.length_ref_m]
                else:
                    tail += [0.0, 0.0, 0.0]
        if cfg.time_slack:                         # beyond the thesis: lag behind the constant-speed schedule
            tail.append((self._t - cfg.t_max_s * x / self.length_m) / cfg.t_max_s)
        if cfg.action_preview:                     # beyond the thesis: one-segment physics preview per level
            tail += list(self._preview())
        return np.asarray(head + tail, dtype=np.float32)

    def _preview(self) -> np.ndarray:
        """(4 L,): per level, exit speed, time after, energy term and lowest speed of the upcoming segment."""
        ep, cfg = self._episode, self.config
        i, L = self._i, self.power_levels_w.size
        if i >= self.n_segments:
            return np.zeros(4 * L)
        sl = ep["steps"].segment(i)
        f = self._final(np.full(L, self._v), np.repeat(self.power_levels_w[:, None], sl.stop - sl.start, axis=1), sl)
        c_frac = float(ep["lengths"][i]) / self.length_m
        return np.concatenate([f.v_mps / self.v_cap_mps, (self._t + f.t_s) / cfg.t_max_s,
                               f.energy_j / (self.e_max_j * c_frac), f.v_min_mps / self.v_cap_mps])

    def _discrete_lookahead(self, x_m: float) -> np.ndarray:
        from .segmentation import lookahead_slopes

        return np.asarray(lookahead_slopes(self.route, x_m, self.config.lookahead_points,
                                           self.config.lookahead_spacing_m), float)

    def expected_speed_mps(self, x_m: float, t_s: float, vmax_mps: float) -> float:
        """Speed that runs the rest of the trip on time, clipped to [v_min, v_max] (thesis 3.5)."""
        left_s = self.config.t_max_s - t_s
        if left_s <= 0:
            return float(vmax_mps)
        return float(np.clip((self.length_m - x_m) / left_s, self.config.v_min_mps, vmax_mps))

    def step(self, action):
        if self._episode is None:
            raise RuntimeError("call reset() before step()")
        if self._i >= self.n_segments:
            raise RuntimeError("episode is over; call reset()")
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} is not in {self.action_space}")
        ep, cfg, p = self._episode, self.config, self.params
        i = self._i
        steps = ep["steps"]
        sl = steps.segment(i)
        chosen = int(action)
        driven = self._shielded_level(chosen) if cfg.shield else chosen
        power_w = float(self.power_levels_w[driven])
        # a batch of one runs the serial kernel (physics._SERIAL_MAX_BATCH): no thread-pool wake-up
        res = simulate_steps(self._v, power_w, steps.ds_m[sl], steps.dh_m[sl], ep["vmax"][sl], ep["mass_kg"],
                             p.mu, p.cd, p.area_m2, p.v_floor_mps, p.g_mps2, p.rho_kgm3)
        v_exit = res.v_mps[0]
        seg_time_s = float(res.t_s[0, -1])
        seg_energy_j = float(res.energy_j[0, -1])
        x0 = float(ep["boundaries_m"][i])
        x1 = float(ep["boundaries_m"][i + 1])
        seg_len = x1 - x0
        c_frac = seg_len / self.length_m                                      # thesis Eq. (33)

        v_exp = self.expected_speed_mps(x0, self._t, float(ep["seg_vmax"][i]))
        t_exp = seg_len / v_exp
        if cfg.reward == "punctual":
            r_base = max(-1.0, 0.5 * (1.0 - abs(1.0 - seg_time_s / t_exp)))     # thesis Eq. (36)
        else:
            r_base = 1.0 - cfg.energy_scale * seg_energy_j / (self.e_max_j * c_frac)   # thesis Eq. (37) at k = 1

        t1 = self._t + seg_time_s
        t_sched = cfg.t_max_s * x1 / self.length_m
        not_on_schedule = not ((1.0 - cfg.schedule_tolerance) * t_sched <= t1 <= (1.0 + cfg.schedule_tolerance) * t_sched)
        already_late = t1 > cfg.t_max_s
        speed_violated = bool(v_exit[1:].min() < cfg.v_min_mps) if v_exit.size > 1 else False
        r_punish = -0.2 * not_on_schedule - 0.4 * already_late - 0.4 * speed_violated   # thesis Eq. (34)
        terminated = i + 1 == self.n_segments
        target_time_achieved = bool(terminated and cfg.early_fraction * cfg.t_max_s <= t1 <= cfg.t_max_s)
        r_goal = 1.0 * target_time_achieved                                    # thesis Eq. (35)
        reward = c_frac * r_base + c_frac * r_punish + r_goal                  # thesis Eq. (33)

        self._v = float(v_exit[-1])
        self._t = t1
        self._e += seg_energy_j
        self._i = i + 1
        info = {
            "segment": i, "power_kw": power_w / 1000.0, "position_m": x1, "time_s": t1, "speed_mps": self._v,
            "energy_j": self._e, "segment_energy_j": seg_energy_j, "segment_time_s": seg_time_s,
            "min_speed_mps": float(v_exit[1:].min()) if v_exit.size > 1 else self._v,
            "expected_speed_mps": v_exp, "expected_time_s": t_exp, "c_frac": c_frac,
            "r_base": r_base, "r_punish": float(r_punish), "r_goal": r_goal,
            "not_on_schedule": bool(not_on_schedule), "already_late": bool(already_late),
            "speed_violated": speed_violated, "target_time_achieved": target_time_achieved,
            "mass_kg": ep["mass_kg"], "action_driven": driven, "shielded": driven != chosen,
        }
        return self._obs(), float(reward), bool(terminated), False, info


def unavoidable_schedule_punishments(env: TrainPowerEnv, mass_kg: float | None = None) -> list[int]:
    """Segments whose ``not_on_schedule`` punishment no schedule can avoid (beyond the thesis).

    Full power is the fastest schedule at every boundary (the step map rises with power and with
    the entry speed), so where even full power from the start ends segment i after
    (1 + tolerance) t_max x_{i+1} / L, every schedule does.  On the default route the standing
    start makes the first segment (0-2.5 km) such a case.  Nominal boundaries; ``mass_kg``
    defaults to the nominal mass.
    """
    p, cfg = env.params, env.config
    b = env.nominal_boundaries_m
    steps, vmax = env._segments(env.segmentation)[:2]                  # the env's cached nominal steps
    m = p.mass_kg if mass_kg is None else float(mass_kg)
    full = simulate_steps(p.v_floor_mps, np.full((1, steps.ds_m.size), env.p_max_w), steps.ds_m, steps.dh_m, vmax,
                          m, p.mu, p.cd, p.area_m2, p.v_floor_mps, p.g_mps2, p.rho_kgm3)
    t_end = full.t_s[0, steps.segment_edges[1:]]                        # elapsed time at each segment end
    late = t_end > (1.0 + cfg.schedule_tolerance) * cfg.t_max_s * b[1:] / env.length_m
    return [int(i) for i in np.flatnonzero(late)]


def make_env(route: Route | None = None, config: EnvConfig | None = None, params: TrainParams | None = None,
             boundaries_m=None) -> TrainPowerEnv:
    """Entry point of the registered id (``gymnasium.make("trainlib/TrainPower-v0", route=...)``)."""
    return TrainPowerEnv(route=route, config=config, params=params, boundaries_m=boundaries_m)


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="trainlib.env:make_env")
