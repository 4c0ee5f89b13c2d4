"""IQL: Implicit Q-Learning (Kostrikov, Nair and Levine 2022, arXiv 2110.06169).

Its own update order on the shared Agent machinery (no SAC/TD3 hooks fit): an expectile value
function, a TD critic bootstrapped from V, and advantage-weighted regression for the actor.

    L_V(psi)   = E_D [ L2^tau( min_i Q'_i(s, a) - V(s) ) ],  L2^tau(u) = |tau - 1(u < 0)| u^2   (Eq. 5)
    L_Q(theta) = E_D [ (r + gamma V(s') - Q(s, a))^2 ]                                           (Eq. 6)
    L_pi(phi)  = -E_D [ min(exp(beta (Q'(s, a) - V(s))), 100) log pi(a|s) ]                     (Eq. 7)

Defaults (paper appendix B, locomotion): tau (``expectile``) 0.7, beta (``temperature``) 3.0,
weights clipped at 100, target rate 0.005, lr 3e-4, 2x256 networks, rewards scaled by
1000 / return range. The policy is a Gaussian with tanh-squashed mean, evaluated at its mean.

DEVIATION: the three losses use the same pre-step parameters and share one backward pass (the
official code updates V, then the actor, then Q, in sequence); the actor's learning rate is
constant (the official code decays it with a cosine schedule); the log-std is state-dependent.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from offline_rl_bench.core.agent import Agent, make_target, soft_update
from offline_rl_bench.core.config import CommonConfig, doc
from offline_rl_bench.nets import EnsembleCritic, GaussianPolicy, ValueNet


@dataclass
class IQLConfig(CommonConfig):
    gamma: float = doc("Discount factor.")
    tau: float = doc("Polyak rate of the target critics.")
    actor_lr: float = doc("Actor learning rate (Adam).")
    critic_lr: float = doc("Critic learning rate (Adam).")
    value_lr: float = doc("Value-function learning rate (Adam).")
    n_critics: int = doc("Number of Q-functions; V regresses on their minimum.")
    expectile: float = doc("Expectile tau of the value loss (Eq. 5); 0.7 for locomotion.")
    temperature: float = doc("Inverse temperature beta of the advantage weights (Eq. 7); 3.0 for locomotion.")
    max_weight: float = doc("Clip of the advantage weights exp(beta A).")


def expectile_loss(diff: torch.Tensor, expectile: float) -> torch.Tensor:
    """L2^tau(u) = |tau - 1(u < 0)| u^2, averaged."""
    weight = torch.where(diff < 0, 1.0 - expectile, expectile)
    return (weight * diff**2).mean()


class IQL(Agent):
    name = "iql"
    Config = IQLConfig

    def __init__(self, cfg: IQLConfig, obs_dim: int, act_dim: int):
        super().__init__(cfg, obs_dim, act_dim)
        self.actor = GaussianPolicy(obs_dim, act_dim, cfg.hidden, tanh_mean=True)
        self.critic = EnsembleCritic(obs_dim, act_dim, cfg.hidden, cfg.n_critics)
        self.critic_targ = make_target(self.critic)
        self.value = ValueNet(obs_dim, cfg.hidden)

    def owners(self):
        return {"actor": (list(self.actor.parameters()), self.cfg.actor_lr),
                "critic": (list(self.critic.parameters()), self.cfg.critic_lr),
                "value": (list(self.value.parameters()), self.cfg.value_lr)}

    def losses(self, batch):
        obs, act = batch["obs"], batch["act"]
        with torch.no_grad():
            q_targ = self.critic_targ(obs, act).min(0).values  # (B,)
            y = batch["rew"] + self.cfg.gamma * (1.0 - batch["done"]) * self.value(batch["next_obs"])
        v = self.value(obs)
        v_loss = expectile_loss(q_targ - v, self.cfg.expectile)  # Eq. 5
        q = self.critic(obs, act)  # (E, B)
        q_loss = ((q - y) ** 2).mean(-1).sum()  # Eq. 6, each critic
        adv = q_targ - v.detach()
        w = torch.exp(self.cfg.temperature * adv).clamp(max=self.cfg.max_weight)
        logp = self.actor.log_prob(obs, act)
        actor_loss = -(w * logp).mean()  # Eq. 7
        metrics = {"value/loss": v_loss, "value/mean": v.mean(), "critic/loss": q_loss, "q/data_mean": q.mean(),
                   "q/target_mean": y.mean(), "actor/loss": actor_loss, "actor/adv_weight": w.mean(),
                   "actor/logp_data": logp.mean()}
        return {"value": v_loss, "critic": q_loss, "actor": actor_loss}, metrics

    def after_step(self):
        soft_update(self.critic_targ, self.critic, self.cfg.tau)

    def policy(self, obs):
        return self.actor(obs, deterministic=True)[0]

    def sample_action(self, obs):
        return self.actor(obs)[0].clamp(-1.0, 1.0)

    def q_value(self, obs, act):
        return self.critic(obs, act).min(0).values
