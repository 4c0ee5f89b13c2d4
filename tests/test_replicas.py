"""`bench data make` on a tiny budget: five replicas in D4RL layout with cards, determinism, and
the Minari round trip."""

import json

import h5py
import numpy as np
import pytest

from offline_rl_bench.cli import main
from offline_rl_bench.data.d4rl import read_d4rl
from offline_rl_bench.data.minari import read_minari
from offline_rl_bench.data.registry import get_task
from offline_rl_bench.errors import ConfigError
from offline_rl_bench.replicas.generate import card_paths, make_from_policy, make_random, rollout_arrays, uniform_policy
from offline_rl_bench.replicas.make import pick_expert, pick_medium

KINDS = ("random", "medium", "medium-replay", "expert", "medium-expert")


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """One tiny `bench data make --env hopper` for the whole module."""
    import os

    root = tmp_path_factory.mktemp("make")
    old = os.environ.get("OFFLINE_RL_BENCH_CACHE")
    os.environ["OFFLINE_RL_BENCH_CACHE"] = str(root / "cache")
    try:
        assert main(["data", "make", "--env", "hopper", "--preset", "tiny", "--no-progress"]) == 0
    finally:
        if old is None:
            os.environ.pop("OFFLINE_RL_BENCH_CACHE")
        else:
            os.environ["OFFLINE_RL_BENCH_CACHE"] = old
    return root / "cache"


def test_make_writes_five_replicas_in_d4rl_layout(made):
    for kind in KINDS:
        path = made / "replicas" / f"hopper_{kind.replace('-', '_')}-replica.hdf5"
        assert path.exists(), kind
        with h5py.File(path) as f:  # plain h5py sees D4RL's keys
            for key in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts",
                        "infos/qpos", "infos/qvel", "infos/action_log_probs"):
                assert key in f, (kind, key)
            n = f["observations"].shape[0]
            assert f["infos/qpos"].shape == (n, 6) and f["infos/action_log_probs"].shape == (n,)
            assert f["metadata"].attrs["dataset_kind"] == "replica"
            assert f["metadata"].attrs["replica_of"] == kind
            if kind in ("medium", "expert"):
                assert any(k.startswith("policy") for k in f["metadata"].keys())  # the behaviour policy's weights
        ds = read_d4rl(path)
        assert ds.kind == "replica" and ds.env_id == "Hopper-v4"
        assert len(ds) == (4000 if kind == "medium-expert" else (2000 if kind != "medium-replay" else len(ds)))


def test_cards_hold_provenance_and_references(made):
    for kind in KINDS:
        path = made / "replicas" / f"hopper_{kind.replace('-', '_')}-replica.hdf5"
        jpath, mpath = card_paths(path)
        card = json.loads(jpath.read_text())
        assert card["env_id"] == "Hopper-v4" and card["gymnasium_version"] and card["mujoco_version"]
        assert isinstance(card["seed"], int) and card["transitions"] == len(read_d4rl(path))
        assert card["episodes"] >= 1 and len(card["sha256"]) == 64
        assert "ref_random_return" in card and "ref_expert_return" in card
        assert "NOT a D4RL dataset" in card["kind"] and "replica" in mpath.read_text()
        if kind in ("medium", "expert"):
            assert card["policy_train_steps"] > 0 and "policy_return_mean" in card and card["policy_seed"] == 0
    refs = json.loads((made / "behavior" / "hopper_seed0" / "references.json").read_text())
    assert refs["episodes"] >= 10


def test_medium_is_the_checkpoint_nearest_a_third_of_final():
    log = [{"step": s, "return_mean": r} for s, r in [(1, 100.0), (2, 900.0), (3, 1500.0), (4, 3000.0)]]
    pick, rule = pick_medium(log)
    assert pick["step"] == 2 and "a third" in rule
    targets = {"medium_data_return": [800, 2000], "d4rl_medium_return": 1400, "d4rl_expert_return": 3500}
    assert pick_medium(log, targets)[0]["step"] == 2  # 900 is within reach of the range: D4RL's rule stands


