"""Datasets the suite makes itself by D4RL's recipe (Fu et al. 2020), written in the exact D4RL
-v2 layout and always named as replicas (``<env>_<dataset>-replica.hdf5``).

- ``random``: uniform actions in [-1, 1].
- ``medium``: the behaviour SAC's policy early-stopped near a third of its final return.
- ``medium-replay``: the behaviour SAC's replay buffer up to that checkpoint.
- ``expert``: the fully trained policy.
- ``medium-expert``: medium and expert concatenated.

Policies act stochastically (actions sampled from the tanh-Gaussian), as D4RL's did. Rollouts
run in ``num_envs`` vector envs; each env's stream is written contiguously, so every episode is
one contiguous block, and the last, cut episode of each stream is marked as a timeout (the 1000
step limit is one too).
"""

from __future__ import annotations

import copy
import hashlib
import json
import sys
from pathlib import Path

import gymnasium
import h5py
import mujoco
import numpy as np
import torch

from offline_rl_bench import stack
from offline_rl_bench.data.d4rl import write_d4rl
from offline_rl_bench.data.dataset import episode_returns, file_sha256
from offline_rl_bench.data.registry import family_of, get_task
from offline_rl_bench.envs import make_env, make_vec_env
from offline_rl_bench.errors import DatasetError
from offline_rl_bench.eval import evaluate
from offline_rl_bench.progress import progress_bar
from offline_rl_bench.replicas.behavior import float32_sha256, load_actor, load_npz
from offline_rl_bench.replicas.policies import policy_dir, read_manifest

#: D4RL's dataset size: 1M transitions.
D4RL_SIZE = 1_000_000
#: Episodes over which a card reports its policy's return.
POLICY_EVAL_EPISODES = 10


def uniform_policy(act_dim: int):
    logp = -act_dim * np.log(2.0)

    def policy(obs, rng):
        return rng.uniform(-1.0, 1.0, size=(obs.shape[0], act_dim)).astype(np.float32), np.full(obs.shape[0], logp)

    return policy


