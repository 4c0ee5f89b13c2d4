"""Soft Actor-Critic backbone (Haarnoja et al. 2018, arXiv 1812.05905) with strategy hooks.

An offline algorithm on SAC overrides one or more hooks. In a main-phase update they are called
in this order, each with the step's context ``ctx`` (what :meth:`prepare` returned), and each
returns its values with its metrics; nothing passes between hooks through attributes:

1. :meth:`SACAgent.prepare` ``(batch) -> ctx``: per-step values several hooks need (BRS/PBRS:
   the shifts b+ and b- of the batch's states);
2. :meth:`SACAgent.critic_target` ``(batch, ctx) -> (y, metrics)``: the Bellman target of dataset
   transitions, (B,);
3. :meth:`SACAgent.td_weight` ``(batch, ctx) -> (B,) or None``: a weight on each transition's TD
   residual, ``((Q - y) w)^2`` (UWAC's inverse-uncertainty weight); None: unweighted;
4. :meth:`SACAgent.critic_regulariser` ``(batch, ctx, q_data) -> (losses by owner, metrics)``: extra
   losses on the critic's (and other owners') parameters, e.g. ``{"critic": CQL's penalty,
   "alpha_prime": its Lagrange loss}``;
5. :meth:`SACAgent.actor_objective` ``(batch, ctx, pi_act, pi_logp) -> (loss, metrics)``.

Extra models are declared with :meth:`SACAgent.extra_owners` and trained in a pretraining phase
by :meth:`Agent.pretrain_losses` (PBRS's behaviour policy).

A BC warm-up is built in (``bc_warmup_steps``): for the first main-phase updates the actor
maximises alpha H(pi) + log pi(a|s) on dataset actions instead of the SAC objective, as the CQL
authors' code does (aviralkumar2907/CQL ``rlkit/torch/sac/cql.py``, ``policy_eval_start``;
CORL's ``bc_steps``). The critic trains with its full loss throughout.

DEVIATION (from the sequential SAC update): critic, actor and temperature losses of a step are
computed from the same pre-step parameters and applied with one backward pass and one Adam step;
the actor's Q term goes through the critic with detached weights, so no actor gradient reaches the
critic. Standard SAC steps the critic first and then evaluates the actor against the updated
critic; here the actor sees the critic one step older (as in implementations that update the actor
first). This removes two backward passes and two optimiser calls per step.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from offline_rl_bench.core.agent import Agent, is_vectorizable, make_target, soft_update
from offline_rl_bench.core.config import CommonConfig, doc
from offline_rl_bench.nets import EnsembleCritic, TanhGaussianActor, td_in_fp32


@dataclass
class SACConfig(CommonConfig):
    gamma: float = doc("Discount factor.")
    tau: float = doc("Polyak rate of the target critics.")
    actor_lr: float = doc("Actor learning rate (Adam).")
    critic_lr: float = doc("Critic learning rate (Adam).")
    alpha_lr: float = doc("Entropy-temperature learning rate (Adam).")
    n_critics: int = doc("Number of Q-functions; targets and the actor use their minimum.")
    init_alpha: float = doc("Initial entropy temperature.")
    auto_alpha: bool = doc("Tune the temperature toward target_entropy (else keep init_alpha).")
    target_entropy: float = doc("Target entropy per action dimension, times act_dim (-1.0: SAC's -|A|).")
    backup_entropy: bool = doc("Subtract alpha * log pi(a'|s') in the Bellman target.")
    actor_style: str = doc("default (log-std clamped to [-5, 2]) or corl (CORL's CQL actor: trainable log-std offset -1, "
                           "clamp [-20, 2], last layer Xavier gain 1e-2).")
    bc_warmup_steps: int = doc("Main-phase updates whose actor loss is BC, alpha H - log pi(a_data|s) (CQL's "
                               "policy_eval_start); 0: none.")

#: Fields added after behaviour policies were first saved, with the value that reproduces them.
SAC_FIELD_DEFAULTS = {"actor_style": "default", "bc_warmup_steps": 0}


def _noise(batch: dict, i: int) -> torch.Tensor | None:
    """The i-th up-front standard-normal draw of this update (:meth:`Agent.noise_shapes`), if any."""
    noise = batch.get("noise")
    return noise[i] if noise else None


class SACAgent(Agent):
    name = "sac"
    Config = SACConfig
    vectorizable = True  # its draws: a' ~ pi(s') and a ~ pi(s), both up front (noise_shapes)

    def __init__(self, cfg: SACConfig, obs_dim: int, act_dim: int):
        super().__init__(cfg, obs_dim, act_dim)
        self.actor = TanhGaussianActor(obs_dim, act_dim, cfg.hidden, style=cfg.actor_style)
        self.critic = EnsembleCritic(obs_dim, act_dim, cfg.hidden, cfg.n_critics)
        self.critic_targ = make_target(self.critic)
        self.log_alpha = torch.nn.Parameter(torch.tensor(float(cfg.init_alpha)).log())
        self.target_entropy = cfg.target_entropy * act_dim

    # -- owners ------------------------------------------------------------------------------
    def owners(self):
        out = {"actor": (list(self.actor.parameters()), self.cfg.actor_lr),
               "critic": (list(self.critic.parameters()), self.cfg.critic_lr)}
        if self.cfg.auto_alpha:
            out["alpha"] = ([self.log_alpha], self.cfg.alpha_lr)
        out.update(self.extra_owners())
        return out

    def extra_owners(self) -> dict:
        return {}

    def noise_shapes(self, batch_size: int) -> list[tuple[int, ...]]:
        # Plain SAC only: subclasses draw more inside their hooks, in an order these would change.
        return [(batch_size, self.act_dim)] * 2 if is_vectorizable(type(self)) else []

    @property
    def alpha(self) -> torch.Tensor:
        return self.log_alpha.detach().exp()

    # -- hooks (called in this order; see the module docstring) -------------------------------
    def prepare(self, batch) -> dict:
        """Per-step values several hooks need; passed to each of them as ``ctx``."""
        return {}

    @torch.no_grad()
    def critic_target(self, batch, ctx) -> tuple[torch.Tensor, dict]:
        """y = r + gamma (1 - d) [min_i Q'_i(s', a') - alpha log pi(a'|s')], a' ~ pi(s'): (B,)."""
        next_act, next_logp = self.actor(batch["next_obs"], eps=_noise(batch, 0))
        q_next = self.critic_targ(batch["next_obs"], next_act).min(0).values
        if self.cfg.backup_entropy:
            q_next = q_next - self.alpha * next_logp
        return batch["rew"] + self.cfg.gamma * (1.0 - batch["done"]) * q_next, {}

    def td_weight(self, batch, ctx) -> torch.Tensor | None:
        """A weight per transition on the TD residual (none for plain SAC)."""
        return None

    def critic_regulariser(self, batch, ctx, q_data: torch.Tensor) -> tuple[dict, dict]:
        """Extra losses by owner (none for plain SAC) and their metrics. ``q_data``: (E, B)."""
        return {}, {}

    @property
    def in_bc_warmup(self) -> bool:
        return self.num_updates - self.cfg.pretrain_steps < self.cfg.bc_warmup_steps

    def actor_objective(self, batch, ctx, pi_act: torch.Tensor, pi_logp: torch.Tensor):
        """SAC: E[alpha log pi(a|s) - min_i Q_i(s, a)], a ~ pi(s), critic weights detached; during
        the BC warm-up E[alpha log pi(a|s) - log pi(a_data|s)]."""
        if self.in_bc_warmup:
            bc = self.actor.log_prob(batch["obs"], batch["act"])
            return (self.alpha * pi_logp - bc).mean(), {"actor/bc_logp": bc.mean()}
        q_pi = self.critic(batch["obs"], pi_act, detach_params=True).min(0).values
        return (self.alpha * pi_logp - q_pi).mean(), {"actor/q_pi": q_pi.mean()}

    # -- the update --------------------------------------------------------------------------
    def losses(self, batch):
        ctx = self.prepare(batch)
        with td_in_fp32(batch["obs"]):  # under --precision bf16 too
            y, target_m = self.critic_target(batch, ctx)  # (B,)
            q = self.critic(batch["obs"], batch["act"])  # (E, B)
        w = self.td_weight(batch, ctx)
        td = (((q - y) if w is None else (q - y) * w) ** 2).mean(-1).sum()  # each critic's, summed
        pi_act, pi_logp = self.actor(batch["obs"], eps=_noise(batch, 1))  # (B, A), (B,)
        extra, reg_m = self.critic_regulariser(batch, ctx, q)
        actor_loss, actor_m = self.actor_objective(batch, ctx, pi_act, pi_logp)
        losses = {"critic": td, "actor": actor_loss}
        for owner, loss in extra.items():
            losses[owner] = losses[owner] + loss if owner in losses else loss
        if self.cfg.auto_alpha:
            losses["alpha"] = -(self.log_alpha * (pi_logp.detach() + self.target_entropy)).mean()
        metrics = {
            "critic/loss": losses["critic"],
            "critic/td_loss": td,
            "q/data_mean": q.mean(),
            "q/target_mean": y.mean(),
            "actor/loss": actor_loss,
            "actor/entropy": -pi_logp.mean(),
            "alpha/value": self.alpha,
            **target_m,
            **reg_m,
            **actor_m,
        }
        return losses, metrics

    def after_step(self) -> None:
        soft_update(self.critic_targ, self.critic, self.cfg.tau)

    def policy(self, obs):
        return self.actor(obs, deterministic=True)[0]

    def sample_action(self, obs):
        return self.actor(obs)[0]

    def q_value(self, obs, act):
        return self.critic(obs, act).min(0).values
