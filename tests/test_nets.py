import torch
from torch import nn

from offline_rl_bench.nets import EnsembleCritic, EnsembleLinear, TanhGaussianActor


def test_ensemble_linear_equals_separate_linear_layers():
    torch.manual_seed(0)
    layer = EnsembleLinear(5, 4, ensemble=3)
    x2, x3 = torch.randn(7, 5), torch.randn(3, 7, 5)
    for e in range(3):
        ref = nn.Linear(5, 4)
        with torch.no_grad():
            ref.weight.copy_(layer.weight[e].T)
            ref.bias.copy_(layer.bias[e, 0])
        torch.testing.assert_close(layer(x2)[e], ref(x2))  # shared input
        torch.testing.assert_close(layer(x3)[e], ref(x3[e]))  # per-member input
        torch.testing.assert_close(layer(x2, members=slice(e, e + 1))[0], ref(x2))


def test_detached_params_pass_gradient_to_input_only():
    critic = EnsembleCritic(3, 2, [8, 8], n_critics=2)
    obs, act = torch.randn(4, 3), torch.randn(4, 2, requires_grad=True)
    critic(obs, act, detach_params=True).sum().backward()
    assert act.grad is not None and act.grad.abs().sum() > 0
    assert all(p.grad is None for p in critic.parameters())


def test_critic_handles_sampled_action_sets_in_one_pass():
    critic = EnsembleCritic(3, 2, [8], n_critics=2)
    obs, acts = torch.randn(4, 3), torch.randn(10, 4, 2)
    q = critic(obs.expand(10, 4, 3), acts)
    assert q.shape == (2, 10, 4)
    torch.testing.assert_close(q[:, 3], critic(obs, acts[3]))


def test_tanh_gaussian_log_prob_matches_sampling():
    torch.manual_seed(0)
    actor = TanhGaussianActor(3, 2, [16])
    obs = torch.randn(5, 3)
    a, logp = actor(obs)
    torch.testing.assert_close(actor.log_prob(obs, a), logp, atol=2e-3, rtol=1e-3)
    a_n, logp_n = actor(obs, n=7)
    assert a_n.shape == (7, 5, 2) and logp_n.shape == (7, 5)
    assert actor(obs, deterministic=True)[0].abs().max() <= 1
