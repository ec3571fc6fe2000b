"""The environment options beyond the thesis, as Gymnasium wrappers around :class:`trainlib.env.TrainPowerEnv`.

:func:`make_env` builds the thesis's env and wraps it as the config says, innermost first::

    TrainPowerEnv                  the thesis (state, lookaheads, rewards Eqs. 33-37, mass and boundary noise)
      -> TimeTargetShield          env.shield            ActionWrapper: the level actually driven
      -> TimeSlack                 env.time_slack        ObservationWrapper: + 1 feature
      -> ActionPreview             env.action_preview    ObservationWrapper: + 4 L features
      -> EnergyScale               env.energy_scale != 1 (energy reward only): the reward's energy term weighed

None of them draws a random number, so a wrapped env draws from its ``np_random`` exactly what the
thesis's env draws (boundary noise, then mass, at every reset).  The wrappers read the trip's
state from ``env.unwrapped.episode`` (:class:`trainlib.env.Episode`) after the inner env has
moved, so the observation features describe the state the agent decides in.
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np

from .env import EnvConfig, TrainPowerEnv, box, energy_base_reward, total_reward
from .physics import TrainParams, simulate
from .route import Route


class TimeTargetShield(gym.ActionWrapper):
    """The time target in the dynamics (beyond the thesis; constraints in the dynamics as Shang et al., thesis 1.6).

    If the chosen level could not arrive by t_max even with full power on every later segment
    (checked by simulating it, in one batch for all levels), the lowest level above it that
    still can is driven instead (full power if none can).  ``info["action_driven"]`` is the level
    driven, ``info["shielded"]`` whether it differs from the chosen one.  The agent keeps its own
    choice in its replay memory; to it the shield is part of the environment.
    """

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._t_fast_floor_s = self._full_power_times_from_floor()
        return obs, info

    def step(self, action):
        self.unwrapped.check_action(action)
        chosen = int(action)
        driven = self.action(chosen)
        obs, reward, terminated, truncated, info = self.env.step(driven)
        info["action_driven"] = driven
        info["shielded"] = driven != chosen
        return obs, reward, terminated, truncated, info

    def _full_power_times_from_floor(self) -> np.ndarray:
        """(n+1,) full-power time from each boundary to the end, entering at the floor speed.

        An upper bound on the full-power time from any faster entry (a faster entry is a faster
        trip); used only as a shortcut before the exact check in :meth:`action`.
        """
        env = self.unwrapped
        ep = env.episode
        steps, n = ep.steps, env.n_segments
        # one batch of n trips over the whole route, trip j with zero-length (no-op) steps before boundary j
        before = np.arange(steps.ds_m.size)[None, :] < steps.segment_edges[:n, None]
        f = simulate(np.full(n, env.params.v_floor_mps), np.full(before.shape, env.p_max_w),
                     np.where(before, 0.0, steps.ds_m), np.where(before, 0.0, steps.dh_m), ep.vmax_mps, env.params,
                     mass_kg=ep.mass_kg, final=True)
        out = np.zeros(n + 1)
        out[:n] = f.t_s
        return out

    def action(self, action: int) -> int:
        """The level actually driven: ``action`` unless it makes arrival by t_max impossible."""
        env = self.unwrapped
        ep, t_max, levels = env.episode, env.config.t_max_s, env.power_levels_w
        i, steps = ep.segment, ep.steps
        sl = steps.segment(i)
        # shortcut: the chosen level, then full power from the floor speed, is already in time
        if ep.t_s + float(env.level_outcomes().t_s[action]) + self._t_fast_floor_s[i + 1] <= t_max - 1.0:
            return action
        # exact: every level on this segment followed by full power to the end, one batch
        pw = np.full((levels.size, steps.ds_m.size - sl.start), env.p_max_w)
        pw[:, : sl.stop - sl.start] = levels[:, None]
        f = env.final_states(np.full(levels.size, ep.v_mps), pw, slice(sl.start, None))
        ok = np.flatnonzero(ep.t_s + f.t_s <= t_max)
        ok = ok[ok >= action]
        return int(ok[0]) if ok.size else levels.size - 1


class _AppendFeatures(gym.ObservationWrapper):
    """Appends ``n`` unbounded float32 features, computed by :meth:`features` from the trip's state."""

    n_features = 0

    def __init__(self, env: gym.Env, n: int):
        super().__init__(env)
        self.n_features = n
        space = env.observation_space
        self.observation_space = box(np.concatenate([space.low, np.full(n, -np.inf)]),
                                     np.concatenate([space.high, np.full(n, np.inf)]))

    def observation(self, observation):
        return np.concatenate([observation, np.asarray(self.features(), dtype=np.float32)])

    def features(self) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError


