"""A straightforward IQL, written as CORL's ``algorithms/offline/iql.py`` writes it: twin Q
networks, a V network and a Gaussian policy with a tanh mean and a state-independent log-std,
each with its own Adam (plain, ``foreach=False``); V steps first, then Q (with the Polyak
update), then the actor. Used by the IQL benchmark pair (``tests/benchmarks/bench_updates.py``)
and by the test that it computes the suite's IQL losses (``tests/test_references.py``).

One deviation makes the reference faster, not slower: the policy's log-density is
``Normal(...).log_prob(a).sum(-1)``, where CORL builds a ``MultivariateNormal`` with a diagonal
``scale_tril`` (the same density, through a triangular solve). No learning-rate schedule: the
benchmark's suite agent has no horizon either, so neither runs CORL's cosine schedule."""

from __future__ import annotations

import copy

import torch

from tests.reference_cql import mlp, polyak


class RefIQL:
    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int], expectile: float = 0.7,
                 beta: float = 3.0, max_weight: float = 100.0, gamma: float = 0.99, lr: float = 3e-4):
        self.expectile, self.beta, self.max_weight, self.gamma = expectile, beta, max_weight, gamma
        self.actor = mlp(obs_dim, act_dim, hidden)
        self.log_std = torch.zeros(act_dim, requires_grad=True)
        self.q1, self.q2 = mlp(obs_dim + act_dim, 1, hidden), mlp(obs_dim + act_dim, 1, hidden)
        self.q1_t, self.q2_t = copy.deepcopy(self.q1), copy.deepcopy(self.q2)
        self.v = mlp(obs_dim, 1, hidden)
        self.opt_v = torch.optim.Adam(self.v.parameters(), lr, foreach=False)
        self.opt_q = torch.optim.Adam([*self.q1.parameters(), *self.q2.parameters()], lr, foreach=False)
        self.opt_a = torch.optim.Adam([*self.actor.parameters(), self.log_std], lr, foreach=False)

    def losses(self, b: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """V's, Q's and the actor's losses, all from the pre-step parameters, as in CORL: there
        V steps before Q's loss is formed, but Q's target reads V(s') computed before, detached,
        and the actor's weights the advantage computed before V's step."""
        x = torch.cat([b["obs"], b["act"]], -1)
        with torch.no_grad():
            target_q = torch.min(self.q1_t(x), self.q2_t(x)).squeeze(-1)
            next_v = self.v(b["next_obs"]).squeeze(-1)
        v = self.v(b["obs"]).squeeze(-1)
        adv = target_q - v
        v_loss = (torch.abs(self.expectile - (adv < 0).float()) * adv**2).mean()  # CORL's asymmetric_l2_loss
        y = b["rew"] + (1 - b["done"]) * self.gamma * next_v
        q_loss = (((self.q1(x).squeeze(-1) - y) ** 2).mean() + ((self.q2(x).squeeze(-1) - y) ** 2).mean()) / 2
        w = torch.exp(self.beta * adv.detach()).clamp(max=self.max_weight)
        dist = torch.distributions.Normal(torch.tanh(self.actor(b["obs"])), self.log_std.clamp(-20.0, 2.0).exp())
        actor_loss = (w * -dist.log_prob(b["act"]).sum(-1)).mean()
        return v_loss, q_loss, actor_loss

    def update(self, b: dict) -> None:
        v_loss, q_loss, actor_loss = self.losses(b)
        for opt, loss in ((self.opt_v, v_loss), (self.opt_q, q_loss), (self.opt_a, actor_loss)):
            opt.zero_grad()
            loss.backward()
            opt.step()
            if opt is self.opt_q:
                polyak((self.q1_t, self.q1), (self.q2_t, self.q2))
