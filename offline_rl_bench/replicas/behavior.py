"""Online SAC for the behaviour policies of the replica datasets (D4RL's recipe, Fu et al. 2020:
SAC, 2x256 tanh-Gaussian, lr 3e-4, batch 256, tau 5e-3, automatic entropy), on the suite's own
SAC backbone (``algorithms/sac.toml`` holds exactly those settings).

One environment step, then one gradient step, after ``start_steps`` uniform-random steps. Every
``checkpoint_every`` steps the actor is saved (a few hundred kB) and evaluated, and the training
state is saved: networks, optimisers, random streams and counters, and the actions taken, from
which the replay buffer is re-simulated (:func:`train_behavior`). An interrupted run resumes
exactly where it stopped.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from pathlib import Path

import gymnasium
import mujoco
import numpy as np
import torch

from offline_rl_bench import stack
from offline_rl_bench.algos.sac import SACAgent
from offline_rl_bench.core.config import resolve
from offline_rl_bench.core.sac import SAC_FIELD_DEFAULTS, SACConfig
from offline_rl_bench.data.dataset import file_sha256
from offline_rl_bench.envs import make_env
from offline_rl_bench.errors import DatasetError
from offline_rl_bench.eval import evaluate
from offline_rl_bench.fsutil import atomic_torch_save, atomic_write_json, atomic_write_with, safe_load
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
                   progress: bool = True, overrides: dict | None = None, keep_policies: str = "all") -> list[dict]:
    """Train (or resume) the behaviour SAC; returns the checkpoint log [{step, return_mean, path}].

    The training state is saved at every checkpoint in ``out_dir/state/`` (:data:`STATE_DIR`):
    ``state.pt`` (networks, optimisers, random streams, counters; a few MB) and the actions
    taken, in one immutable ``actions_<from>_<to>.npz`` per stretch. The replay buffer is not
    saved: MuJoCo is deterministic, so it is re-simulated from the actions on resume and checked
    against digests of its observations and rewards. The state is small enough to commit, and a
    resumed run continues exactly where it stopped, mid-episode included (bit for bit on the same
    CPU kind). ``keep_policies``: "all" checkpoints' actors, or "best" (the best-returning one and
    the latest only, for a long run whose folder is committed)."""
    if keep_policies not in ("all", "best"):
        raise ValueError(f"keep_policies={keep_policies!r}: 'all' or 'best'")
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
    log_path = out_dir / "checkpoints.json"
    log: list[dict] = json.loads(log_path.read_text()) if log_path.exists() else []
    if log and log[-1]["step"] >= steps:
        # Trained this far already: resuming would retrain past the final checkpoint.
        return [e for e in log if e["step"] <= steps]
    step, episode, ep_len, chunks = 0, 0, 0, []
    obs = None
    state_path = out_dir / STATE_DIR / "state.pt"
    if not state_path.exists() and not (out_dir / "train_state.pt").exists() and (
            log or any((out_dir / STATE_DIR).glob("actions_*.npz"))):
        raise DatasetError(f"{state_path}: missing, but {out_dir} holds a training ({len(log)} checkpoints in "
                           f"{log_path.name}): restore it (e.g. git checkout -- {state_path}) or train in another "
                           f"folder. Starting again from step 0 would overwrite its kept actors and chunks")
    if state_path.exists():
        st = load_state(out_dir, env_id, seed)
        if st.get("checkpoint_every", checkpoint_every) != checkpoint_every:
            raise DatasetError(f"{state_path}: trained with a checkpoint every {st['checkpoint_every']:,} steps, not "
                               f"{checkpoint_every:,}: give --checkpoint-every {st['checkpoint_every']}")
        start_steps = st.get("start_steps", start_steps)  # as the run began, however far it now goes
        if st.get("checkpoint") and (not log or log[-1]["step"] < st["step"]):
            log.append(st["checkpoint"])  # stopped between the state and the log: the state's entry
            atomic_write_json(log_path, log, indent=1)
        if st["step"] >= steps:
            return [e for e in log if e["step"] <= steps]
        agent.load_full_state(st["agent"])
        step, episode, chunks = st["step"], st["episode"], list(st["chunks"])
        obs, ep_len = _resimulate(env, seed, out_dir, chunks, replay, st, progress)
        rng.bit_generator.state = st["np_rng"]
        torch.set_rng_state(st["torch_rng"])
        log = [e for e in log if e["step"] <= step]
    elif (out_dir / "train_state.pt").exists():
        # A state of an earlier version of the suite: the whole replay, cut at the last finished
        # episode, so the episode in progress is restarted (same start state, newer policy).
        st = safe_load(out_dir / "train_state.pt")
        agent.load_full_state(st["agent"])
        for k, v in st["replay"].items():
            replay.data[k][: len(v)] = v.numpy()
        replay.size, step, episode = st["size"], st["step"], st["episode"]
        rng.bit_generator.state = st["np_rng"]
        torch.set_rng_state(st["torch_rng"])
        log = [e for e in log if e["step"] <= step]
    if obs is None:
        obs, _ = env.reset(seed=seed + episode)  # episodes are reset with seed + episode
    t0 = time.perf_counter() - (log[-1].get("wall_s", 0.0) if log else 0.0)  # wall-clock over resumes
    made = {"machine": stack.cpu_label(), "code": stack.code_label(stack.code_version())}  # of this stretch
    with progress_bar(progress, "ret") as bar:
        task = bar.add_task(f"behaviour SAC {env_id}", total=steps, completed=step,
                            ret=f"return {log[-1]['return_mean']:.0f}" if log else "return --")
        while step < steps:
            if step < start_steps:
                act = rng.uniform(-1, 1, act_dim).astype(np.float32)
                logp = -act_dim * np.log(2.0)
            else:
                with torch.no_grad():
                    a, lp = agent.actor(torch.as_tensor(obs, dtype=torch.float32, device=dev)[None])
                act, logp = a[0].cpu().numpy(), float(lp[0])
            obs, episode, ep_len = _env_step(env, obs, act, logp, replay, seed, episode, ep_len)
            step += 1
            if step >= start_steps:
                agent.update(replay.sample(cfg.batch_size, rng, dev))
            if step % checkpoint_every == 0 or step == steps:
                ev = evaluate(agent.act, env_id, eval_episodes, seed=20_000)
                path = out_dir / f"policy_{step:08d}.pt"
                save_actor(agent, path, env_id, step, ev, seed)
                entry = {"step": step, "return_mean": ev["return_mean"], "return_std": ev["return_std"],
                         "path": path.name, "wall_s": round(time.perf_counter() - t0, 1), **made}
                # the state first: a stop before the log is written leaves the state's own entry
                _save_state(out_dir, agent, replay, step, episode, ep_len, rng, chunks, env_id, seed,
                            {"start_steps": start_steps, "checkpoint_every": checkpoint_every, "checkpoint": entry})
                log.append(entry)
                if keep_policies == "best":
                    _prune_policies(out_dir, log)
                atomic_write_json(log_path, log, indent=1)
                bar.update(task, ret=f"return {ev['return_mean']:.0f}")
            if step % 200 == 0:
                bar.update(task, completed=step)
        bar.update(task, completed=step)
    return log


def float32_sha256(x: np.ndarray) -> str:
    """sha256 of an array's float32 bytes: the digest a re-simulated replay is checked against."""
    return hashlib.sha256(np.ascontiguousarray(x, dtype=np.float32).tobytes()).hexdigest()