class TimeSlack(_AppendFeatures):
    """Beyond the thesis: appends ``(t - t_max S / L) / t_max``, the lag behind the constant-speed on-time schedule."""

    def __init__(self, env: gym.Env):
        super().__init__(env, 1)

    def features(self) -> list[float]:
        env = self.unwrapped
        t_max = env.config.t_max_s
        return [(env.episode.t_s - t_max * env.position_m() / env.length_m) / t_max]


class ActionPreview(_AppendFeatures):
    """Beyond the thesis: for each of the L levels the simulated outcome of driving the upcoming segment at it.

    With the episode's mass and boundaries: exit speeds / v_max, (t + segment time) / t_max,
    segment energy / E_max,segment (the energy term of Eq. 37) and the lowest speed / v_max,
    grouped by quantity (4 L values; zeros once the trip is over).
    """

    def __init__(self, env: gym.Env):
        super().__init__(env, 4 * env.unwrapped.power_levels_w.size)

    def features(self) -> np.ndarray:
        env = self.unwrapped
        ep, levels = env.episode, env.power_levels_w
        i, n_levels = ep.segment, levels.size
        if i >= env.n_segments:
            return np.zeros(4 * n_levels)
        f = env.level_outcomes()
        c_frac = float(ep.lengths_m[i]) / env.length_m
        return np.concatenate([f.v_mps / env.v_cap_mps, (ep.t_s + f.t_s) / env.config.t_max_s,
                               f.energy_j / (env.e_max_j * c_frac), f.v_min_mps / env.v_cap_mps])


class EnergyScale(gym.Wrapper):
    """Beyond the thesis: the energy base weighed by k, ``r_base = 1 - k E_spent / E_max,segment`` (Eq. 37: k = 1).

    Not a ``gymnasium.RewardWrapper``: that sees only the reward, and the scaled reward
    ``c_frac (1 - k E / (E_max c_frac)) + c_frac r_punish + r_goal`` needs the step's energy
    (``r_k = r_1 - (k - 1) E / E_max`` in exact arithmetic, but not in floating point).  So it
    recomputes Eq. (33) from the step's info with the same expressions as the env, and
    reports the weighed ``info["r_base"]``.  Only for ``reward = "energy"``.
    """

    def __init__(self, env: gym.Env, scale: float):
        super().__init__(env)
        if env.unwrapped.config.reward != "energy":
            raise ValueError("EnergyScale weighs the energy reward (Eq. 37); the env's reward is "
                             f"{env.unwrapped.config.reward!r}")
        self.scale = float(scale)

    def step(self, action):
        obs, _, terminated, truncated, info = self.env.step(action)
        r_base = energy_base_reward(info["segment_energy_j"], self.unwrapped.e_max_j, info["c_frac"], self.scale)
        info["r_base"] = r_base
        return obs, float(total_reward(info["c_frac"], r_base, info["r_punish"], info["r_goal"])), terminated, \
            truncated, info


def _stack(config: EnvConfig) -> list[tuple[type, tuple, bool]]:
    """(wrapper, its extra arguments, whether ``config`` asks for it), innermost first."""
    return [(TimeTargetShield, (), config.shield),
            (TimeSlack, (), config.time_slack),
            (ActionPreview, (), config.action_preview),
            (EnergyScale, (config.energy_scale,), config.energy_scale != 1.0 and config.reward == "energy")]


def wrap(env: TrainPowerEnv, config: EnvConfig) -> gym.Env:
    """``env`` wrapped with the options of ``config`` beyond the thesis (module doc for the order).

    ``energy_scale`` weighs the energy reward only (the punctual reward has no energy term: no wrapper).
    """
    for wrapper, args, on in _stack(config):
        if on:
            env = wrapper(env, *args)
    return env


def wrapper_stack(config: EnvConfig) -> list[str]:
    """Names of the wrappers :func:`wrap` puts around the thesis's env for ``config``, innermost first."""
    return [wrapper.__name__ for wrapper, _, on in _stack(config) if on]


def make_env(route: Route | None = None, config: EnvConfig | None = None, params: TrainParams | None = None,
             boundaries_m=None) -> gym.Env:
    """The configured env: :class:`TrainPowerEnv` and the wrappers ``config`` asks for.

    Entry point of the registered id (``gymnasium.make("trainlib/TrainPower-v0", route=..., config=...)``).
    """
    config = config or EnvConfig()
    return wrap(TrainPowerEnv(route=route, config=config, params=params, boundaries_m=boundaries_m), config)