def test_medium_falls_back_to_d4rls_level_when_a_third_is_too_low():
    log = [{"step": s, "return_mean": r} for s, r in [(1, 300.0), (2, 1100.0), (3, 1500.0), (4, 3000.0)]]
    targets = {"medium_data_return": [1000, 2000], "d4rl_medium_return": 1400, "d4rl_expert_return": 3500}
    pick, rule = pick_medium(log, targets)
    assert pick["step"] == 2 and "below" not in rule  # a third (1000) is nearest 1100, inside the range
    log[1]["return_mean"] = 700.0  # now a third (1000) is nearest 700, below the range
    pick, rule = pick_medium(log, targets)
    assert pick["step"] == 3 and "below the medium data range [1000, 2000]" in rule and "1400" in rule


def test_medium_by_step_and_a_third_of_the_chosen_expert():
    log = [{"step": s, "return_mean": r} for s, r in [(1, 300.0), (2, 1100.0), (3, 3300.0), (4, 1500.0)]]
    pick, rule = pick_medium(log, step=1)
    assert pick["step"] == 1 and "--medium-step" in rule
    pick, rule = pick_medium(log, expert=log[2])  # a third of 3300 is nearest 1100; the expert itself is excluded
    assert pick["step"] == 2 and "3300 / 3" in rule
    with pytest.raises(ConfigError, match="--medium-step 9: no checkpoint"):
        pick_medium(log, step=9)


def test_expert_is_the_final_policy_unless_a_step_is_named():
    log = [{"step": s, "return_mean": r} for s, r in [(1, 300.0), (2, 3300.0), (3, 2500.0)]]
    assert pick_expert(log) == (log[-1], "D4RL's recipe: the final policy")
    pick, rule = pick_expert(log, 2)
    assert pick["step"] == 2 and "--expert-step" in rule and "2500" in rule
    with pytest.raises(ConfigError, match="no checkpoint at that step"):
        pick_expert(log, 5)


def test_medium_replay_is_re_simulated_exactly_from_its_pack(made):
    import h5py

    from offline_rl_bench.errors import DatasetError
    from offline_rl_bench.replicas.generate import pack_replay, unpack_replay

    path = made / "replicas" / "hopper_medium_replay-replica.hdf5"
    with h5py.File(path) as f:
        orig = {k: f[k][()] for k in ("observations", "actions", "rewards", "next_observations", "terminals",
                                      "timeouts", "infos/qpos", "infos/qvel", "infos/action_log_probs")}
    pack = dict(np.load(made / "behavior" / "hopper_seed0" / "medium_replay.npz"))
    again = unpack_replay("Hopper-v4", pack, progress=False)
    for k, v in orig.items():
        np.testing.assert_array_equal(again[k], v, err_msg=k)
    assert pack_replay(orig, env_seed=0)["observations_sha256"] == pack["observations_sha256"]
    pack["actions"] = pack["actions"].copy()
    pack["actions"][5] += 0.01  # one changed action: the digest check refuses the result
    with pytest.raises(DatasetError, match="differ from the shipped digest"):
        unpack_replay("Hopper-v4", pack, source="x.npz", progress=False)


def test_rollouts_are_deterministic_and_contiguous(tmp_path, made):
    a = make_random("Hopper-v4", tmp_path / "a.hdf5", size=900, seed=4, progress=False)
    b = make_random("Hopper-v4", tmp_path / "b.hdf5", size=900, seed=4, progress=False)
    da, db = read_d4rl(a), read_d4rl(b)
    np.testing.assert_array_equal(da.observations, db.observations)
    pol = made / "behavior" / "hopper_seed0" / "medium.pt"
    m1 = read_d4rl(make_from_policy("Hopper-v4", tmp_path / "m1.hdf5", pol, "medium", size=700, seed=1, progress=False))
    m2 = read_d4rl(make_from_policy("Hopper-v4", tmp_path / "m2.hdf5", pol, "medium", size=700, seed=1, progress=False))
    np.testing.assert_array_equal(m1.actions, m2.actions)
    ends = set((m1.episode_ends - 1).tolist())
    inner = [i for i in range(len(m1) - 1) if i not in ends]
    np.testing.assert_array_equal(m1.next_observations[inner], m1.observations[np.array(inner) + 1])


