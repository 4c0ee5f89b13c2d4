"""``--precision bf16``: one update's losses and gradients under bfloat16 autocast stay within a
stated tolerance of fp32's, for every algorithm, and the output layers stay in fp32.

Tolerances (measured on this CPU with 2x256 networks, batch 256: loss relative error at most
8e-4, gradient cosine at least 0.997, relative gradient norm error at most 7.4e-2, the largest
for CQL's critic): losses within 5e-3 relative, each owner's gradient within cosine 0.99 of
fp32's. For scale: the minibatch noise of a gradient is of the order of the gradient itself.
"""

import copy

import pytest
import torch

from offline_rl_bench.algos import ALGORITHMS
from offline_rl_bench.core.config import resolve
from offline_rl_bench.nets import EnsembleCritic, TanhGaussianActor
from tests.conftest import ACT, OBS, random_batch, tiny_buffer


def _batch(n=256, seed=0):
    return random_batch(n, seed, done_p=0.05, rew_scale=3.0, next_act=True)


def _one_update(agent, b, bf16: bool):
    """One update's losses and gradients, the way the runner computes them (``Agent.forward``
    under the agent's own autocast, the backward outside it), without the optimiser step."""
    agent = copy.deepcopy(agent)
    agent.autocast_dtype = torch.bfloat16 if bf16 else None
    torch.manual_seed(1)
    losses, _ = agent(b)
    sum(losses.values()).backward()
    grads = {o: torch.cat([p.grad.reshape(-1) for p in ps if p.grad is not None])
             for o, (ps, _) in agent.owners().items() if any(p.grad is not None for p in ps)}
    return {k: v.detach().float() for k, v in losses.items()}, grads


@pytest.mark.parametrize("name", list(ALGORITHMS))
def test_bf16_update_is_close_to_fp32(name):
    cls = ALGORITHMS[name]
    over = {"hidden": [256, 256]}
    if "rollout_batch_size" in cls.Config.__dataclass_fields__:
        over["rollout_batch_size"] = 256  # MOPO: the model rollout of the main phase's first update, smaller
    cfg, _ = resolve(cls.Config, name, "hopper-medium-replay-v2", over)
    torch.manual_seed(0)
    agent = cls(cfg, OBS, ACT)
    agent.attach_data(tiny_buffer(n=400))  # as the runner does (MOPO's model data; a no-op for the others)
    phases = ([0] if cfg.pretrain_steps else []) + [cfg.pretrain_steps + getattr(cfg, "bc_warmup_steps", 0)]
    for n in phases:
        agent.num_updates = n
        b = _batch(seed=n)
        l32, g32 = _one_update(agent, b, False)
        l16, g16 = _one_update(agent, b, True)
        assert l32.keys() == l16.keys() and g32.keys() == g16.keys()
        for k in l32:
            torch.testing.assert_close(l16[k], l32[k], rtol=5e-3, atol=1e-6, msg=f"{name} loss {k}")
        for o in g32:
            cos = float(torch.nn.functional.cosine_similarity(g32[o], g16[o], dim=0))
            assert cos > 0.99, f"{name}: {o} gradient cosine {cos:.4f}"


def test_output_layers_stay_fp32_under_autocast():
    critic, actor = EnsembleCritic(OBS, ACT, [64, 64], 2), TanhGaussianActor(OBS, ACT, [64, 64])
    obs, act = torch.randn(8, OBS), torch.rand(8, ACT)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        q = critic(obs, act)
        mean, log_std = actor.dist_params(obs)
        h = critic.net.layers[0](torch.cat([obs, act], -1))
    assert q.dtype == mean.dtype == log_std.dtype == torch.float32
    assert h.dtype == torch.bfloat16  # the hidden layers do run in bf16


# MOPO's batch mixes in rows of model rollouts, which run under bf16 too; PBRS's b+ (part of its
# target) comes from its KL estimate, which runs in bf16 with the OOD passes.
TD_EXACT = [n for n in ALGORITHMS if n not in ("bc", "mopo")]


@pytest.mark.parametrize("name", TD_EXACT)
def test_the_td_term_runs_in_fp32_under_bf16(name):
    """Under --precision bf16 the Bellman targets and the Q-values of dataset actions are
    float32 computations (``nets.td_in_fp32``): the same numbers as without autocast."""
    cls = ALGORITHMS[name]
    cfg, _ = resolve(cls.Config, name, "hopper-medium-replay-v2", {"hidden": [256, 256]})
    torch.manual_seed(0)
    agent = cls(cfg, OBS, ACT)
    agent.attach_data(tiny_buffer(n=400))
    agent.num_updates = cfg.pretrain_steps + getattr(cfg, "bc_warmup_steps", 0)
    b = _batch()
    got = {}
    for bf16 in (False, True):
        torch.manual_seed(1)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            _, got[bf16] = copy.deepcopy(agent).losses(b)
    keys = ["q/data_mean"] + (["q/target_mean"] if name != "pbrs" else [])
    for k in keys:
        assert got[True][k].dtype == torch.float32
        torch.testing.assert_close(got[True][k], got[False][k], rtol=1e-6, atol=1e-6, msg=f"{name} {k}")
    if name in ("cql", "brs", "pbrs"):  # the OOD passes do run in bf16: their values differ a little
        assert got[True]["q/ood_mean"] != got[False]["q/ood_mean"]


@pytest.mark.parametrize("stacked", [False, True], ids=["alone", "seed-stack"])
@pytest.mark.parametrize("name", ["sac", "td3bc"])
def test_the_td_gradient_is_fp32_under_bf16(name, stacked):
    """The TD term is float32 in its backward pass too: a whole update under ``--precision
    bf16`` (``Agent.update``, or a seed stack's) gives the critic the same gradient as fp32 (for
    SAC and TD3+BC the critic's loss is its TD term alone), while the actor's differs (its passes
    do run in bf16). Under an autocast wrapping ``backward()`` the critic's gradient moved by
    about 2e-3 relative: autocast recast the backward matmuls to bf16."""
    from offline_rl_bench.core.seedstack import SeedStack

    cls = ALGORITHMS[name]
    cfg, _ = resolve(cls.Config, name, "hopper-medium-replay-v2", {"hidden": [256, 256]})
    grads = {}
    for bf16 in (False, True):
        torch.manual_seed(0)
        agent = cls(cfg, OBS, ACT)
        agent.num_updates = 1  # TD3+BC: an actor step
        agent.autocast_dtype = torch.bfloat16 if bf16 else None
        b = _batch()
        if stacked:
            SeedStack([agent], [torch.Generator().manual_seed(3)]).update([b])
        else:
            torch.manual_seed(3)
            agent.update(b)
        grads[bf16] = {o: torch.cat([p.grad.reshape(-1) for p in ps]) for o, (ps, _) in agent.owners().items()}
    torch.testing.assert_close(grads[True]["critic"], grads[False]["critic"], rtol=1e-5, atol=1e-7)
    assert not torch.allclose(grads[True]["actor"], grads[False]["actor"], rtol=1e-5, atol=1e-7)
