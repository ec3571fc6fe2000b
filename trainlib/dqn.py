"""DQN building blocks (thesis 2.4): Q-network, ring replay buffer, decay schedules, one learning step.

The training loop that strings them together (with :func:`epsilon_greedy` and
:func:`store_transition`), top to bottom, is :func:`trainlib.training.train` (CleanRL style).
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn


class QNetwork(nn.Module):
    """Fully connected Q-network: in -> 128 -> 128 -> 9 with ReLU (thesis 2.4, Fig. 6).

    ``dropout > 0`` puts a dropout layer between the two hidden layers (thesis 3.9;
    used on the policy network only).
    """

    def __init__(self, n_obs: int, n_actions: int = 9, hidden: int = 128, dropout: float = 0.0):
        super().__init__()
        # the dropout layer is always present (identity at p = 0) so that policy and
        # target networks share parameter names and the target can be a plain copy
        self.net = nn.Sequential(nn.Linear(n_obs, hidden), nn.ReLU(), nn.Dropout(dropout), nn.Linear(hidden, hidden),
                                 nn.ReLU(), nn.Linear(hidden, n_actions))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


def halflife_decay(k, max_value: float, n_episodes: int, halflives: float):
    """``max_value * 2^(-k / t_half)`` with ``t_half = N / halflives`` (thesis Eqs. 24-25, 30-31)."""
    if halflives == 0:
        return max_value * np.ones_like(np.asarray(k, float))
    t_half = n_episodes / halflives
    return max_value * np.power(2.0, -np.asarray(k, float) / t_half)


class ReplayBuffer:
    """Ring buffer of transitions (s, a, r, s', done) in numpy arrays (thesis 2.4, replay buffer).

    Once full, each new transition overwrites the oldest.  ``sample`` draws a batch
    uniformly (with replacement across draws, without within a batch) from a numpy Generator.

    ``discounts=True`` also stores a per-transition bootstrap discount (gamma^k of an n-step
    transition, :class:`NStepAccumulator`); ``sample`` then returns it as a sixth tensor.
    """

    def __init__(self, capacity: int, n_obs: int, discounts: bool = False):
        self.capacity = int(capacity)
        self.discounts = np.zeros(capacity, np.float32) if discounts else None
        self.obs = np.zeros((capacity, n_obs), np.float32)
        self.next_obs = np.zeros((capacity, n_obs), np.float32)
        self.actions = np.zeros(capacity, np.int64)
        self.rewards = np.zeros(capacity, np.float32)
        self.dones = np.zeros(capacity, np.float32)
        self.pos = 0
        self.size = 0

    def add(self, obs, action: int, reward: float, next_obs, done: bool, discount: float | None = None) -> None:
        i = self.pos
        if self.discounts is not None:
            if discount is None:
                raise ValueError("ReplayBuffer.add: this buffer stores discounts; pass discount=gamma^k")
            self.discounts[i] = discount
        self.obs[i] = obs
        self.next_obs[i] = next_obs
        self.actions[i] = action
        self.rewards[i] = reward
        self.dones[i] = float(done)
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, rng: np.random.Generator, batch_size: int):
        idx = rng.choice(self.size, size=batch_size, replace=False)
        batch = (torch.from_numpy(self.obs[idx]), torch.from_numpy(self.actions[idx]),
                 torch.from_numpy(self.rewards[idx]), torch.from_numpy(self.next_obs[idx]),
                 torch.from_numpy(self.dones[idx]))
        if self.discounts is not None:
            batch += (torch.from_numpy(self.discounts[idx]),)
        return batch

    def state_dict(self) -> dict:
        n = self.size
        return {"obs": torch.from_numpy(self.obs.copy()), "next_obs": torch.from_numpy(self.next_obs.copy()),
                "actions": torch.from_numpy(self.actions.copy()), "rewards": torch.from_numpy(self.rewards.copy()),
                "dones": torch.from_numpy(self.dones.copy()), "pos": self.pos, "size": n,
                **({} if self.discounts is None else {"discounts": torch.from_numpy(self.discounts.copy())})}

    def load_state_dict(self, d: dict) -> None:
        for name in ("obs", "next_obs", "actions", "rewards", "dones"):
            getattr(self, name)[...] = d[name].numpy()
        if self.discounts is not None:
            self.discounts[...] = d["discounts"].numpy()
        self.pos = int(d["pos"])
        self.size = int(d["size"])


def huber(delta: torch.Tensor) -> torch.Tensor:
    """Mean Huber loss of TD errors: 0.5 d^2 for |d| <= 1, |d| - 0.5 otherwise (thesis Eqs. 28-29)."""
    a = delta.abs()
    return torch.where(a <= 1.0, 0.5 * delta * delta, a - 0.5).mean()


class NStepAccumulator:
    """n-step returns (Sutton & Barto 7.1; Rainbow, Hessel et al. 2018) for one episode at a time.

    ``push(s, a, r, s', done)`` returns the finished transitions
    ``(s_t, a_t, sum_{i<k} gamma^i r_{t+i}, s_{t+k}, done, gamma^k)`` with k = n, or fewer at
    the episode end (all pending ones are flushed when ``done``).  n = 1 gives the
    one-step transition with discount gamma.
    """

    def __init__(self, n: int, gamma: float):
        if not (isinstance(n, int) and n >= 1):
            raise ValueError(f"NStepAccumulator: n must be a positive integer, got {n!r}")
        self.n, self.gamma = n, float(gamma)
        self.pending: list[tuple] = []

    def _head(self, next_obs, done: bool) -> tuple:
        g, ret = 1.0, 0.0
        for (_, _, r) in self.pending:
            ret += g * r
            g *= self.gamma
        s0, a0, _ = self.pending[0]
        return (s0, a0, ret, next_obs, done, g)

    def push(self, obs, action: int, reward: float, next_obs, done: bool) -> list[tuple]:
        self.pending.append((np.array(obs, np.float32), int(action), float(reward)))
        out = []
        if len(self.pending) == self.n:
            out.append(self._head(next_obs, done))
            self.pending.pop(0)
        if done:
            while self.pending:
                out.append(self._head(next_obs, True))
                self.pending.pop(0)
        return out


def td_targets(target: QNetwork, batch, gamma: float, policy: QNetwork | None = None) -> torch.Tensor:
    """Bootstrapped targets ``r + gamma_k (1 - done) Q_target(s', a*)`` (thesis Eq. 26).

    ``a* = argmax_a' Q_target(s', a')`` (thesis, vanilla DQN), or, when ``policy`` is
    given, ``a* = argmax_a' Q_policy(s', a')`` (Double DQN, van Hasselt et al. 2016).
    ``gamma_k`` is the batch's sixth tensor (n-step discounts gamma^k) if present, else ``gamma``.
    """
    rewards, next_obs, dones = batch[2], batch[3], batch[4]
    with torch.no_grad():
        q_t = target(next_obs)
        if policy is None:
            q_next = q_t.amax(dim=1)
        else:
            a_star = policy(next_obs).argmax(dim=1, keepdim=True)
            q_next = q_t.gather(1, a_star).squeeze(1)
        disc = batch[5] if len(batch) > 5 else gamma
        return rewards + disc * (1.0 - dones) * q_next


def learn_step(policy: QNetwork, target: QNetwork, optimizer: torch.optim.Optimizer, batch, gamma: float,
               double: bool = False) -> float:
    """One gradient step on a replay batch; returns the loss (thesis Eqs. 26-29).

    ``delta = Q(s, a) - (r + gamma (1 - done) max_a' Q_target(s', a'))``; ``double=True`` uses the
    Double-DQN target, a 6-tensor batch its n-step discounts (:func:`td_targets`).
    """
    obs, actions = batch[0], batch[1]
    td_target = td_targets(target, batch, gamma, policy if double else None)   # thesis Eq. (26)
    q = policy(obs).gather(1, actions[:, None]).squeeze(1)
    # thesis Eqs. (27)-(29): torch's fused huber_loss with delta 1 equals huber(q - td_target) (tested)
    loss = nn.functional.huber_loss(q, td_target, delta=1.0)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return loss.item()


@torch.no_grad()
def soft_update(target: nn.Module, policy: nn.Module, tau: float) -> None:
    """theta' <- tau theta + (1 - tau) theta' (thesis Eq. 23)."""
    for tp, pp in zip(target.parameters(), policy.parameters()):
        tp.mul_(1.0 - tau).add_(pp, alpha=tau)


@torch.no_grad()
def greedy_action(policy: QNetwork, obs: np.ndarray) -> int:
    """argmax_a Q(s, a) for one observation."""
    return int(policy(torch.from_numpy(np.asarray(obs, np.float32))[None, :]).argmax(dim=1).item())


def epsilon_greedy(policy: QNetwork, obs: np.ndarray, eps: float, rng: np.random.Generator, n_actions: int,
                   eval_mode: bool = False) -> int:
    """A uniformly random level with probability eps, else the greedy one (thesis 2.4, Eq. 24).

    Draws ``rng.random()`` once, and ``rng.integers(n_actions)`` when exploring (the order of a
    recorded history).  ``eval_mode`` switches dropout off for the greedy choice (thesis 3.9).
    """
    if rng.random() < eps:
        return int(rng.integers(n_actions))
    if not eval_mode:
        return greedy_action(policy, obs)
    policy.eval()
    try:
        return greedy_action(policy, obs)
    finally:
        policy.train()


def store_transition(buffer: ReplayBuffer, nstep: NStepAccumulator | None, obs, action: int, reward: float,
                     next_obs, done: bool) -> None:
    """Put one transition into ``buffer``: as it is, or through ``nstep`` as n-step returns with gamma^k."""
    if nstep is None:
        buffer.add(obs, action, reward, next_obs, done)
        return
    for s, a, ret, s_next, d, discount in nstep.push(obs, action, reward, next_obs, done):
        buffer.add(s, a, ret, s_next, d, discount=discount)
