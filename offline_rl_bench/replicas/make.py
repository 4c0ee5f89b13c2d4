"""``bench data make``: train the behaviour SAC online, choose the medium and expert policies,
write the env's behaviour-policy folder (``manifest.json`` and the files it names) and the five
replicas with cards. ``bench data ship`` copies such a folder into ``datasets/policies/<env>/``,
from which every machine regenerates the same replicas on first use."""

from __future__ import annotations

import json
import platform
import shutil
from pathlib import Path

import gymnasium
import mujoco
import numpy as np
import torch

from offline_rl_bench.data.dataset import file_sha256
from offline_rl_bench.data.registry import get_task, replica_targets
from offline_rl_bench.envs import make_env
from offline_rl_bench.errors import ConfigError
from offline_rl_bench.eval import evaluate
from offline_rl_bench.fsutil import atomic_write_json
from offline_rl_bench.replicas.behavior import load_actor, load_replay, train_behavior
from offline_rl_bench.replicas.generate import D4RL_SIZE, card_paths, make_kind, move_with_cards, pack_replay
from offline_rl_bench.replicas.policies import SHIPPED_FILES, made_dir, policy_dir, read_manifest, shipped_dir

#: Budgets. `d4rl` is D4RL's (1M SAC steps, 1M transitions per dataset); `small` finishes on a
#: 2-core CPU in well under an hour and reaches a medium-level policy, not an expert.
PRESETS = {
    "d4rl": {"train_steps": 1_000_000, "size": D4RL_SIZE, "checkpoint_every": 10_000},
    "small": {"train_steps": 60_000, "size": 200_000, "checkpoint_every": 5_000},
    "tiny": {"train_steps": 1_200, "size": 2_000, "checkpoint_every": 400},
}

KINDS = ("random", "medium", "expert", "medium-replay", "medium-expert")


def pick_medium(log: list[dict], targets: dict | None = None, expert: dict | None = None,
                step: int | None = None) -> tuple[dict, str]:
    """D4RL's recipe: the checkpoint whose measured return is closest to a third of the expert
    policy's (the final one, unless another was chosen). Where that checkpoint returns less than
    the bottom of the env's medium-data range (``targets``, from ``datasets/tasks.toml``), the
    checkpoint nearest D4RL's own medium data level is taken instead, and the rule says why.
    ``step`` names the checkpoint outright (recorded). Returns (checkpoint, rule)."""
    expert = expert or log[-1]
    if step is not None:
        hit = [e for e in log if e["step"] == step]
        if not hit:
            raise ConfigError(f"--medium-step {step}: no checkpoint at that step; steps: {[e['step'] for e in log]}")
        return hit[0], (f"the checkpoint at step {step:,} (return {hit[0]['return_mean']:.0f}), chosen by "
                        f"--medium-step")
    final = expert["return_mean"]
    candidates = [e for e in log if e["step"] != expert["step"]] or log
    third = min(candidates, key=lambda e: (abs(e["return_mean"] - final / 3), e["step"]))
    rule = (f"D4RL's recipe: the checkpoint nearest a third of the expert policy's return "
            f"({final:.0f} / 3 = {final / 3:.0f})")
    if not targets or third["return_mean"] >= targets["medium_data_return"][0]:
        return third, rule
    lo, hi = targets["medium_data_return"]
    level = targets["d4rl_medium_return"]
    pick = min(candidates, key=lambda e: (abs(e["return_mean"] - level), e["step"]))
    return pick, (f"{rule} is step {third['step']:,} (return {third['return_mean']:.0f}), below the medium data "
                  f"range [{lo}, {hi}]: D4RL's medium data is about {level / targets['d4rl_expert_return']:.2f} of "
                  f"its expert level, not a third, and the expert policy here returns {final:.0f}. So the checkpoint "
                  f"nearest D4RL's medium data level ({level}) was chosen instead: step {pick['step']:,} "
                  f"(return {pick['return_mean']:.0f})")


def pick_expert(log: list[dict], step: int | None = None) -> tuple[dict, str]:
    """D4RL's recipe: the final policy; or the checkpoint at ``step`` when asked (recorded)."""
    if step is None:
        return log[-1], "D4RL's recipe: the final policy"
    hit = [e for e in log if e["step"] == step]
    if not hit:
        raise ConfigError(f"--expert-step {step}: no checkpoint at that step; steps: {[e['step'] for e in log]}")
    return hit[0], (f"the checkpoint at step {step:,} (return {hit[0]['return_mean']:.0f}), chosen by --expert-step; "
                    f"the final policy (step {log[-1]['step']:,}) returned {log[-1]['return_mean']:.0f}")


