"""TrainPowerEnv: Gymnasium API, reward terms against hand computation, encodings, randomisation."""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from trainlib.env import ENV_ID, SLOPE_SCALE, EnvConfig, TrainPowerEnv
from trainlib.segmentation import SegmentationConfig
from trainlib.wrappers import ActionPreview, EnergyScale, TimeSlack, TimeTargetShield, make_env, wrapper_stack

# check_env of a wrapped env is what is meant here (the wrappers are the options under test)
pytestmark = pytest.mark.filterwarnings("ignore:.*different from the unwrapped version:UserWarning")
from trainlib.physics import TrainParams
from trainlib.route import RawRoute, SpeedZone, build_route


def flat_route(length_m=3000.0, limit_kmh=18.0, zones=()):
    x = np.array([0.0, length_m])
    return build_route(RawRoute("flat", "test", x, np.zeros(2), zones=zones, default_limit_kmh=limit_kmh),
                       sigma_m=None)


def ramp_route(length_m=20000.0, grade=0.002, zones=()):
    x = np.linspace(0.0, length_m, 5)
    return build_route(RawRoute("ramp", "test", x, grade * x, zones=zones), sigma_m=None)


def hilly_route():
    x = np.linspace(0.0, 20000.0, 81)
    return build_route(RawRoute("hills", "test", x, 20.0 * np.sin(x / 3000.0),
                                zones=(SpeedZone(5000.0, 7000.0, 40.0),)), sigma_m=None)


B3 = np.array([0.0, 1000.0, 2000.0, 3000.0])
# Speed pinned at 5 m/s: the floor equals the 18 km/h limit, so every 50 m step takes exactly
# 2 * 50 / (5 + 5) = 10 s whatever the power, and a 1000 m segment 200 s.
PINNED = TrainParams(v_floor_mps=5.0)


def run(env, actions, **reset_kw):
    env.reset(seed=0, **reset_kw)
    out = []
    for a in actions:
        out.append(env.step(a))
    return out


@pytest.mark.parametrize("state", ["raw", "regularised"])
@pytest.mark.parametrize("lookahead", ["none", "discrete", "fractional", "metadata"])
def test_check_env_passes(state, lookahead):
    env = TrainPowerEnv(hilly_route(), EnvConfig(t_max_s=1500.0, state=state, lookahead=lookahead,
                                                 boundary_noise_m=5.0, mass_sigma=0.05),
                        boundaries_m=np.arange(0.0, 20001.0, 4000.0))
    check_env(env, skip_render_check=True)
    assert env.action_space == gym.spaces.Discrete(9)
    assert env.observation_space.dtype == np.float32


def test_registered_id_makes_the_env():
    env = gym.make(ENV_ID, route=flat_route(), config=EnvConfig(t_max_s=660.0), boundaries_m=B3)
    obs, _ = env.reset(seed=1)
    assert obs.shape == (4,)
    env.close()


def test_punctual_reward_by_hand():
    """Pinned speed: t_spent = 200 s per segment; expected speeds from (L - S) / (t_max - t)."""
    env = TrainPowerEnv(flat_route(), EnvConfig(t_max_s=660.0), PINNED, boundaries_m=B3)
    steps = run(env, [4, 0, 8])
    v_exp = [3000 / 660, 2000 / 460, 1000 / 260]
    want_base = [0.5 * (1 - abs(1 - 200.0 / (1000.0 / v))) for v in v_exp]
    for (obs, r, term, trunc, info), base, v in zip(steps, want_base, v_exp):
        assert info["segment_time_s"] == pytest.approx(200.0, rel=1e-12)
        assert info["expected_speed_mps"] == pytest.approx(v, rel=1e-12)
        assert info["r_base"] == pytest.approx(base, rel=1e-12)
        assert not (info["not_on_schedule"] or info["already_late"] or info["speed_violated"])
    # schedule band at x = 3000: [594, 726] s; arrival 600 s is also inside the goal window [594, 660]
    assert steps[-1][2] and not steps[-1][3]
    assert steps[-1][4]["target_time_achieved"]
    total = sum(s[1] for s in steps)
    assert total == pytest.approx(sum(want_base) / 3 + 1.0, rel=1e-12)


