"""PBRS's adaptive shift (Eq. 5-6) and BRS's losses (Eq. 3, 4, 9), checked against hand-computed values."""

import math

import numpy as np
import torch

from offline_rl_bench.algos.brs import BRS, BRSConfig, ood_loss
from offline_rl_bench.algos.pbrs import PBRS, PBRSConfig, adaptive_shift, mc_kl
from offline_rl_bench.core.config import resolve
from offline_rl_bench.nets import GaussianPolicy, TanhGaussianActor
from tests.conftest import ACT, OBS
from tests.test_contract import batch


def _agent(cls, cfg_cls, name, **over):
    cfg, _ = resolve(cfg_cls, name, "hopper-medium-v2", {"hidden": [32, 32], "batch_size": 16, **over})
    torch.manual_seed(0)
    return cls(cfg, OBS, ACT)


def _gauss_kl(m1, s1, m2, s2):
    """KL(N(m1, s1^2) || N(m2, s2^2)), diagonal, summed over the last dim: the closed form."""
    return (np.log(s2 / s1) + (s1**2 + (m1 - m2) ** 2) / (2 * s2**2) - 0.5).sum(-1)


def _mc_kl_with_error(actor, behavior, obs, n=50_000, reps=8):
    torch.manual_seed(3)
    r = torch.stack([mc_kl(actor, behavior, obs, n) for _ in range(reps)]).double().numpy()
    return r.mean(0), r.std(0, ddof=1) / np.sqrt(reps)


def test_mc_kl_of_two_tanh_gaussians_equals_the_closed_form_of_their_base_gaussians():
    # tanh is a bijection, so KL(tanh N1 || tanh N2) = KL(N1 || N2): an independent value.
    torch.manual_seed(0)
    pi, beta = TanhGaussianActor(OBS, ACT, [16]), TanhGaussianActor(OBS, ACT, [16])
    obs = torch.randn(4, OBS)
    with torch.no_grad():
        (m1, l1), (m2, l2) = pi.dist_params(obs), beta.dist_params(obs)
    exact = _gauss_kl(m1.double().numpy(), l1.exp().double().numpy(), m2.double().numpy(), l2.exp().double().numpy())
    est, se = _mc_kl_with_error(pi, beta, obs)
    assert exact.min() > 0.05  # a non-trivial pair
    np.testing.assert_array_less(np.abs(est - exact), 5 * se + 1e-3)


def test_mc_kl_of_tanh_gaussian_against_plain_gaussian_matches_numerical_integration():
    # PBRS's actual pair: pi is tanh-squashed, pi_beta an unsquashed Gaussian. 1-D actions, so
    # KL = E_u~N(m, s)[log N(u; m, s) - log(1 - tanh(u)^2) - log N(tanh(u); mb, sb)], by quadrature.
    from scipy import integrate, stats

    torch.manual_seed(1)
    pi, beta = TanhGaussianActor(2, 1, [8]), GaussianPolicy(2, 1, [8])
    obs = torch.randn(3, 2)
    with torch.no_grad():
        (m, ls), (mb, lsb) = pi.dist_params(obs), beta.dist_params(obs)
    exact = []
    for i in range(3):
        mu, s, mub, sb = float(m[i, 0]), float(ls[i, 0].exp()), float(mb[i, 0]), float(lsb[i, 0].exp())

        def integrand(u, mu=mu, s=s, mub=mub, sb=sb):
            log_sech2 = -2.0 * (abs(u) + np.log1p(np.exp(-2.0 * abs(u))) - np.log(2.0))  # log(1 - tanh^2 u)
            log_pi = stats.norm.logpdf(u, mu, s) - log_sech2
            return stats.norm.pdf(u, mu, s) * (log_pi - stats.norm.logpdf(np.tanh(u), mub, sb))

        exact.append(integrate.quad(integrand, mu - 12 * s, mu + 12 * s, limit=200)[0])
    est, se = _mc_kl_with_error(pi, beta, obs)
    np.testing.assert_array_less(np.abs(est - np.array(exact)), 5 * se + 1e-3)


def test_adaptive_shift_clips_on_both_sides():
    kl = torch.tensor([-3.0, 0.0, 0.5, 5.0, 12.0])
    b = adaptive_shift(kl, 0.5, "softplus", 10.0)
    want = [0.5 * math.log1p(math.exp(x)) for x in (0.0, 0.0, 0.5, 5.0, 10.0)]  # clip to [0, 10], then softplus
    torch.testing.assert_close(b, torch.tensor(want))
    b = adaptive_shift(kl, 0.3, "identity", 2.0)
    torch.testing.assert_close(b, torch.tensor([0.0, 0.0, 0.15, 0.6, 0.6]))


