"""Settings as the sources set them (issue "Fidelity"): CORL's per-task CQL/IQL settings, CORL's
CQL actor, the BC warm-up, IQL's cosine schedule, and evaluation seeds per training seed."""

import math

import numpy as np
import pytest
import torch

from offline_rl_bench.algos.cql import CQLConfig
from offline_rl_bench.algos.iql import IQL, IQLConfig
from offline_rl_bench.algos.pbrs import PBRS, PBRSConfig
from offline_rl_bench.core.config import resolve
from offline_rl_bench.eval import run_eval_seed
from offline_rl_bench.nets import TanhGaussianActor
from tests.conftest import ACT, OBS
from tests.test_contract import batch

TASKS = [f"{e}-{d}-v2" for e in ("halfcheetah", "hopper", "walker2d")
         for d in ("medium", "medium-replay", "medium-expert", "expert")]


@pytest.mark.parametrize("algo", ["cql", "brs", "pbrs"])
def test_cql_family_scales_rewards_on_hopper_medium_only_as_corl(algo):
    from offline_rl_bench.algos import get_algo

    for task in TASKS + ["hopper-medium-replica", "walker2d-medium-replica"]:
        cfg, src = resolve(get_algo(algo).Config, algo, task)
        want = "return_range" if task in ("hopper-medium-v2", "hopper-medium-replica") else "none"
        assert cfg.reward_transform == want, task
        assert cfg.alpha_lr == cfg.actor_lr == 3e-5  # CORL's temperature optimiser uses the policy lr
        assert cfg.actor_style == "corl" and cfg.hidden == [256, 256, 256] and not cfg.backup_entropy
    cfg, src = resolve(get_algo(algo).Config, algo, "hopper-medium-replica")
    assert 'hopper-medium-v2' in src["reward_transform"]  # the replica took the D4RL task's table


def test_iql_per_task_settings_follow_corl():
    got = {t: resolve(IQLConfig, "iql", t)[0] for t in TASKS}
    for t, cfg in got.items():
        assert cfg.actor_lr_schedule == "cosine"
        if t in ("hopper-medium-v2", "hopper-medium-replay-v2"):
            assert cfg.deterministic_actor and cfg.tau == 0.001 and cfg.reward_transform == "return_range"
        else:
            assert not cfg.deterministic_actor and cfg.tau == 0.005 and cfg.reward_transform == "none", t
        want = (6.0, 0.5) if t == "hopper-medium-expert-v2" else (3.0, 0.7)
        assert (cfg.temperature, cfg.expectile) == want, t


def test_corl_actor_starts_near_mean_zero_std_037():
    torch.manual_seed(0)
    actor = TanhGaussianActor(OBS, ACT, [256, 256, 256], style="corl")
    mean, log_std = actor.dist_params(torch.randn(512, OBS))
    assert mean.abs().max() < 0.05  # last layer Xavier with gain 1e-2
    torch.testing.assert_close(log_std.exp().mean(), torch.tensor(math.exp(-1.0)), atol=0.01, rtol=0)
    names = dict(actor.named_parameters())
    assert names["log_std_offset"].item() == -1.0 and names["log_std_multiplier"].requires_grad
    assert actor.log_std_min == -20.0
    default = TanhGaussianActor(OBS, ACT, [32], style="default")
    assert "log_std_offset" not in dict(default.named_parameters())  # behaviour SAC checkpoints still load


def test_pbrs_bc_warmup_then_sac_objective():
    cfg, src = resolve(PBRSConfig, "pbrs", "hopper-medium-v2", {"hidden": [32, 32], "batch_size": 16})
    assert cfg.bc_warmup_steps == 40_000  # the CQL authors' policy_eval_start
    cfg.pretrain_steps, cfg.bc_warmup_steps = 2, 3
    torch.manual_seed(0)
    agent = PBRS(cfg, OBS, ACT)
    seen = []
    for i in range(7):
        m = agent.update(batch(i))
        seen.append("bc" if "actor/bc_logp" in m else "sac" if "actor/q_pi" in m else "pre")
    assert seen == ["pre", "pre", "bc", "bc", "bc", "sac", "sac"]
    assert resolve(CQLConfig, "cql", "hopper-medium-v2")[0].bc_warmup_steps == 0  # CORL's bc_steps


def test_iql_cosine_schedule_over_the_run():
    cfg, _ = resolve(IQLConfig, "iql", "walker2d-medium-v2", {"hidden": [16], "batch_size": 8})
    torch.manual_seed(0)
    agent = IQL(cfg, OBS, ACT)
    agent.horizon = 4
    lrs = []
    for i in range(6):
        agent.update(batch(i, n=8))
        lrs.append({g["name"]: g["lr"] for g in agent.optimizer.param_groups})
    want = [3e-4 * 0.5 * (1 + math.cos(math.pi * min(t, 4) / 4)) for t in range(6)]
    np.testing.assert_allclose([lr["actor"] for lr in lrs], want)
    assert all(lr["critic"] == 3e-4 and lr["value"] == 3e-4 for lr in lrs)


def test_iql_deterministic_actor_on_hopper_medium():
    cfg, _ = resolve(IQLConfig, "iql", "hopper-medium-replica", {"hidden": [16], "batch_size": 8})
    torch.manual_seed(0)
    agent = IQL(cfg, OBS, ACT)
    obs = torch.randn(5, OBS)
    torch.testing.assert_close(agent.sample_action(obs), agent.policy(obs))  # deterministic
    m = agent.update(batch(0, n=8))
    assert torch.isfinite(m["actor/loss"])


def test_evaluation_seeds_differ_between_training_seeds():
    assert run_eval_seed(0) == 10_000 and run_eval_seed(3) == 13_000
    assert len({run_eval_seed(s) for s in range(10)}) == 10
