"""DQN building blocks (thesis 2.4): Q-network, ring replay buffer, decay schedules, one learning step.

The training loop that strings them together, top to bottom, is
:func:`trainlib.training.train` (CleanRL style).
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
        self.net = nn.Sequential(nn.Linear(n_obs, hidden), nn.ReLU(), nn.Dropout(dropout),
                                 nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, n_actions))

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
    """

    def __init__(self, capacity: int, n_obs: int):
        self.capacity = int(capacity)
        self.obs = np.zeros((capacity, n_obs), np.float32)
        self.next_obs = np.zeros((capacity, n_obs), np.float32)
        self.actions = np.zeros(capacity, np.int64)
        self.rewards = np.zeros(capacity, np.float32)
        self.dones = np.zeros(capacity, np.float32)
        self.pos = 0
        self.size = 0

    def add(self, obs, action: int, reward: float, next_obs, done: bool) -> None:
        i = self.pos
        self.obs[i] = obs
        self.next_obs[i] = next_obs
        self.actions[i] = action
        self.rewards[i] = reward
        self.dones[i] = float(done)
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, rng: np.random.Generator, batch_size: int):
        idx = rng.choice(self.size, size=batch_size, replace=False)
        return (torch.from_numpy(self.obs[idx]), torch.from_numpy(self.actions[idx]),
                torch.from_numpy(self.rewards[idx]), torch.from_numpy(self.next_obs[idx]),
                torch.from_numpy(self.dones[idx]))

    def state_dict(self) -> dict:
        n = self.size
        return {"obs": torch.from_numpy(self.obs.copy()), "next_obs": torch.from_numpy(self.next_obs.copy()),
                "actions": torch.from_numpy(self.actions.copy()), "rewards": torch.from_numpy(self.rewards.copy()),
                "dones": torch.from_numpy(self.dones.copy()), "pos": self.pos, "size": n}

    def load_state_dict(self, d: dict) -> None:
        for name in ("obs", "next_obs", "actions", "rewards", "dones"):
            getattr(self, name)[...] = d[name].numpy()
        self.pos = int(d["pos"])
        self.size = int(d["size"])


def huber(delta: torch.Tensor) -> torch.Tensor:
    """Mean Huber loss of TD errors: 0.5 d^2 for |d| <= 1, |d| - 0.5 otherwise (thesis Eqs. 28-29)."""
    a = delta.abs()
    return torch.where(a <= 1.0, 0.5 * delta * delta, a - 0.5).mean()


def learn_step(policy: QNetwork, target: QNetwork, optimizer: torch.optim.Optimizer, batch, gamma: float) -> float:
    """One gradient step on a replay batch; returns the loss (thesis Eqs. 26-29).

    ``delta = Q(s, a) - (r + gamma (1 - done) max_a' Q_target(s', a'))``.
    """
    obs, actions, rewards, next_obs, dones = batch
    with torch.no_grad():
        q_next = target(next_obs).amax(dim=1)
        td_target = rewards + gamma * (1.0 - dones) * q_next                  # thesis Eq. (26)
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
