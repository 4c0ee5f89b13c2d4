"""The share of a run's wall-clock spent outside its updates, read from the runs' own records.

    python tests/benchmarks/run_loop_share.py RUNS_DIR [RUNS_DIR ...] [--algos cql,pbrs+cql]

Every train record of `bench run` carries two cumulative rates over the same stretch of the run
(since it started or resumed): ``steps_per_s`` (updates over wall-clock) and
``update_steps_per_s`` (updates over wall-clock less the time spent in evaluations, their
diagnostics, train records and checkpoints: ``Clock.other_s`` in ``runner.py``). Minibatch
sampling and the finite-loss watch count as update time. So ``1 - steps_per_s /
update_steps_per_s`` at a run's last train record is the run loop's share of that stretch: what
the program spends beyond the updates themselves. Both rates come from one process over one
interval, so a busy machine slows both alike and the share stays readable on cores the grids
fill (the rates themselves are not: they are left to `cpu_preset_ceiling.py` on quiet cores).

Printed per algorithm: the median share and its range over the finished runs read, the number
of runs, their protocol (evaluation every N steps, episodes per evaluation) and the CPUs that
made them (config.json's ``machine``).
"""

from __future__ import annotations

import argparse
import json
import statistics
from collections import defaultdict
from pathlib import Path


def last_main_train_record(metrics: Path) -> dict | None:
    last = None
    for line in metrics.read_text().splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if isinstance(rec, dict) and rec.get("type") == "train" and rec.get("phase") == "main":
            last = rec
    return last


def shares(runs_dirs: list[Path], algos: set[str] | None = None) -> dict[str, list[dict]]:
    """{algo: [{run, share, eval_every, eval_episodes, cpu}]} over the finished runs below
    ``runs_dirs`` (``<task>/<algo>/seed<N>/``)."""
    out: dict[str, list[dict]] = defaultdict(list)
    for root in runs_dirs:
        for cfg_path in sorted(Path(root).glob("*/*/seed*/config.json")):
            cfg = json.loads(cfg_path.read_text())
            algo = cfg.get("label") or cfg.get("algo")
            if algos and algo not in algos:
                continue
            rec = last_main_train_record(cfg_path.parent / "metrics.jsonl")
            if rec is None or rec.get("step") != cfg.get("steps") or not rec.get("update_steps_per_s"):
                continue  # unfinished, or made before the records carried both rates
            m = cfg.get("machine") or {}
            cpu = f"{m['model']} ({m.get('torch_capability', 'kernels not recorded')})" if m.get("model") else \
                "CPU not recorded"
            out[algo].append({"run": cfg.get("run_id"), "share": 1 - rec["steps_per_s"] / rec["update_steps_per_s"],
                              "eval_every": cfg.get("eval_every"), "eval_episodes": cfg.get("eval_episodes"),
                              "cpu": cpu})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs_dirs", nargs="+", type=Path)
    ap.add_argument("--algos", help="comma-separated labels (default: all)")
    args = ap.parse_args(argv)
    found = shares(args.runs_dirs, set(args.algos.split(",")) if args.algos else None)
    if not found:
        print("no finished runs with both rates below " + ", ".join(map(str, args.runs_dirs)))
        return 1
    print("| algorithm | run loop's share, median [range] | runs | evaluations | CPUs |")
    print("|---|---|---|---|---|")
    for algo in sorted(found):
        rows = found[algo]
        s = [100 * r["share"] for r in rows]
        protocol = sorted({f"{r['eval_episodes']} episodes every {r['eval_every']:,} steps" for r in rows})
        cpus = sorted({r["cpu"] for r in rows})
        print(f"| {algo} | {statistics.median(s):.1f}% [{min(s):.1f}, {max(s):.1f}] | {len(rows)} | "
              f"{'; '.join(protocol)} | {'; '.join(cpus)} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
