"""Run records without torch: reading ``metrics.jsonl`` and a finished run folder's result. The
runner writes them; ``bench report``, ``bench run --jobs`` and the tests read them here."""

from __future__ import annotations

import json
import math
from pathlib import Path

from offline_rl_bench.eval.scores import final_score


def run_folder(runs_dir: str | Path, task: str, algo: str, label: str, seed: int) -> Path:
    """``<runs_dir>/<task>/<algo or label>/seed<k>``; a sweep member's label ``pbrs c=0.3`` gives
    the folder ``pbrs-c0.3``."""
    folder = label.replace(" ", "-").replace("=", "") if label else algo
    return Path(runs_dir) / task / folder / f"seed{seed}"


def read_records(path: Path) -> list[dict]:
    if not path.exists():
        return []
    out = []
    with open(path) as f:
        for line in f:
            line = line.strip()
            if line:
                try:
                    out.append(json.loads(line))
                except json.JSONDecodeError:
                    break  # a line cut by a crash: everything after it is dropped on resume
    return out


def jsonable(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None if math.isnan(v) else str(v)
    return v


def folder_result(out: Path, config: dict | None = None) -> dict:
    """The summary row of one run folder: final score (mean of the last 10 evaluations), return,
    own-reference score, steps evaluated."""
    config = config if config is not None else json.loads((Path(out) / "config.json").read_text())
    evals = [r for r in read_records(Path(out) / "metrics.jsonl") if r.get("type") == "eval"]
    score_key = "score_mean" if evals and evals[-1].get("score_mean") is not None else "return_mean"
    return {
        "algo": config.get("label") or config["algo"], "task": config["task"], "seed": config["seed"],
        "steps": evals[-1]["step"] if evals else 0,
        "final_score": final_score([e[score_key] for e in evals]) if evals else float("nan"),
        "final_return": final_score([e["return_mean"] for e in evals]) if evals else float("nan"),
        "normalized": score_key == "score_mean",
        "final_score_own": final_score([e["score_own_mean"] for e in evals])
        if evals and "score_own_mean" in evals[-1] else None,
        "kind": config.get("dataset_kind", ""),
        "out": str(out),
    }
