"""The suite's batched BRS and PBRS compute the same critic loss, gradients and shifts as the
straightforward ones of ``tests/reference_brs.py``, given the same networks, batch, targets and
sampled actions (the BRS/PBRS counterpart of ``tests/test_cql.py``)."""

import pytest
import torch

from offline_rl_bench.algos.brs import BRS, BRSConfig
from offline_rl_bench.algos.pbrs import PBRS, PBRSConfig
from offline_rl_bench.core.config import resolve
from offline_rl_bench.core.sac import SACAgent
from tests.conftest import ACT, OBS
from tests.reference_brs import brs_critic_loss, gaussian_log_prob, pbrs_shift
from tests.reference_cql import copy_member, mlp

HIDDEN, B, K = [32, 32, 32], 16, 4


def _batch(g):
    return {"obs": torch.randn(B, OBS, generator=g), "act": torch.rand(B, ACT, generator=g) * 2 - 1,
            "next_obs": torch.randn(B, OBS, generator=g)}


def _fixed_actor(monkeypatch, agent, acts, logp):
    """The agent's actor, asked for ``n`` actions per state, returns the given ones; single
    samples (the actor's own loss) come from the real actor."""
    real = agent.actor.forward

    def forward(obs, deterministic=False, n=None, eps=None):
        if n is None:
            return real(obs, deterministic, n, eps)
        assert n == acts.shape[0] and obs.shape[0] == acts.shape[1]
        return acts, logp
    monkeypatch.setattr(agent.actor, "forward", forward)


@pytest.mark.parametrize("shift", ["constant", "per_state"])
def test_batched_brs_matches_one_forward_per_critic(monkeypatch, shift):
    """The critic loss of the agent's own ``losses()`` (TD term on y + b+, then the OOD term)
    against the reference, with the backbone's target y fixed and the OOD actions given."""
    cfg, _ = resolve(BRSConfig, "brs", "t", {"hidden": HIDDEN, "batch_size": B, "n_ood_actions": K})
    torch.manual_seed(0)
    agent = BRS(cfg, OBS, ACT)
    g = torch.Generator().manual_seed(1)
    batch = {**_batch(g), "rew": torch.randn(B, generator=g), "done": torch.zeros(B)}
    y = torch.randn(B, generator=g)
    ood = torch.rand(K, B, ACT, generator=g) * 2 - 1
    _fixed_actor(monkeypatch, agent, ood, torch.zeros(K, B))
    monkeypatch.setattr(SACAgent, "critic_target", lambda self, batch, ctx: (y, {}))  # BRS adds b+ to it
    if shift == "per_state":  # PBRS's case: b+ = -b- differs per state
        b = torch.rand(B, generator=g) * 3
        monkeypatch.setattr(agent, "shift", lambda batch: (b, -b, {}))
    b_plus, b_minus, _ = agent.shift(batch)
    losses, metrics = agent.losses(batch)
    suite = losses["critic"]
    q1, q2 = copy_member(agent.critic, 0, HIDDEN), copy_member(agent.critic, 1, HIDDEN)
    ref = brs_critic_loss(q1, q2, batch["obs"], batch["act"], y, b_plus, b_minus, ood)
    torch.testing.assert_close(suite, ref, rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(metrics["q/target_mean"], (y + b_plus).mean())
    suite.backward()
    ref.backward()
    for member, q in ((0, q1), (1, q2)):
        lin = [m for m in q if isinstance(m, torch.nn.Linear)]
        for l_ref, layer in zip(lin, agent.critic.net.layers, strict=True):
            assert l_ref.weight.grad.abs().sum() > 0
            torch.testing.assert_close(layer.weight.grad[member], l_ref.weight.grad.T, rtol=1e-4, atol=1e-4)
            torch.testing.assert_close(layer.bias.grad[member, 0], l_ref.bias.grad, rtol=1e-4, atol=1e-4)


def test_brs_critic_target_adds_b_plus():
    cfg, _ = resolve(BRSConfig, "brs", "t", {"hidden": HIDDEN, "batch_size": B, "b_plus": 2.5})
    torch.manual_seed(0)
    agent = BRS(cfg, OBS, ACT)
    batch = {**_batch(torch.Generator().manual_seed(1)), "rew": torch.randn(B), "done": torch.zeros(B)}
    ctx = agent.prepare(batch)
    torch.manual_seed(5)
    y, _ = agent.critic_target(batch, ctx)
    torch.manual_seed(5)
    y_sac, _ = super(BRS, agent).critic_target(batch, ctx)
    torch.testing.assert_close(y, y_sac + 2.5)


def test_pbrs_shift_matches_reference(monkeypatch):
    n = 6
    cfg, _ = resolve(PBRSConfig, "pbrs", "t", {"hidden": HIDDEN, "batch_size": B, "kl_samples": n, "c": 0.7})
    torch.manual_seed(0)
    agent = PBRS(cfg, OBS, ACT)
    g = torch.Generator().manual_seed(1)
    batch = _batch(g)
    acts = torch.rand(n, B, ACT, generator=g) * 1.8 - 0.9
    logp = torch.randn(n, B, generator=g) + torch.linspace(-20.0, 30.0, B)  # KL from below 0 to above u
    _fixed_actor(monkeypatch, agent, acts, logp)
    b_plus, b_minus, metrics = agent.shift(batch)
    behavior = mlp(OBS, 2 * ACT, HIDDEN)
    behavior.load_state_dict(agent.behavior.trunk.net.state_dict())
    rows = batch["obs"].unsqueeze(0).expand(n, B, OBS).reshape(n * B, OBS)
    logb = gaussian_log_prob(behavior, rows, acts.reshape(n * B, ACT)).view(n, B)
    kl = (logp - logb).mean(0)
    ref = pbrs_shift(kl, 0.7)
    assert (kl < 0).any() and (kl > cfg.kl_clip).any() and ((kl > 0) & (kl < cfg.kl_clip)).any()  # both clips
    torch.testing.assert_close(b_plus, ref, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(b_minus, -ref, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(metrics["shift/kl_mean"], kl.mean(), rtol=1e-5, atol=1e-5)