#: Where :func:`train_behavior` keeps its resumable state, inside the training folder.
STATE_DIR = "state"


def _env_step(env, obs, act, logp, replay: Replay, seed: int, episode: int, ep_len: int):
    """One environment step of the behaviour training, its row added to the replay, and a reset
    (with ``seed + episode``) when the episode ends: (next obs, episode, steps into it). Training
    and the re-simulation of a saved state both step through here, so they cannot drift apart."""
    data = env.unwrapped.data
    qpos, qvel = data.qpos.copy(), data.qvel.copy()
    nxt, rew, term, trunc, _ = env.step(act)
    replay.add(observations=obs, actions=act, rewards=rew, next_observations=nxt, terminals=term,
               timeouts=trunc and not term, **{"infos/qpos": qpos, "infos/qvel": qvel,
                                               "infos/action_log_probs": logp})
    if term or trunc:
        episode += 1
        obs, _ = env.reset(seed=seed + episode)
        return obs, episode, 0
    return nxt, episode, ep_len + 1


def _save_state(out_dir: Path, agent, replay: Replay, step: int, episode: int, ep_len: int, rng,
                chunks: list[dict], env_id: str, seed: int, extra: dict) -> None:
    """The actions since the last saved stretch as a new chunk, then ``state.pt`` naming every
    chunk with its sha256 (written last: a chunk without a state naming it is ignored)."""
    sdir = out_dir / STATE_DIR
    sdir.mkdir(exist_ok=True)
    begin = chunks[-1]["end"] if chunks else 0
    if step > begin:
        name = f"actions_{begin:08d}_{step:08d}.npz"
        arrays = {"actions": replay.data["actions"][begin:step],
                  "action_log_probs": replay.data["infos/action_log_probs"][begin:step]}

        def write(tmp: Path) -> None:
            with open(tmp, "wb") as f:
                np.savez(f, **arrays)

        atomic_write_with(sdir / name, write)
        chunks.append({"file": name, "start": begin, "end": step, "sha256": file_sha256(sdir / name)})
    d = replay.data
    state = {"format": 2, "env_id": env_id, "seed": seed, "agent": agent.full_state(), "step": step,
             "episode": episode, "ep_len": ep_len, "chunks": chunks, "np_rng": rng.bit_generator.state,
             "torch_rng": torch.get_rng_state(), "observations_sha256": float32_sha256(d["observations"][:step]),
             "rewards_sha256": float32_sha256(d["rewards"][:step]), "machine": stack.cpu_label(), **extra}
    atomic_torch_save(state, sdir / "state.pt")


