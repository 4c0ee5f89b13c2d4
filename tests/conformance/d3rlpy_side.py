"""The d3rlpy side of the conformance run (``tox -e conformance``; README "Conformance").

Runs in its own environment (d3rlpy 2.8.1 pins gymnasium 1.0.0) and imports nothing from the
suite: it reads the replica's HDF5 with h5py, trains d3rlpy's TD3+BC, IQL or CQL with the
settings the suite's run uses (passed on the command line by ``compare.py``), evaluates the
deterministic policy with the suite's protocol (``eval_episodes`` episodes, episode i reset with
seed 10,000 + 1,000 x seed + i, D4RL-normalised) every ``eval_every`` steps, and writes one
JSON file with the curve and the update rate.
"""

from __future__ import annotations

import argparse
import json
import time

import h5py
import numpy as np

D4RL_REFS = {"hopper": (-20.272305, 3234.3), "halfcheetah": (-280.178953, 12135.0), "walker2d": (1.629008, 4592.3)}


def load(path: str):
    import d3rlpy

    with h5py.File(path) as f:
        arr = {k: f[k][()] for k in ("observations", "actions", "rewards", "terminals", "timeouts")}
    timeouts = arr["timeouts"].astype(bool) & ~arr["terminals"].astype(bool)
    timeouts[-1] = timeouts[-1] or not arr["terminals"][-1]
    return d3rlpy.dataset.MDPDataset(arr["observations"].astype(np.float32), arr["actions"].astype(np.float32),
                                     arr["rewards"].astype(np.float32), arr["terminals"].astype(np.float32),
                                     timeouts.astype(np.float32))


def build(a):
    import d3rlpy
    from d3rlpy.models.encoders import VectorEncoderFactory
    from d3rlpy.optimizers import AdamFactory, CosineAnnealingLRFactory
    from d3rlpy.preprocessing import MultiplyRewardScaler, StandardObservationScaler

    enc = VectorEncoderFactory(hidden_units=a.hidden)
    common = {"batch_size": a.batch_size, "gamma": 0.99, "observation_scaler": StandardObservationScaler(),
              "actor_encoder_factory": enc, "critic_encoder_factory": enc}
    if a.reward_scale != 1.0:
        common["reward_scaler"] = MultiplyRewardScaler(multiplier=a.reward_scale)
    if a.algo == "td3bc":
        return d3rlpy.algos.TD3PlusBCConfig(actor_learning_rate=a.actor_lr, critic_learning_rate=a.critic_lr,
                                            tau=a.tau, alpha=2.5, target_smoothing_sigma=0.2,
                                            target_smoothing_clip=0.5, update_actor_interval=2, **common).create()
    if a.algo == "iql":
        sched = AdamFactory(lr_scheduler_factory=CosineAnnealingLRFactory(T_max=a.steps))
        return d3rlpy.algos.IQLConfig(actor_learning_rate=a.actor_lr, critic_learning_rate=a.critic_lr, tau=a.tau,
                                      expectile=0.7, weight_temp=3.0, max_weight=100.0, actor_optim_factory=sched,
                                      value_encoder_factory=enc, **common).create()
    if a.algo == "cql":
        # alpha_learning_rate = 0: a fixed conservative weight (no Lagrange step), as the suite's CQL
        return d3rlpy.algos.CQLConfig(actor_learning_rate=a.actor_lr, critic_learning_rate=a.critic_lr,
                                      temp_learning_rate=a.alpha_lr, alpha_learning_rate=0.0, initial_alpha=1.0,
                                      conservative_weight=a.cql_alpha, n_action_samples=a.n_actions, tau=a.tau,
                                      **common).create()
    raise SystemExit(f"unknown --algo {a.algo}")


def evaluate(algo, env_id: str, episodes: int, seed0: int) -> list[float]:
    import gymnasium as gym

    env = gym.make(env_id)
    rets = []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed0 + i)
        done, ret = False, 0.0
        while not done:
            act = np.clip(algo.predict(obs[None].astype(np.float32))[0], -1.0, 1.0)
            obs, r, term, trunc, _ = env.step(act)
            ret += float(r)
            done = term or trunc
        rets.append(ret)
    env.close()
    return rets


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--dataset", required=True)
    p.add_argument("--env", default="Hopper-v4")
    p.add_argument("--algo", required=True, choices=["td3bc", "iql", "cql"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=10_000)
    p.add_argument("--eval-every", type=int, default=1_000)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--hidden", type=lambda s: [int(x) for x in s.split(",")], default=[256, 256])
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--actor-lr", type=float, default=3e-4)
    p.add_argument("--critic-lr", type=float, default=3e-4)
    p.add_argument("--alpha-lr", type=float, default=3e-4)
    p.add_argument("--tau", type=float, default=0.005)
    p.add_argument("--cql-alpha", type=float, default=10.0)
    p.add_argument("--n-actions", type=int, default=10)
    p.add_argument("--reward-scale", type=float, default=1.0)
    p.add_argument("--out", required=True)
    a = p.parse_args()

    import d3rlpy
    import torch

    torch.set_num_threads(1)
    d3rlpy.seed(a.seed)
    dataset = load(a.dataset)
    algo = build(a)
    lo, hi = D4RL_REFS[a.env.split("-")[0].lower()]
    curve, train_s = [], 0.0
    t = [time.perf_counter()]

    def on_epoch(algo, epoch, step):
        nonlocal train_s
        train_s += time.perf_counter() - t[0]
        rets = evaluate(algo, a.env, a.eval_episodes, 10_000 + 1_000 * a.seed)
        curve.append({"step": step, "return_mean": float(np.mean(rets)),
                      "score_mean": float(100 * (np.mean(rets) - lo) / (hi - lo))})
        print(json.dumps(curve[-1]), flush=True)
        t[0] = time.perf_counter()

    algo.fit(dataset, n_steps=a.steps, n_steps_per_epoch=a.eval_every, show_progress=False, save_interval=10**9,
             logger_adapter=d3rlpy.logging.NoopAdapterFactory(), epoch_callback=on_epoch)
    out = {"library": f"d3rlpy {d3rlpy.__version__}", "algo": a.algo, "seed": a.seed, "settings": vars(a),
           "curve": curve, "steps_per_s": a.steps / train_s}
    with open(a.out, "w") as f:
        json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