def test_energy_reward_by_hand():
    env = TrainPowerEnv(flat_route(), EnvConfig(t_max_s=660.0, reward="energy"), PINNED, boundaries_m=B3)
    steps = run(env, [4, 0, 8])
    e_max_seg = 1.6e6 * 660.0 / 3                                  # E_max S_seg / S_total
    for (obs, r, term, trunc, info), p_w in zip(steps, [8e5, 0.0, 1.6e6]):
        assert info["segment_energy_j"] == pytest.approx(p_w * 200.0, rel=1e-12)   # E = P t
        assert info["r_base"] == pytest.approx(1 - p_w * 200.0 / e_max_seg, rel=1e-12)
    assert sum(s[1] for s in steps) == pytest.approx(
        (1 - 1.6e8 / e_max_seg + 1 + 1 - 3.2e8 / e_max_seg) / 3 + 1.0, rel=1e-12)
    assert steps[-1][4]["energy_j"] == pytest.approx((8e5 + 1.6e6) * 200.0, rel=1e-12)


def test_schedule_and_late_punishments_by_hand():
    """t_max 500 s: expected speed clipped to v_max = 5 m/s; off the band every segment, late at the end."""
    env = TrainPowerEnv(flat_route(), EnvConfig(t_max_s=500.0), PINNED, boundaries_m=B3)
    steps = run(env, [8, 8, 8])
    flags = [(s[4]["not_on_schedule"], s[4]["already_late"], s[4]["speed_violated"]) for s in steps]
    # segment ends: t = 200, 400, 600 s vs bands [150, 183], [300, 367], [450, 550]
    assert flags == [(True, False, False), (True, False, False), (True, True, False)]
    assert all(s[4]["expected_speed_mps"] == pytest.approx(5.0) for s in steps)
    assert [s[4]["r_base"] for s in steps] == pytest.approx([0.5, 0.5, 0.5])
    assert not steps[-1][4]["target_time_achieved"]
    assert sum(s[1] for s in steps) == pytest.approx((0.3 + 0.3 - 0.1) / 3, rel=1e-12)


def test_stall_gives_truncated_base_and_speed_punishment():
    """0 kW from the 0.1 m/s floor on flat track: stalled, 500 s per 50 m step (analytic)."""
    env = TrainPowerEnv(flat_route(), EnvConfig(t_max_s=660.0), TrainParams(), boundaries_m=B3)
    env.reset(seed=0)
    obs, r, term, trunc, info = env.step(0)
    assert info["speed_mps"] == pytest.approx(0.1)
    assert info["segment_time_s"] == pytest.approx(20 * 500.0, rel=1e-12)
    assert info["r_base"] == -1.0                          # 0.5 (1 - |1 - 10000/220|) < -1, truncated
    assert info["speed_violated"] and info["already_late"] and info["not_on_schedule"]
    assert r == pytest.approx((-1.0 - 0.2 - 0.4 - 0.4) / 3, rel=1e-12)


def test_early_arrival_gets_no_goal():
    """Pinned trip arrives at 600 s; with t_max 700 s the window [630, 700] is missed (too early)."""
    env = TrainPowerEnv(flat_route(), EnvConfig(t_max_s=700.0), PINNED, boundaries_m=B3)
    steps = run(env, [8, 8, 8])
    assert steps[-1][4]["time_s"] == pytest.approx(600.0)
    assert not steps[-1][4]["target_time_achieved"] and steps[-1][4]["r_goal"] == 0.0


