"""Cross-check the suite's aggregate statistics (report/stats.py) against rliable 1.2.0 on the same
score matrices (5 seeds x 3 tasks, and 4 x 2: run counts not divisible by 4).

    python tests/conformance/rliable_check.py --rliable-python PATH/TO/venv/bin/python

rliable needs its own environment (it pins arch<8, and arch 7.2 fails at import under pandas 3):
``python -m venv v && v/bin/pip install rliable==1.2.0 "pandas<3"``. Point estimates must agree
to float precision; the bootstrap intervals use different random draws, so they agree to about
the Monte Carlo error of 2,000 replications.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile

import numpy as np

from offline_rl_bench.report import stats


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--rliable-python", required=True)
    a = p.parse_args()
    rng = np.random.default_rng(0)
    matrices = {"pbrs": rng.uniform(20, 100, (5, 3)), "cql": rng.uniform(10, 90, (5, 3)),
                "small": rng.uniform(0, 110, (4, 2))}
    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
        json.dump({"matrices": {k: v.tolist() for k, v in matrices.items()}, "pairs": [["pbrs", "cql"]]}, f)
    theirs = json.loads(subprocess.run([a.rliable_python, "tests/conformance/rliable_side.py", f.name],
                                       capture_output=True, text=True, check=True).stdout)
    ok = True
    print(f"{'matrix':<7} {'statistic':<16} {'suite':>10} {'rliable':>10}   suite 95% CI        rliable 95% CI")
    for name, m in matrices.items():
        per_task = {f"t{j}": m[:, j] for j in range(m.shape[1])}
        for i, (stat, fn) in enumerate((("IQM", stats.iqm), ("mean", stats.mean),
                                        ("optimality gap", stats.optimality_gap))):
            pt, lo, hi = stats.stratified_bootstrap_ci(fn, per_task)
            rp = theirs["points"][name][i]
            rlo, rhi = theirs["cis"][name][0][i], theirs["cis"][name][1][i]
            ok &= abs(pt - rp) < 1e-9
            print(f"{name:<7} {stat:<16} {pt:10.4f} {rp:10.4f}   [{lo:7.2f}, {hi:7.2f}]   [{rlo:7.2f}, {rhi:7.2f}]")
    x = {f"t{j}": matrices["pbrs"][:, j] for j in range(3)}
    y = {f"t{j}": matrices["cql"][:, j] for j in range(3)}
    pt, lo, hi = stats.stratified_bootstrap_ci(stats.probability_of_improvement, x, y)
    rp = theirs["poi"]["pbrs,cql"]
    ok &= abs(pt - rp) < 1e-9
    print(f"{'pbrs>cql':<7} {'P(improvement)':<16} {pt:10.4f} {rp:10.4f}   [{lo:7.2f}, {hi:7.2f}]   "
          f"[{np.ravel(theirs['poi_ci']['pbrs,cql'])[0]:7.2f}, {np.ravel(theirs['poi_ci']['pbrs,cql'])[1]:7.2f}]")
    print("point estimates equal" if ok else "POINT ESTIMATES DIFFER")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
