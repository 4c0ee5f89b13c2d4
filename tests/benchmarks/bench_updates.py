"""Gradient steps/s of the backbone's updates against a straightforward reference, measured in
the same run; and achieved GFLOP/s against this machine's measured fp32 matmul peak.

Run: ``tox -e bench`` or ``pytest tests/benchmarks/bench_updates.py`` (not part of the tests).
The reference is written the usual way: two separate ``nn.Sequential`` critics, plain Adam
(``foreach=False``), one optimiser and one backward pass per loss, critic stepped before actor.
"""

from __future__ import annotations

import copy
import statistics
import time

import pytest
import torch
from torch import nn
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode

from offline_rl_bench.algos import get_algo
from offline_rl_bench.core.config import resolve
from offline_rl_bench.stack import cpu_label, native_bf16
from tests.benchmarks._results import RESULTS
from tests.benchmarks.conftest import record
from tests.conftest import tiny_buffer
from tests.reference_brs import RefBRS, RefPBRS
from tests.reference_cql import RefCQL, polyak, tanh_gaussian_sample
from tests.reference_iql import RefIQL

OBS, ACT, B, H = 17, 6, 256, 256  # walker2d / halfcheetah sizes, paper nets


def batch():
    g = torch.Generator().manual_seed(0)
    return {"obs": torch.randn(B, OBS, generator=g), "act": torch.rand(B, ACT, generator=g) * 2 - 1,
            "rew": torch.randn(B, generator=g), "next_obs": torch.randn(B, OBS, generator=g),
            "done": torch.zeros(B), "next_act": torch.rand(B, ACT, generator=g) * 2 - 1}  # next_act: ReBRAC


def suite_agent(name, seed: int = 0):
    cls = get_algo(name)
    cfg, _ = resolve(cls.Config, name, "walker2d-medium-v2")
    torch.manual_seed(seed)
    return cls(cfg, OBS, ACT)


def mlp(i, o):
    return nn.Sequential(nn.Linear(i, H), nn.ReLU(), nn.Linear(H, H), nn.ReLU(), nn.Linear(H, o))


class RefSAC:
    """SAC written the usual way (CORL / CleanRL shape)."""

    def __init__(self):
        torch.manual_seed(0)
        self.actor = mlp(OBS, 2 * ACT)
        self.q1, self.q2 = mlp(OBS + ACT, 1), mlp(OBS + ACT, 1)
        self.q1_t, self.q2_t = copy.deepcopy(self.q1), copy.deepcopy(self.q2)
        self.log_alpha = torch.zeros((), requires_grad=True)
        self.opt_a = torch.optim.Adam(self.actor.parameters(), 3e-4, foreach=False)
        self.opt_q = torch.optim.Adam([*self.q1.parameters(), *self.q2.parameters()], 3e-4, foreach=False)
        self.opt_al = torch.optim.Adam([self.log_alpha], 3e-4, foreach=False)

    def sample(self, obs):
        return tanh_gaussian_sample(self.actor, obs)

    def update(self, b):
        alpha = self.log_alpha.exp().detach()
        with torch.no_grad():
            na, nlp = self.sample(b["next_obs"])
            x = torch.cat([b["next_obs"], na], -1)
            qn = torch.min(self.q1_t(x), self.q2_t(x)).squeeze(-1) - alpha * nlp
            y = b["rew"] + 0.99 * (1 - b["done"]) * qn
        x = torch.cat([b["obs"], b["act"]], -1)
        ql = ((self.q1(x).squeeze(-1) - y) ** 2).mean() + ((self.q2(x).squeeze(-1) - y) ** 2).mean()
        self.opt_q.zero_grad()
        ql.backward()
        self.opt_q.step()
        a, lp = self.sample(b["obs"])
        x = torch.cat([b["obs"], a], -1)
        al = (alpha * lp - torch.min(self.q1(x), self.q2(x)).squeeze(-1)).mean()
        self.opt_a.zero_grad()
        al.backward()
        self.opt_a.step()
        tl = -(self.log_alpha * (lp.detach() - ACT)).mean()
        self.opt_al.zero_grad()
        tl.backward()
        self.opt_al.step()
        polyak((self.q1_t, self.q1), (self.q2_t, self.q2))