def test_regularised_state_values():
    env = TrainPowerEnv(flat_route(), EnvConfig(t_max_s=660.0), PINNED, boundaries_m=B3)
    obs, _ = env.reset(seed=0)
    assert obs == pytest.approx([0.0, 1.0, 0.0, 1.0])
    obs, *_ = env.step(3)
    assert obs == pytest.approx([1 / 3, 1.0, 200 / 660, 1.0], rel=1e-6)
    raw = TrainPowerEnv(flat_route(), EnvConfig(t_max_s=660.0, state="raw"), PINNED, boundaries_m=B3)
    raw.reset(seed=0)
    obs, *_ = raw.step(3)
    assert obs == pytest.approx([1000.0, 5.0, 200.0], rel=1e-6)


def test_lookahead_on_a_constant_grade():
    """On a constant 0.002 grade every window slope is 0.002 -> 0.5 after division by 0.004."""
    route = ramp_route(grade=0.002)
    b = np.array([0.0, 3000.0, 9000.0, 20000.0])
    for la, n in (("discrete", 4), ("fractional", 4)):
        env = TrainPowerEnv(route, EnvConfig(lookahead=la), boundaries_m=b)
        obs, _ = env.reset(seed=0)
        assert obs.shape == (4 + n,)
        assert obs[4:] == pytest.approx(np.full(n, 0.002 / SLOPE_SCALE), rel=1e-6)
    # at the last segment the fractional "first third of the next" lies past the end: 0
    env = TrainPowerEnv(route, EnvConfig(lookahead="fractional"), boundaries_m=b)
    env.reset(seed=0)
    env.step(8)
    obs, *_ = env.step(8)
    assert obs[4:] == pytest.approx([0.5, 0.5, 0.5, 0.0], rel=1e-6)
    # discrete: windows of 2000 m from 18 km; the one beyond 20 km is flat (0)
    env = TrainPowerEnv(route, EnvConfig(lookahead="discrete"),
                        boundaries_m=np.array([0.0, 18000.0, 20000.0]))
    env.reset(seed=0)
    obs, *_ = env.step(8)
    assert obs[4:] == pytest.approx([0.5, 0.0, 0.0, 0.0], abs=1e-6)


def test_segment_metadata_values():
    route = ramp_route(grade=0.002, zones=(SpeedZone(4000.0, 5000.0, 45.0),))
    b = np.array([0.0, 3000.0, 9000.0, 20000.0])
    env = TrainPowerEnv(route, EnvConfig(lookahead="metadata"), boundaries_m=b)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (10,)
    # route cap 90 km/h; segment 1 (3-9 km) contains the 45 km/h zone; longest segment 11 km
    assert obs[4:] == pytest.approx([1.0, 0.5, 3 / 11, 0.5, 0.5, 6 / 11], rel=1e-6)
    for _ in range(2):
        obs, *_ = env.step(8)
    assert obs[4:] == pytest.approx([1.0, 0.5, 1.0, 0.0, 0.0, 0.0], rel=1e-6)


def test_mass_randomisation_recovers_sigma_and_is_seeded():
    env = TrainPowerEnv(flat_route(), EnvConfig(t_max_s=660.0, mass_sigma=0.05), boundaries_m=B3)
    m = [env.reset(seed=7)[1]["mass_kg"]] + [env.reset()[1]["mass_kg"] for _ in range(799)]
    rel = np.array(m) / 1.75e6
    assert abs(rel.mean() - 1.0) < 4 * 0.05 / np.sqrt(800)
    assert rel.std() == pytest.approx(0.05, rel=0.15)
    env2 = TrainPowerEnv(flat_route(), EnvConfig(t_max_s=660.0, mass_sigma=0.05), boundaries_m=B3)
    m2 = [env2.reset(seed=7)[1]["mass_kg"]] + [env2.reset()[1]["mass_kg"] for _ in range(9)]
    assert m2 == m[:10]
    obs, info = env.reset(options={"mass_kg": 1.6e6})
    assert info["mass_kg"] == 1.6e6 and obs[3] == pytest.approx(1.6e6 / 1.75e6)


