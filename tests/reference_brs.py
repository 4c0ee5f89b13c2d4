"""A straightforward BRS and PBRS (PBRS paper, Eq. 3-6 and 9), written the way CORL and d3rlpy
write CQL (``tests/reference_cql.py``): two separate ``nn.Sequential`` critics, one forward pass
per critic and per action set, states repeated for every sampled action (the actor and the
behaviour policy run once per repeated row), plain Adam, one optimiser and one backward pass per
loss. Used by the BRS/PBRS benchmark pairs (``tests/benchmarks/bench_updates.py``) and by
``tests/test_brs_reference.py``, which checks that the suite's batched BRS/PBRS compute the same
critic loss, gradients and shifts."""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F

from tests.reference_cql import mlp, tanh_gaussian_sample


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


class RefBRS:
    """The full BRS update (constant b+ and b-), for the benchmark."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int], n_ood: int = 10,
                 b_plus: float = 5.0, b_minus: float = -5.0):
        self.actor = mlp(obs_dim, 2 * act_dim, hidden)
        self.q1, self.q2 = mlp(obs_dim + act_dim, 1, hidden), mlp(obs_dim + act_dim, 1, hidden)
        self.q1_t, self.q2_t = copy.deepcopy(self.q1), copy.deepcopy(self.q2)
        self.log_alpha = torch.zeros((), requires_grad=True)
        self.opt_a = torch.optim.Adam(self.actor.parameters(), 3e-5, foreach=False)
        self.opt_q = torch.optim.Adam([*self.q1.parameters(), *self.q2.parameters()], 3e-4, foreach=False)
        self.opt_al = torch.optim.Adam([self.log_alpha], 3e-5, foreach=False)
        self.n_ood, self.act_dim, self.b_plus, self.b_minus = n_ood, act_dim, b_plus, b_minus

    def sample(self, obs):
        return tanh_gaussian_sample(self.actor, obs)

    def shifts(self, obs):
        ones = torch.ones(obs.shape[0])
        return self.b_plus * ones, self.b_minus * ones

    def update(self, b):
        obs, k = b["obs"], self.n_ood
        bsz = obs.shape[0]
        b_plus, b_minus = self.shifts(obs)
        a_pi, lp = self.sample(obs)
        al = -(self.log_alpha * (lp.detach() - self.act_dim)).mean()
        self.opt_al.zero_grad()
        al.backward()
        self.opt_al.step()
        alpha = self.log_alpha.exp().detach()
        x = torch.cat([obs, a_pi], -1)
        pl = (alpha * lp - torch.min(self.q1(x), self.q2(x)).squeeze(-1)).mean()
        self.opt_a.zero_grad()
        pl.backward()
        self.opt_a.step()
        with torch.no_grad():
            na, _ = self.sample(b["next_obs"])
            xn = torch.cat([b["next_obs"], na], -1)
            y = b["rew"] + 0.99 * (1 - b["done"]) * torch.min(self.q1_t(xn), self.q2_t(xn)).squeeze(-1)
            ood, _ = self.sample(repeat(obs, k))
        ql = brs_critic_loss(self.q1, self.q2, obs, b["act"], y, b_plus, b_minus, ood.view(k, bsz, -1))
        self.opt_q.zero_grad()
        ql.backward()
        self.opt_q.step()
        with torch.no_grad():
            for t, s in ((self.q1_t, self.q1), (self.q2_t, self.q2)):
                for pt, ps in zip(t.parameters(), s.parameters(), strict=True):
                    pt.mul_(0.995).add_(0.005 * ps)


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