def test_timeouts_at_1000_steps():
    arrays = rollout_arrays("HalfCheetah-v4", uniform_policy(6), 2100, seed=0, num_envs=1, progress=False)
    assert np.flatnonzero(arrays["timeouts"]).tolist() == [999, 1999, 2099]  # the last: the file's cut
    assert not arrays["terminals"].any()


def test_minari_export_round_trip(made, tmp_path, monkeypatch):
    import minari  # a dev dependency (pyproject [dev])
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    monkeypatch.setenv("OFFLINE_RL_BENCH_CACHE", str(made))
    assert main(["data", "export", "--minari", "--task", "hopper-medium-replica"]) == 0
    dataset_id = "offline-rl-bench/hopper/medium-replica-v0"
    md = minari.load_dataset(dataset_id)
    src = read_d4rl(get_task("hopper-medium-replica").path)
    assert md.total_steps == len(src) and md.total_episodes == len(src.episode_ends)
    eps = list(md.iterate_episodes())
    np.testing.assert_allclose(np.concatenate([e.actions for e in eps]), src.actions)
    back = read_minari(dataset_id)
    np.testing.assert_array_equal(back.observations, src.observations)
    np.testing.assert_array_equal(back.next_observations, src.next_observations)
    np.testing.assert_array_equal(back.terminals, src.terminals)
    assert md.recover_environment().spec.id == "Hopper-v4"


def test_behaviour_training_resumes_from_its_checkpoint(tmp_path):
    from offline_rl_bench.replicas.behavior import train_behavior

    log = train_behavior("Hopper-v4", tmp_path, steps=400, checkpoint_every=200, start_steps=100,
                         eval_episodes=1, progress=False, overrides={"hidden": [32, 32], "batch_size": 32})
    assert [e["step"] for e in log] == [200, 400]
    longer = train_behavior("Hopper-v4", tmp_path, steps=600, checkpoint_every=200, start_steps=100,
                            eval_episodes=1, progress=False, overrides={"hidden": [32, 32], "batch_size": 32})
    assert [e["step"] for e in longer] == [200, 400, 600]  # continued, the first two kept
    assert (tmp_path / "policy_00000600.pt").exists()
    final = (tmp_path / "policy_00000600.pt").read_bytes()
    again = train_behavior("Hopper-v4", tmp_path, steps=600, checkpoint_every=200, start_steps=100,
                           eval_episodes=1, progress=False, overrides={"hidden": [32, 32], "batch_size": 32})
    assert again == longer  # a finished training is not trained further when asked again
    assert (tmp_path / "policy_00000600.pt").read_bytes() == final


_TINY_SAC = {"hidden": [32, 32], "batch_size": 32}


def _train(path, steps, **kw):
    from offline_rl_bench.replicas.behavior import train_behavior

    return train_behavior("Hopper-v4", path, steps=steps, checkpoint_every=200, start_steps=100, eval_episodes=1,
                          progress=False, overrides=_TINY_SAC, **kw)


