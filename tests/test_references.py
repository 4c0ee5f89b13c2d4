"""The benchmark's straightforward references compute what the suite computes: given the same
networks and batch, the same losses, and after one update the same parameters. A reference
that did less (or other) work would make the ratio table of ``tests/benchmarks`` meaningless.
(CQL, BRS and PBRS: ``tests/test_cql.py``, ``tests/test_brs_reference.py``.)"""

import torch

from offline_rl_bench.algos.iql import IQL, IQLConfig
from offline_rl_bench.core.config import resolve
from tests.conftest import ACT, OBS, random_batch
from tests.reference_cql import copy_member
from tests.reference_iql import RefIQL

HIDDEN, B = [32, 32], 16


def _iql_pair():
    cfg, _ = resolve(IQLConfig, "iql", "t", {"hidden": HIDDEN, "batch_size": B})
    assert not cfg.deterministic_actor and cfg.expectile == 0.7 and cfg.temperature == 3.0
    torch.manual_seed(0)
    agent = IQL(cfg, OBS, ACT)
    ref = RefIQL(OBS, ACT, HIDDEN)
    with torch.no_grad():
        ref.actor.load_state_dict(agent.actor.trunk.net.state_dict())
        ref.log_std.copy_(agent.actor.log_std)
        ref.v.load_state_dict(agent.value.net.net.state_dict())
        for mine, theirs in ((ref.q1, 0), (ref.q2, 1)):
            mine.load_state_dict(copy_member(agent.critic, theirs, HIDDEN).state_dict())
        for mine, theirs in ((ref.q1_t, 0), (ref.q2_t, 1)):
            mine.load_state_dict(copy_member(agent.critic_targ, theirs, HIDDEN).state_dict())
    return agent, ref, random_batch(B, 1, done_p=0.2, act_bound=0.9)


def test_reference_iql_losses_match_the_suite():
    agent, ref, batch = _iql_pair()
    losses, _ = agent.losses(batch)
    v_loss, q_loss, actor_loss = ref.losses(batch)
    torch.testing.assert_close(losses["value"], v_loss, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(losses["critic"], 2 * q_loss, rtol=1e-5, atol=1e-6)  # the suite sums its critics' MSEs
    torch.testing.assert_close(losses["actor"], actor_loss, rtol=1e-5, atol=1e-6)


def test_reference_iql_update_matches_the_suite():
    """One update of each from the same start: V, the critics, their Polyak targets and the
    actor land on the same parameters. The suite sums its critics' MSEs where CORL averages
    them: the critics' gradients differ by that factor of 2, exactly, and Adam's first step,
    lr g / (|g| + eps), by up to lr eps / |g| where |g| is near eps = 1e-8 (seen: 4.6e-6 on one
    of 1,024 weights), hence the critics' looser absolute tolerance, 1e-5 against steps of 3e-4."""
    agent, ref, batch = _iql_pair()
    agent.update(batch)
    ref.update(batch)
    pairs = [(agent.value.net.net, ref.v), (agent.actor.trunk.net, ref.actor)]
    for mine, theirs in pairs:
        for (name, p), q in zip(mine.named_parameters(), theirs.parameters(), strict=True):
            torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6, msg=lambda m, name=name: f"{name}: {m}")
    torch.testing.assert_close(agent.actor.log_std, ref.log_std, rtol=1e-5, atol=1e-6)
    for ens, (q1, q2) in ((agent.critic, (ref.q1, ref.q2)), (agent.critic_targ, (ref.q1_t, ref.q2_t))):
        for member, q in ((0, q1), (1, q2)):
            copied = copy_member(ens, member, HIDDEN)
            for p, r in zip(copied.parameters(), q.parameters(), strict=True):
                torch.testing.assert_close(p, r, rtol=1e-5, atol=1e-5)
    for layer, i in zip(agent.critic.net.layers, (0, 2, 4), strict=True):  # the Linear layers of mlp()
        for member, q in ((0, ref.q1), (1, ref.q2)):
            torch.testing.assert_close(layer.weight.grad[member], 2 * q[i].weight.grad.T, rtol=1e-5, atol=1e-7)
    # and the update moved them (a reference that trained nothing would pass the above trivially
    # only if the suite did not train either)
    before, _, _ = _iql_pair()
    assert not torch.allclose(before.value.net.net[0].weight, agent.value.net.net[0].weight)
