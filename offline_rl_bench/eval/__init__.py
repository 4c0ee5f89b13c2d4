"""Evaluation: deterministic rollouts in gymnasium vector envs and D4RL-normalised scores."""

from offline_rl_bench.eval.evaluate import evaluate, run_eval_seed
from offline_rl_bench.eval.scores import final_score, normalized_score

__all__ = ["evaluate", "run_eval_seed", "normalized_score", "final_score"]
