"""Behaviour-policy folders for the replicas: shipped in ``datasets/policies/<env>/`` (small
files, so every replica can be regenerated offline) or made by ``bench data make`` under the
cache. A folder is usable when it holds ``manifest.json``; a shipped one wins, so every machine
regenerates the same data.

A folder holds ``medium.pt`` and ``expert.pt`` (actor checkpoints), ``medium_replay.npz`` (the
replay up to the medium checkpoint as actions and episode seeds, re-simulated on use),
``references.json`` (the env's measured random and expert returns), ``checkpoints.json`` (every
checkpoint's evaluation) and ``manifest.json`` (how it was made and how to regenerate each
replica: rollout seeds, size, the rules that chose medium and expert).
"""

from __future__ import annotations

import json
from pathlib import Path

from offline_rl_bench.errors import DatasetError
from offline_rl_bench.paths import DATASETS_DIR, cache_dir

#: The files a policy folder ships (``bench data ship``).
SHIPPED_FILES = ("manifest.json", "references.json", "checkpoints.json", "medium.pt", "expert.pt",
                 "medium_replay.npz")


def shipped_dir(env: str) -> Path:
    return DATASETS_DIR / "policies" / env


def made_dir(env: str, seed: int = 0) -> Path:
    return cache_dir() / "behavior" / f"{env}_seed{seed}"


def policy_dir(env: str) -> Path | None:
    """The folder the env's replicas are made from: the shipped one, else the most recently made
    one in the cache; None if there is neither."""
    if (shipped_dir(env) / "manifest.json").exists():
        return shipped_dir(env)
    made = sorted((cache_dir() / "behavior").glob(f"{env}_seed*/manifest.json"), key=lambda p: p.stat().st_mtime)
    return made[-1].parent if made else None


def read_manifest(pdir: Path) -> dict:
    path = pdir / "manifest.json"
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DatasetError(f"{path}: cannot read the behaviour-policy manifest: {e}") from None


def how_made(env: str, dataset: str) -> str:
    """For `bench list`: how a missing replica file would be made."""
    if dataset == "random":
        return "no: made on use"
    pdir = policy_dir(env)
    if pdir is None:
        return "no: bench data make"
    return "no: made on use (shipped policies)" if pdir == shipped_dir(env) else "no: made on use (cached policies)"


def reference_attrs(env: str) -> dict:
    """The replica's own reference returns (random and expert policy, measured on the same env)."""
    pdir = policy_dir(env)
    if pdir is None or not (pdir / "references.json").exists():
        return {}
    r = json.loads((pdir / "references.json").read_text())
    return {"ref_random_return": r["random_return_mean"], "ref_expert_return": r["expert_return_mean"]}
