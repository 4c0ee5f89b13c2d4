"""Reading run folders (``config.json`` + ``metrics.jsonl``) for reports."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from offline_rl_bench.eval.scores import FINAL_EVALS
from offline_rl_bench.records import read_records

#: The paper's protocol: a cell with fewer steps is marked.
PAPER_STEPS = 1_000_000


@dataclass
class RunData:
    path: Path
    algo: str  # column label (the algorithm, or e.g. "pbrs c=0.3" for a sweep)
    task: str
    seed: int
    config: dict
    evals: list[dict] = field(default_factory=list)
    train: list[dict] = field(default_factory=list)

    @property
    def target_steps(self) -> int:
        return int(self.config.get("steps", 0))

    @property
    def steps_done(self) -> int:
        return self.evals[-1]["step"] if self.evals else 0

    @property
    def kind(self) -> str:
        return self.config.get("dataset_kind", "")

    @property
    def preset(self) -> str:
        return self.config.get("preset", "") or "custom"

    @property
    def diverged(self) -> bool:
        def bad(x):
            return x is None or (isinstance(x, float) and not math.isfinite(x)) or x in ("inf", "-inf")

        if any(bad(e.get("return_mean")) for e in self.evals):
            return True
        return any(any(isinstance(v, float) and not math.isfinite(v) or v is None
                       for k, v in r.items() if "/" in k) for r in self.train[-3:])

    @property
    def status(self) -> str:
        if self.diverged:
            return "diverged"
        if not self.evals:
            return "no evaluations"
        return "complete" if self.steps_done >= self.target_steps else "running"

    def scores(self, key: str = "score_mean") -> list[float]:
        return [e[key] for e in self.evals if e.get(key) is not None]

    def final(self, key: str = "score_mean") -> float | None:
        s = self.scores(key)
        return float(np.mean(s[-FINAL_EVALS:])) if s else None


def protocol_label(runs: list[RunData]) -> str:
    """``cpu preset, 30,000 steps, 3 seeds``: what every figure and table built from these runs
    says about the protocol they followed."""
    presets = sorted({r.preset for r in runs})
    steps = sorted({r.target_steps for r in runs})
    seeds = sorted({len({x.seed for x in runs if (x.task, x.algo) == (r.task, r.algo)}) for r in runs})
    p = "/".join(presets) + (" preset" if len(presets) == 1 else " presets")
    st = "/".join(f"{s:,}" for s in steps) + " steps"
    se = "/".join(map(str, seeds)) + (" seed" if seeds == [1] else " seeds")
    return f"{p}, {st}, {se}"


def load_runs(roots: list[str | Path]) -> list[RunData]:
    out = []
    for root in roots:
        for cfg_path in sorted(Path(root).rglob("config.json")):
            cfg = json.loads(cfg_path.read_text())
            if "algo" not in cfg or "task" not in cfg:
                continue
            recs = read_records(cfg_path.parent / "metrics.jsonl")
            out.append(RunData(cfg_path.parent, cfg.get("label") or cfg["algo"], cfg["task"], int(cfg.get("seed", 0)),
                               cfg, [r for r in recs if r.get("type") == "eval"],
                               [r for r in recs if r.get("type") == "train"]))
    return out
