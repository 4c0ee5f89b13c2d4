"""Online SAC for the behaviour policies of the replica datasets (D4RL's recipe, Fu et al. 2020:
SAC, 2x256 tanh-Gaussian, lr 3e-4, batch 256, tau 5e-3, automatic entropy), on the suite's own
SAC backbone (``algorithms/sac.toml`` holds exactly those settings).

One environment step, then one gradient step, after ``start_steps`` uniform-random steps. Every
``checkpoint_every`` steps the actor is saved (a few hundred kB) and evaluated; the full state
(networks, optimiser, replay buffer, env RNG position) is saved too, so an interrupted run
resumes where it stopped.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch

from offline_rl_bench.algos.sac import SACAgent
from offline_rl_bench.core.config import resolve
from offline_rl_bench.core.sac import SAC_FIELD_DEFAULTS, SACConfig
from offline_rl_bench.envs import make_env
from offline_rl_bench.eval import evaluate
from offline_rl_bench.fsutil import atomic_torch_save, atomic_write_json, safe_load
from offline_rl_bench.progress import progress_bar


class Replay:
    """The online replay buffer, in insertion order: it becomes the medium-replay dataset."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, qpos_dim: int, qvel_dim: int):
        self.data = {
            "observations": np.zeros((capacity, obs_dim), np.float32),
            "actions": np.zeros((capacity, act_dim), np.float32),
            "rewards": np.zeros(capacity, np.float32),
            "next_observations": np.zeros((capacity, obs_dim), np.float32),
            "terminals": np.zeros(capacity, bool),
            "timeouts": np.zeros(capacity, bool),
            "infos/qpos": np.zeros((capacity, qpos_dim), np.float32),
            "infos/qvel": np.zeros((capacity, qvel_dim), np.float32),
            "infos/action_log_probs": np.zeros(capacity, np.float32),
        }
        self.size = 0

    def add(self, **row) -> None:
        for k, v in row.items():
            self.data[k][self.size] = v
        self.size += 1

    def sample(self, n: int, rng: np.random.Generator, device) -> dict[str, torch.Tensor]:
        idx = rng.integers(0, self.size, n)
        d = self.data

        def t(x):
            return torch.as_tensor(x, device=device)

        return {"obs": t(d["observations"][idx]), "act": t(d["actions"][idx]), "rew": t(d["rewards"][idx]),
                "next_obs": t(d["next_observations"][idx]), "done": t(d["terminals"][idx].astype(np.float32))}

    def head(self, n: int) -> dict[str, np.ndarray]:
        return {k: v[:n].copy() for k, v in self.data.items()}


def load_actor(path: Path, device="cpu") -> tuple[SACAgent, dict]:
    """A saved behaviour policy: (agent with its actor loaded, the checkpoint's info)."""
    ckpt = safe_load(path, map_location=device)
    cfg = SACConfig(**{**SAC_FIELD_DEFAULTS, **ckpt["config"]})
    agent = SACAgent(cfg, ckpt["obs_dim"], ckpt["act_dim"])
    agent.actor.load_state_dict(ckpt["actor"])
    return agent.to(device), ckpt