class RefTD3BC:
    """TD3+BC as in the authors' TD3_BC.py: two critics, separate optimisers and backward passes."""

    def __init__(self):
        torch.manual_seed(0)
        self.actor = mlp(OBS, ACT)
        self.q1, self.q2 = mlp(OBS + ACT, 1), mlp(OBS + ACT, 1)
        self.actor_t = copy.deepcopy(self.actor)
        self.q1_t, self.q2_t = copy.deepcopy(self.q1), copy.deepcopy(self.q2)
        self.opt_a = torch.optim.Adam(self.actor.parameters(), 3e-4, foreach=False)
        self.opt_q = torch.optim.Adam([*self.q1.parameters(), *self.q2.parameters()], 3e-4, foreach=False)
        self.it = 0

    def update(self, b):
        self.it += 1
        with torch.no_grad():
            noise = (torch.randn(B, ACT) * 0.2).clamp(-0.5, 0.5)
            na = (torch.tanh(self.actor_t(b["next_obs"])) + noise).clamp(-1, 1)
            x = torch.cat([b["next_obs"], na], -1)
            y = b["rew"] + 0.99 * (1 - b["done"]) * torch.min(self.q1_t(x), self.q2_t(x)).squeeze(-1)
        x = torch.cat([b["obs"], b["act"]], -1)
        ql = ((self.q1(x).squeeze(-1) - y) ** 2).mean() + ((self.q2(x).squeeze(-1) - y) ** 2).mean()
        self.opt_q.zero_grad()
        ql.backward()
        self.opt_q.step()
        if self.it % 2 == 0:
            pi = torch.tanh(self.actor(b["obs"]))
            q = self.q1(torch.cat([b["obs"], pi], -1))
            al = -2.5 / q.abs().mean().detach() * q.mean() + ((pi - b["act"]) ** 2).mean()
            self.opt_a.zero_grad()
            al.backward()
            self.opt_a.step()
            polyak((self.q1_t, self.q1), (self.q2_t, self.q2), (self.actor_t, self.actor))


def count_flops(fn, steps: int = 2) -> float:
    with FlopCounterMode(display=False) as fc:
        for _ in range(steps):
            fn()
    return fc.get_total_flops() / steps


def data_agent(name):
    """The suite's agent with a dataset attached, as the runner gives it (MOPO's model data)."""
    agent = suite_agent(name)
    agent.attach_data(tiny_buffer(n=5000, obs_dim=OBS, act_dim=ACT))
    return agent


def steady_agent(name):
    """:func:`data_agent` with any pretraining phase and BC warm-up skipped, so that the steady
    main update is timed (MOPO: with its model buffer filled by the first update's rollout,
    which the warm-up runs)."""
    agent = data_agent(name)
    agent.num_updates = agent.cfg.pretrain_steps + getattr(agent.cfg, "bc_warmup_steps", 0)
    return agent


def main_phase_agent(name):
    return steady_agent(name).update


def pretrain_agent(name):
    """The pretraining phase's update (MOPO's 7 dynamics models)."""
    return data_agent(name).update


def compiled(name):
    """The suite's steady update with ``--compile`` (``Agent.compile_update``: the whole forward
    pass for SAC, TD3+BC, IQL and BC, each network for the others)."""
    agent = steady_agent(name)
    agent.compile_update(torch.device("cpu"))
    return agent.update


def bf16(make):
    """The agent's update with ``--precision bf16``, set as the runner sets it (the losses under
    bfloat16 autocast, their backward outside it: ``Agent.forward``)."""
    update = make()
    update.__self__.autocast_dtype = torch.bfloat16
    return update


def ref_iql():
    torch.manual_seed(0)
    return RefIQL(OBS, ACT, [H, H])


def ref_cql():
    torch.manual_seed(0)
    return RefCQL(OBS, ACT, [256, 256, 256]).update


def ref_brs(cls):
    torch.manual_seed(0)
    return cls(OBS, ACT, [256, 256, 256]).update