def measure_references(env_id: str, expert_path: Path, episodes: int = 10) -> dict:
    act_dim = make_env(env_id).action_space.shape[0]
    rng = np.random.default_rng(0)
    rand = evaluate(lambda o: rng.uniform(-1, 1, (o.shape[0], act_dim)).astype(np.float32), env_id, episodes)
    agent, _ = load_actor(expert_path)
    exp = evaluate(agent.act, env_id, episodes)
    return {"env_id": env_id, "episodes": episodes, "random_return_mean": rand["return_mean"],
            "random_return_std": rand["return_std"], "expert_return_mean": exp["return_mean"],
            "expert_return_std": exp["return_std"], "expert_policy": expert_path.name,
            "note": "random: uniform actions; expert: the expert policy, deterministic; fixed eval seeds"}


def behaviour_settings(start_steps: int) -> str:
    """How the behaviour SAC was trained, as its manifest and run.json say it."""
    start = f"{start_steps // 1000}k" if start_steps and start_steps % 1000 == 0 else f"{start_steps:,}"
    return (f"algorithms/sac.toml (D4RL's behaviour SAC: 2x256, lr 3e-4, batch 256, tau 5e-3, automatic entropy), "
            f"{start} uniform start steps, one update per env step")


def _versions() -> dict[str, str]:
    """The versions that decide a behaviour training's and its replicas' numbers."""
    return {"gymnasium": gymnasium.__version__, "mujoco": mujoco.__version__, "torch": torch.__version__}


