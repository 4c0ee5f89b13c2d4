"""Behaviour policies for the replicas: shipped in ``datasets/policies/<env>/`` (small actor
checkpoints, so the default dataset can be regenerated offline) or made by ``bench data make``
under the cache. Shipped ones win, so every machine regenerates the same default data."""

from __future__ import annotations

import json
from pathlib import Path

from offline_rl_bench.paths import DATASETS_DIR, cache_dir


def shipped_dir(env: str) -> Path:
    return DATASETS_DIR / "policies" / env


def made_dir(env: str, seed: int = 0) -> Path:
    return cache_dir() / "behavior" / f"{env}_seed{seed}"


def find_policies(env: str) -> dict[str, Path]:
    out: dict[str, Path] = {}
    for d in (made_dir(env), shipped_dir(env)):  # later wins: shipped
        for kind in ("medium", "expert"):
            p = d / f"{kind}.pt"
            if p.exists():
                out[kind] = p
    return out


def reference_attrs(env: str) -> dict:
    """The replica's own reference returns (random and expert policy, measured on the same env)."""
    for d in (shipped_dir(env), made_dir(env)):
        p = d / "references.json"
        if p.exists():
            r = json.loads(p.read_text())
            return {"ref_random_return": r["random_return_mean"], "ref_expert_return": r["expert_return_mean"]}
    return {}
