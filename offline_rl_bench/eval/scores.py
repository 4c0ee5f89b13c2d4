"""The one score normaliser (D4RL, Fu et al. 2020): ``100 * (R - min) / (max - min)``, with the
reference returns of ``datasets/ref_scores.csv``; and the paper's final score."""

from __future__ import annotations

import numpy as np

from offline_rl_bench.data.registry import ref_scores_for

#: PBRS paper sec. 5.2: "averaged over the final 10 evaluations".
FINAL_EVALS = 10


def normalize(returns, ref_min: float, ref_max: float):
    return 100.0 * (np.asarray(returns, dtype=np.float64) - ref_min) / (ref_max - ref_min)


def normalized_score(env_id: str, returns):
    """D4RL-normalised score(s) x 100 for ``env_id``'s family, or None if it has no references."""
    refs = ref_scores_for(env_id)
    return None if refs is None else normalize(returns, *refs)


def final_score(eval_scores) -> float:
    """Mean of the last 10 evaluation scores (fewer if the run had fewer)."""
    s = list(eval_scores)[-FINAL_EVALS:]
    return float(np.mean(s)) if s else float("nan")