def train_behavior(env_id: str, out_dir: Path, steps: int, seed: int = 0, start_steps: int = 5_000,
                   checkpoint_every: int = 10_000, eval_episodes: int = 5, device: str = "cpu",
                   progress: bool = True, overrides: dict | None = None) -> list[dict]:
    """Train (or resume) the behaviour SAC; returns the checkpoint log [{step, return_mean, path}]."""
    out_dir.mkdir(parents=True, exist_ok=True)
    cfg, _ = resolve(SACConfig, "sac", env_id, overrides or {})
    env = make_env(env_id)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    data = env.unwrapped.data
    dev = torch.device(device)
    torch.manual_seed(seed)
    agent = SACAgent(cfg, obs_dim, act_dim).to(dev)
    replay = Replay(steps, obs_dim, act_dim, data.qpos.shape[0], data.qvel.shape[0])
    rng = np.random.default_rng(seed)
    log_path, state_path = out_dir / "checkpoints.json", out_dir / "train_state.pt"
    log: list[dict] = json.loads(log_path.read_text()) if log_path.exists() else []
    if log and log[-1]["step"] >= steps:
        # Trained this far already. The saved state ends at the last finished episode, before
        # the final checkpoint: resuming it would retrain that episode and replace the policy.
        return [e for e in log if e["step"] <= steps]
    step, episode = 0, 0
    if state_path.exists():
        st = safe_load(state_path)
        agent.load_full_state(st["agent"])
        for k, v in st["replay"].items():
            replay.data[k][: len(v)] = v.numpy()
        replay.size, step, episode = st["size"], st["step"], st["episode"]
        rng.bit_generator.state = st["np_rng"]
        torch.set_rng_state(st["torch_rng"])
        log = [e for e in log if e["step"] <= step]
    # Episodes are reset with seed + episode. The saved state ends at the last finished
    # episode, so a resumed run restarts the episode that was in progress (same start state,
    # newer policy): resumable, not bit-identical to an uninterrupted run.
    obs, _ = env.reset(seed=seed + episode)
    ep_len = 0
    t0 = time.perf_counter() - (log[-1].get("wall_s", 0.0) if log else 0.0)  # wall-clock over resumes
    with progress_bar(progress, "ret") as bar:
        task = bar.add_task(f"behaviour SAC {env_id}", total=steps, completed=step,
                            ret=f"return {log[-1]['return_mean']:.0f}" if log else "return --")
        while step < steps:
            qpos, qvel = data.qpos.copy(), data.qvel.copy()
            if step < start_steps:
                act = rng.uniform(-1, 1, act_dim).astype(np.float32)
                logp = -act_dim * np.log(2.0)
            else:
                with torch.no_grad():
                    a, lp = agent.actor(torch.as_tensor(obs, dtype=torch.float32, device=dev)[None])
                act, logp = a[0].cpu().numpy(), float(lp[0])
            nxt, rew, term, trunc, _ = env.step(act)
            ep_len += 1
            replay.add(observations=obs, actions=act, rewards=rew, next_observations=nxt, terminals=term,
                       timeouts=trunc and not term, **{"infos/qpos": qpos, "infos/qvel": qvel,
                                                       "infos/action_log_probs": logp})
            if term or trunc:
                episode += 1
                obs, _ = env.reset(seed=seed + episode)
                ep_len = 0
            else:
                obs = nxt
            step += 1
            if step >= start_steps:
                agent.update(replay.sample(cfg.batch_size, rng, dev))
            if step % checkpoint_every == 0 or step == steps:
                ev = evaluate(agent.act, env_id, eval_episodes, seed=20_000)
                path = out_dir / f"policy_{step:08d}.pt"
                save_actor(agent, path, env_id, step, ev, seed)
                log.append({"step": step, "return_mean": ev["return_mean"], "return_std": ev["return_std"],
                            "path": path.name, "wall_s": round(time.perf_counter() - t0, 1)})
                atomic_write_json(log_path, log, indent=1)
                # Cut the replay at the last finished episode for the resumable state.
                _save_state(state_path, agent, replay, step, episode, rng, ep_len)
                bar.update(task, ret=f"return {ev['return_mean']:.0f}")
            if step % 200 == 0:
                bar.update(task, completed=step)
        bar.update(task, completed=step)
    return log


def save_actor(agent: SACAgent, path: Path, env_id: str, step: int, ev: dict, seed: int) -> None:
    state = {"actor": agent.actor.state_dict(), "config": dataclasses.asdict(agent.cfg), "obs_dim": agent.obs_dim,
             "act_dim": agent.act_dim, "env_id": env_id, "step": step, "seed": seed,
             "return_mean": float(ev["return_mean"]), "return_std": float(ev["return_std"])}
    atomic_torch_save(state, path)


def _save_state(path: Path, agent, replay: Replay, step: int, episode: int, rng, ep_len: int) -> None:
    size = replay.size - ep_len  # the replay up to the last finished episode
    # Tensors, ints and strings only, so that the file loads with weights_only=True (no pickle code).
    replay_t = {k: torch.from_numpy(v) for k, v in replay.head(size).items()}
    state = {"agent": agent.full_state(), "replay": replay_t, "size": size, "step": step - ep_len,
             "episode": episode, "np_rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state()}
    atomic_torch_save(state, path)