def make_all(family: str, env_id: str, train_steps: int, size: int, checkpoint_every: int, seed: int = 0,
             out_dir: Path | None = None, device: str = "cpu", progress: bool = True,
             dataset_path=None, expert_step: int | None = None, medium_step: int | None = None,
             command: str = "") -> dict:
    """Train (or resume) the behaviour SAC, write the policy folder, then the five replicas.
    ``dataset_path(kind) -> Path`` says where each file goes."""
    bdir = out_dir or made_dir(family, seed)
    start_steps = min(5_000, train_steps // 4)
    log = train_behavior(env_id, bdir, train_steps, seed=seed, checkpoint_every=checkpoint_every,
                         start_steps=start_steps, device=device, progress=progress)
    targets = replica_targets(family)
    expert, expert_rule = pick_expert(log, expert_step)
    medium, medium_rule = pick_medium(log, targets, expert, medium_step)
    shutil.copyfile(bdir / medium["path"], bdir / "medium.pt")
    shutil.copyfile(bdir / expert["path"], bdir / "expert.pt")
    refs = measure_references(env_id, bdir / "expert.pt")
    atomic_write_json(bdir / "references.json", refs, indent=2)
    full = load_replay(bdir, env_id, seed, progress=progress)
    n = min(medium["step"], len(full["actions"]))
    replay = {k: v[:n] for k, v in full.items()}
    if not (replay["terminals"][-1] or replay["timeouts"][-1]):
        replay["timeouts"][-1] = True  # the replay is cut at the medium checkpoint: an episode cut
    pack = pack_replay(replay, env_seed=seed)
    np.savez_compressed(bdir / "medium_replay.npz", **pack)
    manifest = {
        "env": family, "env_id": env_id, "size": size,
        "behavior": {"seed": seed, "train_steps": log[-1]["step"], "checkpoint_every": checkpoint_every,
                     "settings": behaviour_settings(start_steps),
                     "wall_s": log[-1].get("wall_s"), "command": command,
                     "machine": f"{platform.machine()}, {platform.processor() or 'cpu'}, device {device}"},
        "medium": {"step": medium["step"], "return_mean": medium["return_mean"], "rule": medium_rule},
        "expert": {"step": expert["step"], "return_mean": expert["return_mean"], "rule": expert_rule},
        "rollout_seeds": {"random": seed, "medium": seed + 1, "expert": seed + 2},
        "medium_replay": {"file": "medium_replay.npz", "transitions": int(n),
                          "episodes": int(len(pack["episode_lengths"]))},
        "references": refs, "targets": targets,
        "versions": _versions(),
    }
    atomic_write_json(bdir / "manifest.json", manifest, indent=2)
    paths = {k: Path(dataset_path(k)) for k in KINDS}
    for kind in KINDS:
        make_kind(env_id, kind, paths[kind], bdir, progress=progress, size=size, paths=paths)
    return {"behavior_dir": str(bdir), "medium_checkpoint": medium, "final_checkpoint": log[-1],
            "expert_checkpoint": expert, "references": refs, "files": {k: str(v) for k, v in paths.items()},
            "manifest": manifest}


def ship(family: str, bdir: Path) -> Path:
    """Copy a made policy folder into ``datasets/policies/<env>/`` with a README saying how it was
    made; replicas of that env are then regenerated from it on every machine."""
    man = read_manifest(bdir)
    out = shipped_dir(family)
    out.mkdir(parents=True, exist_ok=True)
    for name in SHIPPED_FILES:
        shutil.copyfile(bdir / name, out / name)
    cards = {}
    for kind in KINDS:
        jpath = card_paths(get_task(f"{family}-{kind}-replica").path)[0]
        if jpath.exists():
            card = json.loads(jpath.read_text())
            if card.get("env_id") == man["env_id"]:  # cards of this folder's env (not another version's)
                cards[kind] = card
    (out / "README.md").write_text(policy_readme(man, json.loads((bdir / "checkpoints.json").read_text()), cards))
    return out


def policy_readme(man: dict, log: list[dict], cards: dict | None = None) -> str:
    b, m, e, r, t = man["behavior"], man["medium"], man["expert"], man["references"], man["targets"]
    wall = f"{b['wall_s'] / 60:.0f} min" if b.get("wall_s") else "unknown"
    curve = ", ".join(f"{c['step'] // 1000}k: {c['return_mean']:.0f}" for c in log)
    return f"""# Shipped behaviour policies: {man['env']} ({man['env_id']})

The files from which every `{man['env']}-*-replica` dataset is regenerated on first use, offline,
by D4RL's recipe, in D4RL's layout: {man['size']:,} transitions per rollout dataset, actions
sampled from the policy (as D4RL's were).

Made by `{b['command'] or 'bench data make'}`: this suite's SAC backbone with {b['settings']}; seed
{b['seed']}, {b['train_steps']:,} online steps, {wall} of wall-clock on {b['machine']} (one torch
thread, beside other work). Versions: {', '.join(f'{k} {v}' for k, v in man['versions'].items())}.

| file | what |
|---|---|
| `medium.pt` | checkpoint at step {m['step']:,} (5-episode return {m['return_mean']:.0f}): {m['rule']} |
| `expert.pt` | checkpoint at step {e['step']:,} (5-episode return {e['return_mean']:.0f}): {e['rule']} |
| `medium_replay.npz` | the replay buffer up to the medium checkpoint ({man['medium_replay']['transitions']:,} transitions, {man['medium_replay']['episodes']:,} episodes) as its actions, action log-probabilities and episode reset seeds; re-simulated in MuJoCo on use and checked against digests of the original observations and rewards |
| `references.json` | this env's own reference returns (10 deterministic episodes): uniform random {r['random_return_mean']:.1f} ± {r['random_return_std']:.1f}, expert policy {r['expert_return_mean']:.1f} ± {r['expert_return_std']:.1f} |
| `checkpoints.json` | every checkpoint's step and 5-episode deterministic return |
| `manifest.json` | all of the above, and the rollout seeds of each replica ({man['rollout_seeds']}) |

Targets (issue "Evidence"; D4RL's own levels are about {t['d4rl_medium_return']} for medium data and
{t['d4rl_expert_return']} for the expert): the expert policy returns at least {t['expert_min_return']}; the medium
data's mean episode return lies in {t['medium_data_return']}. The dataset cards
(`<replica>.card.json`, written beside each generated file) state whether each was met.

Learning curve (step: 5-episode deterministic return): {curve}.
""" + _measured(cards or {})


def _measured(cards: dict) -> str:
    if not cards:
        return ""
    lines = ["", "Measured on the replicas made from these files (their cards):", "",
             "| replica | transitions | episodes | mean episode return | policy's return (10 episodes) | target |",
             "|---|---|---|---|---|---|"]
    for _kind, c in cards.items():
        pol = f"{c['policy_return_mean']:.0f} ± {c['policy_return_std']:.0f}" if "policy_return_mean" in c else ""
        tgt = f"{c['target']}: {'met' if c['target_met'] else 'NOT met'}" if "target" in c else ""
        lines.append(f"| {c['name']} | {c['transitions']:,} | {c['episodes']:,} | {c['dataset_episode_return_mean']:.0f} | "
                     f"{pol} | {tgt} |")
    return "\n".join(lines) + "\n"


def expert_run_dir(family: str, seed: int) -> Path:
    """Where ``bench data expert`` trains by default: inside the env's shipped policy folder, so
    that its small resumable state is committed with the repository and a later sitting (on
    another machine) goes on from it."""
    return shipped_dir(family) / f"expert-run-seed{seed}"


def train_expert(family: str, env_id: str, train_steps: int, seed: int, out_dir: Path,
                 checkpoint_every: int = 10_000, device: str = "cpu", progress: bool = True,
                 command: str = "", start_steps: int = 5_000) -> dict:
    """Train (or resume) a separate behaviour SAC for the env's expert policy, D4RL's "trained to
    completion", keeping only the best and the latest actors. The medium and medium-replay
    replicas come from the shipped seed-0 run and are not touched. Returns a summary against the
    env's targets (``datasets/tasks.toml``)."""
    if seed < 0 or train_steps < 1 or checkpoint_every < 1 or start_steps < 0:
        raise ConfigError("--seed and --start-steps must be 0 or more, --train-steps and --checkpoint-every positive")
    if train_steps % checkpoint_every:
        raise ConfigError(f"--train-steps {train_steps:,} is not a multiple of --checkpoint-every {checkpoint_every:,}: "
                          f"a run that stops there would add a checkpoint off the grid of the others")
    info = out_dir / "run.json"
    log_path = out_dir / "checkpoints.json"
    trained = json.loads(log_path.read_text()) if log_path.exists() else []
    done = trained[-1]["step"] if trained else 0
    if done > train_steps:
        raise ConfigError(f"{out_dir}: trained to step {done:,} already; give --train-steps {done:,} or more (a run "
                          f"goes on, it is never cut back)")
    out_dir.mkdir(parents=True, exist_ok=True)
    if not info.exists():
        atomic_write_json(info, {
            "env": family, "env_id": env_id, "seed": seed, "checkpoint_every": checkpoint_every,
            "start_steps": start_steps,
            "purpose": "a separate behaviour SAC for the expert policy (D4RL: a policy trained to completion); "
                       "the medium and medium-replay replicas come from the shipped seed-0 run",
            "settings": behaviour_settings(start_steps), "command": command, "versions": _versions()},
            indent=2)
    else:
        old = json.loads(info.read_text())
        mine = (env_id, seed, checkpoint_every, start_steps)
        if (old.get("env_id"), old.get("seed"), old.get("checkpoint_every"), old.get("start_steps")) != mine:
            raise ConfigError(f"{info}: this folder trains {old.get('env_id')} seed {old.get('seed')} with a "
                              f"checkpoint every {old.get('checkpoint_every')} steps after {old.get('start_steps')} "
                              f"uniform start steps; it cannot go on as {env_id} seed {seed}, every "
                              f"{checkpoint_every}, after {start_steps} (give those, or another --dir)")
    log = train_behavior(env_id, out_dir, train_steps, seed=seed, checkpoint_every=checkpoint_every,
                         start_steps=start_steps, device=device, progress=progress,
                         keep_policies="best")
    targets = replica_targets(family) or {}
    best = max(log, key=lambda e: (e["return_mean"], e["step"]))
    return {"dir": out_dir, "log": log, "best": best, "final": log[-1], "targets": targets,
            "done": log[-1]["step"] >= train_steps}


def adopt_expert(family: str, run_dir: Path, pdir: Path, step: int | None = None, episodes: int = 10) -> dict:
    """Make the expert of ``bench data expert``'s run the env's expert policy in the policy folder
    ``pdir``: its kept actors (the best and the latest, or the one at ``step``) are evaluated over
    ``episodes`` deterministic episodes and the better one becomes ``expert.pt``. The manifest
    keeps the replaced expert (``expert_history``), and the medium policy's rule keeps the expert
    it was chosen against (``medium.expert_rule``), so that the medium, medium-replay and random
    replicas regenerate to the same bytes. The env's own reference returns (``references.json``)
    stay those of the first expert, so every replica and committed run of the env keeps one
    normaliser. The cached expert and medium-expert replicas are moved aside; ``bench data digests
    --env <env> --write`` then regenerates them and records their digests. Returns the pick."""
    man = read_manifest(pdir)
    if man.get("env") != family:
        raise ConfigError(f"{pdir}: the policy folder of {man.get('env')}, not of {family}")
    run = json.loads((run_dir / "run.json").read_text()) if (run_dir / "run.json").exists() else None
    if run is None or not (run_dir / "checkpoints.json").exists():
        raise ConfigError(f"{run_dir}: not a `bench data expert` folder (run.json and checkpoints.json)")
    if run["env_id"] != man["env_id"]:
        raise ConfigError(f"{run_dir}: an expert run of {run['env_id']}, not of {man['env_id']} ({pdir})")
    log = json.loads((run_dir / "checkpoints.json").read_text())
    kept = [e for e in log if not e.get("dropped") and (run_dir / e["path"]).is_file()]
    if step is not None:
        kept = [e for e in kept if e["step"] == step]
        if not kept:
            raise ConfigError(f"--step {step}: no kept actor at that step in {run_dir} (kept: "
                              f"{', '.join(str(e['step']) for e in log if not e.get('dropped'))})")
    if not kept:
        raise ConfigError(f"{run_dir}: no kept actor to adopt")
    scored = []
    for e in kept:
        agent, _ = load_actor(run_dir / e["path"])
        ev = evaluate(agent.act, man["env_id"], episodes)
        scored.append((ev["return_mean"], e["step"], e, ev))
    ret, _, pick, ev = max(scored, key=lambda x: (x[0], x[1]))
    result = {"pick": pick, "return_mean": ret, "scored": [(st, r) for r, st, _, _ in scored], "aside": [],
              "unchanged": man["expert"].get("run") == run_dir.name and man["expert"]["step"] == pick["step"]}
    if result["unchanged"]:
        return result
    others = "; ".join(f"step {st:,}: {r:.0f}" for r, st, _, _ in scored if st != pick["step"])
    rule = (f"a separate behaviour SAC ({run_dir.name}: seed {run['seed']}, {log[-1]['step']:,} steps), its checkpoint "
            f"at step {pick['step']:,}: the better of its kept actors over {episodes} deterministic episodes "
            f"({ret:.0f}{'; ' + others if others else ''})")
    man["medium"].setdefault("expert_rule", man["expert"]["rule"])
    man.setdefault("expert_history", []).append({**man["expert"], "replaced_by": f"{run_dir.name} step {pick['step']}"})
    man["expert"] = {"step": pick["step"], "return_mean": ret, "return_std": ev["return_std"], "episodes": episodes,
                     "rule": rule, "run": run_dir.name, "seed": run["seed"], "train_steps": log[-1]["step"]}
    first = man["expert_history"][0]
    note = (f"random: uniform actions; expert: the env's first expert policy (step {first['step']:,} of the seed "
            f"{man['behavior']['seed']} run), deterministic; fixed eval seeds. Kept when the expert was replaced, so "
            f"that every replica and run of this env is normalised alike")
    man["references"] = {**man["references"], "expert_policy": "expert_history[0]", "note": note}
    refs = json.loads((pdir / "references.json").read_text())
    atomic_write_json(pdir / "references.json", {**refs, "expert_policy": "expert_history[0]", "note": note}, indent=2)
    shutil.copyfile(run_dir / pick["path"], pdir / "expert.pt")
    man.get("replicas", {}).pop("expert", None)
    man.get("replicas", {}).pop("medium-expert", None)
    atomic_write_json(pdir / "manifest.json", man, indent=2)
    made_from = policy_dir(family)
    for kind in ("expert", "medium-expert"):
        path = get_task(f"{family}-{kind}-replica").path
        if path.exists() and made_from is not None and made_from.resolve() == pdir.resolve():
            to = path.with_name(path.name.removesuffix(".hdf5") + f".replaced-{file_sha256(path)[:8]}.hdf5")
            move_with_cards(path, to)
            result["aside"].append(str(to))
    return {**result, "rule": rule, "replicas_from": made_from}