def test_boundary_noise_sigma_and_option_off():
    route = hilly_route()
    b = np.arange(0.0, 20001.0, 4000.0)
    env = TrainPowerEnv(route, EnvConfig(boundary_noise_m=5.0), boundaries_m=b)
    d = np.array([env.reset(seed=3 if i == 0 else None)[1]["boundaries_m"] - b for i in range(300)])
    assert np.all(d[:, [0, -1]] == 0)
    assert d[:, 1:-1].std() == pytest.approx(5.0, rel=0.1)
    assert np.array_equal(env.reset(options={"noise": False})[1]["boundaries_m"], b)


def test_bad_input_raises():
    with pytest.raises(ValueError, match="lookahead"):
        EnvConfig(lookahead="sideways")
    env = TrainPowerEnv(flat_route(), EnvConfig(t_max_s=660.0), boundaries_m=B3)
    with pytest.raises(ValueError, match="unknown option"):
        env.reset(options={"mass": 1.0})
    with pytest.raises(ValueError, match="boundary"):
        TrainPowerEnv(flat_route(), boundaries_m=[0.0, 2000.0, 1000.0, 3000.0])


def test_segment_stepping_equals_one_whole_trip():
    """Stepping segment by segment reproduces simulate_trip over the whole route (same physics, one call)."""
    from trainlib.physics import simulate_trip

    route = hilly_route()
    b = np.array([0.0, 2500.0, 6000.0, 7000.0, 13000.0, 20000.0])
    env = TrainPowerEnv(route, EnvConfig(t_max_s=1500.0), boundaries_m=b)
    actions = [8, 3, 0, 6, 2]
    steps = run(env, actions, options={"mass_kg": 1.9e6})
    trip = simulate_trip(route, np.array(actions) * 200e3, boundaries_m=b, mass_kg=1.9e6)
    last = steps[-1][4]
    assert last["time_s"] == pytest.approx(trip.arrival_s, rel=1e-12)
    assert last["energy_j"] == pytest.approx(trip.energy_j[-1], rel=1e-12)
    assert last["speed_mps"] == pytest.approx(trip.v_mps[-1], rel=1e-12)
    ends = np.searchsorted(trip.x_m, b[1:])
    assert [s[4]["time_s"] for s in steps] == pytest.approx(trip.t_s[ends].tolist(), rel=1e-12)


def test_time_slack_feature_by_hand():
    """Beyond the thesis: (t - t_max S / L) / t_max appended; off by default (the thesis's state)."""
    cfg = EnvConfig(t_max_s=660.0, lookahead="metadata")
    plain = TrainPowerEnv(flat_route(), cfg, PINNED, boundaries_m=B3)
    env = make_env(flat_route(), cfg.replace(time_slack=True), PINNED, boundaries_m=B3)
    assert isinstance(env, TimeSlack)
    assert env.observation_space.shape == (plain.obs_dim + 1,) == (11,)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (11,) and obs[-1] == 0.0                       # t = 0 at S = 0
    o1, *_ = env.step(4)
    o2, *_ = env.step(4)
    # speed pinned: 200 s per 1000 m segment; the schedule is 660 s * S / 3000 m = 220 s per segment
    assert o1[-1] == pytest.approx((200.0 - 220.0) / 660.0, rel=1e-6)
    assert o2[-1] == pytest.approx((400.0 - 440.0) / 660.0, rel=1e-6)
    p0, _ = plain.reset(seed=0)
    assert np.array_equal(obs[:-1], p0)                                 # the thesis's features unchanged
    check_env(make_env(hilly_route(), EnvConfig(t_max_s=1500.0, lookahead="metadata", time_slack=True,
                                                boundary_noise_m=5.0, mass_sigma=0.05),
                       boundaries_m=np.arange(0.0, 20001.0, 4000.0)), skip_render_check=True)
    with pytest.raises(ValueError, match="time_slack"):
        EnvConfig(time_slack=1)


