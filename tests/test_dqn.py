"""DQN pieces against independent references; SB3's DQN on the environment."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch

from trainlib.dqn import QNetwork, ReplayBuffer, halflife_decay, huber, learn_step, soft_update
from trainlib.env import EnvConfig, TrainPowerEnv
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


def test_sb3_dqn_trains_on_the_env():
    sb3 = pytest.importorskip("stable_baselines3")
    x = np.linspace(0.0, 12000.0, 25)
    route = build_route(RawRoute("hills", "test", x, 10.0 * np.sin(x / 2000.0)), sigma_m=None)
    env = TrainPowerEnv(route, EnvConfig(t_max_s=1000.0, lookahead="fractional", reward="energy"),
                        boundaries_m=np.arange(0.0, 12001.0, 2000.0))
    model = sb3.DQN("MlpPolicy", env, learning_starts=50, buffer_size=500, batch_size=32,
                    policy_kwargs={"net_arch": [128, 128]}, seed=0, device="cpu", verbose=0)
    model.learn(total_timesteps=200)
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert env.action_space.contains(int(action))
    assert model.num_timesteps == 200
