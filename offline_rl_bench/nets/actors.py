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


#: Actor parameterisations. ``default``: log-std is the trunk's raw output clamped to [-5, 2].
#: ``corl``: CORL's CQL actor (tinkoff-ai/CORL algorithms/offline/cql.py, TanhGaussianPolicy):
#: log_std = m * raw + b with a trainable multiplier m (starts at 1) and offset b (starts at -1),
#: clamped to [-20, 2]; the last layer Xavier-uniform with gain 1e-2 and zero bias, so the policy
#: starts near mean 0 and std exp(-1) = 0.37.
ACTOR_STYLES = ("default", "corl")


class _GaussianHead(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int], style: str = "default",
                 state_independent_std: bool = False):
        super().__init__()
        if style not in ACTOR_STYLES:
            raise ValueError(f"actor style '{style}' is unknown; choose one of {', '.join(ACTOR_STYLES)}")
        self.state_independent_std = state_independent_std
        self.trunk = MLP(obs_dim, act_dim if state_independent_std else 2 * act_dim, hidden)
        self.act_dim, self.style = act_dim, style
        self.log_std_min = -20.0 if style == "corl" else LOG_STD_MIN
        if state_independent_std:  # IQL (CORL iql.py GaussianPolicy): one log-std per action dim, starts at 0
            self.log_std = nn.Parameter(torch.zeros(act_dim))
            self.log_std_min = -20.0
        if style == "corl":
            self.log_std_multiplier = nn.Parameter(torch.tensor(1.0))
            self.log_std_offset = nn.Parameter(torch.tensor(-1.0))
            last = self.trunk.net[-1]
            nn.init.xavier_uniform_(last.weight, gain=1e-2)
            nn.init.zeros_(last.bias)

    def dist_params(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.trunk(obs)
        if self.state_independent_std:
            mean, log_std = out, self.log_std.expand_as(out)
        else:
            mean, log_std = out.split(self.act_dim, dim=-1)
        if self.style == "corl":
            log_std = self.log_std_multiplier * log_std + self.log_std_offset
        return mean, log_std.clamp(self.log_std_min, LOG_STD_MAX)


class TanhGaussianActor(_GaussianHead):
    """pi(a|s) = tanh(N(mu(s), sigma(s))), actions in [-1, 1] (Haarnoja et al. 2018)."""

    def forward(self, obs: torch.Tensor, deterministic: bool = False, n: int | None = None,
                eps: torch.Tensor | None = None):
        """Sample actions with the reparameterisation trick: ``(action, log_prob)``.

        With ``n``, draws n actions per state: shapes ``(n, B, act)`` and ``(n, B)``. ``eps``: the
        standard-normal draws to use (drawn here when None)."""
        mean, log_std = self.dist_params(obs)
        if deterministic:
            return torch.tanh(mean), None
        if n is not None:
            mean, log_std = mean.expand(n, *mean.shape), log_std.expand(n, *log_std.shape)
        u = mean + log_std.exp() * (torch.randn_like(mean) if eps is None else eps)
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

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int], tanh_mean: bool = False,
                 state_independent_std: bool = False):
        super().__init__(obs_dim, act_dim, hidden, state_independent_std=state_independent_std)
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
