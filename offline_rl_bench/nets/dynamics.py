"""A probabilistic ensemble of dynamics models (PETS/MBPO/MOPO's model), vectorised.

Each of E members maps a standardised (s, a) to a diagonal Gaussian over (s' - s, r): four
hidden layers of 200 swish units, separate mean and log-variance heads from the last hidden
layer (MOPO's ``separate_mean_var``), log-variance soft-bounded by learned per-output limits
(Chua et al. 2018, appendix A.1: ``logvar = max - softplus(max - logvar)``, then
``min + softplus(logvar - min)``, limits starting at 0.5 and -10). The sizes, the per-layer
weight decays (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4 on ``sum(W^2) / 2``) and the initialisation
(weights truncated-normal with std 1 / (2 sqrt(in)), biases 0) are those of the MOPO authors'
code (tianheyu927/mopo 3d632fc8, ``mopo/models/constructor.py``, ``mopo/models/fc.py``,
``mopo/models/bnn.py``). All E members run as one batched matmul per layer (``EnsembleLinear``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from offline_rl_bench.nets.layers import EnsembleLinear, fp32_head

#: the authors' weight decay per hidden layer (a deeper model repeats the last) and of the output layers
MOPO_HIDDEN_DECAYS = (2.5e-5, 5e-5, 7.5e-5, 7.5e-5)
MOPO_OUTPUT_DECAY = 1e-4


def layer_decays(n_hidden: int) -> tuple[float, ...]:
    """Weight decay of each hidden layer, then of the output layers."""
    hidden = [MOPO_HIDDEN_DECAYS[min(i, len(MOPO_HIDDEN_DECAYS) - 1)] for i in range(n_hidden)]
    return (*hidden, MOPO_OUTPUT_DECAY)


class GaussianEnsembleDynamics(nn.Module):
    """``(s, a) -> (mean, logvar)`` of ``(s' - s, r)`` for every member: ``(E, B, obs_dim + 1)``."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int], ensemble: int, spectral_norm: bool = False):
        super().__init__()
        self.obs_dim, self.act_dim, self.ensemble = obs_dim, act_dim, ensemble
        out = obs_dim + 1
        dims = [obs_dim + act_dim, *hidden]
        # the authors' code normalises the hidden and mean layers (sn=True), never the variance head
        self.hidden = nn.ModuleList(EnsembleLinear(a, b, ensemble, spectral_norm)
                                    for a, b in zip(dims[:-1], dims[1:], strict=True))
        self.mean_head = EnsembleLinear(dims[-1], out, ensemble, spectral_norm)
        self.logvar_head = EnsembleLinear(dims[-1], out, ensemble)
        self.max_logvar = nn.Parameter(torch.full((out,), 0.5))
        self.min_logvar = nn.Parameter(torch.full((out,), -10.0))
        self.weight_decays = layer_decays(len(hidden))
        # the input scaler: mean and std of the training split's (s, a), set by fit_scaler
        self.register_buffer("in_mean", torch.zeros(obs_dim + act_dim))
        self.register_buffer("in_std", torch.ones(obs_dim + act_dim))
        for layer in (*self.hidden, self.mean_head, self.logvar_head):
            with torch.no_grad():
                nn.init.trunc_normal_(layer.weight, std=1 / (2 * math.sqrt(layer.in_dim)),
                                      a=-1 / math.sqrt(layer.in_dim), b=1 / math.sqrt(layer.in_dim))
                layer.bias.zero_()

    @torch.no_grad()
    def fit_scaler(self, obs: torch.Tensor, act: torch.Tensor) -> None:
        x = torch.cat([obs, act], -1)
        self.in_mean.copy_(x.mean(0))
        std = x.std(0)
        self.in_std.copy_(torch.where(std < 1e-12, torch.ones_like(std), std))

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``obs``/``act``: (B, .) shared by all members or (E, B, .) one batch per member."""
        x = (torch.cat([obs, act], -1) - self.in_mean) / self.in_std
        for layer in self.hidden:
            x = F.silu(layer(x))
        mean = fp32_head(self.mean_head, x)
        logvar = fp32_head(self.logvar_head, x)
        logvar = self.max_logvar - F.softplus(self.max_logvar - logvar)
        logvar = self.min_logvar + F.softplus(logvar - self.min_logvar)
        return mean, logvar

    def decay_loss(self) -> torch.Tensor:
        """sum over layers of decay * sum(W^2) / 2 (TensorFlow's l2_loss, as the authors')."""
        layers = [*self.hidden, self.mean_head]
        total = sum(d * 0.5 * (layer.weight ** 2).sum() for d, layer in zip(self.weight_decays, layers, strict=True))
        return total + self.weight_decays[-1] * 0.5 * (self.logvar_head.weight ** 2).sum()

    def nll_loss(self, obs: torch.Tensor, act: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The authors' training loss, with (E, B, .) inputs and targets: per member the mean over
        rows and outputs of (mu - y)^2 exp(-logvar) + logvar, summed over members; plus 0.01 (sum
        max_logvar - sum min_logvar) and the weight decays. Also returns each member's MSE (E,)."""
        mean, logvar = self(obs, act)
        sq = (mean - target) ** 2
        nll = (sq * torch.exp(-logvar) + logvar).mean(dim=(1, 2)).sum()
        loss = nll + 0.01 * (self.max_logvar.sum() - self.min_logvar.sum()) + self.decay_loss()
        return loss, sq.detach().mean(dim=(1, 2))

    @torch.no_grad()
    def mse(self, obs: torch.Tensor, act: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Each member's mean squared error of its mean on (B, .) rows: (E,)."""
        mean, _ = self(obs, act)
        return ((mean - target) ** 2).mean(dim=(1, 2))
