"""MOPO (algos/mopo.py, nets/dynamics.py): the termination rules against gymnasium's, the model's
loss and bounds against direct computations, the held-out split, elites, the penalty, rollouts
that stop at terminals, the model buffer and the real/model mix, and a run that is cut during its
model pretraining and resumes from there."""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from offline_rl_bench.algos.mopo import MOPO, TERMINATION
from offline_rl_bench.core.config import resolve
from offline_rl_bench.errors import ConfigError
from offline_rl_bench.nets.dynamics import GaussianEnsembleDynamics, layer_decays
from tests.conftest import ACT, OBS, tiny_buffer

SMALL = {"hidden": [32, 32], "batch_size": 16, "model_hidden": [16, 16], "n_models": 4, "n_elites": 2,
         "model_batch_size": 32, "rollout_batch_size": 20, "rollout_length": 3, "rollout_every": 5,
         "model_retain_epochs": 2, "pretrain_steps": 4}


def agent(buffer=None, **over):
    cfg, _ = resolve(MOPO.Config, "mopo", "hopper-medium-v2", {**SMALL, **over})
    torch.manual_seed(0)
    a = MOPO(cfg, OBS, ACT)
    a.attach_data(buffer if buffer is not None else tiny_buffer(n=400))
    return a


@pytest.mark.parametrize("env_id,rule", [("Hopper-v4", "hopper"), ("Walker2d-v4", "walker2d")])
def test_termination_rules_match_gymnasium(env_id, rule):
    env = gym.make(env_id).unwrapped
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    agree = []
    for _ in range(400):  # heights and angles around the healthy bounds
        qpos = env.init_qpos + rng.normal(0, 0.05, env.model.nq)
        qpos[1] = rng.uniform(0.5, 2.2)  # z
        qpos[2] = rng.uniform(-1.3, 1.3) if rule == "walker2d" else rng.uniform(-0.3, 0.3)  # torso angle
        qvel = rng.uniform(-5, 5, env.model.nv)  # within the observation's clip: obs equals the state
        env.set_state(qpos, qvel)
        obs = torch.as_tensor(env._get_obs(), dtype=torch.float32)[None]
        agree.append(bool(TERMINATION[rule](obs)[0]) == (not env.is_healthy))
    assert all(agree)
    assert not TERMINATION["halfcheetah"](torch.zeros(3, 17)).any()


def test_dynamics_loss_bounds_and_decay_equal_direct_computations():
    torch.manual_seed(0)
    m = GaussianEnsembleDynamics(5, 2, [8, 8, 8], ensemble=3)
    obs, act, y = torch.randn(3, 10, 5), torch.randn(3, 10, 2), torch.randn(3, 10, 6)
    mean, logvar = m(obs, act)
    assert mean.shape == logvar.shape == (3, 10, 6)
    assert (logvar <= m.max_logvar + 1e-6).all() and (logvar >= m.min_logvar - 1e-6).all()
    loss, mse = m.nll_loss(obs, act, y)
    direct = sum((((mean[i] - y[i]) ** 2) * torch.exp(-logvar[i]) + logvar[i]).mean() for i in range(3))
    direct = direct + 0.01 * (m.max_logvar.sum() - m.min_logvar.sum())
    decays = layer_decays(3)
    assert decays == (2.5e-5, 5e-5, 7.5e-5, 1e-4)
    ws = [layer.weight for layer in m.hidden] + [m.mean_head.weight]
    direct = direct + sum(d * (w ** 2).sum() / 2 for d, w in zip(decays, ws, strict=True))
    direct = direct + 1e-4 * (m.logvar_head.weight ** 2).sum() / 2
    torch.testing.assert_close(loss, direct)
    torch.testing.assert_close(mse, ((mean - y) ** 2).mean(dim=(1, 2)).detach())
    assert layer_decays(5) == (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 7.5e-5, 1e-4)


def test_the_model_learns_a_known_system_and_bad_members_are_not_elites():
    """s' = s + 0.1 A s + 0.2 B a, r = s_0 + a_0: the held-out error falls well below the
    targets' variance; two members spoilt after training are left out of the elites."""
    g = torch.Generator().manual_seed(0)
    n = 2000
    obs, act = torch.randn(n, OBS, generator=g), torch.rand(n, ACT, generator=g) * 2 - 1
    A, B = torch.randn(OBS, OBS, generator=g) * 0.3, torch.randn(ACT, OBS, generator=g) * 0.3
    buf = tiny_buffer(n=n)
    buf.obs, buf.act = obs, act
    buf.next_obs = obs + 0.1 * obs @ A + 0.2 * act @ B
    buf.rew = obs[:, 0] + act[:, 0]
    a = agent(buf, model_hidden=[64, 64], pretrain_steps=600, model_lr=3e-3)
    hold, train, _ = a._split()
    assert len(hold) == 400 and len(set(hold.tolist()) & set(train.tolist())) == 0
    assert len(hold) + len(train) == n
    first = None
    while a.in_pretraining:
        m = a.update(buf.sample(16))
        first = first if first is not None else float(m["model/holdout_mse"])
    a._refresh_holdout()
    var = torch.cat([buf.next_obs - obs, buf.rew[:, None]], -1).var(0).mean()
    assert float(a.holdout_mse.max()) < 0.05 * float(var) < first
    with torch.no_grad():  # spoil members 0 and 1
        for layer in a.dynamics.hidden:
            layer.weight[:2] += torch.randn_like(layer.weight[:2])
    a.select_elites()
    assert set(a.elites.tolist()).isdisjoint({0, 1})


