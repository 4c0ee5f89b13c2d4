"""CUDA throughput of the CQL, PBRS and TD3+BC updates at paper sizes, with achieved FLOP/s and a
check that ``update()`` makes no host-device synchronisation (``torch.cuda.set_sync_debug_mode``);
and seed stacks (``--vectorize-seeds``) of 1, 4 and 16 seeds of TD3+BC, SAC and IQL against the
same seeds updated one by one.

Run on a machine with a GPU: ``pytest tests/benchmarks/bench_cuda.py -s`` (or ``tox -e bench``).
Without CUDA every case reports that it did not run: this is a benchmark, not a test.
"""

from __future__ import annotations

import time

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from offline_rl_bench.algos import get_algo
from offline_rl_bench.core.config import resolve

OBS, ACT, B = 17, 6, 256
NEEDS_CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")


def _agent(name: str, precision: str):
    cls = get_algo(name)
    cfg, _ = resolve(cls.Config, name, "walker2d-medium-v2")
    cfg.pretrain_steps = 0
    if hasattr(cfg, "bc_warmup_steps"):
        cfg.bc_warmup_steps = 0
    torch.manual_seed(0)
    agent = cls(cfg, OBS, ACT).cuda()
    # --precision bf16 as the runner sets it: the losses under autocast, the backward outside it
    agent.autocast_dtype = torch.bfloat16 if precision == "bf16" else None
    return agent


def _batch():
    g = torch.Generator(device="cuda").manual_seed(0)
    return {"obs": torch.randn(B, OBS, device="cuda", generator=g),
            "act": torch.rand(B, ACT, device="cuda", generator=g) * 2 - 1,
            "rew": torch.randn(B, device="cuda", generator=g),
            "next_obs": torch.randn(B, OBS, device="cuda", generator=g), "done": torch.zeros(B, device="cuda")}


@NEEDS_CUDA
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
@pytest.mark.parametrize("name", ["cql", "pbrs", "td3bc"])
def test_cuda_update_rate_and_no_sync(name, precision):
    agent, b = _agent(name, precision), _batch()
    for _ in range(10):  # warm-up (kernels, allocator)
        agent.update(b)
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")  # a synchronising call inside update() raises
    try:
        agent.update(b)
    finally:
        torch.cuda.set_sync_debug_mode("default")
    with FlopCounterMode(display=False) as fc:
        agent.update(b)
    flops = fc.get_total_flops()
    torch.cuda.synchronize()
    n, t = 200, time.perf_counter()
    for _ in range(n):
        agent.update(b)
    torch.cuda.synchronize()
    rate = n / (time.perf_counter() - t)
    print(f"\n{torch.cuda.get_device_name()}: {name} {precision}: {rate:,.0f} steps/s, "
          f"{flops * rate / 1e12:.2f} TFLOP/s ({flops / 1e9:.2f} GFLOP per step)")


@NEEDS_CUDA
@pytest.mark.parametrize("k", [1, 4, 16])
@pytest.mark.parametrize("name", ["td3bc", "sac", "iql"])
def test_cuda_seed_stack_rate(name, k):
    from tests.benchmarks.bench_updates import seeds

    b = _batch()
    rates = {}
    for how in ("stacked", "alone"):
        update = seeds(name, k, how == "stacked", device="cuda")
        for _ in range(10):
            update(b)
        torch.cuda.synchronize()
        n, t = 100, time.perf_counter()
        for _ in range(n):
            update(b)
        torch.cuda.synchronize()
        rates[how] = n * k / (time.perf_counter() - t)
    print(f"\n{torch.cuda.get_device_name()}: {name} x {k} seeds: stacked {rates['stacked']:,.0f} seed-steps/s, "
          f"one by one {rates['alone']:,.0f} ({rates['stacked'] / rates['alone']:.2f}x)")
