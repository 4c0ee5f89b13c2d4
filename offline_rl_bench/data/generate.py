"""Datasets the suite makes itself, written in the exact D4RL -v2 layout and named as replicas.

For now: ``random`` (D4RL recipe, Fu et al. 2020: uniform actions, episodes cut at 1000 steps
and marked ``timeouts``). The learned-policy replicas come with ``bench data make``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from offline_rl_bench.data.d4rl import write_d4rl
from offline_rl_bench.envs import make_env
from offline_rl_bench.progress import progress_bar

#: D4RL's dataset size: 1M transitions.
D4RL_SIZE = 1_000_000


def rollout_arrays(env_id: str, policy, size: int, seed: int, progress: bool = True, label: str = "") -> dict:
    """Collect ``size`` transitions with ``policy(obs, rng) -> action`` in one env.

    Returns the D4RL top-level arrays plus ``infos/qpos``, ``infos/qvel``."""
    env = make_env(env_id)
    rng = np.random.default_rng(seed)
    env.action_space.seed(seed)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    out = {
        "observations": np.empty((size, obs_dim), np.float32),
        "next_observations": np.empty((size, obs_dim), np.float32),
        "actions": np.empty((size, act_dim), np.float32),
        "rewards": np.empty(size, np.float32),
        "terminals": np.zeros(size, bool),
        "timeouts": np.zeros(size, bool),
    }
    data = env.unwrapped.data
    qpos = np.empty((size, data.qpos.shape[0]), np.float32)
    qvel = np.empty((size, data.qvel.shape[0]), np.float32)
    episode = 0
    obs, _ = env.reset(seed=seed)
    with progress_bar(progress) as bar:
        t = bar.add_task(label or f"collecting {env_id}", total=size)
        for i in range(size):
            qpos[i], qvel[i] = data.qpos, data.qvel
            act = policy(obs, rng)
            nxt, rew, term, trunc, _ = env.step(act)
            out["observations"][i], out["actions"][i], out["rewards"][i] = obs, act, rew
            out["next_observations"][i] = nxt
            out["terminals"][i], out["timeouts"][i] = term, trunc and not term
            if term or trunc:
                episode += 1
                obs, _ = env.reset()  # the env RNG seeded at the first reset carries on
            else:
                obs = nxt
            if i % 2000 == 0:
                bar.update(t, completed=i)
        bar.update(t, completed=size)
    # The last transition of the file ends its (cut) episode: mark it a timeout, as D4RL does.
    out["timeouts"][-1] |= not out["terminals"][-1]
    env.close()
    return {**out, "infos/qpos": qpos, "infos/qvel": qvel}


def make_random(env_id: str, path: Path, size: int = D4RL_SIZE, seed: int = 0, progress: bool = True) -> Path:
    def uniform(obs, rng):
        return rng.uniform(-1.0, 1.0, size=act_dim).astype(np.float32)

    act_dim = make_env(env_id).action_space.shape[0]
    arrays = rollout_arrays(env_id, uniform, size, seed, progress, label=f"random {env_id}")
    infos = {k.split("/")[1]: arrays.pop(k) for k in [k for k in arrays if k.startswith("infos/")]}
    import gymnasium
    import mujoco

    return write_d4rl(
        path,
        arrays,
        infos=infos,
        attrs={
            "env_id": env_id,
            "dataset_kind": "replica",
            "replica_of": "random",
            "policy": "uniform random actions in [-1, 1]",
            "seed": seed,
            "gymnasium_version": gymnasium.__version__,
            "mujoco_version": mujoco.__version__,
            "generator": "offline-rl-bench",
        },
    )


def make_replica(task, path: Path, progress: bool = True, size: int | None = None, seed: int = 0) -> Path:
    if task.dataset == "random":
        return make_random(task.gym_id, path, size=size or D4RL_SIZE, seed=seed, progress=progress)
    raise NotImplementedError(f"replica '{task.dataset}' needs `bench data make` (not built yet)")