def load_state(out_dir: Path, env_id: str, seed: int) -> dict:
    """``out_dir/state/state.pt``, checked: the env and seed it was made with, and every chunk of
    actions it names present, contiguous and unchanged. A DatasetError names what is wrong."""
    sdir = out_dir / STATE_DIR
    st = safe_load(sdir / "state.pt")
    where = sdir / "state.pt"
    if not isinstance(st, dict) or st.get("format") != 2:
        raise DatasetError(f"{where}: not a behaviour-training state of this suite (no format 2)")
    if st["env_id"] != env_id or st["seed"] != seed:
        raise DatasetError(f"{where}: a training state of {st['env_id']} seed {st['seed']}, not of {env_id} seed "
                           f"{seed}: give the matching --env and --seed, or another folder")
    at = 0
    for c in st["chunks"]:
        path = sdir / c["file"]
        if c["start"] != at:
            raise DatasetError(f"{where}: its chunks of actions are not contiguous ({c['file']} starts at "
                               f"{c['start']:,}, not {at:,})")
        if not path.is_file():
            raise DatasetError(f"{path}: missing; {where} needs it to re-create the replay buffer (restore it, "
                               f"e.g. git checkout -- {path})")
        if file_sha256(path) != c["sha256"]:
            raise DatasetError(f"{path}: changed since {where} was saved (sha256 differs): the replay cannot be "
                               f"re-created from it")
        at = c["end"]
    if at != st["step"]:
        raise DatasetError(f"{where}: its chunks of actions end at step {at:,}, the state at {st['step']:,}")
    return st


