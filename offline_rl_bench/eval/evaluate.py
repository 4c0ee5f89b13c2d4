"""The one evaluation loop: a deterministic policy for N episodes in a gymnasium vector env.

Episode i is reset with seed ``seed + i``. A training run evaluates with
``run_eval_seed(training seed)``: every evaluation of one run sees the same N start states, and
runs of different training seeds see different ones (as CORL's ``eval_actor`` reseeds the env
with the training seed at every evaluation), so the spread over seeds includes start-state
variance. All N episodes run side by side in one ``SyncVectorEnv`` (one policy forward pass
per step for all of them); an env whose episode ended is ignored until the rest finish.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from offline_rl_bench.envs import make_vec_env
from offline_rl_bench.eval.scores import normalize, normalized_score

#: Evaluation seeds start here, far from training seeds.
EVAL_SEED = 10_000


#: Episodes rolled out at once (one vector env): an evaluation of N episodes from seed S runs its
#: first MAX_ENVS episodes exactly as an evaluation of MAX_ENVS from S does.
MAX_ENVS = 10


def run_eval_seed(train_seed: int) -> int:
    """The first evaluation seed of a run with this training seed: 10,000 + 1,000 x seed (room
    for 1,000 episodes per evaluation)."""
    return EVAL_SEED + 1_000 * train_seed


def evaluate(
    policy: Callable[[np.ndarray], np.ndarray],
    env_id: str,
    episodes: int,
    seed: int = EVAL_SEED,
    obs_transform: Callable[[np.ndarray], np.ndarray] | None = None,
    max_envs: int = MAX_ENVS,
    own_refs: tuple[float, float] | None = None,
    frames: list | None = None,
    on_episodes: Callable[[int, int], None] | None = None,
) -> dict:
    """Returns ``{"returns", "lengths", "return_mean", "return_std", "score_mean", "score_std"}``
    (scores are D4RL-normalised x 100, None when the env has no reference scores). With
    ``own_refs`` (a replica's own measured random and expert returns) also
    ``score_own_mean`` / ``score_own_std``, normalised against those. With ``frames`` (a list),
    the first episode is rendered (``rgb_array``) into it, one frame per step; rendering changes
    nothing of the episodes (the same seeds, actions and returns). ``on_episodes(done, episodes)``
    is called at the start and after each batch of ``max_envs`` episodes with the number finished (a progress
    bar's hook; it changes nothing of the episodes)."""
    returns, lengths = [], []
    done_eps = 0
    if on_episodes is not None:
        on_episodes(0, episodes)
    while done_eps < episodes:
        n = min(max_envs, episodes - done_eps)
        record = frames is not None and done_eps == 0
        env = make_vec_env(env_id, n, **({"render_mode": "rgb_array", "width": 240, "height": 240} if record else {}))
        try:
            obs, _ = env.reset(seed=[seed + done_eps + i for i in range(n)])
            active = np.ones(n, dtype=bool)
            ret = np.zeros(n)
            length = np.zeros(n, dtype=int)
            while active.any():
                if record and active[0]:
                    frames.append(env.envs[0].render())
                x = obs_transform(obs) if obs_transform else obs
                act = np.clip(policy(x.astype(np.float32)), -1.0, 1.0)
                obs, rew, term, trunc, _ = env.step(act)
                ret += np.where(active, rew, 0.0)
                length += active
                active &= ~(term | trunc)
        finally:
            env.close()
        returns += ret.tolist()
        lengths += length.tolist()
        done_eps += n
        if on_episodes is not None:
            on_episodes(done_eps, episodes)
    scores = normalized_score(env_id, returns)
    own = {}
    if own_refs is not None:
        o = normalize(returns, *own_refs)
        own = {"score_own_mean": float(np.mean(o)), "score_own_std": float(np.std(o))}
    return {
        "returns": returns,
        "lengths": lengths,
        "return_mean": float(np.mean(returns)),
        "return_std": float(np.std(returns)),
        "score_mean": None if scores is None else float(np.mean(scores)),
        "score_std": None if scores is None else float(np.std(scores)),
        **own,
    }