def test_pbrs_shift_feeds_the_clipped_kl_to_both_directions(monkeypatch):
    agent = _agent(PBRS, PBRSConfig, "pbrs", pretrain_steps=0)
    assert agent.cfg.c == 0.3  # a medium task takes the small c (algorithms/pbrs.toml)
    b = batch(n=5)
    kl = torch.tensor([-1.0, 0.0, 2.0, 9.0, 30.0])
    monkeypatch.setattr(agent, "kl_estimate", lambda obs: kl)
    bp, bm, m = agent.shift(b)
    assert m["shift/kl_mean"] == kl.mean()
    want = torch.tensor([0.3 * math.log1p(math.exp(x)) for x in (0.0, 0.0, 2.0, 9.0, 10.0)])
    torch.testing.assert_close(bp, want)
    torch.testing.assert_close(bm, -want)


def test_pbrs_shift_takes_no_gradient_and_kl_uses_the_difference_of_logs():
    agent = _agent(PBRS, PBRSConfig, "pbrs", pretrain_steps=0)
    bp, _, _ = agent.shift(batch())
    assert not bp.requires_grad
    # The paper's printed ratio of logs would give about 1 for identical policies; the KL gives 0.
    agent.behavior = TanhGaussianActor(OBS, ACT, [32, 32], style=agent.cfg.actor_style)
    agent.behavior.load_state_dict(agent.actor.state_dict())
    torch.testing.assert_close(agent.kl_estimate(batch()["obs"]), torch.zeros(16), atol=1e-5, rtol=0)


def test_behaviour_policy_trains_in_pretraining_and_stays_frozen_after():
    agent = _agent(PBRS, PBRSConfig, "pbrs", pretrain_steps=3)

    def snap(mod):
        return [p.detach().clone() for p in mod.parameters()]

    def same(a, b):
        return all(torch.equal(x, y) for x, y in zip(a, b, strict=True))

    beh0, actor0, critic0 = snap(agent.behavior), snap(agent.actor), snap(agent.critic)
    for i in range(3):
        agent.update(batch(i))
    assert not same(beh0, snap(agent.behavior))  # Eq. 11 fits pi_beta ...
    assert same(actor0, snap(agent.actor)) and same(critic0, snap(agent.critic))  # ... and nothing else
    beh1, actor1 = snap(agent.behavior), snap(agent.actor)
    for i in range(5):
        agent.update(batch(10 + i))
    assert same(beh1, snap(agent.behavior))  # frozen in the main phase
    assert not same(actor1, snap(agent.actor))


def test_pbrs_c_per_dataset_type():
    c = {t: resolve(PBRSConfig, "pbrs", t)[0].c for t in
         ("hopper-medium-v2", "hopper-medium-replay-v2", "hopper-medium-expert-v2", "hopper-expert-v2",
          "walker2d-medium-replica")}
    assert c == {"hopper-medium-v2": 0.3, "hopper-medium-replay-v2": 0.5, "hopper-medium-expert-v2": 0.7,
                 "hopper-expert-v2": 0.9, "walker2d-medium-replica": 0.3}


def test_brs_target_and_ood_gradient():
    agent = _agent(BRS, BRSConfig, "brs", b_plus=2.0, b_minus=-3.0)
    b = batch()
    torch.manual_seed(1)
    ctx = agent.prepare(b)
    y, _ = agent.critic_target(b, ctx)
    torch.manual_seed(1)
    y0, _ = super(BRS, agent).critic_target(b, ctx)
    torch.testing.assert_close(y, y0 + 2.0)  # Eq. 3: r + b+ + gamma Q'
    q = torch.randn(2, 4, 16, requires_grad=True)
    loss = ood_loss(q, q.detach(), -3.0)
    loss.backward()
    # d/dQ of mean (Q - (sg Q + b-))^2 is -2 b- / (K B) per entry: Q is pushed down where b- < 0
    torch.testing.assert_close(q.grad, torch.full_like(q, 2 * 3.0 / (4 * 16)))


def test_pbrs_bc_warmup_uses_dataset_log_likelihood():
    agent = _agent(PBRS, PBRSConfig, "pbrs", pretrain_steps=0, bc_warmup_steps=3)
    b = batch()
    assert agent.in_bc_warmup
    losses, m = agent.losses(b)
    assert "actor/bc_logp" in m
    agent.num_updates = 3
    assert not agent.in_bc_warmup
    _, m = agent.losses(b)
    assert "actor/q_pi" in m


def test_gaussian_kl_is_the_closed_form():
    from offline_rl_bench.algos.pbrs import gaussian_kl

    g = torch.Generator().manual_seed(0)
    m1, m2, l1, l2 = (torch.randn(5, ACT, generator=g, dtype=torch.float64) for _ in range(4))
    want = torch.distributions.kl_divergence(torch.distributions.Normal(m1, l1.exp()),
                                             torch.distributions.Normal(m2, l2.exp())).sum(-1)
    torch.testing.assert_close(gaussian_kl(m1, l1, m2, l2), want)
    np.testing.assert_allclose(gaussian_kl(m1, l1, m2, l2).numpy(),
                               _gauss_kl(m1.numpy(), l1.exp().numpy(), m2.numpy(), l2.exp().numpy()))


