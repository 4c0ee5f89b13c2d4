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


def make_vec_env(env_id: str, num_envs: int, **kwargs):
    """``num_envs`` copies in one ``SyncVectorEnv``; ``kwargs`` go to each (``render_mode``)."""
    import gymnasium as gym

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            return gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="sync", **kwargs)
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


#: Env kwargs that change how an env is shown, never its dynamics, rewards or observations.
DISPLAY_KWARGS = frozenset({"render_mode", "width", "height", "camera_id", "camera_name", "default_camera_config",
                            "visual_options", "max_geom"})


def env_default_kwargs(env_id: str) -> tuple[dict, int | None] | None:
    """What ``make_env(env_id)`` builds: the env's keyword defaults (its registered kwargs over its
    constructor's defaults) and its episode limit; None for an id gymnasium does not know."""
    import inspect

    import gymnasium as gym
    from gymnasium.envs.registration import load_env_creator

    try:
        spec = gym.spec(env_id)
    except gym.error.Error:
        return None
    defaults = dict(spec.kwargs)
    try:
        for name, par in inspect.signature(load_env_creator(spec.entry_point)).parameters.items():
            if par.default is not inspect.Parameter.empty:
                defaults.setdefault(name, par.default)
    except (ImportError, AttributeError, ValueError, TypeError):  # an entry point that cannot be inspected
        pass
    return defaults, spec.max_episode_steps


@functools.cache
def episode_limit(env_id: str) -> int | None:
    """The most steps an episode of ``env_id`` lasts (its registered time limit); None for an id
    gymnasium does not know or one without a limit."""
    import gymnasium as gym

    try:
        return gym.spec(env_id).max_episode_steps
    except gym.error.Error:
        return None
