"""Collects the benchmark rates and prints the ratios and GFLOP/s at the end of the session."""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch

from offline_rl_bench.stack import cpu, cpu_label, native_bf16
from tests.benchmarks._results import RESULTS

THREADS = int(os.environ.get("BENCH_THREADS", str(os.cpu_count() or 1)))
torch.set_num_threads(THREADS)


def record(name: str, benchmark, flops_per_step: float | None = None) -> None:
    # The median, not the mean: on a shared 2-core VM single rounds can stall for milliseconds.
    median = benchmark.stats.stats.median
    RESULTS[name] = {"steps_per_s": 1.0 / median, "flops_per_step": flops_per_step}


def pytest_terminal_summary(terminalreporter):
    if not RESULTS:
        return
    w = terminalreporter.write_line
    peak = RESULTS.get("peak_matmul", {}).get("gflops")
    w("")
    # every figure below holds for this CPU only (bf16 and kernel choices differ by CPU): name it first
    w(f"offline-rl-bench update throughput on {cpu_label()} (torch {torch.__version__}, {THREADS} thread(s); "
      f"native bf16 matmul: {'yes' if native_bf16() else 'no, emulated'})")
    for name, r in RESULTS.items():
        if name == "peak_matmul" or name.startswith(("paired_", "bound_")):
            continue
        line = f"  {name:<28} {r['steps_per_s']:8.1f} steps/s (median round)"
        if r.get("flops_per_step"):
            gf = r["flops_per_step"] * r["steps_per_s"] / 1e9
            line += f"  {gf:6.1f} GFLOP/s" + (f" ({100 * gf / peak:4.1f}% of peak)" if peak else "")
        w(line)
    if peak:
        w(f"  {'peak fp32 matmul (2048^2)':<28} {peak:8.1f} GFLOP/s")
        bf = RESULTS["peak_matmul"].get("bf16_gflops")
        if bf:
            w(f"  {'peak bf16 matmul (2048^2)':<28} {bf:8.1f} GFLOP/s")
    pairs = {name[7:]: r for name, r in RESULTS.items() if name.startswith("paired_")}
    if pairs:  # the README's ratio table (Speed), as markdown
        w("")
        w("| pair (suite against the straightforward reference, interleaved) | suite steps/s | reference steps/s "
          "| ratio | rounds x updates timed together |")
        w("|---|---|---|---|---|")
        for name, r in pairs.items():
            w(f"| {name} | {r['suite_steps_per_s']:.1f} | {r['ref_steps_per_s']:.1f} | {r['ratio']:.2f}x | {r['rounds']} x {r['updates_per_round']} |")
    bounds = {name[6:]: r for name, r in RESULTS.items() if name.startswith("bound_")}
    if bounds:  # where a SAC-sized update's time goes, and the ratio its matmuls leave at most
        w("")
        w("| update | suite ms: total = matmul kernels + other kernels + interpreter | reference ms, the same "
          "| ratio | ceiling: reference / suite's matmul kernels | other kernels an update, suite / reference |")
        w("|---|---|---|---|---|---|")
        for name, r in bounds.items():
            parts = {}
            for key in ("suite", "ref"):
                t, m, o = r[f"{key}_total"], r[f"{key}_matmul"], r[f"{key}_other"]
                parts[key] = f"{t:.2f} = {m:.2f} + {o:.2f} + {t - m - o:.2f}"
            w(f"| {name} | {parts['suite']} | {parts['ref']} | {r['ratio']:.2f}x | {r['bound']:.2f}x | "
              f"{r['suite_n_other']:.0f} / {r['ref_n_other']:.0f} |")
    out = Path(".benchmarks")
    out.mkdir(exist_ok=True)
    (out / "summary.json").write_text(json.dumps({"threads": THREADS, "torch": torch.__version__, "cpu": cpu(),
                                                  **RESULTS}, indent=2))
