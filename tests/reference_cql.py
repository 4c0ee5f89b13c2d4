"""A straightforward CQL(H), written the usual way (CORL's cql.py shape): two separate
``nn.Sequential`` critics, one forward pass per action set, plain Adam, one optimiser and one
backward pass per loss. Used by the CQL benchmark and by the test that the suite's batched CQL
computes the same losses."""

from __future__ import annotations

import copy
import math

import torch
from torch import nn


def mlp(i: int, o: int, hidden: list[int]) -> nn.Sequential:
    layers, d = [], i
    for h in hidden:
        layers += [nn.Linear(d, h), nn.ReLU()]
        d = h
    return nn.Sequential(*layers, nn.Linear(d, o))


def copy_member(ens_critic, member: int, hidden: list[int]) -> nn.Sequential:
    """One member of the suite's ``EnsembleCritic`` as a separate ``nn.Sequential`` critic."""
    q = mlp(ens_critic.net.layers[0].in_dim, 1, hidden)
    linears = [m for m in q if isinstance(m, nn.Linear)]
    with torch.no_grad():
        for lin, layer in zip(linears, ens_critic.net.layers, strict=True):
            lin.weight.copy_(layer.weight[member].T)
            lin.bias.copy_(layer.bias[member, 0])
    return q


def tanh_gaussian_sample(actor: nn.Module, obs: torch.Tensor):
    """a = tanh(u), u ~ N(mean, std) from an MLP emitting (mean, log_std); with log pi(a|s)."""
    mean, log_std = actor(obs).chunk(2, -1)
    dist = torch.distributions.Normal(mean, log_std.clamp(-5, 2).exp())
    u = dist.rsample()
    a = torch.tanh(u)
    return a, (dist.log_prob(u) - torch.log(1 - a.pow(2) + 1e-6)).sum(-1)


def critic_loss(q1, q2, obs, act, y, sets, alpha: float, temp: float = 1.0):
    """TD + CQL(H) penalty, one critic and one action set at a time.

    ``sets``: [(actions (N, B, A), log density (N, B))] for uniform, pi(.|s), pi(.|s')."""
    n, b = sets[0][0].shape[:2]
    obs_rep = obs.unsqueeze(0).expand(n, *obs.shape).reshape(n * b, -1)
    total = 0.0
    for q in (q1, q2):
        q_data = q(torch.cat([obs, act], -1)).squeeze(-1)
        td = ((q_data - y) ** 2).mean()
        cat = []
        for acts, logp in sets:
            q_set = q(torch.cat([obs_rep, acts.reshape(n * b, -1)], -1)).view(n, b)
            cat.append(q_set - logp)
        lse = temp * torch.logsumexp(torch.cat(cat, 0) / temp, dim=0)
        total = total + td + alpha * (lse.mean() - q_data.mean())
    return total


@torch.no_grad()
def polyak(*pairs, tau: float = 0.005) -> None:
    """target <- (1 - tau) target + tau source, parameter by parameter, for each (target, source)."""
    for target, source in pairs:
        for pt, ps in zip(target.parameters(), source.parameters(), strict=True):
            pt.mul_(1 - tau).add_(tau * ps)


class RefSACBase:
    """What the straightforward CQL, BRS and PBRS share, written as CORL writes it: an actor, two
    critics and their targets, one plain Adam per part; the temperature step, then the actor
    step against the critics, the Bellman target, and the Polyak step after the critic's."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int], actor_lr: float, alpha_lr: float):
        self.actor = mlp(obs_dim, 2 * act_dim, hidden)
        self.q1, self.q2 = mlp(obs_dim + act_dim, 1, hidden), mlp(obs_dim + act_dim, 1, hidden)
        self.q1_t, self.q2_t = copy.deepcopy(self.q1), copy.deepcopy(self.q2)
        self.log_alpha = torch.zeros((), requires_grad=True)
        self.opt_a = torch.optim.Adam(self.actor.parameters(), actor_lr, foreach=False)
        self.opt_q = torch.optim.Adam([*self.q1.parameters(), *self.q2.parameters()], 3e-4, foreach=False)
        self.opt_al = torch.optim.Adam([self.log_alpha], alpha_lr, foreach=False)
        self.act_dim = act_dim

    def sample(self, obs):
        return tanh_gaussian_sample(self.actor, obs)

    def actor_and_alpha_step(self, obs) -> None:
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

    @torch.no_grad()
    def target(self, b) -> torch.Tensor:
        na, _ = self.sample(b["next_obs"])
        xn = torch.cat([b["next_obs"], na], -1)
        return b["rew"] + 0.99 * (1 - b["done"]) * torch.min(self.q1_t(xn), self.q2_t(xn)).squeeze(-1)

    def critic_step(self, loss) -> None:
        self.opt_q.zero_grad()
        loss.backward()
        self.opt_q.step()
        polyak((self.q1_t, self.q1), (self.q2_t, self.q2))


class RefCQL(RefSACBase):
    """The full update, for the benchmark."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int], n_actions: int = 10, alpha: float = 10.0):
        super().__init__(obs_dim, act_dim, hidden, actor_lr=3e-5, alpha_lr=3e-4)
        self.n, self.alpha = n_actions, alpha

    def update(self, b):
        obs, n = b["obs"], self.n
        bsz = obs.shape[0]
        self.actor_and_alpha_step(obs)
        y = self.target(b)
        with torch.no_grad():
            rep = lambda t: t.unsqueeze(0).expand(n, *t.shape).reshape(n * bsz, -1)  # noqa: E731
            uni = torch.rand(n, bsz, self.act_dim) * 2 - 1
            cur, cur_lp = self.sample(rep(obs))
            nxt, nxt_lp = self.sample(rep(b["next_obs"]))
            sets = [(uni, torch.full((n, bsz), self.act_dim * math.log(0.5))),
                    (cur.view(n, bsz, -1), cur_lp.view(n, bsz)), (nxt.view(n, bsz, -1), nxt_lp.view(n, bsz))]
        self.critic_step(critic_loss(self.q1, self.q2, obs, b["act"], y, sets, self.alpha))
