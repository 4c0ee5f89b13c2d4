"""PBRS's adaptive shift (Eq. 5-6) and BRS's losses (Eq. 3, 4, 9), checked against hand-computed values."""

import torch
import torch.nn.functional as F

from offline_rl_bench.algos.brs import BRS, BRSConfig, ood_loss
from offline_rl_bench.algos.pbrs import PBRS, PBRSConfig
from offline_rl_bench.core.config import resolve
from tests.conftest import ACT, OBS
from tests.test_contract import batch


def _agent(cls, cfg_cls, name, **over):
    cfg, _ = resolve(cfg_cls, name, "hopper-medium-v2", {"hidden": [32, 32], "batch_size": 16, **over})
    torch.manual_seed(0)
    return cls(cfg, OBS, ACT)


def test_pbrs_shift_is_c_g_of_clipped_monte_carlo_kl():
    agent = _agent(PBRS, PBRSConfig, "pbrs", pretrain_steps=0)
    b = batch()
    torch.manual_seed(5)
    bp, bm = agent.shift(b)
    torch.manual_seed(5)
    a, logp = agent.actor(b["obs"], n=agent.cfg.kl_samples)
    logb = agent.behavior.log_prob(b["obs"].expand(agent.cfg.kl_samples, *b["obs"].shape), a)
    kl = (logp - logb).mean(0)  # the difference of logs, not the paper's printed ratio
    want = agent.cfg.c * F.softplus(kl.clamp(0, agent.cfg.kl_clip))
    torch.testing.assert_close(bp, want)
    torch.testing.assert_close(bm, -want)
    assert not bp.requires_grad
    assert agent.cfg.c == 0.3  # a medium task takes the small c (algorithms/pbrs.toml)


def test_pbrs_c_per_dataset_type():
    c = {t: resolve(PBRSConfig, "pbrs", t)[0].c for t in
         ("hopper-medium-v2", "hopper-medium-replay-v2", "hopper-medium-expert-v2", "hopper-expert-v2",
          "walker2d-medium-replica")}
    assert c == {"hopper-medium-v2": 0.3, "hopper-medium-replay-v2": 0.5, "hopper-medium-expert-v2": 0.7,
                 "hopper-expert-v2": 0.9, "walker2d-medium-replica": 0.3}


def test_identity_g_and_clip():
    agent = _agent(PBRS, PBRSConfig, "pbrs", pretrain_steps=0, g="identity", kl_clip=0.25)
    bp, _ = agent.shift(batch())
    assert bp.max() <= agent.cfg.c * 0.25 + 1e-6 and bp.min() >= 0


def test_brs_target_and_ood_gradient():
    agent = _agent(BRS, BRSConfig, "brs", b_plus=2.0, b_minus=-3.0)
    b = batch()
    torch.manual_seed(1)
    y = agent.critic_target(b)
    torch.manual_seed(1)
    y0 = super(BRS, agent).critic_target(b)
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
