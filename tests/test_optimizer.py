"""Adam runs fused (one kernel per parameter group); optimizer states written by the foreach
Adam of earlier versions (checkpoints, cached behaviour-SAC states) load and go on fused, to
the numbers the foreach Adam would have given."""

import copy

import torch

from offline_rl_bench.algos import get_algo
from offline_rl_bench.core.config import resolve
from tests.conftest import ACT, OBS
from tests.pin_metrics import _batch


def _agent(name="sac"):
    cls = get_algo(name)
    cfg, _ = resolve(cls.Config, name, "t", {"hidden": [32, 32], "batch_size": 16})
    torch.manual_seed(0)
    return cls(cfg, OBS, ACT)


def _foreach(agent):
    """The agent with the foreach Adam of earlier versions."""
    groups = [{k: g[k] for k in ("params", "lr", "base_lr", "name")} for g in agent.optimizer.param_groups]
    agent._opt = torch.optim.Adam(groups, foreach=True)
    return agent


def test_the_optimizer_is_fused():
    assert all(g["fused"] for g in _agent().optimizer.param_groups)


def test_a_foreach_state_loads_and_goes_on_fused_to_the_same_numbers():
    old = _foreach(_agent())
    for i in range(3):
        torch.manual_seed(i)
        old.update(_batch(i))
    saved = copy.deepcopy(old.full_state())
    assert not any(g["fused"] for g in saved["optimizer"]["param_groups"])
    new = _agent()
    new.load_full_state(saved)
    assert all(g["fused"] and not g["foreach"] for g in new.optimizer.param_groups)
    for i in range(3, 8):
        for agent in (old, new):
            torch.manual_seed(i)
            agent.update(_batch(i))
    for (name, p_old), p_new in zip(old.named_parameters(), new.parameters(), strict=True):
        assert not torch.equal(p_old, saved["model"][name]), name  # every parameter moved
        torch.testing.assert_close(p_new, p_old, rtol=1e-5, atol=1e-6)
