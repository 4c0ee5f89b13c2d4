"""The suite against CORL's single-file scripts, side by side, on the CPU at hand (issue 29).

    python tests/benchmarks/vs_corl.py --peer-venv /tmp/peer-venv [--algos cql,td3bc,iql]

For each pair (the suite's ``bench run --algo cql`` and CORL's ``cql.py``; td3bc and ``td3_bc.py``;
iql and ``iql.py``) it starts both at the same moment, one torch thread each, on the same
D4RL-layout file (by default the hopper-medium replica from the suite's cache), first for a short
run and then for a longer one. Each rate is the step difference over the wall-clock difference,
so start-up (imports, data loading, one evaluation for the suite) cancels. The suite runs at the
paper's settings (preset ``paper``: CQL 3x256 with 10 + 10 + 10 actions, as CORL's defaults),
fp32, eager unless ``--compile`` (then after one untimed run, so that both timed runs find a warm
compile cache). Needs the peers' venv (``../shared/peers/make_peer_venv.sh``)
and idle cores: anything else running skews both sides.

Prints a table headed by the CPU (model, matmul flags, torch's kernels) and writes it as JSON
with ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from offline_rl_bench import stack
from offline_rl_bench.paths import cache_dir

PEERS = Path(__file__).resolve().parents[3] / "shared" / "peers"
#: suite algorithm -> (CORL script, short steps, long steps)
PAIRS = {"cql": ("cql", 20, 220), "td3bc": ("td3_bc", 200, 2200), "iql": ("iql", 200, 2200)}


def timed_pair(suite_cmd: list[str], corl_cmd: list[str], env: dict) -> tuple[float, float]:
    """Wall seconds of both commands, started together."""
    t0 = time.perf_counter()
    procs = [subprocess.Popen(c, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for c in (suite_cmd, corl_cmd)]
    ends = [None, None]
    while any(e is None for e in ends):
        for i, p in enumerate(procs):
            if ends[i] is None and p.poll() is not None:
                ends[i] = time.perf_counter() - t0
                if p.returncode != 0:
                    raise SystemExit(f"{' '.join((suite_cmd, corl_cmd)[i][:6])} ... failed:\n{p.stderr.read()[-2000:]}")
        time.sleep(0.05)
    return ends[0], ends[1]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--peer-venv", required=True, help="the peers' venv (make_peer_venv.sh)")
    p.add_argument("--algos", default="cql,td3bc,iql")
    p.add_argument("--dataset", default=str(cache_dir() / "replicas" / "hopper_medium-replica.hdf5"))
    p.add_argument("--task", default="hopper-medium-replica", help="the suite's task for --dataset")
    p.add_argument("--corl-env", default="hopper-medium-v2", help="CORL's --env (picks its reference scores)")
    p.add_argument("--compile", action="store_true", help="the suite with --compile")
    p.add_argument("--out", help="write the rows as JSON here")
    a = p.parse_args()
    if not Path(a.dataset).is_file():
        raise SystemExit(f"{a.dataset}: no such file (bench data make, or run the task once)")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    rows = []
    print(f"CPU: {stack.cpu_label()}; one torch thread each, side by side; fp32", flush=True)
    for algo in a.algos.split(","):
        script, n1, n2 = PAIRS[algo]
        times = {}
        if a.compile:  # compile once first, so that both timed runs start from a warm compile cache
            with tempfile.TemporaryDirectory() as runs:
                subprocess.run([sys.executable, "-m", "offline_rl_bench.cli", "run", "--algo", algo, "--task", a.task,
                                "--preset", "paper", "--steps", str(n1), "--eval-every", str(n1), "--eval-episodes",
                                "1", "--threads", "1", "--no-progress", "--runs-dir", runs, "--compile"], env=env,
                               check=True, capture_output=True)
        for n in (n1, n2):
            with tempfile.TemporaryDirectory() as runs:
                suite = [sys.executable, "-m", "offline_rl_bench.cli", "run", "--algo", algo, "--task", a.task,
                         "--preset", "paper", "--steps", str(n), "--eval-every", str(n), "--eval-episodes", "1",
                         "--threads", "1", "--no-progress", "--runs-dir", runs, *(["--compile"] if a.compile else [])]
                corl = ["bash", str(PEERS / "corl.sh"), a.peer_venv, script, a.dataset, str(n), a.corl_env]
                times[n] = timed_pair(suite, corl, env)
        rate_suite = (n2 - n1) / (times[n2][0] - times[n1][0])
        rate_corl = (n2 - n1) / (times[n2][1] - times[n1][1])
        rows.append({"algo": algo, "corl": f"{script}.py", "suite_steps_per_s": rate_suite,
                     "corl_steps_per_s": rate_corl, "ratio": rate_suite / rate_corl, "compile": a.compile,
                     "steps": [n1, n2]})
        print(f"{algo:6s} suite {rate_suite:8.2f} steps/s   CORL {script}.py {rate_corl:8.2f} steps/s   "
              f"ratio {rate_suite / rate_corl:5.2f}x", flush=True)
    if a.out:
        Path(a.out).write_text(json.dumps({"cpu": stack.cpu(), "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
