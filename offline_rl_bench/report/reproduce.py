"""``bench reproduce``: committed runs trained again on this machine, compared with their records.

For each chosen committed run the same settings (every hyperparameter as recorded, the same
preset, protocol, precision and seed, optionally fewer steps) are trained in a fresh runs dir,
then compared with the committed records up to the same step:

- **record by record**: every train and evaluation record equal, except the timing fields
  (``*_per_s``). Expected where the stack (constraints.txt) and the CPU's kernels match: the suite
  is deterministic for one seed on one machine, and float32 kernels round differently on
  other CPUs (AMX, AVX-512, AVX2), after which training follows another trajectory;
- **statistically**, per cell (task and algorithm) over the seeds re-run: the difference of the
  mean final scores (the mean of the last 10 evaluations up to the step cap), with a 95% bootstrap
  interval that resamples seeds and, within each seed, the evaluation episodes (so that one
  seed still has an interval: its evaluation noise), and whether the committed mean lies inside
  the fresh runs' interval. With one seed that interval holds evaluation noise only, not the
  seed-to-seed spread of training, so the committed cell's range over all its seeds is shown too.

This module reads records and imports no torch; the CLI (``cli.cmd_reproduce``) trains.
"""

from __future__ import annotations

import fnmatch
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from offline_rl_bench import stack
from offline_rl_bench.errors import ConfigError
from offline_rl_bench.eval.scores import FINAL_EVALS, normalized_score
from offline_rl_bench.records import config_problem, read_records, recorded_hparams
from offline_rl_bench.report.runs import RunData, load_runs

#: Bootstrap draws of each interval.
BOOTSTRAP = 4000


def timing_key(key: str) -> bool:
    """Record fields that measure time, not the run: they differ between any two runs."""
    return key.endswith("per_s") or key in ("wall_s", "eta_s", "time_s")


def select(runs: list[RunData], cells: list[str] | None, seeds: list[int] | None) -> list[RunData]:
    """The committed runs to re-run: ``cells`` are ``task/label`` glob patterns (``*/cql``,
    ``hopper-medium-replica/pbrs``), ``seeds`` the seeds (default: all)."""
    out, damaged = [], []
    for r in runs:
        name = f"{r.task}/{r.algo}"
        if cells and not any(fnmatch.fnmatchcase(name, p) or fnmatch.fnmatchcase(f"{r.task}/{r.path.parent.name}", p)
                             for p in cells):
            continue
        if seeds is not None and r.seed not in seeds:
            continue
        if r.damage or not r.config:
            damaged.append(f"{r.path}: {r.damage or 'no config.json'}")
            continue
        out.append(r)
    if damaged:  # a damaged record cannot be compared with, and leaving it out would say less than was asked
        raise ConfigError(f"{len(damaged)} committed run(s) that --cells/--seeds select are damaged, so nothing was "
                          f"re-run (leave them out with --cells or --seeds, or mend them):\n  " + "\n  ".join(damaged))
    if not out:
        raise ConfigError(f"no committed run matches --cells {','.join(cells or ['*'])}"
                          f"{' --seeds ' + ','.join(map(str, seeds)) if seeds is not None else ''}")
    return out


