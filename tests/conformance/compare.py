"""Conformance run: the suite's TD3+BC, IQL and CQL against d3rlpy's on the same replica, with
matched settings, 3 seeds each (``tox -e conformance``; README "Conformance"). Not in CI: about
two hours on 2 CPU cores.

    python tests/conformance/compare.py --d3rlpy-python PATH/TO/d3rlpy-venv/bin/python

Writes ``reports/conformance/``: ``curves.png`` (both libraries' learning curves overlaid),
``results.md`` (final scores and update rates side by side, the settings, what could not be
matched), ``d3rlpy/*.json`` and the suite's run records under ``runs/``. Both sides run one
process at a time with one torch thread.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

OUT = Path("reports/conformance")
TASK = "hopper-medium-replica"
STEPS, EVAL_EVERY, EPISODES = 10_000, 500, 10
SEEDS = (0, 1, 2)

#: The suite's settings for each algorithm (bench run flags) and the same settings for d3rlpy.
#: CQL: the cpu preset's (2x256, 3 actions per set, lr 3e-4); IQL: the stochastic actor and
#: tau 5e-3 (d3rlpy has no deterministic IQL actor, which CORL uses on hopper-medium).
MATCH = {
    "td3bc": {"suite": [], "d3rlpy": ["--hidden", "256,256"]},
    "iql": {"suite": ["--set", "iql.deterministic_actor=false", "--set", "iql.tau=0.005"],
            "d3rlpy": ["--hidden", "256,256", "--tau", "0.005"]},
    "cql": {"suite": ["--preset", "cpu"],
            "d3rlpy": ["--hidden", "256,256", "--n-actions", "3", "--actor-lr", "3e-4", "--alpha-lr", "3e-4",
                       "--cql-alpha", "10"]},
}
UNMATCHED = [
    "CQL actor: the suite uses CORL's parameterisation (trainable log-std offset starting at -1, last layer "
    "Xavier gain 1e-2); d3rlpy's NormalPolicy has a plain log-std head clamped to [-20, 2].",
    "All three: the suite computes each step's losses from the same pre-step parameters and takes one backward "
    "pass (README, The design); d3rlpy steps critic and actor in sequence.",
    "IQL: d3rlpy's policy has a state-dependent log-std unless use_std_parameter; the suite's is "
    "state-independent (CORL's). d3rlpy's cosine schedule runs over its own step count (the same 10k).",
    "Evaluation: the suite runs its episodes in a vector env, d3rlpy's side one after another; the start states "
    "are the same (seeded 10,000 + 1,000 x seed + i).",
]


def suite_run(algo: str, seed: int) -> Path:
    cmd = [sys.executable, "-m", "offline_rl_bench.cli", "run", "--algo", algo, "--task", TASK, "--seeds", str(seed),
           "--steps", str(STEPS), "--eval-every", str(EVAL_EVERY), "--eval-episodes", str(EPISODES),
           "--runs-dir", str(OUT / "runs"), "--threads", "1", "--no-progress", *MATCH[algo]["suite"]]
    subprocess.run(cmd, check=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    return OUT / "runs" / TASK / algo / f"seed{seed}"


def d3rlpy_run(py: str, algo: str, seed: int, dataset: str, reward_scale: float) -> Path:
    out = OUT / "d3rlpy" / f"{algo}_seed{seed}.json"
    if out.exists():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = [py, str(Path(__file__).with_name("d3rlpy_side.py")), "--dataset", dataset, "--algo", algo,
           "--seed", str(seed), "--steps", str(STEPS), "--eval-every", str(EVAL_EVERY),
           "--eval-episodes", str(EPISODES), "--reward-scale", str(reward_scale), "--out", str(out),
           *MATCH[algo]["d3rlpy"]]
    subprocess.run(cmd, check=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    return out


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--d3rlpy-python", required=True, help="python of an environment with d3rlpy 2.8.1")
    p.add_argument("--algos", default="td3bc,iql,cql")
    a = p.parse_args()
    from offline_rl_bench.data.registry import get_task
    from offline_rl_bench.records import read_records
    from offline_rl_bench.replicas import load_task

    task = get_task(TASK)
    load_task(task)  # make the replica if it is not there yet
    rows, curves = [], {}
    for algo in a.algos.split(","):
        suite, lib, rate_s, rate_d, scale = [], [], [], [], 1.0
        for seed in SEEDS:
            folder = suite_run(algo, seed)
            scale = json.loads((folder / "transforms.json").read_text())["reward_transform"]["scale"]
            recs = read_records(folder / "metrics.jsonl")
            ev = [(r["step"], r["score_mean"]) for r in recs if r["type"] == "eval"]
            tr = [r for r in recs if r["type"] == "train" and r.get("phase") == "main"]
            rate_s.append(tr[-1]["update_steps_per_s"])
            suite.append(ev)
            d = json.loads(d3rlpy_run(a.d3rlpy_python, algo, seed, str(task.path), scale).read_text())
            lib.append([(c["step"], c["score_mean"]) for c in d["curve"]])
            rate_d.append(d["steps_per_s"])
        curves[algo] = (suite, lib)
        fin = lambda runs: np.array([np.mean([s for _, s in r[-10:]]) for r in runs])  # noqa: E731
        fs, fd = fin(suite), fin(lib)
        rows.append((algo, fs, fd, np.mean(rate_s), np.mean(rate_d)))
    _plot(curves)
    _write(rows)
    return 0


def _plot(curves) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(curves), figsize=(5 * len(curves), 3.8), squeeze=False)
    for ax, (algo, (suite, lib)) in zip(axes[0], curves.items(), strict=True):
        for runs, name, color in ((suite, "offline-rl-bench", "C0"), (lib, "d3rlpy 2.8.1", "C3")):
            for i, r in enumerate(runs):
                x, y = zip(*r, strict=True)
                ax.plot(x, y, color=color, alpha=0.8, lw=1, label=name if i == 0 else None)
        ax.set_title(f"{algo} on {TASK}, {len(SEEDS)} seeds each", fontsize=10)
        ax.set_xlabel("gradient steps")
        ax.set_ylabel("D4RL-normalised score")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    OUT.mkdir(parents=True, exist_ok=True)
    fig.savefig(OUT / "curves.png", dpi=150)
    fig.savefig(OUT / "curves.pdf")
    plt.close(fig)


def _welch(a: np.ndarray, b: np.ndarray) -> float:
    se = np.sqrt(a.var(ddof=1) / len(a) + b.var(ddof=1) / len(b))
    return float((a.mean() - b.mean()) / se) if se > 0 else float("nan")


def _write(rows) -> None:
    lines = [f"# Conformance: offline-rl-bench against d3rlpy 2.8.1 on {TASK}", "",
             "Made by `tox -e conformance`, i.e. `python tests/conformance/compare.py --d3rlpy-python "
             "D3RLPY_VENV/bin/python` with d3rlpy 2.8.1, torch 2.13.0 and gymnasium[mujoco] 1.0.0 in that venv; "
             "a rerun re-reads finished runs on both sides (delete `d3rlpy/` and `runs/` to redo them).", "",
             f"{STEPS:,} gradient steps, evaluation every {EVAL_EVERY} steps with {EPISODES} episodes (the same "
             f"start states on both sides), {len(SEEDS)} seeds each; final score = mean of the last 10 evaluations "
             "(D4RL-normalised); ± is the std over seeds (ddof 0, as the suite's tables). The difference's t is "
             "Welch's (sample stds): |t| below about 2.8 (4 degrees of freedom, 5%) is no evidence of a difference "
             "at 3 seeds. Update rates exclude evaluation; one torch thread, one process of this script at a time, "
             "but the runs shared the 2 cores with 2-3 other 1-thread training processes (the suite's table runs and "
             "behaviour SAC): the two columns compare with each other, not with DESIGN.md's quiet-machine rates.", "",
             "| algorithm | suite final (per seed) | d3rlpy final (per seed) | difference of means (Welch t) | "
             "suite steps/s | d3rlpy steps/s |", "|---|---|---|---|---|---|"]
    for algo, fs, fd, rs, rd in rows:
        lines.append(f"| {algo} | {fs.mean():.1f} ± {fs.std():.1f} ({', '.join(f'{x:.1f}' for x in fs)}) | "
                     f"{fd.mean():.1f} ± {fd.std():.1f} ({', '.join(f'{x:.1f}' for x in fd)}) | "
                     f"{fs.mean() - fd.mean():+.1f} ({_welch(fs, fd):+.2f}) | {rs:.1f} | {rd:.1f} |")
    lines += ["", "Settings matched (the suite's flags and d3rlpy's arguments are in `tests/conformance/compare.py`, "
              "MATCH): network sizes, learning rates, batch 256, discount 0.99, target rate, TD3+BC alpha 2.5 with "
              "smoothing 0.2 / 0.5 and actor every 2 steps, IQL expectile 0.7, beta 3, weight clip 100 and a cosine "
              "actor schedule, CQL weight 10 fixed (d3rlpy's alpha_learning_rate = 0), 3 + 3 + 3 sampled actions, "
              "no entropy in the backup; states standardised with std + 1e-3 on both sides; rewards scaled by the "
              "suite's factor (1000 / return range on hopper-medium, given to d3rlpy's MultiplyRewardScaler).", "",
              "Not matched:", "", *[f"- {u}" for u in UNMATCHED], ""]
    (OUT / "results.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    sys.exit(main())
