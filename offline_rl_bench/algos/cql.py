"""CQL(H) (Kumar et al. 2020, "Conservative Q-Learning for Offline Reinforcement Learning",
arXiv 2006.04779), on the SAC backbone: one changed hook, the critic regulariser.

Eq. 4 of the paper with the R(mu) = H(mu) regulariser (CQL(H), appendix F):

    min_Q  alpha E_s~D [ log sum_a exp Q(s, a) - E_a~pi_beta Q(s, a) ] + 1/2 E_D (Q - B^pi Q_k)^2

The log-sum-exp over a continuous action space is estimated by importance sampling (appendix F,
"CQL(H) ... variant"): with N actions each from U(-1, 1), pi(.|s) and pi(.|s'),

    log sum_a exp Q(s, a) ~= log [ 1/3N sum_j exp(Q(s, a_j) - log p(a_j)) ]    (+ const)

where p is the density each a_j was drawn from (uniform: (1/2)^|A|). All 3N action sets of a
batch go through the critic ensemble in ONE batched pass.

Lagrange variant (sec. 4 / appendix F, Eq. 30): alpha' >= 0 is tuned so that the penalty stays
near ``target_action_gap``: alpha' <- argmax_alpha' alpha' (penalty - tau).

Defaults: the CORL reproduction (tinkoff-ai/CORL, ``configs/offline/cql/*/*_v2.yaml`` and
``algorithms/offline/cql.py``; ``algorithms/cql.toml`` cites the commits): 3x256 networks,
policy lr 3e-5 (the temperature's too), critic lr 3e-4, alpha 10, 10 actions per set,
temperature 1, automatic entropy, no entropy term in the backup, CORL's actor (trainable log-std
offset starting at -1, clamp [-20, 2], last layer Xavier gain 1e-2), rewards left as they are
except on hopper-medium (1000 / return range). The Lagrange variant's log alpha' starts at 1.0
(alpha' = e), as in CORL.
DEVIATION: CORL initialises the critics orthogonally; here they keep PyTorch's default
initialisation.

The TD term uses the backbone's ``mean((Q - y)^2)`` (CQL code's convention, not the paper's
1/2): in that convention CQL equals BRS with b+ = alpha / 2, b- = -alpha / 2, which is what
``shift/mean`` logs (see ``bench verify cql-brs``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from offline_rl_bench.core.config import doc
from offline_rl_bench.core.sac import SACAgent, SACConfig


@dataclass
class CQLConfig(SACConfig):
    cql_alpha: float = doc("Weight alpha of the CQL penalty (fixed, or the multiplier of alpha' with lagrange).")
    n_actions: int = doc("Actions sampled per set (uniform, pi(.|s), pi(.|s')) for the log-sum-exp.")
    temperature: float = doc("Temperature of the log-sum-exp.")
    lagrange: bool = doc("Tune alpha' by dual gradient ascent toward target_action_gap.")
    target_action_gap: float = doc("tau of the Lagrange variant: the penalty level alpha' aims at.")
    alpha_prime_lr: float = doc("Learning rate of log alpha' (Lagrange variant).")


def sample_action_sets(actor, obs, next_obs, n: int):
    """The 3 sets of ``n`` actions per state and their log densities: (3n, B, A), (3n, B).
    Drawn without gradient: the penalty trains the critic only."""
    with torch.no_grad():
        b, a_dim = obs.shape[0], actor.act_dim
        uni = torch.rand(n, b, a_dim, device=obs.device, dtype=obs.dtype) * 2 - 1
        uni_logp = torch.full((n, b), a_dim * math.log(0.5), device=obs.device, dtype=obs.dtype)
        cur, cur_logp = actor(obs, n=n)
        nxt, nxt_logp = actor(next_obs, n=n)
    return torch.cat([uni, cur, nxt]), torch.cat([uni_logp, cur_logp, nxt_logp])


def cql_logsumexp(q_ood: torch.Tensor, log_density: torch.Tensor, temperature: float) -> torch.Tensor:
    """Importance-sampled ``T log sum_j exp((Q(s, a_j) - log p(a_j)) / T)``: (E, K, B) -> (E, B)."""
    return temperature * torch.logsumexp((q_ood - log_density) / temperature, dim=1)


class CQL(SACAgent):
    name = "cql"
    Config = CQLConfig

    def __init__(self, cfg: CQLConfig, obs_dim: int, act_dim: int):
        super().__init__(cfg, obs_dim, act_dim)
        self.log_alpha_prime = torch.nn.Parameter(torch.tensor(1.0))  # CORL: Scalar(1.0), alpha' = e

    def extra_owners(self):
        return {"alpha_prime": ([self.log_alpha_prime], self.cfg.alpha_prime_lr)} if self.cfg.lagrange else {}

    def critic_regulariser(self, batch, ctx, q_data):
        acts, logp = sample_action_sets(self.actor, batch["obs"], batch["next_obs"], self.cfg.n_actions)
        q_ood = self.critic(batch["obs"], acts)  # (E, 3N, B): one batched pass
        lse = cql_logsumexp(q_ood, logp, self.cfg.temperature)  # (E, B)
        gap = lse.mean(-1) - q_data.mean(-1)  # (E,) E_s[logsumexp] - E_D[Q]
        weight = gap.new_full((), self.cfg.cql_alpha)  # on the device, no host-to-device copy
        losses = {}
        if self.cfg.lagrange:
            alpha_prime = self.log_alpha_prime.exp().clamp(0.0, 1e6)
            weight = weight * alpha_prime.detach()
            # alpha' ascends on alpha' (penalty - tau): as a loss, its negative (Eq. 30)
            losses["alpha_prime"] = -(alpha_prime * self.cfg.cql_alpha * (gap.detach() - self.cfg.target_action_gap)).mean()
            penalty = (weight * (gap - self.cfg.target_action_gap)).sum()
        else:
            penalty = (weight * gap).sum()
        losses["critic"] = penalty
        shift = weight / 2  # the equivalent constant shift b+ = -b- in the mean((Q-y)^2) convention
        return losses, {"critic/cql_penalty": penalty, "critic/cql_gap": gap.mean(), "cql/alpha": weight,
                        "q/ood_mean": q_ood.mean(), "shift/mean": shift, "shift/std": torch.zeros_like(shift)}