def seeds(name: str, k: int, stacked: bool, device: str = "cpu"):
    """One update of each of ``k`` seeds: one seed stack (``--vectorize-seeds``), or the ``k``
    agents one after another (what separate runs do). Both calls do k seed-updates."""
    from offline_rl_bench.core.seedstack import SeedStack

    agents = [suite_agent(name, s).to(device) for s in range(k)]
    gens = [torch.Generator(device=device).manual_seed(s) for s in range(k)]
    if stacked:
        stack = SeedStack(agents, gens)
        return lambda b: stack.update([b] * k)
    return lambda b: [a.update(b) for a in agents]


# name -> (make the update function, rounds). CQL-sized updates are ~40x slower: fewer rounds.
CASES = {
    "sac_suite": (lambda: suite_agent("sac").update, 300),
    "sac_reference": (lambda: RefSAC().update, 300),
    "td3bc_suite": (lambda: suite_agent("td3bc").update, 300),
    "iql_suite": (lambda: suite_agent("iql").update, 300),
    "iql_reference": (lambda: ref_iql().update, 300),
    "td3bc_reference": (lambda: RefTD3BC().update, 300),
    "cql_suite": (lambda: suite_agent("cql").update, 30),
    "cql_reference": (ref_cql, 30),
    "brs_reference": (lambda: ref_brs(RefBRS), 30),
    "pbrs_reference": (lambda: ref_brs(RefPBRS), 30),
    "td3bc_suite_compiled": (lambda: compiled("td3bc"), 300),
    "sac_suite_compiled": (lambda: compiled("sac"), 300),
    "iql_suite_compiled": (lambda: compiled("iql"), 300),
    "sac_suite_bf16_compiled": (lambda: bf16(lambda: compiled("sac")), 300),
    "td3bc_suite_bf16_compiled": (lambda: bf16(lambda: compiled("td3bc")), 300),
    "iql_suite_bf16_compiled": (lambda: bf16(lambda: compiled("iql")), 300),
    "cql_suite_compiled": (lambda: compiled("cql"), 30),
    "sac_suite_bf16": (lambda: bf16(lambda: suite_agent("sac").update), 300),
    "td3bc_suite_bf16": (lambda: bf16(lambda: suite_agent("td3bc").update), 300),
    "iql_suite_bf16": (lambda: bf16(lambda: suite_agent("iql").update), 300),
    "cql_suite_bf16": (lambda: bf16(lambda: suite_agent("cql").update), 30),
    "brs_suite_bf16": (lambda: bf16(lambda: main_phase_agent("brs")), 30),
    "cql_suite_bf16_compiled": (lambda: bf16(lambda: compiled("cql")), 30),
    "pbrs_suite_bf16_compiled": (lambda: bf16(lambda: compiled("pbrs")), 30),
    "brs_suite_bf16_compiled": (lambda: bf16(lambda: compiled("brs")), 30),
    "pbrs_suite_bf16": (lambda: bf16(lambda: main_phase_agent("pbrs")), 30),
    **{f"algo_{a}": ((lambda a=a: main_phase_agent(a)), 30 if a in ("cql", "brs", "pbrs", "sacn", "edac") else 200)
       for a in ("bc", "td3bc", "iql", "td3cvae", "cql", "brs", "pbrs", "rebrac", "sacn", "edac", "mopo")},
    # UWAC at the authors' settings evaluates 2 x 100 x 10 x 256 critic rows per target: seconds per update
    "algo_uwac": (lambda: main_phase_agent("uwac"), 3),
    "pretrain_mopo_dynamics": (lambda: pretrain_agent("mopo"), 100),
    # K seeds: one stacked update against K separate ones (rates per call: K seed-updates each)
    **{f"{a}_seeds{k}_{how}": ((lambda a=a, k=k, st=(how == "stacked"): seeds(a, k, st)), 100)
       for a in ("td3bc", "sac", "iql") for k in (4,) for how in ("stacked", "alone")},
}


@pytest.mark.parametrize("name", list(CASES))
def test_update_throughput(benchmark, name):
    if "bf16" in name and not native_bf16():
        pytest.skip(f"{cpu_label()} has no native bf16 matmul: bf16 is emulated there (--precision bf16 is refused)")
    make, rounds = CASES[name]
    update = make()
    b = batch()
    for _ in range(5):  # warm-up (allocator, Adam state)
        update(b)
    flops = count_flops(lambda: update(b))
    benchmark.pedantic(update, args=(b,), rounds=rounds, iterations=1, warmup_rounds=2)
    record(name, benchmark, flops)


