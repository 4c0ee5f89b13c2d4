"""The table ``bench run`` prints at the end: final score per (task, algorithm), mean ± std over
seeds, where a seed's score is the mean of its last 10 evaluations (PBRS paper sec. 5.2)."""

from __future__ import annotations

import sys
from collections import defaultdict

import numpy as np
from rich.console import Console
from rich.table import Table


def aggregate(results: list[dict]) -> list[dict]:
    groups: dict = defaultdict(list)
    for r in results:
        groups[(r["task"], r["algo"])].append(r)
    rows = []
    for (task, algo), rs in groups.items():
        s = np.array([r["final_score"] for r in rs], dtype=float)
        ret = np.array([r["final_return"] for r in rs], dtype=float)
        rows.append({
            "task": task, "algo": algo, "seeds": len(rs), "steps": min(r["steps"] for r in rs),
            "score_mean": float(s.mean()), "score_std": float(s.std()),
            "return_mean": float(ret.mean()), "return_std": float(ret.std()),
            "normalized": all(r["normalized"] for r in rs),
        })
    return rows


def print_summary(results: list[dict], protocol, console: Console | None = None) -> list[dict]:
    rows = aggregate(results)
    t = Table(title="final D4RL-normalised scores (x100): mean ± std over seeds of each seed's mean of its last 10 evaluations")
    t.add_column("task", no_wrap=True)
    t.add_column("algo", no_wrap=True)
    for col in ("seeds", "steps", "score", "return"):
        t.add_column(col, justify="right", no_wrap=True)
    for r in rows:
        score = f"{r['score_mean']:.1f} ± {r['score_std']:.1f}" if r["normalized"] else "n/a (no reference scores)"
        steps = f"{r['steps']:,}" + (" *" if r["steps"] < 1_000_000 else "")
        t.add_row(r["task"], r["algo"], str(r["seeds"]), steps, score, f"{r['return_mean']:.1f} ± {r['return_std']:.1f}")
    console = console or Console(width=None if sys.stdout.isatty() else 120)
    console.print(t)
    if any(r["steps"] < 1_000_000 for r in rows):
        console.print("* fewer steps than the paper's protocol (1M): not comparable to published scores")
    return rows