def test_behaviour_training_resumes_exactly_from_a_small_committable_state(tmp_path):
    import torch

    from offline_rl_bench.fsutil import safe_load
    from offline_rl_bench.replicas.behavior import STATE_DIR, load_replay

    whole, parts = tmp_path / "whole", tmp_path / "parts"
    _train(whole, 600)
    _train(parts, 400)
    st = safe_load(parts / STATE_DIR / "state.pt")
    assert st["step"] == 400 and st["ep_len"] > 0  # saved mid-episode, not cut back to the last episode's end
    assert not (parts / "train_state.pt").exists()  # no replay buffer on disk: only the actions taken
    _train(parts, 600)  # resumed: the replay re-simulated from the actions, then 200 more steps
    for name in ("policy_00000400.pt", "policy_00000600.pt"):
        a, b = safe_load(whole / name)["actor"], safe_load(parts / name)["actor"]
        assert all(torch.equal(a[k], b[k]) for k in a), name  # the same run, bit for bit
    assert sorted(p.name for p in (parts / STATE_DIR).iterdir()) == [
        "actions_00000000_00000200.npz", "actions_00000200_00000400.npz", "actions_00000400_00000600.npz",
        "state.pt"]
    rw, rp = load_replay(whole, "Hopper-v4", 0, progress=False), load_replay(parts, "Hopper-v4", 0, progress=False)
    assert len(rw["observations"]) == 600
    for k in rw:
        np.testing.assert_array_equal(rw[k], rp[k], err_msg=k)


def test_behaviour_state_damage_is_named(tmp_path):
    from offline_rl_bench.errors import DatasetError
    from offline_rl_bench.replicas.behavior import STATE_DIR, train_behavior

    _train(tmp_path, 400)
    sdir = tmp_path / STATE_DIR
    with pytest.raises(DatasetError, match="a training state of Hopper-v4 seed 0, not of Hopper-v4 seed 3"):
        train_behavior("Hopper-v4", tmp_path, steps=600, seed=3, checkpoint_every=200, start_steps=100,
                       eval_episodes=1, progress=False, overrides=_TINY_SAC)
    chunk = sdir / "actions_00000200_00000400.npz"
    good = chunk.read_bytes()
    with np.load(chunk) as f:
        acts, logps = f["actions"].copy(), f["action_log_probs"]
    acts[0, 0] = -acts[0, 0]
    with open(chunk, "wb") as f:
        np.savez(f, actions=acts, action_log_probs=logps)
    with pytest.raises(DatasetError, match="actions_00000200_00000400.npz: changed since"):
        _train(tmp_path, 600)
    chunk.unlink()
    with pytest.raises(DatasetError, match="actions_00000200_00000400.npz: missing"):
        _train(tmp_path, 600)
    chunk.write_bytes(good)
    log = _train(tmp_path, 600)  # restored: resumes
    assert [e["step"] for e in log] == [200, 400, 600]


def test_behaviour_training_keeps_the_best_and_latest_policies(tmp_path):
    log = _train(tmp_path, 800, keep_policies="best")
    kept = sorted(p.name for p in tmp_path.glob("policy_*.pt"))
    best = max(log, key=lambda e: (e["return_mean"], e["step"]))
    assert kept == sorted({best["path"], "policy_00000800.pt"})
    assert [e["step"] for e in log if not e.get("dropped")] == sorted({best["step"], 800})


def test_behaviour_state_that_another_mujoco_would_not_reproduce_is_refused(tmp_path):
    import torch

    from offline_rl_bench.errors import DatasetError
    from offline_rl_bench.fsutil import safe_load
    from offline_rl_bench.replicas.behavior import STATE_DIR

    _train(tmp_path, 400)
    path = tmp_path / STATE_DIR / "state.pt"
    st = safe_load(path)
    st["rewards_sha256"] = "0" * 64  # as if this MuJoCo stepped the saved actions to other rewards
    torch.save(st, path)
    with pytest.raises(DatasetError, match="re-simulating its actions does not give the saved replay"):
        _train(tmp_path, 600)


