"""bf16 against fp32 on real training: CQL, PBRS and TD3+BC from the same seed in both precisions
on hopper-medium-replica (cpu preset, 3k steps, evaluation every 250), curves side by side.

    python tests/benchmarks/precision_curves.py [--run]

``--run`` trains the six runs first (about 20 minutes on one core of this CPU); without it the
committed records in ``reports/precision/`` are plotted. Writes ``reports/precision/curves.png``
(and .pdf) and prints final scores and update rates.

    python tests/benchmarks/precision_curves.py --seeds [--algo cql]

compares whole cpu-preset runs over seeds instead: the bf16 runs of ``reports/precision/cpu-bf16/runs``
(made by ``bench sweep --preset cpu --algo cql --task hopper-medium-replica --seeds 0,1,2
--precision bf16 --compile --runs-dir reports/precision/cpu-bf16/runs --jobs 2``, and ``--seeds 3,4``
for CQL) against the fp32 runs of the same algorithm, task and seeds in ``reports/cpu-hopper/runs-float32-replica``
and ``reports/precision/cpu-fp32/runs`` (:data:`FP32_ROOTS`): final scores per seed, mean ±
std, the difference of the means with a 95% bootstrap interval over seeds, P(bf16 > fp32), update
rates; writes ``reports/precision/seeds-<algo>.md`` and ``.png``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

OUT = Path("reports/precision")
#: fp32 runs compared with --seeds: the cpu-hopper grid's seeds 0-2 and the extra seeds (3, 4) run
#: for the comparison (``bench sweep --preset cpu --algo cql --task hopper-medium-replica --seeds 3,4
#: --runs-dir reports/precision/cpu-fp32/runs --jobs 2``)
FP32_ROOTS = (Path("reports/cpu-hopper/runs-float32-replica"), OUT / "cpu-fp32" / "runs")
ALGOS = ("td3bc", "cql", "pbrs")


def run() -> None:
    for prec in ("fp32", "bf16"):
        subprocess.run([sys.executable, "-m", "offline_rl_bench.cli", "run", "--algo", ",".join(ALGOS), "--task",
                        "hopper-medium-replica", "--seeds", "0", "--preset", "cpu", "--steps", "3000", "--eval-every",
                        "250", "--set", "pbrs.pretrain_steps=2000", "--set", "pbrs.bc_warmup_steps=200", "--precision",
                        prec, "--threads", "1", "--runs-dir", str(OUT / f"runs-{prec}")], check=True,
                       env={**os.environ, "OMP_NUM_THREADS": "1"})


def _score_axes(ax, title: str) -> None:
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("gradient steps")
    ax.set_ylabel("D4RL-normalised score")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)


def _flag(values: set) -> str:
    return "mixed" if len(values) > 1 else ("yes" if values.pop() else "no")


def seeds_report(algo: str, bf16_root: Path, task: str = "hopper-medium-replica") -> int:
    """bf16 against fp32 over whole cpu-preset runs of several seeds (see the module docstring).
    ``bf16_root``: the bf16 runs (``reports/precision/<name>/runs``); the report is
    ``seeds-<algo>.md`` for ``cpu-bf16``, ``seeds-<algo>-<name minus cpu->.md`` otherwise."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from offline_rl_bench.records import recorded_precision
    from offline_rl_bench.report import stats
    from offline_rl_bench.report.runs import load_runs

    def runs(roots: list[Path], prec: str) -> dict:
        got = {}
        for r in load_runs([p for p in roots if p.is_dir()]):
            if r.algo == algo and r.task == task and r.status == "complete" and r.config.get("precision", "fp32") == prec:
                if r.seed in got:
                    raise SystemExit(f"seed {r.seed} of {prec} {algo} twice: {got[r.seed].path} and {r.path}")
                got[r.seed] = r
        if not got:
            raise SystemExit(f"no complete {prec} {algo} runs on {task} under {', '.join(map(str, roots))}")
        return got

    # fp32: the grid's seeds (reports/cpu-hopper) and any further seeds run for this comparison
    fp32_roots = [p for p in FP32_ROOTS if p.is_dir()]
    bf16, fp32 = runs([bf16_root], "bf16"), runs(fp32_roots, "fp32")
    name = bf16_root.parent.name
    stem = f"seeds-{algo}" + ("" if name == "cpu-bf16" else "-" + name.removeprefix("cpu-"))
    details = {recorded_precision(r.config)["precision_detail"] for r in bf16.values()}
    if len(details) != 1:
        raise SystemExit(f"{bf16_root}: bf16 runs of different precision schemes: {sorted(details)}")
    detail = details.pop()
    seeds = sorted(set(bf16) & set(fp32))
    if not seeds:
        raise SystemExit(f"no seed has both a bf16 and an fp32 run ({sorted(bf16)} / {sorted(fp32)})")
    ref = fp32[seeds[0]]
    for r in (*bf16.values(), *fp32.values()):  # the same protocol apart from the precision
        diff = [k for k in ("steps", "preset", "hparams", "dataset_sha256", "eval_every", "eval_episodes")
                if r.config.get(k) != ref.config.get(k)]
        if diff:
            raise SystemExit(f"{r.path}: made with other settings than {ref.path}: {diff}")
    final = {p: {s: d[s].final() for s in seeds} for p, d in (("fp32", fp32), ("bf16", bf16))}

    def rate(r):
        main = [t for t in r.train if t.get("phase") == "main" and t.get("update_steps_per_s")]
        return main[-1]["update_steps_per_s"] if main else float("nan")

    rates = {p: [rate(d[s]) for s in seeds] for p, d in (("fp32", fp32), ("bf16", bf16))}
    x, y = {task: np.array(list(final["bf16"].values()))}, {task: np.array(list(final["fp32"].values()))}
    d, lo, hi = stats.stratified_bootstrap_ci(lambda a, b: stats.mean(a) - stats.mean(b), x, y)
    p_imp = stats.probability_of_improvement(x, y)
    lines = [f"# bf16 against fp32: {algo}, {task}, cpu preset, {len(seeds)} seeds", "",
             "Made by `python tests/benchmarks/precision_curves.py --seeds --algo " + algo
             + ("" if name == "cpu-bf16" else f" --bf16-runs {bf16_root}") + "` from the runs in "
             f"`{bf16_root}` (bf16) and " + " and ".join(f"`{p}`" for p in fp32_roots) + " (fp32): the same preset, "
             "steps, settings and seeds; `--precision` differs (and `--compile` where said below). Final score: the mean of the last 10 "
             "evaluations. Update rates: the last main-phase train record's `update_steps_per_s` (one torch "
             "thread, 2-4 runs sharing the 2 cores, so they compare loosely).", "",
             f"bf16 here: {detail}. `--compile` (the same arithmetic, fused kernels): bf16 runs "
             f"{_flag({r.config.get('compile', False) for r in bf16.values()})}, fp32 runs "
             f"{_flag({r.config.get('compile', False) for r in fp32.values()})}.", "",
             "| precision | " + " | ".join(f"seed {s}" for s in seeds) + " | mean ± std | update steps/s (mean) |",
             "|---" * (len(seeds) + 3) + "|"]
    for p in ("fp32", "bf16"):
        v = np.array(list(final[p].values()))
        lines.append(f"| {p} | " + " | ".join(f"{final[p][s]:.1f}" for s in seeds)
                     + f" | {v.mean():.1f} ± {v.std():.1f} | {np.mean(rates[p]):.1f} |")
    lines += ["", f"bf16 - fp32, difference of the means: {d:+.1f}, 95% bootstrap interval over seeds "
              f"[{lo:+.1f}, {hi:+.1f}]; P(bf16 > fp32) = {p_imp:.2f}."]
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / f"{stem}.md").write_text("\n".join(lines) + "\n")
    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    for p, color, runs_ in (("fp32", "C0", fp32), ("bf16", "C3", bf16)):
        for i, s in enumerate(seeds):
            r = runs_[s]
            ax.plot([e["step"] for e in r.evals], r.scores(), color=color, alpha=0.6, lw=1,
                    label=f"{p} (seeds {', '.join(map(str, seeds))})" if i == 0 else None)
    _score_axes(ax, f"{algo}, {task}: bf16 vs fp32, cpu preset")
    fig.tight_layout()
    fig.savefig(OUT / f"{stem}.png", dpi=150)
    print("\n".join(lines))
    return 0


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--run", action="store_true")
    p.add_argument("--seeds", action="store_true", help="compare whole cpu-preset runs over seeds (docstring)")
    p.add_argument("--algo", default="cql")
    p.add_argument("--bf16-runs", type=Path, default=OUT / "cpu-bf16" / "runs",
                   help="the bf16 runs to compare with --seeds (default: reports/precision/cpu-bf16/runs)")
    a = p.parse_args()
    if a.seeds:
        return seeds_report(a.algo, a.bf16_runs)
    if a.run:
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
        _score_axes(ax, f"{algo}, hopper-medium-replica, seed 0 (cpu preset)")
    fig.tight_layout()
    fig.savefig(OUT / "curves.png", dpi=300)
    fig.savefig(OUT / "curves.pdf")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