def test_pretraining_trains_on_the_training_split_only(monkeypatch):
    a = agent()
    hold, _, _ = a._split()
    seen = []
    real = a._targets

    def spy(idx):
        seen.append(idx.flatten())
        return real(idx)

    monkeypatch.setattr(a, "_targets", spy)
    for _ in range(3):
        a.pretrain_losses(None)
    used = torch.cat([s for s in seen if s.numel() == SMALL["n_models"] * SMALL["model_batch_size"]])
    assert used.numel() == 3 * 4 * 32 and not set(used.tolist()) & set(hold.tolist())


def test_penalty_is_the_largest_std_norm_over_members():
    a = agent()
    obs, act = tiny_buffer(n=50).obs[:10], torch.rand(10, ACT) * 2 - 1
    torch.manual_seed(1)
    next_obs, rew, done, penalty = a.step_model(obs, act)
    with torch.no_grad():
        mean, logvar = a.dynamics(obs, act)
    std = (0.5 * logvar).exp()
    want = torch.tensor([max(float(std[i, r].norm()) for i in range(4)) for r in range(10)])
    torch.testing.assert_close(penalty, want)
    assert next_obs.shape == obs.shape and rew.shape == (10,) and done.dtype == torch.bool
    assert torch.equal(done, TERMINATION["hopper"](next_obs))


def test_rollouts_stop_at_terminals_and_fill_the_buffer_first_in_first_out(monkeypatch):
    a = agent()
    calls = []
    real = a.step_model

    def spy(obs, act):
        out = real(obs, act)
        calls.append((obs.shape[0], int(out[2].sum())))
        return out

    monkeypatch.setattr(a, "step_model", spy)
    a.rollout()
    for (rows, ended), (next_rows, _) in zip(calls[:-1], calls[1:], strict=True):
        assert next_rows == rows - ended  # ended rows are not continued
    assert a.model_count == sum(r for r, _ in calls) == int(a.rollout_stats[0])
    cap = a.model_capacity
    assert cap == 20 * 3 * 2
    for _ in range(6):
        a.rollout()
    assert a.model_count == cap and 0 <= a.model_ptr < cap
    # the newest transitions are the last stored ones
    obs = torch.full((5, OBS), 7.0)
    a._store(obs, torch.zeros(5, ACT), torch.zeros(5), obs, torch.zeros(5, dtype=torch.bool))
    last = (a.model_ptr - 1) % cap
    assert torch.equal(a.model_buf["obs"][last], obs[0])


def test_the_sac_batch_mixes_real_and_model_rows_by_real_ratio():
    a = agent(real_ratio=0.25)
    a.rollout()
    b = tiny_buffer(n=400).sample(16)
    mixed = a.mixed_batch(b)
    assert all(v.shape[0] == 16 for v in mixed.values())
    assert torch.equal(mixed["obs"][:4], b["obs"][:4])
    model_rows = {tuple(r) for r in a.model_buf["obs"][: a.model_count].tolist()}
    assert all(tuple(r) in model_rows for r in mixed["obs"][4:].tolist())


def test_the_main_phase_selects_elites_then_rolls_out_on_schedule():
    a = agent()
    b = tiny_buffer(n=400)
    counts = []
    while a.num_updates < SMALL["pretrain_steps"] + 11:
        m = a.update(b.sample(16))
        counts.append(a.model_count)
        assert all(math.isfinite(float(v)) for v in m.values())
    main = counts[SMALL["pretrain_steps"]:]
    assert counts[: SMALL["pretrain_steps"]] == [0] * SMALL["pretrain_steps"]
    # rollouts at main steps 0, 5 and 10 only
    grew = [i for i in range(len(main)) if main[i] != (main[i - 1] if i else 0)]
    assert grew == [0, 5, 10]


