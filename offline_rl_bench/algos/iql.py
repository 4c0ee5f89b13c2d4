"""IQL: Implicit Q-Learning (Kostrikov, Nair and Levine 2022, arXiv 2110.06169).

Its own update order on the shared Agent machinery (no SAC/TD3 hooks fit): an expectile value
function, a TD critic bootstrapped from V, and advantage-weighted regression for the actor.

    L_V(psi)   = E_D [ L2^tau( min_i Q'_i(s, a) - V(s) ) ],  L2^tau(u) = |tau - 1(u < 0)| u^2   (Eq. 5)
    L_Q(theta) = E_D [ (r + gamma V(s') - Q(s, a))^2 ]                                           (Eq. 6)
    L_pi(phi)  = -E_D [ min(exp(beta (Q'(s, a) - V(s))), 100) log pi(a|s) ]                     (Eq. 7)

Settings follow the CORL reproduction (tinkoff-ai/CORL ``configs/offline/iql/<env>/<dataset>_v2.yaml``
and ``algorithms/offline/iql.py``), per task, as ``algorithms/iql.toml`` cites: expectile 0.7,
beta 3.0, weights clipped at 100, target rate 0.005, lr 3e-4 with a cosine schedule on the
actor's (over the run's steps), 2x256 networks, states normalised; on hopper-medium and
hopper-medium-replay a deterministic actor, target rate 1e-3 and rewards scaled by 1000 / return
range; on hopper-medium-expert beta 6.0 and expectile 0.5. The stochastic policy is a Gaussian
with a tanh-squashed mean and a state-independent log-std (starts at 0), evaluated at its mean;
the deterministic one is trained by advantage-weighted squared error (CORL's
``DeterministicPolicy``).

DEVIATION: the three losses use the same pre-step parameters and share one backward pass (CORL
updates V, then Q, then the actor, in sequence).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from offline_rl_bench.core.agent import Agent, make_target, soft_update
from offline_rl_bench.core.config import CommonConfig, doc
from offline_rl_bench.errors import ConfigError
from offline_rl_bench.nets import DeterministicActor, EnsembleCritic, GaussianPolicy, ValueNet, td_in_fp32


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
    deterministic_actor: bool = doc("Deterministic tanh actor trained by exp(beta A)-weighted squared error (CORL's iql_deterministic).")
    actor_lr_schedule: str = doc("constant or cosine (CORL: CosineAnnealingLR over the run's steps).")


def expectile_loss(diff: torch.Tensor, expectile: float) -> torch.Tensor:
    """L2^tau(u) = |tau - 1(u < 0)| u^2, averaged."""
    weight = torch.where(diff < 0, 1.0 - expectile, expectile)
    return (weight * diff**2).mean()


class IQL(Agent):
    name = "iql"
    Config = IQLConfig
    vectorizable = True  # no random draws in its losses

    def __init__(self, cfg: IQLConfig, obs_dim: int, act_dim: int):
        if cfg.actor_lr_schedule not in ("constant", "cosine"):
            raise ConfigError(f"iql: actor_lr_schedule = '{cfg.actor_lr_schedule}' is unknown; choose constant or cosine")
        super().__init__(cfg, obs_dim, act_dim)
        if cfg.deterministic_actor:
            self.actor = DeterministicActor(obs_dim, act_dim, cfg.hidden)
        else:
            self.actor = GaussianPolicy(obs_dim, act_dim, cfg.hidden, tanh_mean=True, state_independent_std=True)
        self.critic = EnsembleCritic(obs_dim, act_dim, cfg.hidden, cfg.n_critics)
        self.critic_targ = make_target(self.critic)
        self.value = ValueNet(obs_dim, cfg.hidden)

    def owners(self):
        return {"actor": (list(self.actor.parameters()), self.cfg.actor_lr),
                "critic": (list(self.critic.parameters()), self.cfg.critic_lr),
                "value": (list(self.value.parameters()), self.cfg.value_lr)}

    def losses(self, batch):
        obs, act = batch["obs"], batch["act"]
        with td_in_fp32(obs):  # the value and Q regressions, under --precision bf16 too
            with torch.no_grad():
                q_targ = self.critic_targ(obs, act).min(0).values  # (B,)
                y = batch["rew"] + self.cfg.gamma * (1.0 - batch["done"]) * self.value(batch["next_obs"])
            v = self.value(obs)
            v_loss = expectile_loss(q_targ - v, self.cfg.expectile)  # Eq. 5
            q = self.critic(obs, act)  # (E, B)
        q_loss = ((q - y) ** 2).mean(-1).sum()  # Eq. 6, each critic
        adv = q_targ - v.detach()
        w = torch.exp(self.cfg.temperature * adv).clamp(max=self.cfg.max_weight)
        if self.cfg.deterministic_actor:
            fit = -((self.actor(obs)[0] - act) ** 2).sum(-1)  # CORL: weighted squared error
        else:
            fit = self.actor.log_prob(obs, act)
        actor_loss = -(w * fit).mean()  # Eq. 7
        metrics = {"value/loss": v_loss, "value/mean": v.mean(), "critic/loss": q_loss, "q/data_mean": q.mean(),
                   "q/target_mean": y.mean(), "actor/loss": actor_loss, "actor/adv_weight": w.mean(),
                   "actor/fit_data": fit.mean()}
        return {"value": v_loss, "critic": q_loss, "actor": actor_loss}, metrics

    def after_step(self):
        soft_update(self.critic_targ, self.critic, self.cfg.tau)

    def lr_factors(self):
        """CORL's CosineAnnealingLR(T_max = steps) on the actor: 0.5 (1 + cos(pi t / T))."""
        if self.cfg.actor_lr_schedule != "cosine" or not self.horizon:
            return {}
        t = min(self.num_updates - self.cfg.pretrain_steps, self.horizon)
        return {"actor": 0.5 * (1.0 + math.cos(math.pi * t / self.horizon))}

    def policy(self, obs):
        return self.actor(obs, deterministic=True)[0]

    def sample_action(self, obs):
        return self.actor(obs, deterministic=self.cfg.deterministic_actor)[0].clamp(-1.0, 1.0)

    def q_value(self, obs, act):
        return self.critic(obs, act).min(0).values
