"""A straightforward BRS and PBRS (PBRS paper, Eq. 3-6 and 9), written the way CORL and d3rlpy
write CQL (``tests/reference_cql.py``): two separate ``nn.Sequential`` critics, one forward pass
per critic and per action set, states repeated for every sampled action (the actor and the
behaviour policy run once per repeated row), plain Adam, one optimiser and one backward pass per
loss. Used by the BRS/PBRS benchmark pairs (``tests/benchmarks/bench_updates.py``) and by
``tests/test_brs_reference.py``, which checks that the suite's batched BRS/PBRS compute the same
critic loss, gradients and shifts."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from tests.reference_cql import RefSACBase, mlp


def repeat(t: torch.Tensor, n: int) -> torch.Tensor:
    """(B, d) -> (n * B, d): the rows repeated n times (row j * B + i is state i)."""
    return t.unsqueeze(0).expand(n, *t.shape).reshape(n * t.shape[0], -1)


def brs_critic_loss(q1, q2, obs, act, y, b_plus, b_minus, ood_acts):
    """Eq. 9, one critic at a time: E_D[(Q - (y + b+))^2] + E_s E_a~pi[(Q - (sg Q + b-))^2].

    ``y``: r + gamma Q'(s', a'), (B,); ``b_plus``, ``b_minus``: (B,); ``ood_acts``: (K, B, A)."""
    k, b = ood_acts.shape[:2]
    x_ood = torch.cat([repeat(obs, k), ood_acts.reshape(k * b, -1)], -1)
    b_minus_rep = b_minus.repeat(k)
    total = 0.0
    for q in (q1, q2):
        q_data = q(torch.cat([obs, act], -1)).squeeze(-1)
        td = ((q_data - (y + b_plus)) ** 2).mean()
        q_ood = q(x_ood).squeeze(-1)
        ood = ((q_ood - (q_ood.detach() + b_minus_rep)) ** 2).mean()
        total = total + td + ood
    return total


def gaussian_log_prob(net, obs, act):
    """log pi_beta(a|s) of an MLP emitting (mean, log_std), log-std clamped to [-5, 2]."""
    mean, log_std = net(obs).chunk(2, -1)
    return torch.distributions.Normal(mean, log_std.clamp(-5, 2).exp()).log_prob(act).sum(-1)


def pbrs_shift(kl: torch.Tensor, c: float, u: float = 10.0) -> torch.Tensor:
    """b_k(s) = c softplus(clip(KL, 0, u)) (Eq. 5)."""
    return c * F.softplus(kl.clamp(0.0, u))


class RefBRS(RefSACBase):
    """The full BRS update (constant b+ and b-), for the benchmark."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int], n_ood: int = 10,
                 b_plus: float = 5.0, b_minus: float = -5.0):
        super().__init__(obs_dim, act_dim, hidden, actor_lr=3e-5, alpha_lr=3e-5)
        self.n_ood, self.b_plus, self.b_minus = n_ood, b_plus, b_minus

    def shifts(self, obs):
        ones = torch.ones(obs.shape[0])
        return self.b_plus * ones, self.b_minus * ones

    def update(self, b):
        obs, k = b["obs"], self.n_ood
        b_plus, b_minus = self.shifts(obs)  # from the actor before its step, as the suite's
        self.actor_and_alpha_step(obs)
        y = self.target(b)
        with torch.no_grad():
            ood, _ = self.sample(repeat(obs, k))
        self.critic_step(brs_critic_loss(self.q1, self.q2, obs, b["act"], y, b_plus, b_minus,
                                         ood.view(k, obs.shape[0], -1)))


class RefPBRS(RefBRS):
    """PBRS's main-phase update: BRS with b+ = -b- = b_k(s) from the Monte Carlo KL of N actions
    a_i ~ pi(.|s) against the frozen behaviour policy (Eq. 5-6)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int], n_ood: int = 10, kl_samples: int = 10,
                 c: float = 0.5):
        super().__init__(obs_dim, act_dim, hidden, n_ood)
        self.behavior = mlp(obs_dim, 2 * act_dim, hidden)
        for p in self.behavior.parameters():
            p.requires_grad_(False)
        self.kl_samples, self.c = kl_samples, c

    def shifts(self, obs):
        with torch.no_grad():
            rep = repeat(obs, self.kl_samples)
            a, logp = self.sample(rep)
            kl = (logp - gaussian_log_prob(self.behavior, rep, a)).view(self.kl_samples, -1).mean(0)
            shift = pbrs_shift(kl, self.c)
        return shift, -shift
