import h5py
import numpy as np

from offline_rl_bench.cli import main
from offline_rl_bench.data.d4rl import read_d4rl
from offline_rl_bench.data.registry import get_task
from offline_rl_bench.eval import evaluate
from offline_rl_bench.replicas import load_task
from offline_rl_bench.replicas.generate import make_random


def test_random_replica_is_d4rl_layout_and_deterministic(tmp_path):
    a = make_random("Hopper-v4", tmp_path / "a.hdf5", size=1500, seed=3, progress=False)
    b = make_random("Hopper-v4", tmp_path / "b.hdf5", size=1500, seed=3, progress=False)
    with h5py.File(a) as fa, h5py.File(b) as fb:
        for key in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts"):
            assert key in fa, key  # plain h5py sees the D4RL keys
            np.testing.assert_array_equal(fa[key][()], fb[key][()])
        assert fa["infos/qpos"].shape == (1500, 6) and fa["infos/qvel"].shape == (1500, 6)
        assert fa["metadata"].attrs["dataset_kind"] == "replica"
    ds = read_d4rl(a)
    assert ds.kind == "replica" and ds.env_id == "Hopper-v4" and len(ds) == 1500
    assert np.all(np.abs(ds.actions) <= 1.0)
    # episodes chain: next_observations[i] == observations[i+1] inside an episode
    ends = set((ds.episode_ends - 1).tolist())
    inner = [i for i in range(len(ds) - 1) if i not in ends]
    np.testing.assert_array_equal(ds.next_observations[inner], ds.observations[np.array(inner) + 1])
    assert ds.terminals.sum() > 0  # a random hopper falls


def test_replica_task_is_generated_on_first_use(isolated_paths, monkeypatch):
    import offline_rl_bench.replicas.generate as gen

    real = gen.read_manifest
    monkeypatch.setattr(gen, "read_manifest", lambda pdir: {**real(pdir), "size": 800})  # the shipped hopper's, small
    task = get_task("hopper-random-replica")
    ds = load_task(task, progress=False)
    assert task.path.exists() and str(task.path).startswith(str(isolated_paths / "cache"))
    assert "replica" in task.path.name and len(ds) == 800 and ds.kind == "replica"
    assert ds.meta["attrs"]["seed"] == real(gen.policy_dir("hopper"))["rollout_seeds"]["random"]
    # an env without shipped policies still gets its random replica
    monkeypatch.setattr(gen, "D4RL_SIZE", 600)
    monkeypatch.setattr(gen, "policy_dir", lambda env: None)
    task = get_task("walker2d-random-replica")
    assert len(load_task(task, progress=False)) == 600


def test_bench_data_random_cli(tmp_path, capsys):
    out = tmp_path / "w.hdf5"
    assert main(["data", "random", "--env", "walker2d", "--size", "500", "--out", str(out), "--no-progress"]) == 0
    assert read_d4rl(out).env_id == "Walker2d-v4"
    before = out.read_bytes()
    assert main(["data", "random", "--env", "walker2d", "--size", "400", "--out", str(out), "--no-progress"]) == 2
    assert "exists" in capsys.readouterr().err and out.read_bytes() == before  # never replaced unasked
    assert main(["data", "random", "--env", "walker2d", "--size", "400", "--out", str(out), "--no-progress",
                 "--force"]) == 0
    assert len(read_d4rl(out)) == 400


def test_bench_data_random_makes_the_task_file_by_the_tasks_recipe(isolated_paths, monkeypatch, capsys):
    """The default output is the random replica task's file, made as a run of the task makes it
    (the shipped manifest's seed and size, the replica's reference returns); never replaced
    unasked, and never by other --size/--seed (hostile tryout and review)."""
    import offline_rl_bench.replicas.generate as gen

    real = gen.read_manifest
    monkeypatch.setattr(gen, "read_manifest", lambda pdir: {**real(pdir), "size": 800})
    assert main(["data", "random", "--env", "hopper", "--size", "2000", "--no-progress"]) == 2
    assert "give --out" in capsys.readouterr().err
    task = get_task("hopper-random-replica")
    assert not task.path.exists()
    assert main(["data", "random", "--env", "hopper", "--no-progress"]) == 0
    made = task.path.read_bytes()
    ds = read_d4rl(task.path)
    assert len(ds) == 800 and ds.meta["attrs"]["seed"] == real(gen.policy_dir("hopper"))["rollout_seeds"]["random"]
    assert main(["data", "random", "--env", "hopper", "--no-progress"]) == 2  # exists: not replaced unasked
    assert "pass --force" in capsys.readouterr().err and task.path.read_bytes() == made
    assert main(["data", "random", "--env", "hopper", "--no-progress", "--force"]) == 0
    assert read_d4rl(task.path).observations.tobytes() == ds.observations.tobytes()  # the same recipe, the same data


def test_evaluation_uses_fixed_seeds():
    def policy(obs):
        return np.tanh(obs[:, :3])

    a = evaluate(policy, "Hopper-v4", episodes=3)
    b = evaluate(policy, "Hopper-v4", episodes=3)
    assert a == b and len(a["returns"]) == 3
    assert a["score_mean"] is not None and all(1 <= n <= 1000 for n in a["lengths"])
    c = evaluate(policy, "Hopper-v4", episodes=3, max_envs=2)  # split over two vector envs
    assert c["returns"] == a["returns"]


def test_bench_list_shows_tasks_and_presence(isolated_paths, capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    assert "hopper-medium-replay-v2" in out and "td3bc" in out and "no: made on use" in out
    assert str(isolated_paths / "d4rl") in out
    assert main(["list", "--fields", "td3bc"]) == 0
    assert "policy_noise" in capsys.readouterr().out
