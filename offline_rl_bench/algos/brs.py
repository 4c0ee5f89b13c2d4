"""BRS: Bi-direction Reward Shifting (PBRS paper, sec. 4.1), on the SAC backbone.

Two changed hooks. For dataset transitions the Bellman target is shifted up (Eq. 3):

    T_in Q_k(s, a) = r(s, a) + b+ + gamma E_a'~pi Q_k(s', a')

and for out-of-distribution actions a ~ pi(.|s) at dataset states the target is the current
Q-value shifted down (Eq. 4, with b- < 0):

    T_ood Q_k(s, a) = sg[Q_k(s, a)] + b-

combined in the critic loss as in Eq. 9:

    L(Q) = E_s~D, a~pi [(Q(s, a) - (sg[Q_k(s, a)] + b-))^2] + E_D [(Q(s, a) - (r + b+ + gamma Q_k(s', a')))^2]

``sg`` is the detached *online* critic (sec. 4.3 needs that for the link to CQL). The OOD
actions, ``ood_actions``:

- ``"policy"`` (the paper's practical algorithm, sec. 4.4): ``n_ood_actions`` samples
  a ~ pi(.|s) per state, averaged with equal weights;
- ``"cql"`` (the special case of sec. 4.3): CQL(H)'s own proposal, ``n_ood_actions`` actions
  each from U(-1, 1), pi(.|s) and pi(.|s'), each squared error weighted by the detached softmax
  weights w_j = softmax_j((sg[Q(s, a_j)] - log p(a_j)) / T) that CQL's importance-sampled
  log-sum-exp induces (T = ``ood_temperature``). With b+ = alpha/2, b- = -alpha/2 (this suite's
  mean((Q - y)^2) convention) the critic gradient is then CQL(H)'s exactly: ``bench verify
  cql-brs`` checks that on the two agents' own ``update()``.

``shift()`` is the one place that says what b+ and b- are, so PBRS overrides only it.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from offline_rl_bench.algos.cql import sample_action_sets
from offline_rl_bench.core.config import doc
from offline_rl_bench.core.sac import SACAgent, SACConfig
from offline_rl_bench.errors import ConfigError

OOD_ACTIONS = ("policy", "cql")


@dataclass
class BRSConfig(SACConfig):
    b_plus: float = doc("b+ > 0, added to the reward of dataset transitions (Eq. 3).")
    b_minus: float = doc("b- < 0, added to sg[Q] for policy actions (Eq. 4).")
    n_ood_actions: int = doc("Actions per state for the OOD term of Eq. 9 (per set with ood_actions = cql).")
    ood_actions: str = doc("policy: a ~ pi(.|s), equal weights (Eq. 9); cql: CQL(H)'s 3 sets, softmax weights (sec. 4.3).")
    ood_temperature: float = doc("T of the softmax weights with ood_actions = cql (CQL's temperature).")


def ood_loss(q_ood: torch.Tensor, q_ood_target: torch.Tensor, b_minus, weights: torch.Tensor | None = None):
    """sum over critics of E_s E_a [(Q(s,a) - (Q_target(s,a) + b-))^2]; q: (E, K, B), b-: scalar or (B,).

    With ``weights`` (K, B) or (E, K, B) summing to 1 over K, the K samples of a state are
    weighted instead of averaged (importance-corrected, as sec. 4.3 needs for CQL)."""
    err = (q_ood - (q_ood_target + b_minus)) ** 2  # (E, K, B)
    per_state = err.mean(1) if weights is None else (weights * err).sum(1)  # (E, B)
    return per_state.mean(-1).sum()


class BRS(SACAgent):
    name = "brs"
    Config = BRSConfig

    def __init__(self, cfg: BRSConfig, obs_dim: int, act_dim: int):
        if cfg.ood_actions not in OOD_ACTIONS:
            raise ConfigError(f"{self.name}: ood_actions = '{cfg.ood_actions}' is unknown; choose policy or cql")
        super().__init__(cfg, obs_dim, act_dim)

    def shift(self, batch) -> tuple[torch.Tensor, torch.Tensor, dict]:
        """(b+, b-, metrics) for the batch's states, each (B,): constants for BRS."""
        b = batch["obs"].shape[0]
        ones = torch.ones(b, device=batch["obs"].device)
        return self.cfg.b_plus * ones, self.cfg.b_minus * ones, {}

    def prepare(self, batch):
        b_plus, b_minus, m = self.shift(batch)  # once a step, used by both terms of Eq. 9
        return {"b_plus": b_plus, "b_minus": b_minus, "shift_metrics": m}

    def critic_target(self, batch, ctx):
        y, m = super().critic_target(batch, ctx)
        return y + ctx["b_plus"], m  # Eq. 3

    def critic_regulariser(self, batch, ctx, q_data):
        weights = None
        if self.cfg.ood_actions == "cql":  # sec. 4.3: CQL(H)'s proposal and its softmax weights
            a_ood, logp = sample_action_sets(self.actor, batch["obs"], batch["next_obs"], self.cfg.n_ood_actions)
            q_ood = self.critic(batch["obs"], a_ood)  # (E, 3K, B)
            weights = torch.softmax((q_ood.detach() - logp) / self.cfg.ood_temperature, dim=1)
        else:
            with torch.no_grad():
                a_ood, _ = self.actor(batch["obs"], n=self.cfg.n_ood_actions)  # (K, B, A), a ~ pi
            q_ood = self.critic(batch["obs"], a_ood)  # (E, K, B)
        loss = ood_loss(q_ood, q_ood.detach(), ctx["b_minus"], weights)  # Eq. 4 in Eq. 9
        b_plus = ctx["b_plus"]
        return {"critic": loss}, {"critic/ood_loss": loss, "q/ood_mean": q_ood.mean(), "shift/mean": b_plus.mean(),
                                  "shift/std": b_plus.std(unbiased=False), **ctx["shift_metrics"]}
