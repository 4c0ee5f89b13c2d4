"""PBRS: Proximity-based Bi-direction Reward Shifting (PBRS paper, sec. 4.2 and 4.4,
Algorithm 1), on the SAC backbone: BRS whose shifts adapt per state.

    b_k(s) = c * g( clip( D_KL[pi_k(.|s) || pi_beta(.|s)], 0, u ) )                  (Eq. 5)
    b+ = b_k(s),   b- = -b_k(s)                                                       (Eq. 6)

- pi_beta is a Gaussian behaviour policy, pretrained by maximum likelihood for
  ``pretrain_steps`` updates (Eq. 11, Algorithm 1 lines 2-5), optionally with the entropy term
  ``behavior_entropy * H(pi_beta(.|s))``; it is frozen afterwards. ``behavior_model``:
  ``gaussian`` (an unsquashed diagonal Gaussian, "a simple single Gaussian model", sec. 4.4) or
  ``tanh_gaussian`` (the actor's own family, a tanh-squashed Gaussian, fitted by MLE on the
  dataset's actions; Eq. 11 asks for pi_beta "consistent with the learned policy"). Between two
  tanh-Gaussians the KL is the KL of the unsquashed Gaussians (tanh is a bijection): the Monte
  Carlo estimate is then taken on the pre-tanh samples, where the two log-Jacobians cancel
  exactly and no atanh of a rounded action is needed; an unsquashed pi_beta against the squashed
  pi compares two families, and its KL carries the squashing's log-Jacobian.
- The critic loss is Eq. 9 (BRS's, with b_k); the actor loss is SAC's, Eq. 10.
- b_k(s) is computed without gradient.
- An optional BC warm-up (sec. 5.3: "the warmup of behavior cloning"): for the first
  ``bc_warmup_steps`` main-phase updates the actor maximises alpha H + log pi(a|s) on dataset
  actions, as the CQL authors' code does (``policy_eval_start``).

DEVIATION: the paper prints the KL estimator as (1/N) sum_i log pi(a_i|s) / log pi_beta(a_i|s),
a ratio of logs. That is not a KL estimate (its sign and scale depend on the densities' units).
This file uses the Monte Carlo KL, (1/N) sum_i [log pi(a_i|s) - log pi_beta(a_i|s)], a_i ~ pi(.|s),
then clips it to [0, u] as the paper does.

Unstated in the paper, chosen here from the closest published settings (the CQL reproduction of
CORL): N = 10 samples for the KL (CQL's ``n_actions``), 10 OOD actions per state, 3x256 actor,
critics and behaviour policy, policy lr 3e-5, critic lr 3e-4, rewards scaled by 1000 / return
range; 100k behaviour-pretraining updates (a choice: the MLE fit converges well within it on
1M-transition datasets); BC warm-up 40k updates (the CQL authors' policy_eval_start; algorithms/pbrs.toml). c is per task (paper: {0.3, 0.5, 0.7, 0.9},
low for medium data, high for expert data; Figure 2): see ``algorithms/pbrs.toml``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from offline_rl_bench.algos.brs import BRS, BRSConfig
from offline_rl_bench.core.config import doc
from offline_rl_bench.errors import ConfigError
from offline_rl_bench.nets import GaussianPolicy, TanhGaussianActor
from offline_rl_bench.nets.actors import gaussian_log_prob

BEHAVIOR_MODELS = ("gaussian", "tanh_gaussian")
WARMUP_RULES = ("steps", "kl")


@dataclass
class PBRSConfig(BRSConfig):
    c: float = doc("Scale c of the adaptive shift (Eq. 5); the paper tunes it per task in {0.3, 0.5, 0.7, 0.9}.")
    g: str = doc("Monotone g of Eq. 5: softplus (the paper's main text) or identity (its appendix).")
    kl_clip: float = doc("u: the KL estimate is clipped to [0, u] (paper: 10).")
    kl_samples: int = doc("N: actions a_i ~ pi(.|s) in the Monte Carlo KL estimate.")
    behavior_lr: float = doc("Learning rate of the behaviour policy (MLE, Eq. 11).")
    behavior_entropy: float = doc("tau of the optional entropy term added to Eq. 11 (0: plain MLE).")
    behavior_model: str = doc("pi_beta's family: gaussian (unsquashed, sec. 4.4) or tanh_gaussian (the actor's own).")
    bc_warmup_until: str = doc("steps: the BC warm-up lasts bc_warmup_steps updates; kl: it lasts while the batch-mean KL "
                               "estimate is at least kl_clip (u), and at most bc_warmup_steps updates.")


G = {"softplus": F.softplus, "identity": lambda x: x}


@torch.no_grad()
def mc_kl(actor, behavior, obs: torch.Tensor, n: int) -> torch.Tensor:
    """Monte Carlo D_KL[pi(.|s) || pi_beta(.|s)] = (1/n) sum_i log pi(a_i|s) - log pi_beta(a_i|s),
    a_i ~ pi(.|s): (B,). ``actor(obs, n=n)`` returns samples and their log-densities;
    ``behavior.log_prob`` evaluates pi_beta. A tanh-Gaussian pi_beta (the actor's family): on the
    pre-tanh samples u_i (a_i = tanh(u_i)), where the log-Jacobians of the two cancel."""
    if isinstance(behavior, TanhGaussianActor):
        mean, log_std = actor.dist_params(obs)
        u = mean + log_std.exp() * torch.randn((n, *mean.shape), device=mean.device, dtype=mean.dtype)
        mb, lsb = behavior.dist_params(obs)
        return (gaussian_log_prob(u, mean, log_std) - gaussian_log_prob(u, mb, lsb)).mean(0)
    a, logp = actor(obs, n=n)  # (n, B, A), (n, B)
    logb = behavior.log_prob(obs.expand(n, *obs.shape), a)
    return (logp - logb).mean(0)


def gaussian_kl(mean_p, log_std_p, mean_q, log_std_q) -> torch.Tensor:
    """Closed-form D_KL[N(mean_p, std_p) || N(mean_q, std_q)] of diagonal Gaussians, summed over the
    last dim; also the KL between the tanh-squashed pair (tanh is a bijection)."""
    var_p, var_q = (2 * log_std_p).exp(), (2 * log_std_q).exp()
    return (log_std_q - log_std_p + (var_p + (mean_p - mean_q) ** 2) / (2 * var_q) - 0.5).sum(-1)


def adaptive_shift(kl: torch.Tensor, c: float, g: str, u: float) -> torch.Tensor:
    """b_k(s) = c g(clip(KL, 0, u))  (Eq. 5)."""
    return c * G[g](kl.clamp(0.0, u))


class PBRS(BRS):
    name = "pbrs"
    Config = PBRSConfig

    def __init__(self, cfg: PBRSConfig, obs_dim: int, act_dim: int):
        if cfg.g not in G:
            raise ConfigError(f"pbrs: g = '{cfg.g}' is unknown; choose softplus or identity")
        if cfg.behavior_model not in BEHAVIOR_MODELS:
            raise ConfigError(f"pbrs: behavior_model = '{cfg.behavior_model}' is unknown; choose "
                              f"{' or '.join(BEHAVIOR_MODELS)}")
        if cfg.bc_warmup_until not in WARMUP_RULES:
            raise ConfigError(f"pbrs: bc_warmup_until = '{cfg.bc_warmup_until}' is unknown; choose "
                              f"{' or '.join(WARMUP_RULES)}")
        super().__init__(cfg, obs_dim, act_dim)
        if cfg.bc_warmup_until == "kl":
            # the update at which the KL rule ended the warm-up (-1: not yet), saved with the
            # agent's state so that a resumed run knows; mirrored in a Python flag so that no
            # update after the warm-up reads a tensor
            self.register_buffer("bc_warmup_ended_at", torch.tensor(-1, dtype=torch.long))
        self._warmup_ended: bool | None = None
        self.behavior = (GaussianPolicy(obs_dim, act_dim, cfg.hidden) if cfg.behavior_model == "gaussian"
                         else TanhGaussianActor(obs_dim, act_dim, cfg.hidden))

    def extra_owners(self):
        return {"behavior": (list(self.behavior.parameters()), self.cfg.behavior_lr)}

    def pretrain_losses(self, batch):
        # Eq. 11: max E_D log pi_beta(a|s)  (+ tau H(pi_beta), estimated with one sample)
        logp = self.behavior.log_prob(batch["obs"], batch["act"])
        loss = -logp.mean()
        if self.cfg.behavior_entropy:
            _, logp_own = self.behavior(batch["obs"])
            loss = loss + self.cfg.behavior_entropy * logp_own.mean()
        return {"behavior": loss}, {"behavior/nll": -logp.mean(), "behavior/loss": loss}

    def kl_estimate(self, obs: torch.Tensor) -> torch.Tensor:
        """(1/N) sum_i log pi(a_i|s) - log pi_beta(a_i|s), a_i ~ pi(.|s): (B,)."""
        return mc_kl(self.actor, self.behavior, obs, self.cfg.kl_samples)

    @property
    def in_bc_warmup(self) -> bool:
        """The step rule's window; under the KL rule, only until the KL estimate fell below u."""
        if not super().in_bc_warmup or self.cfg.bc_warmup_until == "steps":
            return super().in_bc_warmup
        if self._warmup_ended is None:  # first asked (or after a resume): the saved state says
            self._warmup_ended = int(self.bc_warmup_ended_at) >= 0
        return not self._warmup_ended

    def load_full_state(self, state: dict) -> None:
        super().load_full_state(state)
        self._warmup_ended = None

    def shift(self, batch):
        kl = self.kl_estimate(batch["obs"])
        b = adaptive_shift(kl, self.cfg.c, self.cfg.g, self.cfg.kl_clip)  # Eq. 5
        m = {"shift/kl_mean": kl.mean()}
        if self.cfg.bc_warmup_until == "kl":
            if self.in_bc_warmup and bool(kl.mean() < self.cfg.kl_clip):  # read during the warm-up only
                self.bc_warmup_ended_at.fill_(self.num_updates)
                self._warmup_ended = True
            m["actor/bc_warmup_ended_at"] = self.bc_warmup_ended_at.float()
        return b, -b, m  # Eq. 6
