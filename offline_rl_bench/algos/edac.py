"""EDAC (An et al. 2021, arXiv 2110.01548, sec. 4): SAC-N plus a term that diversifies the
critics' gradients with respect to the action, so that fewer critics suffice (Eq. 5):

    L_ES = eta / (N - 1) * E_(s,a)~D [ sum_(i != j) <g_i, g_j> ],  g_i = grad_a Q_i(s, a) / ||grad_a Q_i(s, a)||

added to the critics' loss. One hook, the critic regulariser: every member evaluates its own copy
of the dataset actions in one batched pass, so one autograd call gives all N action gradients
(kept in the graph: the single backward pass then takes the second-order term).

Defaults: CORL's reproduction (``algorithms/edac.toml``): as SAC-N, with N and eta per task.
DEVIATION: as SAC-N's, the backbone's initialisation instead of the authors' (biases 0.1).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from offline_rl_bench.algos.sacn import SACN, SACNConfig
from offline_rl_bench.core.config import doc
from offline_rl_bench.errors import ConfigError


@dataclass
class EDACConfig(SACNConfig):
    eta: float = doc("Weight eta of the ensemble gradient-diversity term (Eq. 5).")

    def check(self) -> None:
        if self.n_critics < 2:
            raise ConfigError(f"edac: n_critics = {self.n_critics}: the diversity term needs at least 2 critics")


def diversity_loss(critic, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
    """1/(N-1) E_B sum_(i != j) cos(grad_a Q_i, grad_a Q_j) over the N members of ``critic``."""
    n = critic.n_critics
    a = act.expand(n, *act.shape).clone().requires_grad_(True)  # (N, B, A): member i differentiates its own copy
    x = torch.cat([obs.expand(n, *obs.shape), a], dim=-1)
    q = critic.net(x)  # (N, B, 1)
    (g,) = torch.autograd.grad(q.sum(), a, create_graph=True)  # (N, B, A)
    g = g / (g.norm(dim=-1, keepdim=True) + 1e-10)
    g = g.transpose(0, 1)  # (B, N, A)
    cos = g @ g.transpose(1, 2)  # (B, N, N)
    off = cos.sum(dim=(1, 2)) - cos.diagonal(dim1=1, dim2=2).sum(-1)  # drop i == j
    return off.mean() / (n - 1)


class EDAC(SACN):
    name = "edac"
    Config = EDACConfig


    def critic_regulariser(self, batch, ctx, q_data):
        es = diversity_loss(self.critic, batch["obs"], batch["act"])
        return {"critic": self.cfg.eta * es}, {"critic/diversity": es}