def test_the_pre_tanh_estimate_equals_the_action_space_estimate_on_the_same_draws():
    """With a tanh-Gaussian pi_beta the KL is estimated on the pre-tanh samples; on the same draws
    it equals the action-space difference log pi(a) - log pi_beta(a) (where no action is clipped),
    so the shortcut changes the arithmetic's stability, not its value."""
    torch.manual_seed(0)
    pi, beta = TanhGaussianActor(OBS, ACT, [16]).double(), TanhGaussianActor(OBS, ACT, [16]).double()
    obs = torch.randn(6, OBS, dtype=torch.float64)
    torch.manual_seed(5)
    fast = mc_kl(pi, beta, obs, 64)
    torch.manual_seed(5)  # the same normal draws, mapped to actions
    mean, log_std = pi.dist_params(obs)
    u = mean + log_std.exp() * torch.randn((64, *mean.shape), dtype=torch.float64)
    a = torch.tanh(u)
    from offline_rl_bench.nets.actors import gaussian_log_prob, tanh_log_det

    logp = gaussian_log_prob(u, mean, log_std) - tanh_log_det(u)
    slow = (logp - beta.log_prob(obs.expand(64, *obs.shape), a, eps=0.0)).mean(0)
    torch.testing.assert_close(fast, slow.detach(), atol=1e-9, rtol=1e-9)


def test_a_tanh_gaussian_behaviour_model_is_fitted_and_used(monkeypatch):
    agent = _agent(PBRS, PBRSConfig, "pbrs", pretrain_steps=40, behavior_model="tanh_gaussian")
    assert isinstance(agent.behavior, TanhGaussianActor)
    nll = [agent.update(batch(0))["behavior/nll"] for _ in range(40)]  # one batch: the fit must improve
    assert float(nll[-1]) < float(nll[0])
    m = agent.update(batch(1))  # the main phase: b_k from the same-family KL
    assert torch.isfinite(torch.as_tensor(float(m["shift/kl_mean"])))


def test_an_unknown_behaviour_model_is_refused():
    import pytest

    from offline_rl_bench.errors import ConfigError

    with pytest.raises(ConfigError, match="behavior_model"):
        _agent(PBRS, PBRSConfig, "pbrs", behavior_model="mixture")


def test_the_kl_rule_ends_the_warm_up_when_the_kl_falls_below_u_and_not_before():
    # u far above any estimate: the warm-up ends at the first main-phase update, which is SAC's
    agent = _agent(PBRS, PBRSConfig, "pbrs", pretrain_steps=0, bc_warmup_steps=50, bc_warmup_until="kl",
                   kl_clip=1e9)
    assert agent.in_bc_warmup
    m = agent.update(batch(0))
    assert "actor/q_pi" in m and int(m["actor/bc_warmup_ended_at"]) == 0
    assert "actor/q_pi" in agent.update(batch(1)) and not agent.in_bc_warmup
    # u below every estimate: the warm-up runs its full bc_warmup_steps, then stops
    agent = _agent(PBRS, PBRSConfig, "pbrs", pretrain_steps=0, bc_warmup_steps=4, bc_warmup_until="kl",
                   kl_clip=1e-9)
    ms = [agent.update(batch(i)) for i in range(6)]
    assert ["actor/bc_logp" in m for m in ms] == [True] * 4 + [False] * 2
    assert all(int(m["actor/bc_warmup_ended_at"]) == -1 for m in ms)
    # the step rule ignores the KL
    agent = _agent(PBRS, PBRSConfig, "pbrs", pretrain_steps=0, bc_warmup_steps=3, kl_clip=1e9)
    assert ["actor/bc_logp" in agent.update(batch(i)) for i in range(4)] == [True, True, True, False]


def test_a_resumed_agent_knows_that_the_kl_rule_ended_its_warm_up():
    a = _agent(PBRS, PBRSConfig, "pbrs", pretrain_steps=0, bc_warmup_steps=50, bc_warmup_until="kl", kl_clip=1e9)
    a.update(batch(0))
    state = a.full_state()
    b = _agent(PBRS, PBRSConfig, "pbrs", pretrain_steps=0, bc_warmup_steps=50, bc_warmup_until="kl", kl_clip=1e9)
    assert b.in_bc_warmup
    b.load_full_state(state)
    b.num_updates = a.num_updates
    assert not b.in_bc_warmup and int(b.bc_warmup_ended_at) == 0
