"""Reading run folders (``config.json`` + ``metrics.jsonl``) for reports."""

from __future__ import annotations

import math
import os
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from offline_rl_bench.core.config import load_presets
from offline_rl_bench.errors import BenchError
from offline_rl_bench.eval.scores import FINAL_EVALS
from offline_rl_bench.records import config_problem, loads_config, read_records, run_records_problem
from offline_rl_bench.runfolder import RunFolder

#: The paper's protocol: a cell with fewer steps is marked.
PAPER_STEPS = 1_000_000


@dataclass
class RunData:
    path: Path
    algo: str  # column label (the algorithm, or e.g. "pbrs c=0.3" for a sweep)
    task: str
    seed: int
    config: dict
    evals: list[dict] = field(default_factory=list)
    train: list[dict] = field(default_factory=list)
    damage: str = ""  # "metrics.jsonl: line 3 is not valid JSON": the folder cannot be trusted

    @property
    def target_steps(self) -> int:
        return int(self.config.get("steps", 0))

    @property
    def steps_done(self) -> int:
        return self.evals[-1]["step"] if self.evals else 0

    @property
    def kind(self) -> str:
        return self.config.get("dataset_kind", "")

    @property
    def preset(self) -> str:
        return self.config.get("preset", "") or "custom"

    @property
    def preset_label(self) -> str:
        """``cpu preset``; ``paper preset, --steps 600`` for a run whose steps are not its preset's
        (a paper-preset run of 600 steps is not the paper's protocol)."""
        return f"{self.preset} preset" + (f", --steps {self.target_steps:,}" if self.steps_overridden else "")

    @property
    def steps_overridden(self) -> bool:
        try:
            own = load_presets().get(self.preset, {}).get("steps")
        except Exception:  # noqa: BLE001 - a label: an unreadable presets file names no override
            own = None
        return own is not None and self.target_steps != own

    @property
    def diverged(self) -> bool:
        def bad(x):
            return x is None or (isinstance(x, float) and not math.isfinite(x)) or x in ("inf", "-inf")

        if any(bad(e.get("return_mean")) for e in self.evals):
            return True
        return any(any(isinstance(v, float) and not math.isfinite(v) or v is None
                       for k, v in r.items() if "/" in k) for r in self.train[-3:])

    @property
    def status(self) -> str:
        if self.damage:
            return "damaged"
        if self.config.get("status") == "diverged" or self.diverged:
            return "diverged"
        if not self.evals:
            return "no evaluations"
        return "complete" if self.steps_done >= self.target_steps else "running"

    def scores(self, key: str = "score_mean") -> list[float]:
        """The evaluations' ``key`` values as floats: the runner stores a non-finite one as None
        (NaN, skipped here) or the string "inf" / "-inf" (records.jsonable)."""
        out = []
        for e in self.evals:
            v = e.get(key)
            if v in ("inf", "-inf"):
                v = float(v)
            if isinstance(v, int | float) and not isinstance(v, bool):
                out.append(float(v))
        return out

    def final(self, key: str = "score_mean") -> float | None:
        """The "last" score (the paper's and CORL's): the mean of the last 10 evaluations."""
        s = self.scores(key)
        return float(np.mean(s[-FINAL_EVALS:])) if s else None

    def best(self, key: str = "score_mean") -> float | None:
        """CORL's "best" score: the highest single evaluation of the run (an optimistic number,
        reported beside "last", never instead of it)."""
        s = self.scores(key)
        return float(np.max(s)) if s else None


def protocol_label(runs: list[RunData]) -> str:
    """``cpu preset, 30,000 steps, 3 seeds``: what every figure and table built from these runs
    says about the protocol they followed."""
    presets = sorted({r.preset for r in runs})
    steps = sorted({r.target_steps for r in runs})
    seeds = sorted({len({x.seed for x in runs if (x.task, x.algo) == (r.task, r.algo)}) for r in runs})
    p = "/".join(presets) + (" preset" if len(presets) == 1 else " presets")
    if any(r.steps_overridden for r in runs):
        p += " (steps set by --steps)"
    st = "/".join(f"{s:,}" for s in steps) + " steps"
    se = "/".join(map(str, seeds)) + (" seed" if seeds == [1] else " seeds")
    return f"{p}, {st}, {se}"


RUN_FILES = ("config.json", "metrics.jsonl")


def run_folders(root: str | Path, skipped: list | None = None) -> list[Path]:
    """The run folders under ``root`` (each folder holding config.json or metrics.jsonl), links
    followed, so that a linked task folder's runs are read and a run folder that is itself a link
    is found (and then refused by name: :func:`~offline_rl_bench.runfolder.layout_problem`). A
    folder inside a run folder is not a run: it is left out, and named in ``skipped`` as
    ``(path, why)``."""
    found, walked = [], set()
    for dirpath, dirnames, filenames in os.walk(root, followlinks=True):
        here = Path(dirpath)
        real = os.path.realpath(dirpath)
        if real in walked:  # reached again through a link (or a loop of links): its contents were walked
            dirnames[:] = []
        walked.add(real)
        if any(f in filenames for f in RUN_FILES):
            found.append(here)
    found.sort()
    out, runs_above = [], []
    for folder in found:
        outer = next((r for r in runs_above if folder.is_relative_to(r)), None)
        if outer is not None:
            if skipped is not None:
                skipped.append((folder, f"inside run folder {outer}: a run folder holds no runs, so it is not read"))
            continue
        runs_above.append(folder)
        out.append(folder)
    return out