def test_check_env_passes_without_boundary_noise():
    """With noise off every reset yields the same boundaries; info must still hand out fresh arrays."""
    from gymnasium.utils.env_checker import check_env

    from trainlib.env import EnvConfig, TrainPowerEnv
    from trainlib.route import RawRoute, build_route

    x = np.linspace(0.0, 12_000.0, 25)
    raw = RawRoute("flat-ish", "test", x, 50.0 + 5.0 * np.sin(x / 3000.0))
    env = TrainPowerEnv(build_route(raw), EnvConfig(boundary_noise_m=0.0, mass_sigma=0.0, t_max_s=1500.0),
                        boundaries_m=np.array([0.0, 4000.0, 8000.0, 12_000.0]))
    check_env(env.unwrapped, skip_render_check=True)
    _, info1 = env.reset(seed=1)
    _, info2 = env.reset(seed=1)
    assert info1["boundaries_m"] is not info2["boundaries_m"]
    np.testing.assert_array_equal(info1["boundaries_m"], info2["boundaries_m"])


def test_energy_scale_weighs_the_energy_base_by_hand():
    """Beyond the thesis: r_base = 1 - k E / E_max,segment; k = 1 is Eq. (37)."""
    env = make_env(flat_route(), EnvConfig(t_max_s=660.0, reward="energy", energy_scale=5.0), PINNED,
                   boundaries_m=B3)
    assert isinstance(env, EnergyScale)
    steps = run(env, [4, 0, 8])
    e_max_seg = 1.6e6 * 660.0 / 3
    for (obs, r, term, trunc, info), p_w in zip(steps, [8e5, 0.0, 1.6e6]):
        assert info["r_base"] == pytest.approx(1 - 5.0 * p_w * 200.0 / e_max_seg, rel=1e-12)
        # Eq. (33) with the weighed base: c_frac = 1/3, no punishment; the goal on the last segment
        assert r == pytest.approx((1 - 5.0 * p_w * 200.0 / e_max_seg) / 3 + info["r_goal"], rel=1e-12)
    assert steps[-1][4]["r_goal"] == 1.0
    # the punctual reward has no energy term: k leaves it alone (no wrapper)
    assert isinstance(make_env(flat_route(), EnvConfig(t_max_s=660.0, energy_scale=5.0), PINNED, boundaries_m=B3),
                      TrainPowerEnv)
    with pytest.raises(ValueError, match="energy_scale"):
        EnvConfig(energy_scale=0.0)


def test_unavoidable_schedule_punishments():
    """Pinned speed: every schedule is the same trip, so every band miss is unavoidable (hand case);
    on a hilly route the listed segments are punished under every random schedule."""
    from trainlib.env import unavoidable_schedule_punishments

    env = TrainPowerEnv(flat_route(), EnvConfig(t_max_s=500.0), PINNED, boundaries_m=B3)
    assert unavoidable_schedule_punishments(env) == [0, 1, 2]          # ends 200/400/600 s > 183/367/550 s
    assert unavoidable_schedule_punishments(TrainPowerEnv(flat_route(), EnvConfig(t_max_s=660.0), PINNED,
                                                          boundaries_m=B3)) == []
    # a standing start on a short first segment with a tight t_max: segment 0 is late whatever the power
    b = np.array([0.0, 500.0, 4000.0, 8000.0, 12000.0, 16000.0, 20000.0])
    env = TrainPowerEnv(hilly_route(), EnvConfig(t_max_s=1500.0), boundaries_m=b)
    must = unavoidable_schedule_punishments(env)
    assert 0 in must
    rng = np.random.default_rng(3)
    hit = np.zeros(env.n_segments, int)
    for _ in range(20):
        env.reset(seed=0)
        for a in rng.integers(0, 9, env.n_segments):
            _, _, _, _, info = env.step(int(a))
            hit[info["segment"]] += info["not_on_schedule"]
    assert all(hit[i] == 20 for i in must)
    env.reset(seed=0)
    flags = [env.step(8)[4]["not_on_schedule"] for _ in range(env.n_segments)]
    assert all(flags[i] for i in must)                              # full power itself is punished there