def run_argv(r: RunData, runs_dir: Path, steps: int | None, force_precision: bool = False) -> list[str]:
    """``bench run`` arguments that train committed run ``r`` again, every hyperparameter given
    as recorded (so a later change of a TOML default does not change the re-run)."""
    c = r.config
    if c.get("dataset", {}).get("task_from", "--task") != "--task":
        path = c.get("dataset", {}).get("path")
        if not path or not Path(path).exists():
            raise ConfigError(f"{r.path}: trained on the file {path} (--dataset), which is not on this machine")
        where = ["--dataset", path, "--task", c["task"], "--env", c["env_id"]]
    else:
        where = ["--task", c["task"]]
    n = int(c["steps"]) if steps is None else min(int(steps), int(c["steps"]))
    argv = ["run", "--algo", c["algo"], "--seeds", str(c["seed"]), *where, "--preset", c.get("preset") or "paper",
            "--steps", str(n), "--eval-every", str(c["eval_every"]), "--eval-episodes", str(c["eval_episodes"]),
            "--log-every", str(c["log_every"]), "--precision", c.get("precision", "fp32"), "--device", "cpu",
            "--runs-dir", str(runs_dir), "--threads", "1", "--no-progress"]
    if force_precision:
        argv.append("--force-precision")
    if c.get("compile"):
        argv.append("--compile")
    label = c.get("label") or c["algo"]
    swept = None
    if label != c["algo"]:  # a sweep member, "pbrs c=0.3"
        problem = config_problem(c)  # (its label is checked there: "<algo> key=value", naming its hparams' value)
        if problem:
            raise ConfigError(f"{r.path / 'config.json'}: {problem}: it cannot be re-run as recorded")
        swept = label.split(" ", 1)[1]
        argv += ["--sweep", swept]
    field = swept.split("=", 1)[0] if swept else None
    for k, v in sorted((c.get("hparams") or {}).items()):
        if k != field:
            argv += ["--set", f"{c['algo']}.{k}={json.dumps(v)}"]
    return argv


def _records(path: Path, steps: int) -> list[dict]:
    return [{k: v for k, v in rec.items() if not timing_key(k)}
            for rec in read_records(path / "metrics.jsonl") if rec["step"] <= steps]


#: Record fields added since some committed runs were made: compared where both records hold them.
ADDED_RECORD_FIELDS = ("policy_sha256",)


def first_difference(a: list[dict], b: list[dict]) -> str | None:
    """Where two runs' records first differ (``step 1,500 train critic/loss``), None if equal."""
    for x, y in zip(a, b, strict=False):
        late = [k for k in ADDED_RECORD_FIELDS if (k in x) != (k in y)]
        if late:
            x, y = ({k: v for k, v in r.items() if k not in late} for r in (x, y))
        if x != y:
            keys = sorted(k for k in set(x) | set(y) if x.get(k) != y.get(k))
            return f"step {x.get('step', y.get('step')):,} {x.get('type')} {', '.join(keys[:3])}" + \
                ("..." if len(keys) > 3 else "")
    if len(a) != len(b):
        return f"{len(a)} records against {len(b)}"
    return None


def _episode_scores(r: RunData, steps: int) -> list[np.ndarray]:
    """Per-episode normalised scores of the last 10 evaluations up to ``steps``."""
    evals = [e for e in r.evals if e["step"] <= steps and e.get("returns")][-FINAL_EVALS:]
    out = []
    for e in evals:
        s = normalized_score(r.config.get("env_id", ""), e["returns"])
        out.append(np.asarray(e["returns"] if s is None else s, float))
    return out


def final_at(r: RunData, steps: int) -> float | None:
    ep = _episode_scores(r, steps)
    return float(np.mean([e.mean() for e in ep])) if ep else None


def _boot_means(runs: list[list[np.ndarray]], rng: np.random.Generator, reps: int) -> np.ndarray:
    """Bootstrap draws of the mean final score: seeds resampled, then each evaluation's episodes."""
    out = np.empty(reps)
    for i in range(reps):
        picks = rng.integers(0, len(runs), len(runs))
        finals = []
        for j in picks:
            finals.append(np.mean([ev[rng.integers(0, len(ev), len(ev))].mean() for ev in runs[j]]))
        out[i] = np.mean(finals)
    return out


@dataclass
class Pair:
    committed: RunData
    fresh: RunData | None
    steps: int
    identical: bool | None = None
    difference: str | None = None
    same_stack: bool = False
    note: str = ""


def machine_of(cfg: dict) -> str:
    return stack.machine_label(cfg.get("machine"))


