"""Shared fixtures. Every test process uses one torch thread (DESIGN.md: busy cores make a
2-thread process collapse), and every data path points into a temporary folder."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

torch.set_num_threads(1)

OBS, ACT = 11, 3  # Hopper-v4
#: tiny sizes of the extra models, for the algorithms whose config has the field (MOPO's dynamics)
TINY_EXTRA = {"model_hidden": [16, 16], "n_models": 3, "n_elites": 2, "model_batch_size": 8,
              "rollout_batch_size": 8, "rollout_length": 2, "rollout_every": 2}


def tiny_extra(cls) -> dict:
    """The entries of TINY_EXTRA that ``cls.Config`` has."""
    fields = set(cls.Config.__dataclass_fields__)
    return {k: v for k, v in TINY_EXTRA.items() if k in fields}


def synthetic_arrays(n: int = 300, episode_len: int = 50, seed: int = 0, obs_dim: int = OBS, act_dim: int = ACT,
                     dtype=np.float32) -> dict:
    """D4RL-style arrays: episodes of ``episode_len`` ending alternately in a terminal and a timeout."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n + 1, obs_dim)).astype(dtype)
    terminals = np.zeros(n, bool)
    timeouts = np.zeros(n, bool)
    for k, end in enumerate(range(episode_len - 1, n, episode_len)):
        (terminals if k % 2 == 0 else timeouts)[end] = True
    next_obs = obs[1:].copy()
    return {
        "observations": obs[:n],
        "actions": rng.uniform(-1, 1, size=(n, act_dim)).astype(dtype),
        "rewards": rng.normal(size=n).astype(dtype),
        "next_observations": next_obs,
        "terminals": terminals,
        "timeouts": timeouts,
    }


def random_batch(n: int, seed: int, *, done_p: float = 0.1, rew_scale: float = 1.0, act_bound: float = 1.0,
                 next_act: bool = False, obs_dim: int = OBS, act_dim: int = ACT) -> dict:
    """A minibatch of random transitions from its own generator (``seed``): states N(0, 1),
    actions uniform in [-act_bound, act_bound], rewards N(0, rew_scale^2), terminals with
    probability ``done_p``; with ``next_act``, the next state's action (ReBRAC), drawn last so
    the other tensors stay as they are without it."""
    g = torch.Generator().manual_seed(seed)
    out = {"obs": torch.randn(n, obs_dim, generator=g), "act": torch.rand(n, act_dim, generator=g) * 2 - 1,
           "rew": torch.randn(n, generator=g), "next_obs": torch.randn(n, obs_dim, generator=g),
           "done": (torch.rand(n, generator=g) < done_p).float()}  # drawn in this order
    if act_bound != 1.0:
        out["act"] = out["act"] * act_bound
    if rew_scale != 1.0:
        out["rew"] = rew_scale * out["rew"]
    if next_act:
        out["next_act"] = torch.rand(n, act_dim, generator=g) * 2 - 1
    return out


def tiny_buffer(n: int = 300, seed: int = 0, obs_dim: int = OBS, act_dim: int = ACT):
    """A small dataset on the CPU as the runner hands it to ``Agent.attach_data`` (raw states and
    rewards): for agents that use more of the data than minibatches (MOPO)."""
    from offline_rl_bench.core.buffer import TensorBuffer
    from offline_rl_bench.data.dataset import Dataset
    from offline_rl_bench.data.transforms import RewardTransform, StateNormalizer

    ds = Dataset(**synthetic_arrays(n=n, seed=seed, obs_dim=obs_dim, act_dim=act_dim))
    return TensorBuffer(ds, StateNormalizer.fit(ds.observations, enabled=False),
                        RewardTransform.fit(ds, "none", 1.0, 0.0), torch.device("cpu"), seed=seed)


def write_h5(path, arrays: dict, extra: bool = False, rewards_2d: bool = False, env_id: str | None = None):
    with h5py.File(path, "w") as f:
        for k, v in arrays.items():
            f.create_dataset(k, data=v[:, None] if (k == "rewards" and rewards_2d) else v)
        if extra:
            n = len(arrays["observations"])
            f.create_dataset("infos/qpos", data=np.zeros((n, 6)))
            f.create_dataset("infos/qvel", data=np.zeros((n, 6)))
            f.create_dataset("infos/action_log_probs", data=np.zeros(n))
            f.create_dataset("metadata/algorithm", data="SAC")
            f.create_dataset("metadata/policy/fc0/weight", data=np.zeros((4, 4)))
        if env_id:
            f.require_group("metadata").attrs["env_id"] = env_id
    return path


#: The tiny runs of the reliability tests: TD3+BC on a synthetic hopper file, a few hundred steps.
TINY_RUN = ["--set", "hidden=[16,16]", "--set", "batch_size=32"]


def tiny_run_argv(data, runs, steps=200, *extra) -> list[str]:
    """``bench run`` argv of a tiny TD3+BC run on ``data`` into ``runs``."""
    return ["run", "--algo", "td3bc", "--dataset", str(data), "--steps", str(steps), "--eval-every", "100",
            "--eval-episodes", "1", "--log-every", "50", "--runs-dir", str(runs), "--no-progress", *TINY_RUN,
            *extra]


