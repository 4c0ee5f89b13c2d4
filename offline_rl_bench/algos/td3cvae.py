"""TD3-CVAE: anti-exploration by a CVAE's reconstruction error (Rezaeifar et al. 2022, "Offline
Reinforcement Learning as Anti-Exploration", arXiv 2106.06431), on the TD3 backbone.

A CVAE behaviour model is pretrained on the dataset (``pretrain_steps`` updates of its negative
ELBO) and frozen. Its reconstruction error is an anti-exploration bonus

    b(s, a) = bonus_scale * || a - D(s, E_mu(s, a)) ||^2

which is *subtracted* for the actions the policy would take: in the critic target (sec. 4,
"the bonus is subtracted from the reward")

    y = r + gamma (1 - d) [ min_i Q'_i(s', a') - b(s', a') ],  a' = pi'(s') + clipped noise

and, as in the paper's TD3 instantiation, in the actor objective max E[Q_1(s, pi(s)) - b(s, pi(s))].

Choices (the paper tunes its bonus per task): latent size 2 |A| and a 750x750 CVAE (BCQ's,
Fujimoto et al. 2019), KL weight 0.5 (BCQ), bonus_scale 1.0 on the raw squared error, 100k
pretraining updates, TD3 defaults otherwise (as TD3+BC). States are normalised.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.func import functional_call

from offline_rl_bench.core.config import doc
from offline_rl_bench.core.td3 import TD3Agent, TD3Config
from offline_rl_bench.nets import CVAE


@dataclass
class TD3CVAEConfig(TD3Config):
    vae_hidden: list[int] = doc("Hidden sizes of the CVAE's encoder and decoder.")
    latent_dim: int = doc("CVAE latent size (0: 2 x action size).")
    vae_lr: float = doc("CVAE learning rate (Adam).")
    vae_beta: float = doc("KL weight of the CVAE's ELBO.")
    bonus_scale: float = doc("Scale of the anti-exploration bonus (reconstruction error).")


class TD3CVAE(TD3Agent):
    name = "td3cvae"
    Config = TD3CVAEConfig

    def __init__(self, cfg: TD3CVAEConfig, obs_dim: int, act_dim: int):
        super().__init__(cfg, obs_dim, act_dim)
        self.vae = CVAE(obs_dim, act_dim, cfg.latent_dim or 2 * act_dim, cfg.vae_hidden)

    def extra_owners(self):
        return {"vae": (list(self.vae.parameters()), self.cfg.vae_lr)}

    def pretrain_losses(self, batch):
        loss, recon, kl = self.vae.loss(batch["obs"], batch["act"], self.cfg.vae_beta)
        return {"vae": loss}, {"vae/loss": loss, "vae/recon": recon, "vae/kl": kl}

    def bonus(self, obs, act) -> torch.Tensor:
        """b(s, a) through the frozen CVAE; gradients reach ``act`` but never the CVAE's weights."""
        params = {k: v.detach() for k, v in self.vae.named_parameters()}
        return self.cfg.bonus_scale * functional_call(self.vae, params, (obs, act))

    def next_value(self, batch, next_act):
        # y = r + gamma (1 - d) [min_i Q'_i(s', a') - b(s', a')]
        b = self.bonus(batch["next_obs"], next_act)
        v, m = super().next_value(batch, next_act)
        return v - b, {**m, "critic/target_bonus": b.mean()}

    def actor_objective(self, batch, ctx, pi_act):
        q = self.critic(batch["obs"], pi_act, detach_params=True, members=slice(0, 1))[0]
        b = self.bonus(batch["obs"], pi_act)
        return -(q - b).mean(), {"actor/q_pi": q.mean(), "actor/bonus": b.mean()}