def test_bench_data_expert_trains_resumes_and_refuses_another_run_in_its_folder(tmp_path, capsys):
    from offline_rl_bench.cli import main
    from offline_rl_bench.replicas.behavior import STATE_DIR

    d = tmp_path / "expert-run"
    argv = ["data", "expert", "--env", "hopper", "--checkpoint-every", "200", "--start-steps", "100", "--dir", str(d),
            "--no-progress"]
    assert main([*argv, "--train-steps", "400"]) == 0
    out = capsys.readouterr().out
    assert "hopper expert SAC, seed 1: 400 of 400 steps" in out and "target: an expert returning at least" in out
    assert main([*argv, "--train-steps", "600"]) == 0  # goes on from step 400
    assert "600 of 600 steps" in capsys.readouterr().out
    log = json.loads((d / "checkpoints.json").read_text())
    assert [e["step"] for e in log] == [200, 400, 600] and all(e["machine"] and e["code"] for e in log)
    assert len(list(d.glob("policy_*.pt"))) <= 2 and (d / STATE_DIR / "state.pt").exists()
    run = json.loads((d / "run.json").read_text())
    assert run["seed"] == 1 and run["start_steps"] == 100
    assert main([*argv, "--train-steps", "800", "--seed", "2"]) == 2
    assert "trains Hopper-v4 seed 1" in capsys.readouterr().err
    assert main(["data", "expert", "--env", "cheetah", "--dir", str(d)]) == 2
    assert main([*argv, "--train-steps", "400"]) == 2  # never cut back, never a false "of 400 steps"
    assert "trained to step 600 already; give --train-steps 600 or more" in capsys.readouterr().err
    assert main([*argv, "--train-steps", "700"]) == 2
    assert "not a multiple of --checkpoint-every 200" in capsys.readouterr().err
    assert main([*argv, "--train-steps", "600", "--seed", "-1"]) == 2
    assert main([*argv[:-3], "--dir", str(tmp_path / "neg"), "--train-steps", "400", "--seed", "-1"]) == 2
    assert not (tmp_path / "neg").exists()  # refused before anything was written


def test_an_expert_run_in_sittings_is_the_run_in_one_go(tmp_path):
    import torch

    from offline_rl_bench.fsutil import safe_load

    def run(d, steps):
        assert main(["data", "expert", "--env", "hopper", "--checkpoint-every", "200", "--start-steps", "100",
                     "--dir", str(d), "--no-progress", "--train-steps", str(steps)]) == 0

    run(tmp_path / "one", 600)
    run(tmp_path / "two", 400)
    run(tmp_path / "two", 600)
    a, b = (safe_load(tmp_path / d / "policy_00000600.pt")["actor"] for d in ("one", "two"))
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_behaviour_training_without_its_state_is_refused_not_restarted(tmp_path):
    from offline_rl_bench.errors import DatasetError
    from offline_rl_bench.replicas.behavior import STATE_DIR

    _train(tmp_path, 400)
    kept = sorted(p.name for p in tmp_path.glob("policy_*.pt"))
    (tmp_path / STATE_DIR / "state.pt").unlink()
    with pytest.raises(DatasetError, match="state.pt: missing, but .* holds a training \\(2 checkpoints"):
        _train(tmp_path, 600)
    assert sorted(p.name for p in tmp_path.glob("policy_*.pt")) == kept


def test_behaviour_training_stopped_between_its_state_and_its_log_resumes(tmp_path):
    log = _train(tmp_path, 400)
    path = tmp_path / "checkpoints.json"
    path.write_text(json.dumps(log[:-1]))  # as if stopped after the state at 400 was saved, before the log
    again = _train(tmp_path, 600)
    assert [e["step"] for e in again] == [200, 400, 600] and again[1] == log[1]