def tiny_run_folder(runs, seed=0):
    """The folder :func:`tiny_run_argv` makes (its file is named hopper_tiny-v2.hdf5)."""
    return runs / "hopper_tiny-v2" / "td3bc" / f"seed{seed}"


def folder_files(folder) -> dict:
    """A run folder's files and their bytes, its lock aside: to check that nothing was changed."""
    return {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file() and p.name != ".lock"}


def finished_tiny_run(tmp) -> Path:
    """A finished 200-step TD3+BC run (2x32 networks, evaluations of 2 episodes at 100 and 200)
    on a synthetic hopper file, made in ``tmp``: for the tests that copy it and damage the copy."""
    from offline_rl_bench.cli import main

    data = write_h5(tmp / "hopper_tiny-v2.hdf5", synthetic_arrays(n=400))
    assert main(["run", "--algo", "td3bc", "--dataset", str(data), "--steps", "200", "--eval-every", "100",
                 "--eval-episodes", "2", "--runs-dir", str(tmp / "runs"), "--no-progress", "--set", "hidden=[32,32]",
                 "--set", "batch_size=32"]) == 0
    return next((tmp / "runs").glob("*/td3bc/seed0"))


def as_made_before_policies(run) -> None:
    """Make run folder ``run`` look as a run of the code before runs kept their policy: no
    policy.npz, no ``code`` or ``made_by`` in config.json, no ``policy_sha256`` in its records."""
    from offline_rl_bench.records import dumps, read_records

    (run / "policy.npz").unlink(missing_ok=True)
    cfg = json.loads((run / "config.json").read_text())
    for k in ("code", "made_by"):
        cfg.pop(k, None)
    (run / "config.json").write_text(json.dumps(cfg))
    recs = read_records(run / "metrics.jsonl")
    (run / "metrics.jsonl").write_text("".join(dumps({k: v for k, v in r.items() if k != "policy_sha256"}) + "\n"
                                               for r in recs))


def edit_final_eval(run, **fields) -> None:
    """Set ``fields`` in the last evaluation record of run folder ``run``'s metrics.jsonl (as the
    runner writes records), for the tests that damage a copy of a run."""
    from offline_rl_bench.records import dumps, read_records

    recs = read_records(run / "metrics.jsonl")
    last = max(i for i, r in enumerate(recs) if r["type"] == "eval")
    recs[last].update(fields)
    (run / "metrics.jsonl").write_text("".join(dumps(r) + "\n" for r in recs))


def copy_run(run, tmp_path, name="copy") -> Path:
    """A copy of a run folder under ``tmp_path/name``, at the same <task>/<algo>/seed<k> path."""
    dst = tmp_path / name / run.relative_to(run.parents[2])
    shutil.copytree(run, dst)
    return dst


def write_minari(root, dataset_id: str, arrays: dict, env_id: str = "Hopper-v4", ref=None):
    """A Minari hdf5 dataset as Minari 0.5 lays it out (observations T+1 per episode)."""
    data = root / dataset_id / "data"
    data.mkdir(parents=True)
    ends = np.flatnonzero(arrays["terminals"] | arrays["timeouts"]) + 1
    starts = np.concatenate([[0], ends[:-1]])
    with h5py.File(data / "main_data.hdf5", "w") as f:
        for i, (s, e) in enumerate(zip(starts, ends, strict=True)):
            g = f.create_group(f"episode_{i}")
            g.attrs["id"] = i
            g.attrs["total_steps"] = e - s
            g.create_dataset("observations", data=np.concatenate([arrays["observations"][s:e],
                                                                  arrays["next_observations"][e - 1:e]]))
            g.create_dataset("actions", data=arrays["actions"][s:e])
            g.create_dataset("rewards", data=arrays["rewards"][s:e].astype(np.float64))
            g.create_dataset("terminations", data=arrays["terminals"][s:e])
            g.create_dataset("truncations", data=arrays["timeouts"][s:e])
            g.create_group("infos")
    spec = {"id": env_id, "entry_point": "gymnasium.envs.mujoco.hopper_v4:HopperEnv", "max_episode_steps": 1000}
    meta = {"dataset_id": dataset_id, "total_episodes": int(len(ends)), "total_steps": int(ends[-1]),
            "data_format": "hdf5", "env_spec": json.dumps(spec), "minari_version": "0.5.4"}
    if ref:
        meta["ref_min_score"], meta["ref_max_score"] = ref
    (data / "metadata.json").write_text(json.dumps(meta))
    return data


@pytest.fixture(autouse=True)
def isolated_paths(tmp_path, monkeypatch):
    monkeypatch.setenv("D4RL_DATASET_DIR", str(tmp_path / "d4rl"))
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    monkeypatch.setenv("OFFLINE_RL_BENCH_CACHE", str(tmp_path / "cache"))
    return tmp_path


@pytest.fixture
def d4rl_sizes(monkeypatch):
    """Set D4RL's known transition count of registry tasks (``{"hopper-medium": 300}``) for a test,
    so that a small synthetic file with D4RL's layout stands in for D4RL's own file."""
    from offline_rl_bench.data import registry

    table = registry._registry()["suites"]["d4rl"]["transitions"]

    def set_sizes(sizes: dict) -> None:
        for k, v in sizes.items():
            monkeypatch.setitem(table, k, v)

    return set_sizes
