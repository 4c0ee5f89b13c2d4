"""TD3 backbone (Fujimoto et al. 2018, arXiv 1802.09477) with strategy hooks.

Hooks, called in this order in a main-phase update, each with the step's context ``ctx``:

1. :meth:`TD3Agent.prepare` ``(batch) -> ctx``;
2. :meth:`TD3Agent.critic_target` ``(batch, ctx) -> (y, metrics)``, which bootstraps from
   :meth:`TD3Agent.next_value` ``(batch, next_act) -> (value, metrics)`` (TD3-CVAE subtracts its
   bonus there, ReBRAC its critic BC penalty);
3. on actor steps only (every ``policy_freq`` updates, :attr:`TD3Agent.is_actor_step`, derived
   from the update count): :meth:`TD3Agent.actor_objective` ``(batch, ctx, pi_act) -> (loss,
   metrics)``.

Extra models and their pretraining phase as on the SAC backbone. Critic and actor losses share
one backward pass; the actor's Q term goes through the critic with detached weights. Targets are
updated on actor steps, as in TD3.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from offline_rl_bench.core.agent import Agent, is_vectorizable, make_target, soft_update
from offline_rl_bench.core.config import CommonConfig, doc
from offline_rl_bench.nets import DeterministicActor, EnsembleCritic, td_in_fp32


@dataclass
class TD3Config(CommonConfig):
    gamma: float = doc("Discount factor.")
    tau: float = doc("Polyak rate of the target actor and critics.")
    actor_lr: float = doc("Actor learning rate (Adam).")
    critic_lr: float = doc("Critic learning rate (Adam).")
    n_critics: int = doc("Number of Q-functions; the target uses their minimum.")
    policy_noise: float = doc("Std of the target-policy smoothing noise.")
    noise_clip: float = doc("Clip of the target-policy smoothing noise.")
    policy_freq: int = doc("Actor and target updates every this many critic updates.")


class TD3Agent(Agent):
    name = "td3"
    Config = TD3Config

    def __init__(self, cfg: TD3Config, obs_dim: int, act_dim: int):
        super().__init__(cfg, obs_dim, act_dim)
        self.actor = DeterministicActor(obs_dim, act_dim, cfg.hidden)
        self.actor_targ = make_target(self.actor)
        self.critic = self.make_critic(obs_dim, act_dim)
        self.critic_targ = make_target(self.critic)

    def make_critic(self, obs_dim: int, act_dim: int) -> EnsembleCritic:
        return EnsembleCritic(obs_dim, act_dim, self.cfg.hidden, self.cfg.n_critics)

    def owners(self):
        return {"actor": (list(self.actor.parameters()), self.cfg.actor_lr),
                "critic": (list(self.critic.parameters()), self.cfg.critic_lr), **self.extra_owners()}

    def extra_owners(self) -> dict:
        return {}

    @property
    def is_actor_step(self) -> bool:
        """TD3's delayed policy update: the actor (and the targets) step every ``policy_freq``
        updates, counted from 1."""
        return (self.num_updates + 1) % self.cfg.policy_freq == 0

    def noise_shapes(self, batch_size: int) -> list[tuple[int, ...]]:
        # The target-policy smoothing noise, for the classes that declare vectorizable (TD3+BC);
        # others (TD3-CVAE, ReBRAC) draw it inside, after their own draws.
        return [(batch_size, self.act_dim)] if is_vectorizable(type(self)) else []

    def prepare(self, batch) -> dict:
        return {}

    @torch.no_grad()
    def critic_target(self, batch, ctx) -> tuple[torch.Tensor, dict]:
        """y = r + gamma (1 - d) V'(s', a'), a' = clip(pi'(s') + clip(eps, -c, c), -1, 1): (B,)."""
        next_act = self.actor_targ(batch["next_obs"])[0]
        eps = batch["noise"][0] if batch.get("noise") else torch.randn_like(next_act)
        noise = (eps * self.cfg.policy_noise).clamp(-self.cfg.noise_clip, self.cfg.noise_clip)
        next_act = (next_act + noise).clamp(-1.0, 1.0)
        v, m = self.next_value(batch, next_act)
        return batch["rew"] + self.cfg.gamma * (1.0 - batch["done"]) * v, m

    def next_value(self, batch, next_act) -> tuple[torch.Tensor, dict]:
        """The bootstrapped value of (s', a'): min_i Q'_i(s', a') for TD3."""
        return self.critic_targ(batch["next_obs"], next_act).min(0).values, {}

    def actor_objective(self, batch, ctx, pi_act: torch.Tensor):
        """TD3: -E[Q_1(s, pi(s))], critic weights detached."""
        q_pi = self.critic(batch["obs"], pi_act, detach_params=True, members=slice(0, 1))[0]
        return -q_pi.mean(), {"actor/q_pi": q_pi.mean()}

    def losses(self, batch):
        ctx = self.prepare(batch)
        with td_in_fp32(batch["obs"]):  # under --precision bf16 too
            y, target_m = self.critic_target(batch, ctx)
            q = self.critic(batch["obs"], batch["act"])  # (E, B)
        td = ((q - y) ** 2).mean(-1).sum()
        losses = {"critic": td}
        metrics = {"critic/loss": td, "q/data_mean": q.mean(), "q/target_mean": y.mean(), **target_m}
        if self.is_actor_step:
            pi_act = self.actor(batch["obs"])[0]
            actor_loss, m = self.actor_objective(batch, ctx, pi_act)
            losses["actor"] = actor_loss
            metrics.update({"actor/loss": actor_loss, **m})
        return losses, metrics

    def after_step(self) -> None:
        if self.is_actor_step:  # after_step runs before the update count moves on
            soft_update(self.critic_targ, self.critic, self.cfg.tau)
            soft_update(self.actor_targ, self.actor, self.cfg.tau)

    def policy(self, obs):
        return self.actor(obs)[0]

    def q_value(self, obs, act):
        return self.critic(obs, act).min(0).values
