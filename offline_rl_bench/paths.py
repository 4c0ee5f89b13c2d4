"""Where the suite finds its data files and caches. One place, so every command agrees."""

from __future__ import annotations

import os
from pathlib import Path

#: The repository (or installed source) root: ``algorithms/`` and ``datasets/`` live here.
ROOT = Path(__file__).resolve().parent.parent
ALGORITHMS_DIR = ROOT / "algorithms"
DATASETS_DIR = ROOT / "datasets"

if not (ALGORITHMS_DIR.is_dir() and DATASETS_DIR.is_dir()):  # pragma: no cover - an install problem
    raise ImportError(
        f"offline-rl-bench reads its hyperparameters (algorithms/) and task registry (datasets/) from "
        f"its source checkout, and found none at {ROOT}. Install it editable from a clone: "
        f"`pip install -e .` (see README)."
    )


def d4rl_dir() -> Path:
    """D4RL's own convention: ``$D4RL_DATASET_DIR`` or ``~/.d4rl/datasets``."""
    return Path(os.environ.get("D4RL_DATASET_DIR", "~/.d4rl/datasets")).expanduser()


def minari_dir() -> Path:
    """Minari's convention: ``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``."""
    return Path(os.environ.get("MINARI_DATASETS_PATH", "~/.minari/datasets")).expanduser()


def cache_dir() -> Path:
    """Where the suite writes the datasets it generates itself (replicas)."""
    base = os.environ.get("OFFLINE_RL_BENCH_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME", "~/.cache"), "offline-rl-bench"
    )
    return Path(base).expanduser()
