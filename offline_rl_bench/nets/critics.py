"""Q and V networks."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from offline_rl_bench.nets.layers import MLP, EnsembleMLP


class EnsembleCritic(nn.Module):
    """E Q-functions in one module: ``Q(s, a) -> (E, B)``.

    ``obs`` and ``act`` are ``(B, d)``; extra leading dims are flattened, so
    ``(K, B, d)`` sampled actions give ``(E, K, B)`` values in one pass.
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int], n_critics: int = 2,
                 layer_norm: bool = False, dropout: float = 0.0, spectral_norm: bool = False):
        super().__init__()
        self.net = EnsembleMLP(obs_dim + act_dim, 1, hidden, n_critics, layer_norm=layer_norm, dropout=dropout,
                               spectral_norm=spectral_norm)
        self.n_critics = n_critics

    def forward(self, obs: torch.Tensor, act: torch.Tensor, detach_params: bool = False,
                members: slice | None = None) -> torch.Tensor:
        lead = act.shape[:-1]
        if obs.shape[:-1] != lead:
            obs = obs.expand(*lead, obs.shape[-1])
        x = torch.cat([obs, act], dim=-1).reshape(-1, obs.shape[-1] + act.shape[-1])
        q = self.net(x, detach_params, members)  # (E', prod(lead), 1)
        return q.view(q.shape[0], *lead)

    def mc_moments(self, obs: torch.Tensor, act: torch.Tensor, n: int, detach_params: bool = False):
        """Mean and (unbiased) variance over ``n`` dropout passes, each ``(E, *lead)``: the ``n``
        passes run as one batch of ``n`` copies (UWAC's ``multiple``)."""
        q = self(obs.expand(n, *obs.shape) if obs.shape[:-1] == act.shape[:-1] else obs, act.expand(n, *act.shape),
                 detach_params)  # (E, n, *lead)
        return q.mean(1), q.var(1)


class ValueNet(nn.Module):
    """V(s) -> (B,)."""

    def __init__(self, obs_dim: int, hidden: Sequence[int]):
        super().__init__()
        self.net = MLP(obs_dim, 1, hidden)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs).squeeze(-1)
