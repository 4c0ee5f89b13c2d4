"""ReBRAC (Tarasov et al. 2023, "Revisiting the Minimalist Approach to Offline Reinforcement
Learning", arXiv 2305.09836): TD3+BC with the design choices that make it strong, on the TD3
backbone (sec. 3):

- BC penalties in both losses: the actor minimises
  E[ beta_actor ||pi(s) - a||^2 - lambda min_i Q_i(s, pi(s)) ],  lambda = 1 / sg(E|Q|);
  the critic's target subtracts  beta_critic ||a' - a'_data||^2  at the next state (Eq. 2-3),
  a' the target actor's smoothed action, a'_data the dataset's next action;
- LayerNorm after every hidden layer of the critics; 3 hidden layers; batch 1024; lr 1e-3.

Defaults: CORL's (tinkoff-ai/CORL configs/offline/rebrac/*_v2.yaml and algorithms/offline/rebrac.py;
``algorithms/rebrac.toml`` cites them), the BC coefficients per task.
DEVIATION: CORL initialises hidden biases to 0.1 and the output layers uniformly in +-1e-3
(actor) and +-3e-3 (critics); here the backbone's initialisation. The actor and critic losses
share one backward pass from the same pre-step parameters (CORL steps the actor against the
updated critic). At an episode's last transition the dataset has no next action; the
transition's own action stands in for a'_data (it matters only after a timeout, since terminals
do not bootstrap).
"""

from __future__ import annotations

from dataclasses import dataclass

from offline_rl_bench.core.config import doc
from offline_rl_bench.core.td3 import TD3Agent, TD3Config
from offline_rl_bench.nets import EnsembleCritic


@dataclass
class ReBRACConfig(TD3Config):
    actor_bc_coef: float = doc("beta_actor: weight of ||pi(s) - a||^2 in the actor loss.")
    critic_bc_coef: float = doc("beta_critic: weight of ||a' - a'_data||^2 subtracted from the target.")
    critic_layer_norm: bool = doc("LayerNorm after each hidden layer of the critics.")
    normalize_q: bool = doc("Scale the actor's Q term by lambda = 1 / E|Q| (detached).")


class ReBRAC(TD3Agent):
    name = "rebrac"
    Config = ReBRACConfig
    needs_next_actions = True

    def make_critic(self, obs_dim: int, act_dim: int) -> EnsembleCritic:
        return EnsembleCritic(obs_dim, act_dim, self.cfg.hidden, self.cfg.n_critics,
                              layer_norm=self.cfg.critic_layer_norm)

    def next_value(self, batch, next_act):
        v, m = super().next_value(batch, next_act)
        penalty = ((next_act - batch["next_act"]) ** 2).sum(-1)  # (B,)
        return v - self.cfg.critic_bc_coef * penalty, {**m, "critic/bc_penalty": penalty.mean()}

    def actor_objective(self, batch, ctx, pi_act):
        q = self.critic(batch["obs"], pi_act, detach_params=True).min(0).values  # (B,)
        lmbda = 1.0 / q.abs().mean().detach() if self.cfg.normalize_q else 1.0
        bc = ((pi_act - batch["act"]) ** 2).sum(-1)  # (B,)
        loss = (self.cfg.actor_bc_coef * bc - lmbda * q).mean()
        return loss, {"actor/q_pi": q.mean(), "actor/bc_mse": bc.mean()}
