"""Run records in the shapes other tools read.

- ``scores.csv`` (written by ``bench report``): one row per (task, algorithm, seed) with the
  seed's final ("last": mean of the last 10 evaluations) and "best" (highest evaluation) scores,
  the input of rliable's runs x tasks matrices.
- ``bench export RUNS... --format csv|parquet --out FILE``: long format, one row per (task,
  algorithm, seed, evaluation step), for pandas or rliable without a join.
"""

from __future__ import annotations

import csv
from pathlib import Path

from offline_rl_bench.errors import ConfigError
from offline_rl_bench.fsutil import _replace_or_clean, atomic_write_text
from offline_rl_bench.report.runs import RunData

EVAL_COLUMNS = ("task", "algo", "label", "seed", "step", "update", "score", "score_own", "return", "return_std",
                "episodes", "preset", "dataset_kind", "run")


def final_scores_rows(runs: list[RunData]) -> list[dict]:
    rows = []
    for r in runs:
        rows.append({"task": r.task, "algo": r.config.get("algo", r.algo), "label": r.algo, "seed": r.seed,
                     "status": r.status if not r.damage else f"damaged: {r.damage}",
                     "final_score": r.final(), "final_score_own": r.final("score_own_mean"),
                     "final_return": r.final("return_mean"), "best_score": r.best(), "steps": r.steps_done, "target_steps": r.target_steps,
                     "evaluations": len(r.evals), "preset": r.preset, "dataset_kind": r.kind})
    return rows


def eval_rows(runs: list[RunData]) -> list[dict]:
    rows = []
    for r in runs:
        for e in r.evals:
            rows.append({"task": r.task, "algo": r.config.get("algo", r.algo), "label": r.algo, "seed": r.seed,
                         "step": e["step"], "update": e.get("update"), "score": e.get("score_mean"),
                         "score_own": e.get("score_own_mean"), "return": e.get("return_mean"),
                         "return_std": e.get("return_std"), "episodes": len(e.get("returns", [])),
                         "preset": r.preset, "dataset_kind": r.kind, "run": "/".join(r.path.parts[-3:])})
    return rows


def write_csv(rows: list[dict], path: Path | None, columns=None) -> Path | None:
    """``rows`` as CSV into ``path`` (written whole, then moved into place: a failed write leaves
    what was there), or to standard output for None."""
    import io
    import sys

    columns = list(columns or (rows[0].keys() if rows else []))
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, fieldnames=columns)
    w.writeheader()
    for row in rows:
        w.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in columns})
    if path is None:
        sys.stdout.write(buf.getvalue())
        return None
    atomic_write_text(Path(path), buf.getvalue())
    return path


def export(runs: list[RunData], out: Path, fmt: str) -> Path:
    rows = eval_rows(runs)
    if fmt == "csv":
        return write_csv(rows, out, EVAL_COLUMNS)
    if fmt == "parquet":
        if not Path(out).parent.is_dir():  # (pandas says so in an OSError of its own, with no file named)
            raise ConfigError(f"--out {out}: its folder {Path(out).parent} does not exist (or is not a folder); "
                              f"make it first")
        try:
            import pandas as pd
        except ImportError:
            raise ConfigError('--format parquet needs pandas and pyarrow: pip install -e ".[export]"') from None
        try:
            _replace_or_clean(Path(str(out) + ".tmp"), Path(out),
                              lambda t: pd.DataFrame(rows, columns=list(EVAL_COLUMNS)).to_parquet(t, index=False))
        except ImportError as e:
            raise ConfigError(f'--format parquet: {e}; pip install -e ".[export]"') from None
        return out
    raise ConfigError(f"--format {fmt}: choose csv or parquet")