def test_action_preview_matches_stepping_each_level():
    """Beyond the thesis: the preview of level a equals what step(a) then reports."""
    cfg = EnvConfig(t_max_s=1500.0, lookahead="metadata", reward="energy", action_preview=True,
                    boundary_noise_m=5.0, mass_sigma=0.05)
    b = np.arange(0.0, 20001.0, 4000.0)
    env = make_env(hilly_route(), cfg, boundaries_m=b)
    plain = TrainPowerEnv(hilly_route(), cfg.replace(action_preview=False), boundaries_m=b)
    assert isinstance(env, ActionPreview) and env.observation_space.shape == (plain.obs_dim + 36,)
    check_env(env, skip_render_check=True)
    prefix = [3, 5]
    obs, _ = env.reset(seed=4)
    for a in prefix:
        obs, *_ = env.step(a)
    pv = obs[plain.obs_dim:].reshape(4, 9)
    for a in range(9):
        env.reset(seed=4)
        for a0 in prefix:
            env.step(a0)
        _, _, _, _, info = env.step(a)
        u = env.unwrapped
        assert pv[0, a] == pytest.approx(info["speed_mps"] / u.v_cap_mps, rel=1e-5)
        assert pv[1, a] == pytest.approx(info["time_s"] / 1500.0, rel=1e-5)
        assert pv[2, a] == pytest.approx(info["segment_energy_j"] / (u.e_max_j * info["c_frac"]), rel=1e-5, abs=1e-7)
        assert pv[3, a] * u.v_cap_mps <= info["min_speed_mps"] + 1e-5
    plain_obs, _ = plain.reset(seed=4)
    env_obs, _ = env.reset(seed=4)
    assert np.array_equal(env_obs[:plain.obs_dim], plain_obs)


def test_shield_keeps_every_schedule_on_time_and_drives_the_lowest_safe_level():
    """Beyond the thesis: with the shield no schedule arrives after t_max; each substituted level is the
    lowest one from which full power on the rest of the route still arrives in time (re-simulated)."""
    from trainlib.physics import simulate_trip

    b = np.arange(0.0, 20001.0, 4000.0)
    route = hilly_route()
    p = TrainParams()
    fast = simulate_trip(route, np.full(b.size - 1, 1.6e6), p, boundaries_m=b).arrival_s
    t_max = fast * 1.08                                              # tight: the shield has to act
    env = make_env(route, EnvConfig(t_max_s=t_max, shield=True, mass_sigma=0.05), boundaries_m=b)
    assert isinstance(env, TimeTargetShield)
    plain = TrainPowerEnv(route, EnvConfig(t_max_s=t_max, mass_sigma=0.05), boundaries_m=b)
    n_seg = env.unwrapped.n_segments
    rng = np.random.default_rng(0)
    n_shielded = 0
    for ep in range(15):
        actions = rng.integers(0, 9, n_seg)
        _, info0 = env.reset(seed=ep)
        driven = []
        for a in actions:
            _, _, done, _, info = env.step(int(a))
            driven.append(info["action_driven"])
            n_shielded += info["shielded"]
        assert info["time_s"] <= t_max + 1e-9
        m = info0["mass_kg"]
        for i, (a, d) in enumerate(zip(actions, driven)):
            def arrival(level):
                lv = np.array(driven[:i] + [level] + [8] * (n_seg - i - 1), float) * 200e3
                return simulate_trip(route, lv, p, boundaries_m=b, mass_kg=m).arrival_s
            if d == a:
                continue
            assert d > a and arrival(d) <= t_max + 1e-6 and arrival(d - 1) > t_max
        # with the action preview the shield's shortcut reads the preview's outcomes (one simulation of the
        # segment's levels a step): the same levels are driven
        both = make_env(route, EnvConfig(t_max_s=t_max, shield=True, action_preview=True, mass_sigma=0.05),
                        boundaries_m=b)
        both.reset(seed=ep)
        assert [both.step(int(a))[4]["action_driven"] for a in actions] == driven
    assert n_shielded > 0
    # the unshielded env, same seeds and actions, is late at least once
    late = 0
    for ep in range(15):
        plain.reset(seed=ep)
        for a in np.random.default_rng(ep).integers(0, 9, n_seg):
            _, _, _, _, info = plain.step(int(a))
        late += info["time_s"] > t_max
    assert late > 0
    check_env(env, skip_render_check=True)