def compare(committed: list[RunData], fresh_root: Path, steps: int | None) -> list[Pair]:
    fresh = {(r.task, r.algo, r.seed): r for r in load_runs([fresh_root]) if not r.damage}
    out = []
    for c in committed:
        n = int(c.config["steps"]) if steps is None else min(int(steps), int(c.config["steps"]))
        f = fresh.get((c.task, c.algo, c.seed))
        p = Pair(c, f, n, same_stack=stack.made_here(c.config))
        if f is None or f.steps_done < n:
            p.note = "not re-run" if f is None else f"re-run stopped at step {f.steps_done:,}"
        else:
            fh = f.config.get("hparams") or {}
            if recorded_hparams(c.config.get("hparams") or {}, fh) != fh:
                p.note = "settings differ from the committed run's"
            mine, theirs = _records(c.path, n), _records(f.path, n)
            if not any(r["type"] == "train" and r["step"] == n for r in mine):
                # a run always writes a train record at its last step; a capped re-run's last step is
                # one where the committed run, going on, wrote none
                theirs = [r for r in theirs if not (r["type"] == "train" and r["step"] == n)]
            p.difference = first_difference(mine, theirs)
            p.identical = p.difference is None
            if steps is not None and n < int(c.config["steps"]) and \
                    (c.config.get("hparams") or {}).get("actor_lr_schedule", "constant") != "constant":
                p.note = "its learning-rate schedule runs over the whole run: a capped re-run follows another one"
        out.append(p)
    return out


@dataclass
class CellVerdict:
    task: str
    algo: str
    seeds: list[int]
    steps: int
    committed_mean: float
    fresh_mean: float
    diff: float
    diff_lo: float
    diff_hi: float
    fresh_lo: float
    fresh_hi: float
    inside: bool
    committed_range: tuple[float, float]
    identical: int
    verdict: str
    prediction: tuple[float, float] | None = None  # 95% prediction interval of one more committed seed


def cell_verdicts(pairs: list[Pair], all_committed: list[RunData], seed: int = 0) -> list[CellVerdict]:
    rng = np.random.default_rng(seed)
    by: dict[tuple[str, str], list[Pair]] = {}
    for p in pairs:
        if p.identical is not None:
            by.setdefault((p.committed.task, p.committed.algo), []).append(p)
    out = []
    for (task, algo), ps in sorted(by.items()):
        n = min(p.steps for p in ps)
        c_eps = [_episode_scores(p.committed, n) for p in ps]
        f_eps = [_episode_scores(p.fresh, n) for p in ps]
        cm = float(np.mean([np.mean([e.mean() for e in x]) for x in c_eps]))
        fm = float(np.mean([np.mean([e.mean() for e in x]) for x in f_eps]))
        fb, cb = _boot_means(f_eps, rng, BOOTSTRAP), _boot_means(c_eps, rng, BOOTSTRAP)
        d_lo, d_hi = np.percentile(fb - cb, [2.5, 97.5])
        f_lo, f_hi = np.percentile(fb, [2.5, 97.5])
        everyone = [final_at(r, n) for r in all_committed if (r.task, r.algo) == (task, algo)]
        everyone = [x for x in everyone if x is not None]
        ident = sum(bool(p.identical) for p in ps)
        inside = bool(f_lo <= cm <= f_hi)
        pred = _prediction_interval(everyone)
        elsewhere = not any(p.same_stack for p in ps)
        if ident == len(ps):
            verdict = "bit-identical"
        elif elsewhere and pred is not None:
            # another CPU: a re-run is one more draw of training; the question is whether it falls
            # where another committed seed would (the evaluation-noise interval is far too narrow)
            ok = all(pred[0] <= final_at(p.fresh, n) <= pred[1] for p in ps)
            verdict = ("consistent: every re-run inside the committed seeds' 95% prediction interval" if ok else
                       "differs: a re-run outside the committed seeds' 95% prediction interval")
        elif d_lo <= 0 <= d_hi:
            verdict = "consistent (0 inside the difference's interval)"
        else:
            verdict = "differs (0 outside the difference's interval)"
        out.append(CellVerdict(task, algo, sorted(p.committed.seed for p in ps), n, cm, fm, fm - cm, float(d_lo),
                               float(d_hi), float(f_lo), float(f_hi), inside,
                               (float(min(everyone)), float(max(everyone))), ident, verdict, pred))
    return out