def test_config_checks():
    with pytest.raises(ConfigError, match="normalize_states"):
        resolve(MOPO.Config, "mopo", "hopper-medium-v2", {"normalize_states": True})
    with pytest.raises(ConfigError, match="termination"):
        resolve(MOPO.Config, "mopo", "hopper-medium-v2", {"termination": "ant"})
    with pytest.raises(ConfigError, match="n_elites"):
        resolve(MOPO.Config, "mopo", "hopper-medium-v2", {"n_elites": 9})
    cfg, _ = resolve(MOPO.Config, "mopo", "walker2d-medium-replay-v2")
    assert (cfg.termination, cfg.rollout_length, cfg.penalty_coef, cfg.target_entropy) == ("walker2d", 1, 1.0, -0.5)
    cfg, _ = resolve(MOPO.Config, "mopo", "hopper-medium-replica")  # a replica takes its D4RL task's settings
    assert (cfg.termination, cfg.rollout_length, cfg.penalty_coef) == ("hopper", 5, 5.0)
    cfg = resolve(MOPO.Config, "mopo", "hopper-medium-v2", SMALL)[0]
    a = MOPO(cfg, OBS, ACT)
    with pytest.raises(RuntimeError, match="attach_data"):
        a.pretrain_losses(None)


@pytest.mark.parametrize("cut_at,resumes_at", [(23, 20), (41, 35)])  # in pretraining; in the main phase
def test_a_cut_run_resumes_from_its_checkpoint_and_matches(tmp_path, monkeypatch, cut_at, resumes_at):
    from offline_rl_bench.core.agent import Agent
    from offline_rl_bench.data.d4rl import read_d4rl
    from offline_rl_bench.records import read_records
    from offline_rl_bench.runner import Protocol, Run, RunSpec
    from tests.conftest import synthetic_arrays, write_h5

    ds = read_d4rl(write_h5(tmp_path / "hopper_tiny-v2.hdf5", synthetic_arrays(n=400)))

    def spec(runs):
        return RunSpec(algo="mopo", task="tiny", seed=0, dataset=ds, env_id="Hopper-v4",
                       protocol=Protocol(steps=20, eval_every=10, eval_episodes=1, log_every=5),
                       runs_dir=runs, overrides={**SMALL, "pretrain_steps": 25})

    full = Run(spec(tmp_path / "a")).execute()
    real_update, calls = Agent.update, {"n": 0}

    def crashing_update(self, batch):
        calls["n"] += 1
        if calls["n"] == cut_at:  # after the checkpoint at update 20 (pretraining) or 35 (main step 10)
            raise KeyboardInterrupt
        return real_update(self, batch)

    monkeypatch.setattr(Agent, "update", crashing_update)
    with pytest.raises(KeyboardInterrupt):
        Run(spec(tmp_path / "b")).execute()
    monkeypatch.setattr(Agent, "update", real_update)
    state = torch.load(tmp_path / "b/tiny/mopo/seed0/checkpoint.pt", weights_only=False)
    extra = state["agent"]["model"]["_extra_state"]
    assert extra["num_updates"] == resumes_at and state["main_step"] == max(resumes_at - 25, 0)
    if resumes_at > 25:  # the model buffer's filled rows travel with the checkpoint
        assert extra["model_count"] > 0 and extra["model_rows"]["obs"].shape[0] == extra["model_count"]
    calls["n"] = 0
    counted = []

    def counting_update(self, batch):
        counted.append(self.num_updates)
        return real_update(self, batch)

    monkeypatch.setattr(Agent, "update", counting_update)
    resumed = Run(spec(tmp_path / "b")).execute()
    assert counted[0] == resumes_at  # continued from the checkpoint, not from update 0
    strip = lambda rs: [{k: v for k, v in r.items() if k not in ("steps_per_s", "update_steps_per_s")} for r in rs]  # noqa: E731
    a = read_records(tmp_path / "a/tiny/mopo/seed0/metrics.jsonl")
    b = read_records(tmp_path / "b/tiny/mopo/seed0/metrics.jsonl")
    assert strip(a) == strip(b) and resumed["final_score"] == full["final_score"]
    assert any(r.get("phase") == "pretrain" and "model/holdout_mse" in r for r in a)


def test_bad_model_settings_and_a_dataset_too_small_for_a_holdout_are_refused():
    for over, msg in [({"model_holdout": -5}, "model_holdout"), ({"model_hidden": [0]}, "model_hidden"),
                      ({"model_hidden": [-4]}, "model_hidden"), ({"rollout_length": 0}, "rollout_length")]:
        with pytest.raises(ConfigError, match=msg):
            resolve(MOPO.Config, "mopo", "hopper-medium-v2", over)
    cfg, _ = resolve(MOPO.Config, "mopo", "hopper-medium-v2", SMALL)
    with pytest.raises(ConfigError, match="held-out split"):
        MOPO(cfg, OBS, ACT).attach_data(tiny_buffer(n=4))