class Float64Policy:
    """A behaviour actor (tanh-Gaussian) evaluated in float64, its outputs rounded to float32: the
    policy of every replica rollout, so that a replica's bytes do not depend on the CPU.

    In float32 the matmul kernels of different CPUs (AMX, AVX-512, AVX2) sum in different orders
    and round differently; one ulp in one action, and the chaotic dynamics make another dataset.
    In float64 those differences are of order 1e-16, and after rounding to float32 (what the env
    is stepped with and what the file stores) they survive only where the float64 value lies
    within that distance of a float32 rounding boundary: about 2^-29 per action component. The
    sampling noise is drawn by numpy's seeded ``Generator`` (ziggurat, the same numbers on every
    CPU), not by torch's vectorised ``randn``, whose kernels differ by CPU. Each replica's sha256
    is shipped in its policy folder's manifest and checked after every regeneration, so a flip
    is an error, never a silent new dataset. Cost: about 35 us a call for 16 envs (float32: 270
    us, float64: 305 us, one thread, AMD EPYC AVX2), 2 s of a 1M-transition rollout."""

    def __init__(self, actor: torch.nn.Module):
        self.actor = copy.deepcopy(actor).to("cpu", torch.float64).eval()
        self.act_dim = self.actor.act_dim

    def _obs(self, obs: np.ndarray) -> torch.Tensor:
        # float32 observations, as the policy was trained on, widened exactly to float64
        return torch.from_numpy(np.asarray(obs, np.float32).astype(np.float64))

    def sample(self, obs: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Sampled actions and their log-probabilities, float32."""
        eps = torch.from_numpy(rng.standard_normal((obs.shape[0], self.act_dim)))
        with torch.no_grad():
            a, lp = self.actor(self._obs(obs), eps=eps)
        return a.numpy().astype(np.float32), lp.numpy().astype(np.float32)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The deterministic (mean) action, float32: for the policy's evaluation on the card."""
        with torch.no_grad():
            a, _ = self.actor(self._obs(obs), deterministic=True)
        return a.numpy().astype(np.float32)


def rollout_arrays(env_id: str, policy, size: int, seed: int, num_envs: int = 16, progress: bool = True,
                   label: str = "") -> dict:
    """``size`` transitions of ``policy(obs (n, d), rng) -> (actions, log_probs)`` in D4RL layout,
    plus ``infos/qpos``, ``infos/qvel``, ``infos/action_log_probs``. The same seed gives the same
    data: the envs and ``rng`` (the policy's only source of randomness) are seeded from it."""
    return _rollout(env_id, policy, size, seed, num_envs, progress, label)


def _rollout(env_id, policy, size, seed, num_envs, progress, label) -> dict:
    num_envs = max(1, min(num_envs, size))
    per_env = [size // num_envs + (1 if i < size % num_envs else 0) for i in range(num_envs)]
    env = make_vec_env(env_id, num_envs)
    rng = np.random.default_rng(seed)
    streams = [{k: [] for k in ("observations", "actions", "rewards", "next_observations", "terminals",
                                "timeouts", "qpos", "qvel", "logp")} for _ in range(num_envs)]
    obs, _ = env.reset(seed=[seed + i for i in range(num_envs)])
    skip = np.zeros(num_envs, bool)  # next-step autoreset: the step after an episode end only resets
    counts = np.zeros(num_envs, int)
    with progress_bar(progress) as bar:
        task = bar.add_task(label or f"collecting {env_id}", total=size)
        while (counts < per_env).any():
            datas = [e.unwrapped.data for e in env.envs]
            qpos = np.stack([d.qpos.copy() for d in datas])
            qvel = np.stack([d.qvel.copy() for d in datas])
            act, logp = policy(obs.astype(np.float32), rng)
            nxt, rew, term, trunc, _ = env.step(act)
            for i in range(num_envs):
                if skip[i] or counts[i] >= per_env[i]:
                    continue
                s = streams[i]
                s["observations"].append(obs[i])
                s["actions"].append(act[i])
                s["rewards"].append(rew[i])
                s["next_observations"].append(nxt[i])
                s["terminals"].append(bool(term[i]))
                s["timeouts"].append(bool(trunc[i] and not term[i]))
                s["qpos"].append(qpos[i])
                s["qvel"].append(qvel[i])
                s["logp"].append(logp[i])
                counts[i] += 1
            skip = term | trunc
            obs = nxt
            bar.update(task, completed=int(counts.sum()))
    env.close()
    for s in streams:  # the cut last episode of each stream ends as a timeout
        if s["terminals"] and not s["terminals"][-1]:
            s["timeouts"][-1] = True
    cat = {k: np.concatenate([np.asarray(s[k]) for s in streams]) for k in streams[0]}
    return {
        "observations": cat["observations"].astype(np.float32),
        "actions": cat["actions"].astype(np.float32),
        "rewards": cat["rewards"].astype(np.float32),
        "next_observations": cat["next_observations"].astype(np.float32),
        "terminals": cat["terminals"].astype(bool),
        "timeouts": cat["timeouts"].astype(bool),
        "infos/qpos": cat["qpos"].astype(np.float32),
        "infos/qvel": cat["qvel"].astype(np.float32),
        "infos/action_log_probs": cat["logp"].astype(np.float32),
    }


def write_replica(path: Path, arrays: dict, attrs: dict, policy_state: dict | None = None,
                  target: dict | None = None) -> Path:
    """Write a replica in D4RL layout (policy weights under ``metadata/policy/*``) and its card.
    ``target`` (``{"medium_data_return": [lo, hi]}`` or ``{"expert_min_return": x}``) is checked
    and the result written in the card."""
    arrays = dict(arrays)
    infos = {k.split("/", 1)[1]: arrays.pop(k) for k in [k for k in arrays if k.startswith("infos/")]}
    meta = {f"policy/{k}": v.detach().cpu().numpy() for k, v in (policy_state or {}).items()}
    attrs = {"dataset_kind": "replica", "generator": "offline-rl-bench", "gymnasium_version": gymnasium.__version__,
             "mujoco_version": mujoco.__version__, **attrs}
    write_d4rl(path, arrays, infos=infos, metadata=meta, attrs={k: v for k, v in attrs.items() if v is not None})
    write_card(path, arrays, attrs, target)
    return path


def card_paths(path: Path) -> tuple[Path, Path]:
    stem = path.name.removesuffix(".hdf5")
    return path.with_name(stem + ".card.json"), path.with_name(stem + ".card.md")


def write_card(path: Path, arrays: dict, attrs: dict, target: dict | None = None) -> dict:
    rets = episode_returns(arrays["rewards"], arrays["terminals"], arrays["timeouts"])
    sha = file_sha256(path)
    checks = {}
    if target and "medium_data_return" in target:
        lo, hi = target["medium_data_return"]
        checks = {"target": f"the data's mean episode return in [{lo}, {hi}]",
                  "target_met": bool(lo <= float(rets.mean()) <= hi)}
    elif target and "expert_min_return" in target:
        checks = {"target": f"the policy's deterministic return >= {target['expert_min_return']}",
                  "target_met": bool(attrs.get("policy_return_mean", -np.inf) >= target["expert_min_return"])}
    card = {
        "name": path.name.removesuffix(".hdf5"),
        "kind": "replica (generated by offline-rl-bench by D4RL's recipe; NOT a D4RL dataset)",
        "file": path.name,
        "sha256": sha,
        "transitions": int(len(arrays["rewards"])),
        "episodes": int(len(rets)),
        "dataset_episode_return_mean": float(rets.mean()),
        "dataset_episode_return_std": float(rets.std()),
        **{k: (v.item() if isinstance(v, np.generic) else v) for k, v in attrs.items()},
        **checks,
    }
    jpath, mpath = card_paths(path)
    jpath.write_text(json.dumps(card, indent=2, sort_keys=True))
    lines = [f"# {card['name']}", "", f"A **replica** dataset: generated by offline-rl-bench on gymnasium "
             f"`{card.get('env_id')}` by D4RL's recipe. It is not a D4RL dataset.", ""]
    for k in sorted(card):
        if k not in ("name",):
            lines.append(f"- **{k}**: {card[k]}")
    mpath.write_text("\n".join(lines) + "\n")
    return card


def make_random(env_id: str, path: Path, size: int = D4RL_SIZE, seed: int = 0, progress: bool = True,
                extra_attrs: dict | None = None) -> Path:
    act_dim = make_env(env_id).action_space.shape[0]
    arrays = rollout_arrays(env_id, uniform_policy(act_dim), size, seed, progress=progress, label=f"random {env_id}")
    return write_replica(path, arrays, {"env_id": env_id, "replica_of": "random", "seed": seed,
                                        "policy": "uniform random actions in [-1, 1]", **(extra_attrs or {})})


def make_from_policy(env_id: str, path: Path, policy_path: Path, kind: str, size: int = D4RL_SIZE, seed: int = 0,
                     progress: bool = True, extra_attrs: dict | None = None, target: dict | None = None) -> Path:
    agent, ckpt = load_actor(policy_path)
    policy = Float64Policy(agent.actor)
    arrays = rollout_arrays(env_id, policy.sample, size, seed, progress=progress, label=f"{kind} {env_id}")
    ev = evaluate(policy.act, env_id, POLICY_EVAL_EPISODES)  # deterministic, fixed eval seeds
    return write_replica(path, arrays, {
        "env_id": env_id, "replica_of": kind, "seed": seed, "policy": f"behaviour SAC checkpoint {policy_path.name}",
        "policy_train_steps": ckpt["step"], "policy_seed": ckpt["seed"],
        "policy_return_mean": ev["return_mean"], "policy_return_std": ev["return_std"],
        "policy_eval_episodes": POLICY_EVAL_EPISODES,
        "policy_eval": "deterministic (mean action), fixed evaluation seeds; the data itself samples actions",
        "policy_precision": "float64, actions rounded to float32",
        **(extra_attrs or {}),
    }, policy_state=agent.actor.state_dict(), target=target)


# -- medium-replay: shipped as the actions that made it, re-simulated on first use ---------------

def pack_replay(arrays: dict, env_seed: int) -> dict[str, np.ndarray]:
    """What re-creates a behaviour-training replay exactly: its actions and log-probabilities, the
    length and end of each episode, and the reset seed of each (the training resets episode e with
    ``env_seed + e``), plus digests of the observations and rewards to check the re-simulation."""
    ends = np.flatnonzero(arrays["terminals"] | arrays["timeouts"]) + 1
    if len(ends) == 0 or ends[-1] != len(arrays["terminals"]):
        ends = np.append(ends, len(arrays["terminals"]))
    lengths = np.diff(np.concatenate([[0], ends]))
    last = ends - 1
    kind = np.where(arrays["terminals"][last], 0, 1).astype(np.uint8)  # 0 terminal, 1 timeout / cut
    return {"actions": np.asarray(arrays["actions"], np.float32),
            "action_log_probs": np.asarray(arrays["infos/action_log_probs"], np.float32),
            "episode_lengths": lengths.astype(np.int64), "episode_ends": kind,
            "episode_seeds": (env_seed + np.arange(len(lengths))).astype(np.int64),
            "observations_sha256": np.array(float32_sha256(arrays["observations"])),
            "rewards_sha256": np.array(float32_sha256(arrays["rewards"]))}


def unpack_replay(env_id: str, pack, source: str = "<pack>", progress: bool = True,
                  episodes: int | None = None) -> dict:
    """Re-simulate a packed replay in ``env_id``: each episode is reset with its seed and stepped
    with the stored actions. MuJoCo is deterministic, so the result is the original data; the
    digests check that, and a mismatch (another MuJoCo build, say) is an error naming the file.
    ``episodes``: only the first so many (a prefix, not checked against the whole's digests)."""
    if episodes is not None:
        k = int(episodes)
        n = int(np.asarray(pack["episode_lengths"][:k]).sum())
        pack = {"actions": pack["actions"][:n], "action_log_probs": pack["action_log_probs"][:n],
                "episode_lengths": pack["episode_lengths"][:k], "episode_seeds": pack["episode_seeds"][:k],
                "episode_ends": pack["episode_ends"][:k]}
    env = make_env(env_id)
    acts, lens, seeds = pack["actions"], pack["episode_lengths"], pack["episode_seeds"]
    n = int(lens.sum())
    out = {k: [] for k in ("observations", "rewards", "next_observations", "terminals", "timeouts", "qpos", "qvel")}
    data = env.unwrapped.data
    t = 0
    with progress_bar(progress) as bar:
        task = bar.add_task(f"medium-replay {env_id} (re-simulated)", total=n)
        for e, (length, seed, end) in enumerate(zip(lens, seeds, pack["episode_ends"], strict=True)):
            obs, _ = env.reset(seed=int(seed))
            for i in range(int(length)):
                out["qpos"].append(data.qpos.copy())
                out["qvel"].append(data.qvel.copy())
                nxt, rew, term, trunc, _ = env.step(acts[t])
                out["observations"].append(obs)
                out["rewards"].append(rew)
                out["next_observations"].append(nxt)
                last = i == length - 1
                if (term or trunc) and not last:
                    raise DatasetError(f"{source}: re-simulating episode {e} ended at step {i + 1} of {length}: "
                                       f"this MuJoCo ({_mujoco_version()}) does not reproduce the shipped data")
                out["terminals"].append(bool(term))
                out["timeouts"].append(bool(last and not term))
                if last and bool(term) != (end == 0):
                    raise DatasetError(f"{source}: re-simulated episode {e} ends {'terminal' if term else 'not terminal'}, "
                                       f"the shipped data says otherwise: MuJoCo {_mujoco_version()} differs")
                obs = nxt
                t += 1
            bar.update(task, completed=t)
    env.close()
    arrays = {"observations": np.asarray(out["observations"], np.float32), "actions": np.asarray(acts, np.float32),
              "rewards": np.asarray(out["rewards"], np.float32),
              "next_observations": np.asarray(out["next_observations"], np.float32),
              "terminals": np.asarray(out["terminals"], bool), "timeouts": np.asarray(out["timeouts"], bool),
              "infos/qpos": np.asarray(out["qpos"], np.float32), "infos/qvel": np.asarray(out["qvel"], np.float32),
              "infos/action_log_probs": np.asarray(pack["action_log_probs"], np.float32)}
    for key, dkey in (("observations", "observations_sha256"), ("rewards", "rewards_sha256")):
        if episodes is None and float32_sha256(arrays[key]) != str(pack[dkey]):
            diffs = stack.differences()
            fix = (f"The installed stack is not the pinned one ({stack.describe(diffs)}); install it from the "
                   f"repository root: {stack.FIX}" if diffs else
                   "The installed stack is the pinned one, so this is a defect: please report it, with this message")
            raise DatasetError(f"{source}: the re-simulated {key} differ from the shipped digest: this MuJoCo "
                               f"({_mujoco_version()}) or gymnasium build does not reproduce the data exactly. {fix}.")
    return arrays


def _mujoco_version() -> str:
    return mujoco.__version__


# -- the five replicas from a behaviour-policy folder (shipped, or made by `bench data make`) ------

def make_replica(task, path: Path, progress: bool = True, size: int | None = None) -> Path:
    """Generate a replica task's file on first use from its env's behaviour-policy folder
    (``datasets/policies/<env>/``, else one made by ``bench data make``): ``random`` always;
    ``medium``, ``expert``, ``medium-replay`` and ``medium-expert`` from the folder's
    ``manifest.json`` (rollout seeds, size), policies and packed replay."""
    pdir = policy_dir(task.env)
    if pdir is None:
        if task.dataset == "random":
            return make_random(task.gym_id, path, size=size or D4RL_SIZE, seed=0, progress=progress)
        raise DatasetError(
            f"task {task.id}: replica not found at {path}, and no behaviour policy to make it from "
            f"(datasets/policies/{task.env}/ has none). Run `bench data make --env {task.env}` (trains the "
            f"behaviour SAC and writes all five replicas).")
    return make_kind(task.gym_id, task.dataset, path, pdir, progress=progress, size=size)


def _rows(path: Path) -> int:
    """How many transitions a replica file holds."""
    with h5py.File(path, "r") as f:
        return len(f["rewards"])


def move_with_cards(path: Path, aside: Path) -> None:
    """A replica file and its cards, renamed to ``aside`` (and its cards' names)."""
    path.replace(aside)
    for card, card_aside in zip(card_paths(path), card_paths(aside), strict=True):
        if card.exists():
            card.replace(card_aside)


def set_aside_if_stale(task) -> Path | None:
    """A cached replica file of the shipped size whose sha256 is not the one its shipped policy
    folder names (made by an older version of the suite, or on another stack) is moved aside to
    ``<name>.stale-<sha256[:8]>.hdf5``, with a note on stderr, so that it is regenerated rather
    than trained on. Returns where it went (None when the file is current or unchecked)."""
    pdir = policy_dir(task.env)
    exp = read_manifest(pdir).get("replicas", {}).get(task.dataset) if pdir is not None else None
    if not exp or not task.path.exists():
        return None
    try:
        rows = _rows(task.path)
    except (OSError, KeyError):
        rows = None  # unreadable: the reader names the problem when the run loads it
    if rows is None or (exp.get("transitions") is not None and rows != exp["transitions"]):
        return None  # not a build of the shipped replica (bench data make --size, a tiny test replica)
    sha = file_sha256(task.path)
    if sha == exp["sha256"]:
        return None
    aside = task.path.with_name(task.path.name.removesuffix(".hdf5") + f".stale-{sha[:8]}.hdf5")
    move_with_cards(task.path, aside)
    print(f"note: {task.path} is not the replica that {pdir / 'manifest.json'} names (sha256 {sha[:16]}..., "
          f"expected {exp['sha256'][:16]}...): made by an older version of the suite or on another stack. "
          f"Moved aside to {aside}; regenerating it.", file=sys.stderr)
    return aside


def make_kind(env_id: str, kind: str, path: Path, pdir: Path, progress: bool = True, size: int | None = None,
              paths: dict | None = None, verify: bool = True) -> Path:
    """One replica of ``kind`` from the policy folder ``pdir`` (``paths``: where the other kinds are
    or go, for medium-expert, which concatenates medium and expert). A replica of the shipped size
    whose folder ships its digest is checked against it (:func:`verify_replica`) unless ``verify`` is
    False (``bench data digests --write``, which records new digests)."""
    man = read_manifest(pdir)
    stack.warn_if_unpinned("data")
    out = _make_kind(env_id, kind, path, pdir, man, progress, size, paths, verify)
    if verify:  # a replica of another size than the shipped one is left unchecked there
        verify_replica(out, man, kind, pdir)
    return out


def _make_kind(env_id, kind, path, pdir, man, progress, size, paths, verify) -> Path:
    size = size or man["size"]
    seeds = man["rollout_seeds"]
    refs = {"ref_random_return": man["references"]["random_return_mean"],
            "ref_expert_return": man["references"]["expert_return_mean"]}
    rule = {"medium_rule": man["medium"]["rule"], "expert_rule": man["expert"]["rule"]}
    if kind in ("medium", "medium-replay"):  # the expert the medium policy was chosen against, if since replaced
        rule["expert_rule"] = man["medium"].get("expert_rule", rule["expert_rule"])
    if kind == "random":
        return make_random(env_id, path, size=size, seed=seeds["random"], progress=progress, extra_attrs=refs)
    if kind in ("medium", "expert"):
        t = man.get("targets", {})
        key = "medium_data_return" if kind == "medium" else "expert_min_return"
        return make_from_policy(env_id, path, pdir / f"{kind}.pt", kind, size=size, seed=seeds[kind],
                                progress=progress, extra_attrs={**refs, **rule},
                                target={key: t[key]} if key in t else None)
    if kind == "medium-replay":
        pack = load_pack(pdir / "medium_replay.npz")
        arrays = unpack_replay(env_id, pack, source=str(pdir / "medium_replay.npz"), progress=progress)
        return write_replica(path, arrays, {
            "env_id": env_id, "replica_of": "medium-replay", "seed": man["behavior"]["seed"],
            "policy": f"the behaviour SAC's replay buffer up to step {man['medium']['step']} (the medium checkpoint), "
                      f"re-simulated from its shipped actions and episode seeds",
            "policy_train_steps": man["medium"]["step"], **refs, **rule})
    if kind == "medium-expert":
        family = family_of(env_id)
        parts = []
        for k in ("medium", "expert"):
            p = Path((paths or {}).get(k) or get_task(f"{family}-{k}-replica").path)
            if not p.exists():
                make_kind(env_id, k, p, pdir, progress=progress, size=size, verify=verify)
            parts.append(p)
        return _concat_replicas(parts[0], parts[1], path, env_id, {"seed": man["behavior"]["seed"], **refs, **rule})
    raise ValueError(f"unknown replica kind '{kind}'")


# -- digests: every replica regenerates to the bytes its manifest ships --------------------------

#: The arrays whose content digests a manifest ships beside the file's sha256 (which also covers
#: the attributes and HDF5's layout): on a mismatch they say what differs.
DIGEST_KEYS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts",
               "infos/qpos", "infos/qvel", "infos/action_log_probs")
#: The prefix that the drift test (tests/test_replica_digests.py) regenerates in seconds: a rollout
#: of this many transitions for random, medium and expert (the same process as the full rollout:
#: each env's stream is the full one's beginning), and for medium-replay the first episodes
#: that hold at least as many.
PREFIX_TRANSITIONS = 2_048


def array_digests(arrays: dict) -> dict[str, str]:
    """sha256 of each of :data:`DIGEST_KEYS`' arrays, as stored (dtype and shape as in the file)."""
    return {k: hashlib.sha256(np.ascontiguousarray(arrays[k]).tobytes()).hexdigest() for k in DIGEST_KEYS
            if k in arrays}


def file_digests(path: Path) -> dict[str, str]:
    with h5py.File(path, "r") as f:
        return array_digests({k: f[k][()] for k in DIGEST_KEYS if k in f})


def prefix_arrays(env_id: str, kind: str, pdir: Path, man: dict | None = None) -> dict:
    """The beginning of a replica kind, regenerated from the policy folder in seconds."""
    man = man or read_manifest(pdir)
    seeds = man["rollout_seeds"]
    if kind == "random":
        act_dim = make_env(env_id).action_space.shape[0]
        return rollout_arrays(env_id, uniform_policy(act_dim), PREFIX_TRANSITIONS, seeds["random"], progress=False)
    if kind in ("medium", "expert"):
        agent, _ = load_actor(pdir / f"{kind}.pt")
        return rollout_arrays(env_id, Float64Policy(agent.actor).sample, PREFIX_TRANSITIONS, seeds[kind],
                              progress=False)
    if kind == "medium-replay":
        pack = load_pack(pdir / "medium_replay.npz")
        k = int(np.searchsorted(np.cumsum(pack["episode_lengths"]), PREFIX_TRANSITIONS)) + 1
        return unpack_replay(env_id, pack, source=str(pdir / "medium_replay.npz"), progress=False, episodes=k)
    raise ValueError(f"no prefix for replica kind '{kind}' (medium-expert is medium and expert concatenated)")


def load_pack(path: Path) -> dict:
    """A shipped ``medium_replay.npz``, read whole, or a DatasetError naming it (a cut or damaged
    file, one holding objects, which are never unpickled, or one missing a field)."""
    need = {"actions", "action_log_probs", "episode_lengths", "episode_ends", "episode_seeds",
            "observations_sha256", "rewards_sha256"}
    return load_npz(path, "a packed replay", need, fix=f"; restore it from the repository (git checkout -- {path.name})")


def verify_replica(path: Path, man: dict, kind: str, pdir: Path) -> bool | None:
    """Check a regenerated replica against the sha256 its policy folder's manifest ships: True when
    it matches, None when the manifest ships none. A mismatch moves the file aside (to
    ``<name>.unverified.hdf5``, so that no run trains on it as the task's data) and raises an error
    naming the file, what differs, the installed stack against the pinned one, and the fix. A file
    of another size than the shipped one (``--size``) is not checked (None)."""
    exp = man.get("replicas", {}).get(kind)
    if not exp:
        return None
    if exp.get("transitions") is not None and _rows(path) != exp["transitions"]:
        return None  # a replica of another size (bench data make --size, a test): not the shipped one
    sha = file_sha256(path)
    if sha == exp["sha256"]:
        return True
    got = file_digests(path)
    differ = [k for k in DIGEST_KEYS if k in exp.get("arrays", {}) and got.get(k) != exp["arrays"][k]]
    aside = path.with_name(path.name.removesuffix(".hdf5") + ".unverified.hdf5")
    move_with_cards(path, aside)
    what = (f"its arrays differ ({', '.join(differ)})" if differ else
            "its arrays are the shipped ones, so only the file's attributes or HDF5 layout differ")
    diffs = stack.differences()
    fix = (f"The installed stack is not the pinned one ({stack.describe(diffs)}): install it from the repository "
           f"root with `{stack.FIX}`, then run again." if diffs else
           f"The installed stack is the pinned one ({stack.describe_installed()}), on {stack.cpu_label()}: a "
           f"float rounding this CPU does differently reached the data. Please report it with this message; "
           f"the file is kept at {aside} and can be used explicitly with --dataset.")
    raise DatasetError(f"{path}: the regenerated {kind} replica has sha256 {sha[:16]}..., not the {exp['sha256'][:16]}"
                       f"... that {pdir / 'manifest.json'} ships (made on {exp.get('made_on', 'unknown')}): {what}. "
                       f"Runs of this task would not be comparable with the committed ones, so it is moved aside to "
                       f"{aside}. {fix}")


def replica_digests(env_id: str, kind: str, path: Path, pdir: Path) -> dict:
    """What a manifest ships for one replica: the file's sha256, its arrays' digests and (except
    medium-expert) the digests of its regenerated prefix."""
    out = {"file": path.name, "sha256": file_sha256(path), "transitions": _rows(path), "arrays": file_digests(path),
           "made_on": stack.cpu_label(), "versions": stack.installed()}
    if kind != "medium-expert":
        out["prefix"] = array_digests(prefix_arrays(env_id, kind, pdir))
    return out


def _concat_replicas(medium: Path, expert: Path, path: Path, env_id: str, attrs: dict) -> Path:
    arrays = {}
    with h5py.File(medium) as fm, h5py.File(expert) as fe:
        for k in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts",
                  "infos/qpos", "infos/qvel", "infos/action_log_probs"):
            arrays[k] = np.concatenate([fm[k][()], fe[k][()]])
    return write_replica(path, arrays, {"env_id": env_id, "replica_of": "medium-expert",
                                        "policy": f"concatenation of {medium.name} and {expert.name}", **attrs})
