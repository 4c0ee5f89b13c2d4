"""bf16 against fp32 on real training: CQL, PBRS and TD3+BC from the same seed in both precisions
on hopper-medium-replica (cpu preset, 3k steps, evaluation every 250), curves side by side.

    python tests/benchmarks/precision_curves.py [--run]

``--run`` trains the six runs first (about 20 minutes on one core of this CPU); without it the
committed records in ``reports/precision/`` are plotted. Writes ``reports/precision/curves.png``
(and .pdf) and prints final scores and update rates.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

OUT = Path("reports/precision")
ALGOS = ("td3bc", "cql", "pbrs")


def run() -> None:
    for prec in ("fp32", "bf16"):
        subprocess.run([sys.executable, "-m", "offline_rl_bench.cli", "run", "--algo", ",".join(ALGOS), "--task",
                        "hopper-medium-replica", "--seeds", "0", "--preset", "cpu", "--steps", "3000", "--eval-every",
                        "250", "--set", "pbrs.pretrain_steps=2000", "--set", "pbrs.bc_warmup_steps=200", "--precision",
                        prec, "--threads", "1", "--runs-dir", str(OUT / f"runs-{prec}")], check=True,
                       env={**os.environ, "OMP_NUM_THREADS": "1"})


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--run", action="store_true")
    if p.parse_args().run:
        run()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from offline_rl_bench.report.runs import load_runs

    fig, axes = plt.subplots(1, len(ALGOS), figsize=(5 * len(ALGOS), 3.6))
    lines = ["| algorithm | precision | final (mean of last 4 evaluations) | update steps/s |", "|---|---|---|---|"]
    for ax, algo in zip(axes, ALGOS, strict=True):
        for prec, color in (("fp32", "C0"), ("bf16", "C3")):
            r = next(x for x in load_runs([OUT / f"runs-{prec}"]) if x.algo == algo)
            steps, scores = zip(*[(e["step"], e["score_mean"]) for e in r.evals], strict=True)
            rate = [t for t in r.train if t.get("phase") == "main"][-1]["update_steps_per_s"]
            ax.plot(steps, scores, color=color, marker="o", ms=3, label=f"{prec} ({rate:.0f} steps/s)")
            lines.append(f"| {algo} | {prec} | {np.mean(scores[-4:]):.1f} | {rate:.1f} |")
        ax.set_title(f"{algo}, hopper-medium-replica, seed 0 (cpu preset)", fontsize=10)
        ax.set_xlabel("gradient steps")
        ax.set_ylabel("D4RL-normalised score")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(OUT / "curves.png", dpi=300)
    fig.savefig(OUT / "curves.pdf")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
