"""Making gymnasium MuJoCo envs, quietly and in one place."""

from __future__ import annotations

import functools
import warnings

from offline_rl_bench.errors import ConfigError


def make_env(env_id: str, **kwargs):
    import gymnasium as gym

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gymnasium's "v4 is out of date" notice: v4 is on purpose
        try:
            return gym.make(env_id, **kwargs)
        except gym.error.Error as e:
            raise ConfigError(f"cannot make env '{env_id}': {e}") from None


def make_vec_env(env_id: str, num_envs: int):
    import gymnasium as gym

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            return gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="sync")
        except gym.error.Error as e:
            raise ConfigError(f"cannot make env '{env_id}': {e}") from None


@functools.cache
def env_dims(env_id: str) -> tuple[int, int]:
    """(observation size, action size) of a Box/Box env."""
    env = make_env(env_id)
    try:
        obs, act = env.observation_space, env.action_space
        if len(obs.shape) != 1 or len(act.shape) != 1:
            raise ConfigError(f"env '{env_id}' is not a flat Box/Box env (obs {obs}, action {act})")
        return int(obs.shape[0]), int(act.shape[0])
    finally:
        env.close()
