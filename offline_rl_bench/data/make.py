"""``bench data make``: train the behaviour SAC online and write the five replicas with cards."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from offline_rl_bench.data.behavior import load_actor, train_behavior
from offline_rl_bench.data.generate import D4RL_SIZE, make_from_policy, make_random, write_replica
from offline_rl_bench.data.policies import made_dir
from offline_rl_bench.envs import make_env
from offline_rl_bench.eval import evaluate
from offline_rl_bench.fsutil import safe_load

#: Budgets. `d4rl` is D4RL's (1M SAC steps, 1M transitions per dataset); `small` finishes on a
#: 2-core CPU in well under an hour and reaches a medium-level policy, not an expert.
PRESETS = {
    "d4rl": {"train_steps": 1_000_000, "size": D4RL_SIZE, "checkpoint_every": 10_000},
    "small": {"train_steps": 60_000, "size": 200_000, "checkpoint_every": 5_000},
    "tiny": {"train_steps": 1_200, "size": 2_000, "checkpoint_every": 400},
}


def pick_medium(log: list[dict]) -> dict:
    """The checkpoint whose measured return is closest to a third of the final policy's."""
    final = log[-1]["return_mean"]
    candidates = log[:-1] or log
    return min(candidates, key=lambda e: (abs(e["return_mean"] - final / 3), e["step"]))


def measure_references(env_id: str, expert_path: Path, episodes: int = 10) -> dict:
    act_dim = make_env(env_id).action_space.shape[0]
    rng = np.random.default_rng(0)
    rand = evaluate(lambda o: rng.uniform(-1, 1, (o.shape[0], act_dim)).astype(np.float32), env_id, episodes)
    agent, _ = load_actor(expert_path)
    exp = evaluate(agent.act, env_id, episodes)
    return {"env_id": env_id, "episodes": episodes, "random_return_mean": rand["return_mean"],
            "random_return_std": rand["return_std"], "expert_return_mean": exp["return_mean"],
            "expert_return_std": exp["return_std"], "expert_policy": expert_path.name,
            "note": "random: uniform actions; expert: the final behaviour policy, deterministic; fixed eval seeds"}


def make_all(family: str, env_id: str, train_steps: int, size: int, checkpoint_every: int, seed: int = 0,
             out_dir: Path | None = None, device: str = "cpu", progress: bool = True,
             dataset_path=None) -> dict:
    """Train (or resume) the behaviour SAC, then write random, medium, medium-replay, expert and
    medium-expert replicas. ``dataset_path(kind) -> Path`` says where each file goes."""
    bdir = out_dir or made_dir(family, seed)
    log = train_behavior(env_id, bdir, train_steps, seed=seed, checkpoint_every=checkpoint_every,
                         start_steps=min(5_000, train_steps // 4), device=device, progress=progress)
    medium, final = pick_medium(log), log[-1]
    shutil.copyfile(bdir / medium["path"], bdir / "medium.pt")
    shutil.copyfile(bdir / final["path"], bdir / "expert.pt")
    refs = measure_references(env_id, bdir / "expert.pt")
    (bdir / "references.json").write_text(json.dumps(refs, indent=2))
    ref_attrs = {"ref_random_return": refs["random_return_mean"], "ref_expert_return": refs["expert_return_mean"]}
    out = {"behavior_dir": str(bdir), "medium_checkpoint": medium, "final_checkpoint": final, "references": refs,
           "files": {}}
    paths = {k: Path(dataset_path(k)) for k in ("random", "medium", "medium-replay", "expert", "medium-expert")}
    make_random(env_id, paths["random"], size=size, seed=seed, progress=progress, extra_attrs=ref_attrs)
    make_from_policy(env_id, paths["medium"], bdir / "medium.pt", "medium", size=size, seed=seed + 1,
                     progress=progress, extra_attrs=ref_attrs)
    make_from_policy(env_id, paths["expert"], bdir / "expert.pt", "expert", size=size, seed=seed + 2,
                     progress=progress, extra_attrs=ref_attrs)
    _medium_replay(env_id, bdir, medium, paths["medium-replay"], ref_attrs, seed)
    _medium_expert(paths["medium"], paths["expert"], paths["medium-expert"], env_id, ref_attrs, seed)
    out["files"] = {k: str(v) for k, v in paths.items()}
    return out


def _medium_replay(env_id: str, bdir: Path, medium: dict, path: Path, ref_attrs: dict, seed: int) -> None:
    st = safe_load(bdir / "train_state.pt")
    n = min(medium["step"], st["size"])
    arrays = {k: v[:n].numpy() for k, v in st["replay"].items()}
    if not (arrays["terminals"][-1] or arrays["timeouts"][-1]):
        arrays["timeouts"][-1] = True  # the replay is cut at the medium checkpoint: an episode cut
    write_replica(path, arrays, {"env_id": env_id, "replica_of": "medium-replay", "seed": seed,
                                 "policy": f"the behaviour SAC's replay buffer up to step {n} (medium checkpoint)",
                                 "policy_train_steps": medium["step"], **ref_attrs})


def _medium_expert(medium: Path, expert: Path, path: Path, env_id: str, ref_attrs: dict, seed: int) -> None:
    import h5py

    arrays = {}
    with h5py.File(medium) as fm, h5py.File(expert) as fe:
        for k in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts",
                  "infos/qpos", "infos/qvel", "infos/action_log_probs"):
            arrays[k] = np.concatenate([fm[k][()], fe[k][()]])
    write_replica(path, arrays, {"env_id": env_id, "replica_of": "medium-expert", "seed": seed,
                                 "policy": f"concatenation of {medium.name} and {expert.name}", **ref_attrs})