def load_runs(roots: list[str | Path], skipped: list | None = None) -> list[RunData]:
    """Every run folder under ``roots`` (:func:`run_folders`). A folder that cannot be read is
    kept, labelled ``damaged`` with the file and the reason, so that a report never crashes on it
    and never silently drops it; folders that are not runs (inside a run folder) are named in
    ``skipped`` as ``(path, why)``, or, without it, on stderr."""
    import sys

    out, seen, passed = [], set(), []
    for root in roots:
        for folder in run_folders(root, passed):
            if ".old-" in folder.name:
                continue  # moved aside by --restart
            if not folder.is_symlink():
                if folder.resolve() in seen:
                    continue  # reached again through an overlapping root or a linked parent
                seen.add(folder.resolve())
            out.append(_load_one(folder))
    _mark_disagreeing_references(out)
    if skipped is not None:
        skipped.extend(passed)
    for folder, why in passed if skipped is None else []:
        print(f"bench: not read: {folder}: {why}", file=sys.stderr)
    return out


def _mark_disagreeing_references(runs: list[RunData]) -> None:
    """Runs on the same data (one dataset sha256) measure their own reference returns on it alike
    (the replica's card): a run whose references differ from the others' has had them, and its
    scores by them, edited. Each such run is marked damaged, naming the references the others have."""
    by_data: dict[str, dict[tuple, list[RunData]]] = defaultdict(lambda: defaultdict(list))
    for r in runs:
        sha, own = r.config.get("dataset_sha256"), r.config.get("own_reference_returns")
        if not r.damage and isinstance(sha, str) and own is not None:
            by_data[sha][tuple(own)].append(r)
    for groups in by_data.values():
        if len(groups) < 2:
            continue
        for own, rs in groups.items():
            others = sorted(o for o in groups if o != own)
            for r in rs:
                r.damage = (f"config.json: own_reference_returns {list(own)} differ from those of the other runs on "
                            f"the same data ({', '.join(str(list(o)) for o in others)}): edited")


def check_unique(runs: list[RunData]) -> None:
    """A report counts each (task, column, seed) once: the same one in two folders (two roots
    holding copies of one run, or two runs of one seed) is an error naming both."""
    first: dict[tuple, Path] = {}
    for r in runs:
        if r.damage:
            continue
        key = (r.task, r.algo, r.seed)
        if key in first:
            raise BenchError(f"{r.task} {r.algo} seed {r.seed} is in two run folders, {first[key]} and {r.path}: a "
                             f"report counts each seed once. Report one of them (give fewer or other folders).")
        first[key] = r.path


def _load_one(folder: Path) -> RunData:
    parts = folder.parts
    guess = (parts[-2] if len(parts) > 1 else "?", parts[-3] if len(parts) > 2 else "?")

    def damaged(why: str) -> RunData:
        seed = folder.name.removeprefix("seed")
        return RunData(folder, guess[0], guess[1], int(seed) if seed.isdigit() else 0, {}, damage=why)

    try:
        cfg = loads_config((folder / "config.json").read_text())
    except FileNotFoundError:
        return damaged("config.json: missing")
    except (ValueError, OSError) as e:
        return damaged(f"config.json: {e}")
    if not isinstance(cfg, dict) or not {"algo", "task"} <= cfg.keys():
        return damaged("config.json: not a run config (no algo or task)")
    problem = config_problem(cfg)
    if problem:
        return damaged(f"config.json: {problem}")
    try:
        recs = read_records(folder / "metrics.jsonl", strict=True)
    except ValueError as e:
        return damaged(str(e).replace(str(folder / "metrics.jsonl"), "metrics.jsonl"))
    try:
        seed = int(cfg.get("seed", 0))
    except (TypeError, ValueError):
        return damaged(f"config.json: seed {cfg.get('seed')!r} is not an integer")
    foreign = run_records_problem(recs, cfg) or RunFolder(folder, cfg, seed).records_behind_checkpoint(recs)
    if foreign:
        return damaged(f"metrics.jsonl: {foreign}")
    problem = RunFolder(folder, cfg, seed).folder_problem(recs)
    if problem:
        return damaged(problem)
    return RunData(folder, cfg.get("label") or cfg["algo"], cfg["task"], seed, cfg,
                   [r for r in recs if r.get("type") == "eval"], [r for r in recs if r.get("type") == "train"])
