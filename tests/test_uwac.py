"""UWAC's parts against independent computations: spectral normalisation, MC-dropout moments,
the uncertainty weight, BEAR's MMD, the critic target, the MMD-only warm-up and the Lagrange clamp."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from offline_rl_bench.algos import get_algo
from offline_rl_bench.algos.uwac import mmd
from offline_rl_bench.core.config import resolve
from offline_rl_bench.errors import ConfigError
from offline_rl_bench.nets import EnsembleCritic
from tests.conftest import random_batch

OBS, ACT, B = 5, 2, 16


def agent(**over):
    cfg, _ = resolve(get_algo("uwac").Config, "uwac", "hopper-medium-replica",
                     {"hidden": [32, 32], "vae_hidden": [32], "batch_size": B, "mc_samples": 6, "target_actions": 3,
                      "mmd_warmup_steps": 0, **over})
    return get_algo("uwac")(cfg, OBS, ACT)


def batch(seed=0):
    return random_batch(B, seed, done_p=0.2, obs_dim=OBS, act_dim=ACT)


def test_spectral_norm_brings_each_members_largest_singular_value_to_one():
    torch.manual_seed(0)
    critic = EnsembleCritic(OBS, ACT, [64, 64], 2, spectral_norm=True)
    obs, act = torch.randn(8, OBS), torch.rand(8, ACT)
    for _ in range(60):  # one power iteration per forward
        critic(obs, act)
    for layer in critic.net.layers:
        w = layer._normalised(layer.weight.detach())
        assert torch.allclose(torch.linalg.matrix_norm(w, ord=2), torch.ones(2), atol=1e-3)
        assert (torch.linalg.matrix_norm(layer.weight.detach(), ord=2) - 1).abs().min() > 0.05  # it did rescale


def test_mc_moments_are_the_mean_and_variance_of_separate_dropout_passes():
    torch.manual_seed(0)
    plain = EnsembleCritic(OBS, ACT, [32], 2)
    obs, act = torch.randn(B, OBS), torch.rand(B, ACT)
    mean, var = plain.mc_moments(obs, act, 5)
    assert torch.allclose(mean, plain(obs, act), atol=1e-6) and var.abs().max() < 1e-10  # no dropout: no spread
    drop = EnsembleCritic(OBS, ACT, [32], 2, dropout=0.5)
    drop.load_state_dict(plain.state_dict())
    torch.manual_seed(1)
    mean, var = drop.mc_moments(obs, act, 7)
    torch.manual_seed(1)  # the same dropout masks, drawn pass by pass as one (7, B) batch
    passes = drop(obs.expand(7, B, OBS), act.expand(7, B, ACT))  # (2, 7, B)
    assert torch.allclose(mean, passes.mean(1)) and torch.allclose(var, passes.var(1))
    assert (var > 0).all()


def test_uncertainty_weight_forms_and_clip():
    a = agent(beta=0.5)
    var = torch.tensor([0.0, 1.0, 4.0, 1e6])
    assert torch.allclose(a.weight(var), torch.tensor([1.0, np.exp(-0.5), np.exp(-2.0), 0.0], dtype=torch.float32))
    inv = agent(beta=0.5, weight_form="inverse", clip_top=1.5)
    assert torch.allclose(inv.weight(var), torch.tensor([1.5, 0.5, 0.125, 5e-7]))


def test_mmd_matches_a_loop_over_sample_pairs():
    g = torch.Generator().manual_seed(0)
    x, y = torch.randn(3, 4, ACT, generator=g), torch.randn(3, 5, ACT, generator=g) + 1.0
    def k(p, q, dist):
        return np.mean([np.exp(-float(dist(pi - qj)) / (2 * 20.0)) for pi in p for qj in q])

    for kernel, dist in (("gaussian", lambda d: (d**2).sum()), ("laplacian", lambda d: d.abs().sum())):
        want = []
        for b in range(3):
            want.append(np.sqrt(k(x[b], x[b], dist) + k(y[b], y[b], dist) - 2 * k(x[b], y[b], dist) + 1e-6))
        assert np.allclose(mmd(x, y, 20.0, kernel).numpy(), want, rtol=1e-5)
    assert float(mmd(x, x, 20.0, "gaussian").max()) == pytest.approx(1e-3, rel=1e-3)  # only the 1e-6


def test_critic_target_is_the_soft_clipped_max_over_sampled_actions():
    a = agent(dropout=0.0, spectral_norm=False, soft_min=0.75)
    bt = batch()
    torch.manual_seed(3)
    ctx = a.prepare(bt)
    torch.manual_seed(3)  # prepare draws the next actions first
    with torch.no_grad():
        nxt, _ = a.actor(bt["next_obs"], n=3)
        q = a.critic_targ(bt["next_obs"], nxt)  # (2, K, B)
        soft = 0.75 * q.min(0).values + 0.25 * q.max(0).values
        y = bt["rew"] + 0.99 * (1 - bt["done"]) * soft.max(0).values
    assert torch.allclose(ctx["y"], y, atol=1e-6)
    assert torch.allclose(ctx["w"], torch.ones(B))  # no dropout: zero variance, weight at the clip


def test_mmd_only_warmup_then_the_weighted_q_term_and_the_lagrange_clamp():
    a = agent(mmd_warmup_steps=2)
    m1 = a.update(batch(0))
    assert "actor/q_pi" not in m1 and "actor/mmd" in m1
    a.update(batch(1))
    m3 = a.update(batch(2))
    assert "actor/q_pi" in m3
    with torch.no_grad():
        a.log_lagrange.fill_(20.0)
    a.update(batch(3))
    assert float(a.log_lagrange.detach()) <= 10.0


def test_settings_checked():
    with pytest.raises(ConfigError, match="n_critics = 3"):
        agent(n_critics=3)
    with pytest.raises(ConfigError, match="mc_samples = 1"):
        agent(mc_samples=1)
    with pytest.raises(ConfigError, match="weight_form"):
        agent(weight_form="linear")


@pytest.mark.parametrize("p", [0.1, 0.5])
def test_mc_dropout_keeps_each_element_with_probability_one_minus_p(p):
    from offline_rl_bench.nets.layers import mc_dropout

    torch.manual_seed(0)
    x = torch.ones(2, 500, 256, requires_grad=True)
    y = mc_dropout(x, p)
    kept = (y != 0).float().flatten()
    n = kept.numel()
    assert abs(kept.mean().item() - (1 - p)) < 5 * (p * (1 - p) / n) ** 0.5  # within 5 standard errors
    keep_p = (2**15 - round((2 * p - 1) * 2**15)) / 2**16  # 1 - p rounded to 2^-16
    assert abs(keep_p - (1 - p)) < 2**-16
    assert torch.allclose(y[y != 0], torch.tensor(1 / keep_p))  # inverted dropout: E[y] = x
    # neighbours come from the same 64-bit draw (4 per draw): their decisions are uncorrelated
    c = np.corrcoef(kept[:-1].numpy(), kept[1:].numpy())[0, 1]
    assert abs(c) < 5 / n ** 0.5
    assert not torch.equal(mc_dropout(x, p) != 0, y != 0)  # a new mask at every call
    y.sum().backward()
    assert torch.allclose(x.grad, (y != 0).float() / keep_p)
