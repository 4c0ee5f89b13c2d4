"""Actors: a tanh-squashed Gaussian (SAC), a plain Gaussian (behaviour models) and a
deterministic tanh actor (TD3, BC)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from offline_rl_bench.nets.layers import MLP

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
_LOG_2PI = math.log(2 * math.pi)


def gaussian_log_prob(x: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """Diagonal Gaussian log-density, summed over the last dim."""
    return (-0.5 * ((x - mean) / log_std.exp()) ** 2 - log_std - 0.5 * _LOG_2PI).sum(-1)


def tanh_log_det(u: torch.Tensor) -> torch.Tensor:
    """log |d tanh(u) / du| summed over the last dim, in the stable form of SAC's appendix C."""
    return (2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))).sum(-1)


class _GaussianHead(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int]):
        super().__init__()
        self.trunk = MLP(obs_dim, 2 * act_dim, hidden)
        self.act_dim = act_dim

    def dist_params(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.trunk(obs).split(self.act_dim, dim=-1)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)


class TanhGaussianActor(_GaussianHead):
    """pi(a|s) = tanh(N(mu(s), sigma(s))), actions in [-1, 1] (Haarnoja et al. 2018)."""

    def forward(self, obs: torch.Tensor, deterministic: bool = False, n: int | None = None):
        """Sample actions with the reparameterisation trick: ``(action, log_prob)``.

        With ``n``, draws n actions per state: shapes ``(n, B, act)`` and ``(n, B)``."""
        mean, log_std = self.dist_params(obs)
        if deterministic:
            return torch.tanh(mean), None
        if n is not None:
            mean, log_std = mean.expand(n, *mean.shape), log_std.expand(n, *log_std.shape)
        u = mean + log_std.exp() * torch.randn_like(mean)
        return torch.tanh(u), gaussian_log_prob(u, mean, log_std) - tanh_log_det(u)

    def log_prob(self, obs: torch.Tensor, act: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
        """log pi(a|s) of given actions (clipped inside (-1, 1) for atanh)."""
        mean, log_std = self.dist_params(obs)
        a = act.clamp(-1.0 + eps, 1.0 - eps)
        u = torch.atanh(a)
        return gaussian_log_prob(u, mean, log_std) - tanh_log_det(u)


class GaussianPolicy(_GaussianHead):
    """An unsquashed diagonal Gaussian; actions are clipped to [-1, 1] only when acting.

    ``tanh_mean=True`` squashes the mean (not the samples) into [-1, 1], as IQL's policy does."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int], tanh_mean: bool = False):
        super().__init__(obs_dim, act_dim, hidden)
        self.tanh_mean = tanh_mean

    def dist_params(self, obs):
        mean, log_std = super().dist_params(obs)
        return (torch.tanh(mean) if self.tanh_mean else mean), log_std

    def forward(self, obs: torch.Tensor, deterministic: bool = False, n: int | None = None):
        mean, log_std = self.dist_params(obs)
        if deterministic:
            return mean.clamp(-1.0, 1.0), None
        if n is not None:
            mean, log_std = mean.expand(n, *mean.shape), log_std.expand(n, *log_std.shape)
        a = mean + log_std.exp() * torch.randn_like(mean)
        return a, gaussian_log_prob(a, mean, log_std)

    def log_prob(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        mean, log_std = self.dist_params(obs)
        return gaussian_log_prob(act, mean, log_std)


class DeterministicActor(nn.Module):
    """a = max_action * tanh(f(s)) (Fujimoto et al. 2018)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int]):
        super().__init__()
        self.net = MLP(obs_dim, act_dim, hidden)

    def forward(self, obs: torch.Tensor, deterministic: bool = True, n: int | None = None):
        return torch.tanh(self.net(obs)), None
