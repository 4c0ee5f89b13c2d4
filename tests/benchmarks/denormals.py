"""How many float32 denormals a trained agent holds, and what they cost its update on this CPU.

    python tests/benchmarks/denormals.py RUN_DIR [RUN_DIR ...] [--compile] [--rounds N]

RUN_DIR is a run folder of `bench run` with its ``checkpoint.pt`` (for example one made by
``bench run --algo td3bc --task hopper-medium-replica --steps 5000``). The agent is rebuilt from
``config.json`` and the checkpoint; printed: how many of its parameters and Adam moments are
denormal (nonzero, below 1.2e-38 in magnitude), then the update's time on minibatches of the
run's own dataset with denormals kept and with them flushed to zero
(``runner.updates_flushing_denormals``, what a CPU run's updates do), two copies of the agent
timed alternately in one process (medians of rounds of two updates), one torch thread. With
``--compile``, both copies run the compiled update.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import statistics
import time
from pathlib import Path

import torch

from offline_rl_bench.runner import load_trained, updates_flushing_denormals

TINY = torch.finfo(torch.float32).tiny  # the smallest normal float32, 1.18e-38


def denormals(tensors) -> tuple[int, int]:
    """(denormal values, all values) over ``tensors``."""
    n = total = 0
    for t in tensors:
        if t.is_floating_point():
            n += int(((t != 0) & (t.abs() < TINY)).sum())
            total += t.numel()
    return n, total


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--compile", action="store_true")
    ap.add_argument("--rounds", type=int, default=100)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cpu = torch.device("cpu")
    for run in args.runs:
        config, _, cfg, buf, agent = load_trained(run)
        state = agent.optimizer.state.values()
        for label, ts in (("parameters", list(agent.parameters())),
                          ("Adam first moments", [s["exp_avg"] for s in state if "exp_avg" in s]),
                          ("Adam second moments", [s["exp_avg_sq"] for s in state if "exp_avg_sq" in s])):
            n, total = denormals(ts)
            print(f"{run} ({config['algo']}, {agent.num_updates:,} updates): {label}: {n:,} denormal of {total:,}")
        copies = {"kept": agent, "flushed": copy.deepcopy(agent)}
        for a in copies.values():
            if args.compile:
                a.compile_update(cpu)
        times = {k: [] for k in copies}
        batches = [buf.sample(cfg.batch_size) for _ in range(8)]
        for r in range(args.rounds + 5):  # the first 5 rounds warm up (and compile)
            for key, a in copies.items():
                with updates_flushing_denormals(cpu) if key == "flushed" else contextlib.nullcontext():
                    t0 = time.perf_counter()
                    a.update(batches[r % 8])
                    a.update(batches[(r + 1) % 8])
                    if r >= 5:
                        times[key].append((time.perf_counter() - t0) / 2)
        med = {k: statistics.median(v) * 1e3 for k, v in times.items()}
        how = "compiled" if args.compile else "eager"
        print(f"  update ({how}): {med['kept']:.2f} ms with denormals kept, {med['flushed']:.2f} ms flushed "
              f"({med['kept'] / med['flushed']:.2f}x)")


if __name__ == "__main__":
    main()
