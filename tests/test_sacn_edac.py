"""SAC-N and EDAC (An et al. 2021) on the backbone: N critics in one ensemble, and EDAC's
gradient-diversity term against a member-by-member computation."""

import torch

from offline_rl_bench.algos.edac import EDAC, EDACConfig, diversity_loss
from offline_rl_bench.algos.sacn import SACNConfig
from offline_rl_bench.core.config import resolve
from offline_rl_bench.nets import EnsembleCritic
from tests.conftest import ACT, OBS


def test_diversity_loss_equals_the_member_by_member_cosines():
    torch.manual_seed(0)
    critic = EnsembleCritic(OBS, ACT, [16, 16], 5)
    obs, act = torch.randn(7, OBS), torch.rand(7, ACT) * 2 - 1
    got = diversity_loss(critic, obs, act)
    grads = []
    for i in range(5):  # one member at a time, its own autograd call
        a = act.clone().requires_grad_(True)
        q = critic(obs, a, members=slice(i, i + 1))[0]
        (g,) = torch.autograd.grad(q.sum(), a)
        grads.append(g / g.norm(dim=-1, keepdim=True))
    want = sum((grads[i] * grads[j]).sum(-1) for i in range(5) for j in range(5) if i != j).mean() / 4
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)


def test_edac_term_trains_the_critics_only_and_its_settings_follow_corl():
    cfg, _ = resolve(EDACConfig, "edac", "hopper-medium-replay-v2", {"hidden": [16, 16], "batch_size": 8})
    assert (cfg.n_critics, cfg.eta) == (50, 1.0)
    assert resolve(EDACConfig, "edac", "walker2d-medium-expert-v2")[0].eta == 5.0
    assert resolve(EDACConfig, "edac", "hopper-medium-expert-v2")[0].eta == 1.0  # CORL hopper/medium_expert_v2.yaml
    assert resolve(SACNConfig, "sacn", "hopper-medium-v2")[0].n_critics == 500
    assert resolve(SACNConfig, "sacn", "halfcheetah-expert-v2")[0].n_critics == 10
    cfg.n_critics = 4
    torch.manual_seed(0)
    agent = EDAC(cfg, OBS, ACT)
    b = {"obs": torch.randn(8, OBS), "act": torch.rand(8, ACT) * 2 - 1, "rew": torch.randn(8),
         "next_obs": torch.randn(8, OBS), "done": torch.zeros(8)}
    extra, m = agent.critic_regulariser(b, {}, None)
    assert set(extra) == {"critic"} and torch.isfinite(m["critic/diversity"])
    extra["critic"].backward()
    layers = agent.critic.net.layers
    assert layers[0].weight.grad is not None and layers[0].weight.grad.abs().sum() > 0
    assert layers[-1].bias.grad is None  # the output bias does not move grad_a Q
    assert all(p.grad is None for p in agent.actor.parameters())


def test_rebrac_next_actions_penalties_and_layer_norm():
    import numpy as np

    from offline_rl_bench.algos.rebrac import ReBRAC, ReBRACConfig
    from offline_rl_bench.core.buffer import TensorBuffer
    from offline_rl_bench.data.dataset import Dataset
    from offline_rl_bench.data.transforms import RewardTransform, StateNormalizer
    from tests.conftest import synthetic_arrays

    ds = Dataset(**synthetic_arrays(n=100, episode_len=25))
    buf = TensorBuffer(ds, StateNormalizer.fit(ds.observations, False), RewardTransform.fit(ds, "none"),
                       torch.device("cpu"), seed=0, next_actions=True)
    idx = torch.tensor([0, 23, 24, 99])  # inside an episode, before an end, an episode's last row, the file's last
    b = buf.take(idx)
    want = ds.actions[[1, 24, 24, 99]]
    np.testing.assert_array_equal(b["next_act"].numpy(), want)
    cfg, _ = resolve(ReBRACConfig, "rebrac", "hopper-medium-replay-v2", {"hidden": [16, 16], "batch_size": 4})
    assert (cfg.actor_bc_coef, cfg.critic_bc_coef, cfg.batch_size) == (0.05, 0.5, 4)
    assert resolve(ReBRACConfig, "rebrac", "walker2d-expert-v2")[0].critic_bc_coef == 0.5
    torch.manual_seed(0)
    agent = ReBRAC(cfg, OBS, ACT)
    assert agent.critic.net.norms is not None and agent.critic_targ.net.norms is not None
    torch.manual_seed(1)
    y, m = agent.critic_target(b, {})
    torch.manual_seed(1)
    y0, _ = super(ReBRAC, agent).critic_target(b, {})  # TD3's target, with the same smoothing noise
    # the penalty lowers the target by beta_critic ||a' - a'_data||^2 (times gamma, where not done)
    assert torch.all(y <= y0 + 1e-6) and m["critic/bc_penalty"] > 0