def test_fully_wrapped_env_passes_check_env_and_draws_what_the_thesis_env_draws():
    """All four wrappers: check_env passes, the stack is in the documented order, the thesis's features
    lead the observation, and the wrappers draw nothing (same masses and boundaries as the plain env)."""
    b = np.arange(0.0, 20001.0, 4000.0)
    cfg = EnvConfig(t_max_s=1500.0, lookahead="metadata", reward="energy", boundary_noise_m=5.0, mass_sigma=0.05,
                    shield=True, time_slack=True, action_preview=True, energy_scale=2.0)
    env = make_env(hilly_route(), cfg, boundaries_m=b)
    stack, e = [], env
    while e is not e.unwrapped:
        stack.append(type(e))
        e = e.env
    assert stack == [EnergyScale, ActionPreview, TimeSlack, TimeTargetShield]
    assert wrapper_stack(cfg) == [w.__name__ for w in reversed(stack)]
    check_env(env, skip_render_check=True)
    plain = TrainPowerEnv(hilly_route(), cfg, boundaries_m=b)       # the thesis's env ignores the options
    assert env.observation_space.shape == (plain.obs_dim + 1 + 36,)
    for k in range(5):
        o1, i1 = env.reset(seed=11 if k == 0 else None)
        o2, i2 = plain.reset(seed=11 if k == 0 else None)
        assert i1["mass_kg"] == i2["mass_kg"] and np.array_equal(i1["boundaries_m"], i2["boundaries_m"])
        assert np.array_equal(o1[:plain.obs_dim], o2)
    made = gym.make(ENV_ID, route=hilly_route(), config=cfg, boundaries_m=b)      # the registered id composes too
    assert made.observation_space == env.observation_space
    made.reset(seed=0)
    assert "shielded" in made.step(0)[4]


def test_env_config_file_form_round_trips_and_names_bad_keys():
    cfg = EnvConfig.from_dict({"segmentation": "equal", "segment_count": 7, "slope_thresh": 0.003})
    assert cfg.segmentation == SegmentationConfig(strategy="equal", count=7, slope_thresh=0.003)
    d = cfg.to_dict()
    assert (d["segmentation"], d["segment_count"], d["slope_thresh"]) == ("equal", 7, 0.003)
    assert EnvConfig.from_dict(d) == cfg
    assert EnvConfig(segmentation="slope").segmentation.strategy == "slope"     # shorthand for the strategy
    with pytest.raises(ValueError, match=r"f\.toml: unknown key 'env\.segment_lenght_m'"):
        EnvConfig.from_dict({"segment_lenght_m": 1.0}, source="f.toml")
    with pytest.raises(ValueError, match=r"f\.toml: env\.segment_length_m: .*length_m must be positive"):
        EnvConfig.from_dict({"segment_length_m": -1.0}, source="f.toml")
    with pytest.raises(ValueError, match=r"env\.segmentation: .*unknown strategy"):
        EnvConfig.from_dict({"segmentation": "zigzag"}, source="f.toml")
