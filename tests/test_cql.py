"""The suite's batched CQL computes the same critic loss (and gradients) as the straightforward
one, given the same networks, batch, targets and sampled actions."""

import math

import pytest
import torch

import offline_rl_bench.algos.cql as cql_mod
from offline_rl_bench.algos.cql import CQL, CQLConfig
from offline_rl_bench.core.config import resolve
from tests.conftest import ACT, OBS
from tests.reference_cql import copy_member, critic_loss


@pytest.mark.parametrize("lagrange", [False, True])
def test_batched_cql_matches_one_forward_per_action_set(monkeypatch, lagrange):
    hidden = [32, 32, 32]
    cfg, _ = resolve(CQLConfig, "cql", "t", {"hidden": hidden, "batch_size": 16, "lagrange": lagrange})
    torch.manual_seed(0)
    agent = CQL(cfg, OBS, ACT)
    g = torch.Generator().manual_seed(1)
    n, b = cfg.n_actions, 16
    batch = {"obs": torch.randn(b, OBS, generator=g), "act": torch.rand(b, ACT, generator=g) * 2 - 1,
             "next_obs": torch.randn(b, OBS, generator=g)}
    y = torch.randn(b, generator=g)
    sets = [(torch.rand(n, b, ACT, generator=g) * 2 - 1, torch.randn(n, b, generator=g)) for _ in range(3)]
    monkeypatch.setattr(cql_mod, "sample_action_sets",
                        lambda *a, **k: (torch.cat([s[0] for s in sets]), torch.cat([s[1] for s in sets])))
    q_data = agent.critic(batch["obs"], batch["act"])
    td = ((q_data - y) ** 2).mean(-1).sum()
    extra, _ = agent.critic_regulariser(batch, {}, q_data)
    suite = td + extra["critic"]
    q1, q2 = copy_member(agent.critic, 0, hidden), copy_member(agent.critic, 1, hidden)
    # The Lagrange penalty is alpha alpha' (gap - tau) per critic; log alpha' starts at 1.0 (CORL's
    # Scalar(1.0)), so alpha' = e at the first step.
    ap = math.e if lagrange else 1.0
    assert agent.log_alpha_prime.item() == 1.0
    ref = critic_loss(q1, q2, batch["obs"], batch["act"], y, sets, alpha=cfg.cql_alpha * ap)
    if lagrange:
        ref = ref - 2 * ap * cfg.cql_alpha * cfg.target_action_gap
    torch.testing.assert_close(suite, ref, rtol=1e-5, atol=1e-4)
    suite.backward()
    ref.backward()
    for member, q in ((0, q1), (1, q2)):
        lin = [m for m in q if isinstance(m, torch.nn.Linear)]
        for l_ref, layer in zip(lin, agent.critic.net.layers, strict=True):
            torch.testing.assert_close(layer.weight.grad[member], l_ref.weight.grad.T, rtol=1e-4, atol=1e-4)