#: pair -> (suite case, reference case, updates of each timed: rounds of PAIR_UPDATES)
PAIRS = {"sac": ("sac_suite", "sac_reference", 400), "td3bc": ("td3bc_suite", "td3bc_reference", 400),
         "iql": ("iql_suite", "iql_reference", 400),
         "cql": ("cql_suite", "cql_reference", 40),
         "brs": ("algo_brs", "brs_reference", 40), "pbrs": ("algo_pbrs", "pbrs_reference", 40),
         # the suite with --precision bf16 against the fp32 reference (bf16's numerics: README, Precision)
         "sac_bf16": ("sac_suite_bf16", "sac_reference", 400), "td3bc_bf16": ("td3bc_suite_bf16", "td3bc_reference", 400),
         "iql_bf16": ("iql_suite_bf16", "iql_reference", 400),
         "cql_bf16": ("cql_suite_bf16", "cql_reference", 40),
         "brs_bf16": ("brs_suite_bf16", "brs_reference", 40), "pbrs_bf16": ("pbrs_suite_bf16", "pbrs_reference", 40),
         "cql_bf16_compiled": ("cql_suite_bf16_compiled", "cql_reference", 40),
         "pbrs_bf16_compiled": ("pbrs_suite_bf16_compiled", "pbrs_reference", 40),
         "brs_bf16_compiled": ("brs_suite_bf16_compiled", "brs_reference", 40),
         "sac_compiled": ("sac_suite_compiled", "sac_reference", 400),
         "td3bc_compiled": ("td3bc_suite_compiled", "td3bc_reference", 400),
         "iql_compiled": ("iql_suite_compiled", "iql_reference", 400),
         "sac_bf16_compiled": ("sac_suite_bf16_compiled", "sac_reference", 400),
         "td3bc_bf16_compiled": ("td3bc_suite_bf16_compiled", "td3bc_reference", 400),
         "iql_bf16_compiled": ("iql_suite_bf16_compiled", "iql_reference", 400),
         "cql_compiled": ("cql_suite_compiled", "cql_reference", 40),
         # --vectorize-seeds: 4 seeds as one stack against the same 4 seeds updated one by one
         **{f"{a}_seeds4": (f"{a}_seeds4_stacked", f"{a}_seeds4_alone", 150) for a in ("td3bc", "sac", "iql")}}


#: Updates timed together in each round of a pair: two, so that every timing holds one of
#: TD3+BC's actor steps (every second update) and one update without. Timed one by one, each
#: side's timings fall into two clusters, and the median of such a 50/50 mixture lies anywhere
#: between them (a compiled TD3+BC update: 3.3 ms without its actor step, 5.3 ms with).
PAIR_UPDATES = 2


