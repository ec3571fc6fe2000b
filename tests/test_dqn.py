"""DQN pieces against independent references; SB3 driving the environment."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch

from trainlib.dqn import QNetwork, ReplayBuffer, halflife_decay, huber, learn_step, soft_update
from trainlib.env import EnvConfig
from trainlib.route import RawRoute, build_route
from trainlib.training import selection_scores


def test_network_shape_and_dropout_only_in_training_mode():
    torch.manual_seed(0)
    net = QNetwork(7, 9, 128, dropout=0.5)
    x = torch.randn(32, 7)
    assert net(x).shape == (32, 9)
    hidden = [m for m in net.net if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in hidden] == [(7, 128), (128, 128), (128, 9)]
    net.eval()
    assert torch.equal(net(x), net(x))
    net.train()
    assert not torch.equal(net(x), net(x))
    # same parameter names with and without dropout: the target is a plain copy
    QNetwork(7, 9, 128, 0.0).load_state_dict(net.state_dict())


def test_halflife_decay_halves_every_half_life():
    n, h = 3000, 8
    t_half = n / h
    k = np.arange(0, n + 1, 375)
    assert np.allclose(halflife_decay(k, 1.0, n, h), 0.5 ** (k / t_half))
    assert halflife_decay(n, 1e-4, n, 2) == pytest.approx(0.25e-4)       # two half-lives over N
    assert halflife_decay(0, 0.7, n, 3) == pytest.approx(0.7)


def test_huber_matches_torch_smooth_l1():
    d = torch.linspace(-4, 4, 81)
    assert torch.allclose(huber(d), torch.nn.functional.huber_loss(d, torch.zeros_like(d), delta=1.0))
    assert huber(torch.tensor([0.5])).item() == pytest.approx(0.125)
    assert huber(torch.tensor([3.0])).item() == pytest.approx(2.5)


def test_soft_update_formula():
    torch.manual_seed(1)
    a, b = QNetwork(3), QNetwork(3)
    before = [p.clone() for p in b.parameters()]
    soft_update(b, a, 0.25)
    for pb, pa, p0 in zip(b.parameters(), a.parameters(), before):
        assert torch.allclose(pb, 0.25 * pa + 0.75 * p0)


def test_replay_buffer_is_a_ring():
    buf = ReplayBuffer(5, 2)
    for i in range(8):
        buf.add([i, i], i % 9, float(i), [i + 1, i + 1], i == 7)
    assert buf.size == 5 and buf.pos == 3
    assert sorted(buf.rewards.tolist()) == [3.0, 4.0, 5.0, 6.0, 7.0]     # the oldest three dropped
    obs, act, rew, nxt, done = buf.sample(np.random.default_rng(0), 5)
    assert sorted(rew.tolist()) == [3.0, 4.0, 5.0, 6.0, 7.0]             # a full batch: no repeats
    assert torch.equal(nxt[:, 0], obs[:, 0] + 1)
    assert done.sum().item() == 1.0
    clone = ReplayBuffer(5, 2)
    clone.load_state_dict(buf.state_dict())
    assert np.array_equal(clone.obs, buf.obs) and clone.pos == buf.pos


def test_learn_step_reduces_td_error_on_a_fixed_target():
    """Terminal transitions: the TD target is r; repeated steps drive Q(s, a) to r."""
    torch.manual_seed(0)
    pol, tgt = QNetwork(2), QNetwork(2)
    opt = torch.optim.Adam(pol.parameters(), lr=1e-2)
    obs = torch.tensor([[0.0, 1.0], [1.0, 0.0]])
    batch = (obs, torch.tensor([2, 5]), torch.tensor([1.0, -0.5]), obs, torch.tensor([1.0, 1.0]))
    losses = [learn_step(pol, tgt, opt, batch, 0.99) for _ in range(300)]
    assert losses[-1] < 1e-4 < losses[0]
    q = pol(obs)
    assert q[0, 2].item() == pytest.approx(1.0, abs=0.02) and q[1, 5].item() == pytest.approx(-0.5, abs=0.02)


def test_selection_scores_match_pandas_centred_window():
    r = np.random.default_rng(3).normal(size=37)
    want = r + pd.Series(r).rolling(10, center=True, min_periods=1).mean().to_numpy()
    assert np.allclose(selection_scores(r, 10), want)
    # the thesis's weights: R_i counts 1 + 1/10 inside a full window, each neighbour 1/10
    e = np.zeros(30)
    e[15] = 1.0
    s = selection_scores(e, 10)
    assert s[15] == pytest.approx(1.1) and s[12] == pytest.approx(0.1)


@pytest.mark.filterwarnings("ignore:.*different from the unwrapped version:UserWarning")
def test_sb3_drives_the_wrapped_env_as_our_rollout_does():
    """Stable-Baselines3 as an independent user of the env: its own env checker passes on the fully
    wrapped env, and the trip its DQN drives through its VecEnv/Monitor machinery pays, step by step,
    the rewards our rollout pays for the same actions (and the same trip when it drives the SB3 policy)."""
    sb3 = pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    from trainlib.env import rollout
    from trainlib.wrappers import make_env

    x = np.linspace(0.0, 12000.0, 25)
    route = build_route(RawRoute("hills", "test", x, 10.0 * np.sin(x / 2000.0)), sigma_m=None)
    b = np.arange(0.0, 12001.0, 2000.0)
    cfg = EnvConfig(t_max_s=1000.0, lookahead="fractional", reward="energy", shield=True, time_slack=True,
                    action_preview=True, energy_scale=1.5)
    env = make_env(route, cfg, boundaries_m=b)
    sb3_check_env(env, warn=False)
    model = sb3.DQN("MlpPolicy", env, learning_starts=50, buffer_size=500, batch_size=32,
                    policy_kwargs={"net_arch": [128, 128]}, seed=0, device="cpu", verbose=0)
    model.learn(total_timesteps=200)
    venv = model.get_env()                           # SB3's DummyVecEnv around a Monitor around our env
    obs = venv.reset()
    actions, rewards, done = [], [], [False]
    while not done[0]:
        a, _ = model.predict(obs, deterministic=True)
        obs, r, done, infos = venv.step(a)
        actions.append(int(a[0]))
        rewards.append(float(r[0]))
    assert len(actions) == b.size - 1
    trip = rollout(make_env(route, cfg, boundaries_m=b), actions)
    ours = [_reward(i, cfg) for i in trip.infos]
    assert rewards == pytest.approx(ours, rel=1e-6, abs=1e-7)         # SB3 stores float32 rewards
    assert infos[0]["episode"]["r"] == pytest.approx(trip.reward, abs=1e-5)   # Monitor rounds to 6 digits
    assert infos[0]["episode"]["l"] == len(actions)
    greedy = rollout(make_env(route, cfg, boundaries_m=b), lambda o: int(model.predict(o, deterministic=True)[0]))
    assert greedy.actions == actions and greedy.reward == trip.reward


def _reward(info, cfg):
    """Eq. (33) of one step from its info, the energy base weighed by energy_scale (independent of the env)."""
    base = 1.0 - cfg.energy_scale * info["segment_energy_j"] / (1.6e6 * cfg.t_max_s * info["c_frac"])
    return info["c_frac"] * (base + info["r_punish"]) + info["r_goal"]


# ---------------------------------------------------------------------------
# learner options beyond the thesis (off by default)
# ---------------------------------------------------------------------------

def test_nstep_returns_of_a_hand_made_episode():
    from trainlib.dqn import NStepAccumulator

    gamma, n = 0.9, 3
    r = np.array([1.0, -2.0, 3.0, 0.5, 4.0])
    T = r.size
    acc = NStepAccumulator(n, gamma)
    got = []
    for t in range(T):
        got += acc.push([t], t, r[t], [t + 1], t == T - 1)
    assert len(got) == T and not acc.pending
    for t, (s0, a0, ret, s_next, done, disc) in enumerate(got):
        k = min(n, T - t)                                  # steps summed before bootstrapping / the end
        assert a0 == t and s0[0] == t
        assert ret == pytest.approx(sum(gamma ** i * r[t + i] for i in range(k)))
        assert s_next[0] == t + k
        assert disc == pytest.approx(gamma ** k)
        assert done == (t + k == T)
    # the first one by hand: 1 + 0.9 (-2) + 0.81 * 3 = 1.63, bootstrapped from s_3 with 0.729
    assert got[0][2] == pytest.approx(1.63) and got[0][5] == pytest.approx(0.729)
    # n = 1 is the plain one-step transition
    one = NStepAccumulator(1, gamma).push([0], 4, 2.5, [1], False)
    assert len(one) == 1 and one[0][1:] == (4, 2.5, [1], False, gamma)
    with pytest.raises(ValueError, match="n must be"):
        NStepAccumulator(0, gamma)


def _linear_net(q_rows):
    """A 'network' whose Q-values on the one-hot state e_i are the row q_rows[i]."""
    q = torch.tensor(q_rows, dtype=torch.float32)
    net = torch.nn.Linear(q.shape[0], q.shape[1], bias=False)
    with torch.no_grad():
        net.weight.copy_(q.T)
    return net


def test_double_dqn_target_by_hand():
    from trainlib.dqn import td_targets

    q_target = [[1.0, 5.0, 2.0], [0.0, -1.0, 3.0]]
    q_policy = [[9.0, 0.0, 1.0], [0.0, 2.0, 1.0]]     # argmax 0 in s'_0, 1 in s'_1
    tgt, pol = _linear_net(q_target), _linear_net(q_policy)
    nxt = torch.eye(2)
    batch = (nxt, torch.tensor([0, 0]), torch.tensor([0.5, -1.0]), nxt, torch.tensor([0.0, 0.0]))
    g = 0.9
    vanilla = td_targets(tgt, batch, g)
    double = td_targets(tgt, batch, g, policy=pol)
    assert vanilla.tolist() == pytest.approx([0.5 + g * 5.0, -1.0 + g * 3.0])     # max of the target rows
    assert double.tolist() == pytest.approx([0.5 + g * 1.0, -1.0 + g * -1.0])     # target at the policy's argmax
    # terminal transitions do not bootstrap; a sixth tensor replaces gamma by gamma^k per transition
    done = batch[:4] + (torch.tensor([1.0, 0.0]), torch.tensor([0.5, 0.25]))
    assert td_targets(tgt, done, g).tolist() == pytest.approx([0.5, -1.0 + 0.25 * 3.0])


def test_learn_step_double_uses_the_double_target():
    """With a zero-output policy network at s the loss is the Huber loss of the hand-made target."""
    tgt = _linear_net([[1.0, 5.0, 2.0], [0.0, -1.0, 3.0]])
    pol = _linear_net([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    with torch.no_grad():
        pol.weight[:, 1] = torch.tensor([0.0, 0.1, 0.0])   # Q_pol(s'_1) argmax = action 1
    obs = torch.zeros(1, 2)                                 # Q_pol(s) = 0 for every action
    nxt = torch.tensor([[0.0, 1.0]])
    batch = (obs, torch.tensor([2]), torch.tensor([0.3]), nxt, torch.tensor([0.0]))
    opt = torch.optim.SGD(pol.parameters(), lr=0.0)
    want_double = 0.3 + 0.9 * -1.0                          # target net's value of the policy's action 1
    want_vanilla = 0.3 + 0.9 * 3.0
    loss_d = learn_step(pol, tgt, opt, batch, 0.9, double=True)
    loss_v = learn_step(pol, tgt, opt, batch, 0.9)
    assert loss_d == pytest.approx(0.5 * want_double ** 2)            # |delta| = 0.6 <= 1: quadratic
    assert loss_v == pytest.approx(abs(want_vanilla) - 0.5)           # |delta| = 3 > 1: linear


def test_replay_buffer_with_discounts_samples_and_round_trips():
    buf = ReplayBuffer(4, 1, discounts=True)
    for i in range(6):
        buf.add([i], 0, float(i), [i + 1], False, discount=0.5 ** (i % 3 + 1))
    obs, _, rew, _, _, disc = buf.sample(np.random.default_rng(1), 4)
    for o, rr, dd in zip(obs[:, 0].tolist(), rew.tolist(), disc.tolist()):
        assert rr == o and dd == pytest.approx(0.5 ** (int(o) % 3 + 1))
    clone = ReplayBuffer(4, 1, discounts=True)
    clone.load_state_dict(buf.state_dict())
    assert np.array_equal(clone.discounts, buf.discounts)
    with pytest.raises(ValueError, match="discount"):
        buf.add([0], 0, 0.0, [1], False)
    assert len(ReplayBuffer(4, 1).sample(np.random.default_rng(0), 0)) == 5     # thesis buffer: 5 tensors