def load_npz(path: Path, what: str, need: set[str], fix: str = "") -> dict[str, np.ndarray]:
    """An ``.npz`` of plain arrays, read whole, or a DatasetError naming it: a cut or damaged file,
    one holding objects (never unpickled), or one missing a field of ``need``. ``fix``: what to do,
    appended to the message of an unreadable file."""
    import zipfile

    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise DatasetError(f"{path}: cannot be read as {what} ({type(e).__name__}: {e}){fix}") from None
    if need - set(arrays):
        raise DatasetError(f"{path}: {what} lacks {', '.join(sorted(need - set(arrays)))}")
    return arrays


def _resimulate(env, seed: int, out_dir: Path, chunks: list[dict], replay: Replay, st: dict, progress: bool):
    """Step the env through the saved actions, from the first reset, refilling ``replay``; check
    that it ends where the state says and that its observations and rewards are the saved ones.
    Returns (the current observation, steps into the current episode)."""
    sdir = out_dir / STATE_DIR
    obs, _ = env.reset(seed=seed)
    episode, ep_len = 0, 0
    with progress_bar(progress) as bar:
        task = bar.add_task(f"re-simulating the replay ({st['step']:,} steps)", total=st["step"])
        for c in chunks:
            chunk = load_npz(sdir / c["file"], "a chunk of actions", {"actions", "action_log_probs"})
            acts, logps = chunk["actions"], chunk["action_log_probs"]
            if len(acts) != c["end"] - c["start"]:
                raise DatasetError(f"{sdir / c['file']}: {len(acts):,} actions, not {c['end'] - c['start']:,}")
            for act, logp in zip(acts, logps, strict=True):
                obs, episode, ep_len = _env_step(env, obs, act, float(logp), replay, seed, episode, ep_len)
            bar.update(task, completed=c["end"])
    d, n = replay.data, replay.size
    if (episode, ep_len) != (st["episode"], st["ep_len"]) or float32_sha256(d["observations"][:n]) != \
            st["observations_sha256"] or float32_sha256(d["rewards"][:n]) != st["rewards_sha256"]:
        raise DatasetError(f"{sdir / 'state.pt'}: re-simulating its actions does not give the saved replay (MuJoCo "
                           f"{mujoco.__version__}, gymnasium {gymnasium.__version__}; the state was made on "
                           f"{st.get('machine', 'an unrecorded machine')}): resuming would train on other data")
    return obs, ep_len


def load_replay(out_dir: Path, env_id: str, seed: int, progress: bool = True) -> dict[str, np.ndarray]:
    """The behaviour training's replay buffer, in insertion order, re-simulated from its saved
    state (or read from an earlier version's ``train_state.pt``)."""
    if not (out_dir / STATE_DIR / "state.pt").exists() and (out_dir / "train_state.pt").exists():
        st = safe_load(out_dir / "train_state.pt")
        return {k: v[: st["size"]].numpy() for k, v in st["replay"].items()}
    st = load_state(out_dir, env_id, seed)
    env = make_env(env_id)
    data = env.unwrapped.data
    replay = Replay(st["step"], env.observation_space.shape[0], env.action_space.shape[0], data.qpos.shape[0],
                    data.qvel.shape[0])
    _resimulate(env, seed, out_dir, st["chunks"], replay, st, progress)
    env.close()
    return replay.head(replay.size)


def _prune_policies(out_dir: Path, log: list[dict]) -> None:
    """Keep the actors of the best-returning checkpoint and of the latest; mark the others dropped
    in ``log`` (which the caller then writes)."""
    best = max(log, key=lambda e: (e["return_mean"], e["step"]))
    for e in log:
        if e is best or e is log[-1] or e.get("dropped"):
            continue
        (out_dir / e["path"]).unlink(missing_ok=True)
        e["dropped"] = True


def save_actor(agent: SACAgent, path: Path, env_id: str, step: int, ev: dict, seed: int) -> None:
    state = {"actor": agent.actor.state_dict(), "config": dataclasses.asdict(agent.cfg), "obs_dim": agent.obs_dim,
             "act_dim": agent.act_dim, "env_id": env_id, "step": step, "seed": seed,
             "return_mean": float(ev["return_mean"]), "return_std": float(ev["return_std"])}
    atomic_torch_save(state, path)
