"""A conditional VAE over actions given states (Kingma and Welling 2014; as in BCQ, Fujimoto et
al. 2019, and TD3-CVAE, Rezaeifar et al. 2022): q(z|s,a), p(a|s,z)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from offline_rl_bench.nets.layers import MLP


class CVAE(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, latent_dim: int, hidden: Sequence[int]):
        super().__init__()
        self.encoder = MLP(obs_dim + act_dim, 2 * latent_dim, hidden)
        self.decoder = MLP(obs_dim + latent_dim, act_dim, hidden)
        self.latent_dim = latent_dim

    def encode(self, obs, act):
        mean, log_std = self.encoder(torch.cat([obs, act], -1)).chunk(2, -1)
        return mean, log_std.clamp(-4.0, 15.0)

    def decode(self, obs, z):
        return torch.tanh(self.decoder(torch.cat([obs, z], -1)))

    def loss(self, obs, act, beta: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Negative ELBO: ||a - a_rec||^2 + beta KL(q(z|s,a) || N(0, I)); returns (loss, recon, kl)."""
        mean, log_std = self.encode(obs, act)
        z = mean + log_std.exp() * torch.randn_like(mean)
        recon = ((self.decode(obs, z) - act) ** 2).sum(-1).mean()
        kl = (0.5 * (mean**2 + (2 * log_std).exp() - 1) - log_std).sum(-1).mean()
        return recon + beta * kl, recon, kl

    def forward(self, obs, act) -> torch.Tensor:
        return self.reconstruction_error(obs, act)

    def reconstruction_error(self, obs, act) -> torch.Tensor:
        """||a - dec(s, E[z|s,a])||^2 per row: (..., )."""
        mean, _ = self.encode(obs, act)
        return ((self.decode(obs, mean) - act) ** 2).sum(-1)
