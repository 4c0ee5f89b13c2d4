"""The one score normaliser (D4RL, Fu et al. 2020): ``100 * (R - min) / (max - min)``, with the
reference returns of ``datasets/ref_scores.csv``; and the paper's final score."""

from __future__ import annotations

import csv
import functools

import numpy as np

from offline_rl_bench.data.registry import family_of
from offline_rl_bench.paths import DATASETS_DIR


@functools.cache
def ref_scores() -> dict[str, tuple[float, float]]:
    """env family -> (REF_MIN_SCORE, REF_MAX_SCORE), from D4RL's ``d4rl/infos.py``, kept in the one
    table ``datasets/ref_scores.csv``."""
    with open(DATASETS_DIR / "ref_scores.csv", newline="") as f:
        return {r["env"]: (float(r["ref_min_score"]), float(r["ref_max_score"])) for r in csv.DictReader(f)}


def ref_scores_for(env_id: str) -> tuple[float, float] | None:
    fam = family_of(env_id)
    return ref_scores().get(fam) if fam else None


#: PBRS paper sec. 5.2: "averaged over the final 10 evaluations".
FINAL_EVALS = 10


def normalize(returns, ref_min: float, ref_max: float):
    return 100.0 * (np.asarray(returns, dtype=np.float64) - ref_min) / (ref_max - ref_min)


def normalized_score(env_id: str, returns):
    """D4RL-normalised score(s) x 100 for ``env_id``'s family, or None if it has no references."""
    refs = ref_scores_for(env_id)
    return None if refs is None else normalize(returns, *refs)


def final_score(eval_scores) -> float:
    """Mean of the last 10 evaluation scores (fewer if the run had fewer). A missing or non-finite
    score (a diverged evaluation, stored as null) makes the result NaN: never a number."""
    s = list(eval_scores)[-FINAL_EVALS:]
    if not s or any(not isinstance(x, int | float) or not np.isfinite(x) for x in s):
        return float("nan")
    return float(np.mean(s))
