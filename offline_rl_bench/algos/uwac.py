"""UWAC: Uncertainty Weighted Actor-Critic (Wu et al. 2021, "Uncertainty Weighted Actor-Critic for
Offline Reinforcement Learning", ICML, arXiv 2105.08140), on the SAC backbone.

UWAC is BEAR (Kumar et al. 2019, arXiv 1906.00949) with MC-dropout critics whose uncertainty
down-weights out-of-distribution pairs (sec. 4, Eqs. 9-11). As the authors' code
(apple/ml-uwac ``rlkit/torch/sac/uwac_dropout.py``, 003911fe) does it, per step:

- a CVAE behaviour model is trained on the batch (its own owner, trained throughout);
- the critic target: 10 actions a'_j ~ pi(s') per next state; for each, the mean and variance of
  both target critics over ``mc_samples`` dropout passes; soft clipped double Q,
  0.75 min + 0.25 max over the two critics; the max over the 10 actions,

      y = r + gamma (1 - d) max_j [0.75 min_i Q'_i + 0.25 max_i Q'_i](s', a'_j),
      Var = max_j (Var'_1 + Var'_2)(s', a'_j);

- the critic loss ``((Q(s, a) - y) w)^2`` with one dropout pass for Q(s, a) and the weight
  ``w = clip(exp(-beta Var), clip_bottom, clip_top)`` (``weight_form = "exp"``, the code's default;
  ``"inverse"`` is the paper's Eq. 9 form ``beta / Var``, clipped the same way);
- the actor: BEAR's MMD support constraint between ``mmd_samples`` policy samples and CVAE samples
  (pre-tanh), kept below ``mmd_thresh`` by a Lagrange multiplier (log clamped to [-5, 10]); the
  Q term ``min_i E_dropout[Q_i(s, a)]`` at the first policy sample, times the same weight of its
  dropout variance (``weight_actor``, the script's ``--var_Pi`` default True). For the first
  ``mmd_warmup_steps`` the actor minimises only the MMD term (BEAR's 40k steps).

No entropy term: BEAR's actor has none and its target has none (``auto_alpha = false``,
``backup_entropy = false``).

DEVIATION: the CVAE's loss sums the squared error and the KL over dimensions (the suite's CVAE);
BEAR averages them, so ``vae_beta = 0.25`` here equals BEAR's 0.5 on its means (latent 2|A|),
up to one overall scale.
DEVIATION: evaluation acts with the policy's mean action, as every algorithm in the suite; BEAR's
evaluation samples 10 actions and takes the one with the highest Q_1.
DEVIATION: the authors' layers start with fan-in uniform weights, biases 0.1 and output layers in
+-3e-3; here the backbone's initialisation. Spectral normalisation (their ``--SN`` default True)
is on every critic layer, one power iteration per forward.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from offline_rl_bench.core.config import doc
from offline_rl_bench.core.sac import SACAgent, SACConfig
from offline_rl_bench.errors import ConfigError
from offline_rl_bench.nets import CVAE, EnsembleCritic, td_in_fp32


@dataclass
class UWACConfig(SACConfig):
    dropout: float = doc("Dropout rate after every hidden critic layer (MC dropout, on in every pass).")
    spectral_norm: bool = doc("Spectral normalisation of every critic layer.")
    mc_samples: int = doc("Dropout passes whose mean and variance estimate Q and its uncertainty.")
    target_actions: int = doc("Policy actions per next state in the target (BCQ's 10); the max is taken.")
    soft_min: float = doc("Weight of the min over the two target critics (the rest on the max).")
    beta: float = doc("Scale of the uncertainty weight: exp(-beta Var) or beta / Var.")
    weight_form: str = doc("exp (the authors' code) or inverse (the paper's Eq. 9, beta / Var).")
    clip_bottom: float = doc("Lower clip of the weight.")
    clip_top: float = doc("Upper clip of the weight.")
    weight_actor: bool = doc("Also weight the actor's Q term by its dropout uncertainty (--var_Pi).")
    vae_hidden: list[int] = doc("Hidden sizes of the CVAE's encoder and decoder.")
    latent_dim: int = doc("CVAE latent size (0: 2 x action size).")
    vae_lr: float = doc("CVAE learning rate (Adam).")
    vae_beta: float = doc("KL weight of the CVAE's loss (on sums over dimensions).")
    mmd_kernel: str = doc("MMD kernel: gaussian or laplacian.")
    mmd_sigma: float = doc("MMD kernel width.")
    mmd_samples: int = doc("Policy and CVAE samples per state in the MMD.")
    mmd_thresh: float = doc("MMD threshold the Lagrange multiplier enforces.")
    lagrange_lr: float = doc("Learning rate of log(Lagrange multiplier) (Adam).")
    mmd_warmup_steps: int = doc("Main-phase updates in which the actor minimises only the MMD term.")

    def check(self) -> None:
        bad = [] if 0.0 <= self.dropout < 1.0 else [f"dropout = {self.dropout} must be in [0, 1)"]
        bad += [] if self.mc_samples >= 2 else [f"mc_samples = {self.mc_samples} must be >= 2 (a variance needs two)"]
        bad += [] if self.n_critics == 2 else [f"n_critics = {self.n_critics} must be 2 (soft clipped double Q)"]
        bad += [] if self.soft_min <= 1.0 else [f"soft_min = {self.soft_min} must be <= 1"]
        bad += [] if self.clip_bottom <= self.clip_top else ["clip_bottom must be <= clip_top"]
        if bad:
            raise ConfigError("uwac: " + "; ".join(bad))


def mmd(x: torch.Tensor, y: torch.Tensor, sigma: float, kernel: str) -> torch.Tensor:
    """Per-state MMD between sample sets ``x`` and ``y`` (B, N, A), BEAR's estimator:
    sqrt(k(x,x) + k(y,y) - 2 k(x,y) + 1e-6), kernels averaged over all sample pairs."""
    def k(a, b):
        d = a.unsqueeze(2) - b.unsqueeze(1)  # (B, N, N, A)
        dist = d.pow(2).sum(-1) if kernel == "gaussian" else d.abs().sum(-1)
        return (-dist / (2.0 * sigma)).exp().mean(dim=(1, 2))
    return (k(x, x) + k(y, y) - 2.0 * k(x, y) + 1e-6).sqrt()


class UWAC(SACAgent):
    name = "uwac"
    Config = UWACConfig

    def __init__(self, cfg: UWACConfig, obs_dim: int, act_dim: int):
        super().__init__(cfg, obs_dim, act_dim)
        self.critic = EnsembleCritic(obs_dim, act_dim, cfg.hidden, 2, dropout=cfg.dropout,
                                     spectral_norm=cfg.spectral_norm)
        self.critic_targ = type(self.critic)(obs_dim, act_dim, cfg.hidden, 2, dropout=cfg.dropout,
                                             spectral_norm=cfg.spectral_norm)
        self.critic_targ.load_state_dict(self.critic.state_dict())
        self.critic_targ.requires_grad_(False)
        self.vae = CVAE(obs_dim, act_dim, cfg.latent_dim or 2 * act_dim, cfg.vae_hidden)
        self.log_lagrange = torch.nn.Parameter(torch.zeros(()))

    def extra_owners(self):
        return {"vae": (list(self.vae.parameters()), self.cfg.vae_lr),
                "lagrange": ([self.log_lagrange], self.cfg.lagrange_lr)}

    def weight(self, var: torch.Tensor) -> torch.Tensor:
        c = self.cfg
        w = (-c.beta * var).exp() if c.weight_form == "exp" else c.beta / var.clamp_min(1e-12)
        return w.clamp(c.clip_bottom, c.clip_top)

    # -- hooks ---------------------------------------------------------------------------------
    def prepare(self, batch) -> dict:
        c = self.cfg
        with torch.no_grad(), td_in_fp32(batch["obs"]):  # the Bellman target, under --precision bf16 too
            next_act, _ = self.actor(batch["next_obs"], n=c.target_actions)  # (K, B, A)
            mean, var = self.critic_targ.mc_moments(batch["next_obs"], next_act, c.mc_samples)  # (2, K, B)
            soft = c.soft_min * mean.min(0).values + (1.0 - c.soft_min) * mean.max(0).values  # (K, B)
            q_next = soft.max(0).values
            t_var = var.sum(0).max(0).values  # (B,)
            y = batch["rew"] + c.gamma * (1.0 - batch["done"]) * q_next
        with torch.no_grad():
            # BEAR's MMD targets: CVAE samples (pre-tanh) with z ~ N(0, I) clipped to [-0.5, 0.5]
            obs_n = batch["obs"].expand(c.mmd_samples, *batch["obs"].shape)
            z = torch.randn(*obs_n.shape[:-1], self.vae.latent_dim, device=obs_n.device).clamp(-0.5, 0.5)
            raw_beta = self.vae.decoder(torch.cat([obs_n, z], -1)).transpose(0, 1)  # (B, N, A)
        # policy samples (pre-tanh), with gradients for the actor
        mu, log_std = self.actor.dist_params(batch["obs"])
        u = mu + log_std.exp() * torch.randn(c.mmd_samples, *mu.shape, device=mu.device)  # (N, B, A)
        m = mmd(raw_beta, u.transpose(0, 1), c.mmd_sigma, c.mmd_kernel)  # (B,)
        return {"y": y, "w": self.weight(t_var), "target_var": t_var, "mmd": m, "pi_first": torch.tanh(u[0])}

    def critic_target(self, batch, ctx):
        return ctx["y"], {"critic/target_var": ctx["target_var"].mean(), "critic/weight": ctx["w"].mean()}

    def td_weight(self, batch, ctx):
        return ctx["w"]

    def critic_regulariser(self, batch, ctx, q_data):
        vae_loss, recon, kl = self.vae.loss(batch["obs"], batch["act"], self.cfg.vae_beta)
        lagrange = -(self.log_lagrange.exp() * (ctx["mmd"].detach() - self.cfg.mmd_thresh)).mean()  # ascent
        return {"vae": vae_loss, "lagrange": lagrange}, {"vae/loss": vae_loss, "vae/recon": recon, "vae/kl": kl}

    def actor_objective(self, batch, ctx, pi_act, pi_logp):
        c = self.cfg
        lam = self.log_lagrange.detach().exp()
        constraint = lam * (ctx["mmd"] - c.mmd_thresh)
        metrics = {"actor/mmd": ctx["mmd"].mean(), "actor/lagrange": lam}
        if self.num_updates - c.pretrain_steps < c.mmd_warmup_steps:
            return constraint.mean(), metrics
        mean, var = self.critic.mc_moments(batch["obs"], ctx["pi_first"], c.mc_samples, detach_params=True)
        q = mean.min(0).values  # (B,)
        w = self.weight(var.sum(0)).detach() if c.weight_actor else 1.0
        return (-q * w + constraint).mean(), {**metrics, "actor/q_pi": q.mean()}

    def after_step(self) -> None:
        super().after_step()
        with torch.no_grad():
            self.log_lagrange.clamp_(-5.0, 10.0)

    def q_value(self, obs, act):
        return self.critic.mc_moments(obs, act, self.cfg.mc_samples)[0].min(0).values