@pytest.mark.parametrize("pair", list(PAIRS))
def test_paired_ratio(benchmark, pair):
    """Suite and reference updates alternate within each round, so drifts in machine speed (a
    shared VM) hit both alike; the ratio is of the medians of the interleaved timings, each of
    :data:`PAIR_UPDATES` consecutive updates."""
    suite_name, ref_name, updates = PAIRS[pair]
    if "bf16" in pair and not native_bf16():
        pytest.skip(f"{cpu_label()} has no native bf16 matmul: bf16 is emulated there (--precision bf16 is refused)")
    suite, ref = CASES[suite_name][0](), CASES[ref_name][0]()
    b = batch()
    for _ in range(5):
        suite(b), ref(b)
    times = {"suite": [], "ref": []}

    def one_round():
        for key, fn in (("suite", suite), ("ref", ref)):
            t0 = time.perf_counter()
            for _ in range(PAIR_UPDATES):
                fn(b)
            times[key].append((time.perf_counter() - t0) / PAIR_UPDATES)

    benchmark.pedantic(one_round, rounds=max(updates // PAIR_UPDATES, 1), iterations=1, warmup_rounds=2)
    med = {k: statistics.median(v) for k, v in times.items()}
    RESULTS[f"paired_{pair}"] = {"suite_steps_per_s": 1 / med["suite"], "ref_steps_per_s": 1 / med["ref"],
                                 "ratio": med["ref"] / med["suite"], "rounds": len(times["suite"]),
                                 "updates_per_round": PAIR_UPDATES}


MATMULS = {torch.ops.aten.bmm.default, torch.ops.aten.mm.default, torch.ops.aten.addmm.default,
           torch.ops.aten.baddbmm.default}


class KernelClock(TorchDispatchMode):
    """Sums the wall time of the aten kernels run under it: ``matmul`` (bmm, mm, addmm,
    baddbmm) and ``other`` (``n_other`` of them). View ops (``view``, ``t``, ``expand``,
    ``detach`` ...: no kernel, metadata only) are left out of both: their time, like Python's,
    the dispatcher's and the autograd engine's, is the interpreter's, what an update takes
    beyond its kernels. The mode's own Python between kernels slows the update (so that
    remainder is read from an update timed without the mode), not the kernels."""

    def __init__(self):
        super().__init__()
        self.matmul = self.other = 0.0
        self.n_other = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func.is_view:
            return func(*args, **(kwargs or {}))
        t0 = time.perf_counter()
        out = func(*args, **(kwargs or {}))
        dt = time.perf_counter() - t0
        if func in MATMULS:
            self.matmul += dt
        else:
            self.other += dt
            self.n_other += 1
        return out


@pytest.mark.parametrize("pair", ["sac", "td3bc", "iql"])
def test_matmul_bound(benchmark, pair):
    """Where a SAC-sized update's time goes, for the suite and its reference: matmul kernels,
    other kernels, and the rest (Python, dispatcher, autograd engine); and the most the suite
    could gain on the reference without doing less matmul work: the reference's update time
    over the suite's matmul-kernel time (everything else of the suite's update counted as
    free), a ceiling on the ratio of ``test_paired_ratio``."""
    suite_name, ref_name, _ = PAIRS[pair]
    suite, ref = CASES[suite_name][0](), CASES[ref_name][0]()
    b = batch()
    for _ in range(5):
        suite(b), ref(b)
    times = {f"{key}_{part}": [] for key in ("suite", "ref") for part in ("total", "matmul", "other", "n_other")}

    def one_round():  # two updates at a time: TD3+BC's actor steps every second update
        for key, fn in (("suite", suite), ("ref", ref)):
            t0 = time.perf_counter()
            fn(b), fn(b)
            times[f"{key}_total"].append((time.perf_counter() - t0) / 2)
            with KernelClock() as clock:
                fn(b), fn(b)
            times[f"{key}_matmul"].append(clock.matmul / 2)
            times[f"{key}_other"].append(clock.other / 2)
            times[f"{key}_n_other"].append(clock.n_other / 2)

    benchmark.pedantic(one_round, rounds=100, iterations=1, warmup_rounds=2)
    ms = {k: (1 if k.endswith("n_other") else 1e3) * statistics.median(v) for k, v in times.items()}  # ms; counts
    RESULTS[f"bound_{pair}"] = {**ms, "ratio": ms["ref_total"] / ms["suite_total"],
                                "bound": ms["ref_total"] / ms["suite_matmul"]}


def test_peak_matmul(benchmark):
    a, c = torch.randn(2048, 2048), torch.randn(2048, 2048)
    for _ in range(3):
        a @ c
    benchmark.pedantic(lambda: a @ c, rounds=20, iterations=1)
    t0 = time.perf_counter()
    n = 10
    for _ in range(n):
        a @ c
    dt = (time.perf_counter() - t0) / n
    RESULTS["peak_matmul"] = {"gflops": 2 * 2048**3 / min(dt, benchmark.stats.stats.min) / 1e9}
    if not native_bf16():  # emulated bf16 (no AMX, no AVX512-BF16): slow and beside the point
        return
    ab, cb = a.bfloat16(), c.bfloat16()  # the bf16 peak (AMX on CPUs that have it): what --precision bf16 can reach
    for _ in range(3):
        ab @ cb
    t0 = time.perf_counter()
    for _ in range(n):
        ab @ cb
    RESULTS["peak_matmul"]["bf16_gflops"] = 2 * 2048**3 / ((time.perf_counter() - t0) / n) / 1e9