def _prediction_interval(values: list[float], level: float = 0.95) -> tuple[float, float] | None:
    """Where one more seed of a cell would fall, from its committed seeds' finals (Student t,
    mean +- t s sqrt(1 + 1/n)); None with fewer than two seeds."""
    from scipy import stats as st

    x = np.asarray(values, float)
    if len(x) < 2:
        return None
    half = float(st.t.ppf((1 + level) / 2, len(x) - 1) * x.std(ddof=1) * np.sqrt(1 + 1 / len(x)))
    return float(x.mean() - half), float(x.mean() + half)


def to_markdown(pairs: list[Pair], cells: list[CellVerdict], command: str, runs_dir: str) -> str:
    here = f"{stack.cpu_label()}; {stack.describe_installed()}"
    unpinned = stack.differences()
    lines = [f"# Reproduction of committed runs from `{runs_dir}`", "",
             f"Made by `{command}` on {here}" + (f" (not the pinned stack: {stack.describe(unpinned)})" if unpinned
                                                else " (the pinned stack, constraints.txt)") + ".", "",
             "Each run was trained again in a fresh runs dir with every hyperparameter as recorded, then compared "
             "with its committed records up to the same step (timing fields aside). Records are expected to be "
             "identical where the committed run was made on the same CPU kernels and stack; elsewhere float32 "
             "rounding differs from the first update, and only the statistics below can agree.", "",
             "| run | steps | committed on | same CPU and stack | records | final (committed) | final (re-run) |",
             "|---|---|---|---|---|---|---|"]
    for p in pairs:
        c = p.committed
        rec = ("identical" if p.identical else f"differ from {p.difference}") if p.identical is not None else p.note
        if p.note and p.identical is not None:
            rec += f" ({p.note})"
        fc, ff = final_at(c, p.steps), final_at(p.fresh, p.steps) if p.fresh else None
        lines.append(f"| {c.task}/{c.algo}/seed{c.seed} | {p.steps:,} | {machine_of(c.config)} | "
                     f"{'yes' if p.same_stack else 'no'} | {rec} | {_f(fc)} | {_f(ff)} |")
    if cells:
        lines += ["", "Per cell (final score: the mean of the last 10 evaluations up to the step cap; intervals "
                  "95%, bootstrap over seeds and, within each seed, evaluation episodes):", "",
                  "| cell | seeds | steps | committed | re-run | difference [95% interval] | committed inside "
                  "re-run's interval | committed range, all seeds | next seed's 95% prediction interval | verdict |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for v in cells:
            lines.append(f"| {v.task}/{v.algo} | {','.join(map(str, v.seeds))} | {v.steps:,} | {v.committed_mean:.1f} | "
                         f"{v.fresh_mean:.1f} [{v.fresh_lo:.1f}, {v.fresh_hi:.1f}] | {v.diff:+.1f} "
                         f"[{v.diff_lo:+.1f}, {v.diff_hi:+.1f}] | {'yes' if v.inside else 'no'} | "
                         f"{v.committed_range[0]:.1f} to {v.committed_range[1]:.1f} | "
                         f"{'—' if v.prediction is None else f'[{v.prediction[0]:.1f}, {v.prediction[1]:.1f}]'} | "
                         f"{v.verdict} |")
        if any(len(v.seeds) == 1 for v in cells):
            lines += ["", "With one seed the difference's interval holds the evaluation episodes' noise only, not "
                      "the spread between training seeds. On another CPU a re-run is one more draw of training, so "
                      "its verdict asks whether it falls where one more committed seed would: inside the 95% "
                      "prediction interval of the cell's committed seeds (mean +- t s sqrt(1 + 1/n))."]
    return "\n".join(lines) + "\n"


def _f(x) -> str:
    return "—" if x is None else f"{x:.1f}"


def to_json(pairs: list[Pair], cells: list[CellVerdict]) -> dict:
    return {"machine": stack.cpu(), "versions": stack.installed(),
            "runs": [{"run": f"{p.committed.task}/{p.committed.algo}/seed{p.committed.seed}", "steps": p.steps,
                      "identical": p.identical, "first_difference": p.difference, "same_stack": p.same_stack,
                      "note": p.note, "final_committed": final_at(p.committed, p.steps),
                      "final_rerun": final_at(p.fresh, p.steps) if p.fresh else None} for p in pairs],
            "cells": [v.__dict__ for v in cells]}