def test_adopting_an_expert_run_changes_only_the_expert_replicas(made, tmp_path, monkeypatch, capsys):
    import shutil

    from offline_rl_bench.data.dataset import file_sha256
    from offline_rl_bench.replicas.generate import make_kind

    cache = tmp_path / "cache"
    shutil.copytree(made, cache)
    monkeypatch.setenv("OFFLINE_RL_BENCH_CACHE", str(cache))
    pdir = cache / "behavior" / "hopper_seed0"
    refs_before = json.loads((pdir / "references.json").read_text())
    before = {k: make_kind("Hopper-v4", k, tmp_path / f"before-{k}.hdf5", pdir, progress=False)
              for k in ("random", "medium", "medium-replay", "expert")}
    run = tmp_path / "expert-run"
    assert main(["data", "expert", "--env", "hopper", "--train-steps", "400", "--checkpoint-every", "200",
                 "--start-steps", "100", "--dir", str(run), "--no-progress"]) == 0
    argv = ["data", "expert", "--env", "hopper", "--adopt", "--dir", str(run), "--policies", str(pdir)]
    assert main(["data", "expert", "--env", "walker2d", *argv[4:]]) == 2
    assert "the policy folder of hopper, not of walker2d" in capsys.readouterr().err
    assert main([*argv, "--step", "300"]) == 2
    assert "--step 300: no kept actor at that step" in capsys.readouterr().err
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "hopper: expert policy = expert-run step" in out and "bench data digests --env hopper --write" in out
    man = json.loads((pdir / "manifest.json").read_text())
    assert man["expert"]["run"] == "expert-run" and man["expert"]["seed"] == 1 and man["expert"]["episodes"] == 10
    assert (pdir / "expert.pt").read_bytes() == (run / f"policy_{man['expert']['step']:08d}.pt").read_bytes()
    assert len(man["expert_history"]) == 1 and man["medium"]["expert_rule"] == man["expert_history"][0]["rule"]
    refs = json.loads((pdir / "references.json").read_text())
    assert {k: refs[k] for k in ("random_return_mean", "expert_return_mean")} == \
        {k: refs_before[k] for k in ("random_return_mean", "expert_return_mean")}  # one normaliser for the env
    assert main(argv) == 0  # a second adopt of the same actor changes nothing
    assert "is the expert policy already" in capsys.readouterr().out
    assert json.loads((pdir / "manifest.json").read_text()) == man
    # the cached replicas come from the shipped hopper folder, not this one: left in place
    assert get_task("hopper-expert-replica").path.exists()
    after = {k: make_kind("Hopper-v4", k, tmp_path / f"after-{k}.hdf5", pdir, progress=False)
             for k in ("random", "medium", "medium-replay", "expert")}
    for k in ("random", "medium", "medium-replay"):
        assert file_sha256(after[k]) == file_sha256(before[k]), k  # the same bytes, attributes included
    assert file_sha256(after["expert"]) != file_sha256(before["expert"])


def test_adopting_moves_the_replaced_experts_replicas_aside_under_names_of_their_own(made, tmp_path, monkeypatch,
                                                                                      capsys):
    import shutil

    import offline_rl_bench.replicas.make as make_mod
    from offline_rl_bench.data.dataset import file_sha256
    from offline_rl_bench.replicas.generate import make_kind

    cache = tmp_path / "cache"
    shutil.copytree(made, cache)
    monkeypatch.setenv("OFFLINE_RL_BENCH_CACHE", str(cache))
    pdir = cache / "behavior" / "hopper_seed0"
    monkeypatch.setattr(make_mod, "policy_dir", lambda env: pdir)  # the env's replicas are made from this folder
    expert = get_task("hopper-expert-replica").path
    shas = []
    for seed in (1, 2):  # two expert runs adopted in turn: two different experts replaced
        run = tmp_path / f"expert-run-{seed}"
        assert main(["data", "expert", "--env", "hopper", "--train-steps", "400", "--checkpoint-every", "200",
                     "--start-steps", "100", "--seed", str(seed), "--dir", str(run), "--no-progress"]) == 0
        if not expert.exists():
            make_kind("Hopper-v4", "expert", expert, pdir, progress=False)
        shas.append(file_sha256(expert))
        argv = ["data", "expert", "--env", "hopper", "--adopt", "--seed", str(seed), "--dir", str(run),
                "--policies", str(pdir)]
        assert main(argv) == 0
        assert f"moved aside: {expert.with_name(expert.stem + '.replaced-' + shas[-1][:8] + '.hdf5')}" in \
            capsys.readouterr().out
        assert not expert.exists()
    asides = sorted(expert.parent.glob("hopper_expert-replica.replaced-*.hdf5"))
    assert len(set(shas)) == 2 and sorted(file_sha256(p) for p in asides) == sorted(shas)  # none overwritten
