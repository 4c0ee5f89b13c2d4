"""A grid of runs: (task, algorithm or sweep variant, seed) cells, from flags or a TOML file.

Each cell is one ``bench run`` of one algorithm, one seed and one task, in its own run folder
(``<runs-dir>/<task>/<algo or label>/seed<k>``, records.py). The folder is the cell's key: before
anything runs, every cell's folder is read and the cell is classed as

- ``new``: no run there yet;
- ``partial``: a run of the same settings that was cut off; it resumes from its checkpoint;
- ``done``: finished with these settings; only re-read;
- ``diverged``: stopped on non-finite values (not resumed; ``--retry-failed`` starts it again);
- ``failed``: an earlier sweep recorded that it raised (``<runs-dir>/logs/<cell>.failed.json``);
  it is retried only with ``--retry-failed``;
- ``mismatch``: the folder holds a run with other settings: an error, before anything runs.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import statistics
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from offline_rl_bench.algos import get_algo
from offline_rl_bench.core.config import parse_override, resolve
from offline_rl_bench.data.registry import dataset_label, default_task, get_task, load_path
from offline_rl_bench.errors import ConfigError
from offline_rl_bench.paths import ALGORITHMS_DIR
from offline_rl_bench.records import folder_result, read_records, run_folder


def csv_list(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def load_presets() -> dict:
    with open(ALGORITHMS_DIR / "presets.toml", "rb") as f:
        return tomllib.load(f)


def load_preset(name: str) -> dict:
    presets = load_presets()
    if name not in presets:
        raise ConfigError(f"unknown preset '{name}'; known: {', '.join(presets)} (algorithms/presets.toml)")
    return presets[name]


def parse_seeds(text: str) -> list[int]:
    """``0,1,2`` -> [0, 1, 2]; each a non-negative integer, no repeats."""
    out = []
    for t in csv_list(text):
        if not t.isdigit():
            raise ConfigError(f"--seeds {text}: '{t}' is not a non-negative integer")
        out.append(int(t))
    if not out:
        raise ConfigError(f"--seeds '{text}': give at least one seed, e.g. --seeds 0,1,2")
    if len(set(out)) != len(out):
        raise ConfigError(f"--seeds {text}: a seed is repeated")
    return out


def check_name(name: str, what: str) -> str:
    """A task label becomes a folder name: no path separators, no '..', nothing absolute."""
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._+-]*", name) or ".." in name:
        raise ConfigError(f"{what} '{name}': a task name may hold only letters, digits and . _ + - (no path "
                          f"separators or '..'), since it names the run folder; pass --task NAME to choose one")
    return name


def split_overrides(items: list[str], algos: list[str]) -> dict[str, dict]:
    """``--set key=v`` applies to every algorithm that has the field; ``--set algo.key=v`` to one."""
    per = {a: {} for a in algos}
    for item in items:
        key, value = parse_override(item)
        if "." in key:
            algo, key = key.split(".", 1)
            if algo not in per:
                raise ConfigError(f"--set {item}: '{algo}' is not among --algo {','.join(algos)}")
            per[algo][key] = value  # an unknown field is reported by the config resolver
            continue
        hit = False
        for a in algos:
            if key in {f.name for f in dataclasses.fields(get_algo(a).Config)}:
                per[a][key] = value
                hit = True
        if not hit:
            raise ConfigError(f"--set {item}: no algorithm among {','.join(algos)} has a field '{key}' "
                              f"(`bench list --fields ALGO` lists them)")
    return per


def toml_literal(v) -> str:
    return json.dumps(v)  # numbers, booleans, strings and lists of them read back as TOML literals


def sweep_variants(sweep: str | None, algos: list[str], overrides: dict) -> list[tuple[str, str, dict]]:
    """(algo, label, overrides) per run variant. ``--sweep c=0.3,0.5`` makes one variant per value
    for each selected algorithm that has the field (label ``pbrs c=0.3``)."""
    if not sweep:
        return [(a, "", overrides[a]) for a in algos]
    if "=" not in sweep:
        raise ConfigError(f"--sweep {sweep}: expected field=v1,v2,...")
    key, values = sweep.split("=", 1)
    out = []
    for a in algos:
        if key not in {f.name for f in dataclasses.fields(get_algo(a).Config)}:
            raise ConfigError(f"--sweep {sweep}: algorithm '{a}' has no field '{key}'")
        for raw in csv_list(values):
            check_name(f"{key}{raw}", f"--sweep value '{raw}'")  # it becomes part of a folder name
            _, v = parse_override(f"{key}={raw}")
            out.append((a, f"{a} {key}={raw}", {**overrides[a], key: v}))
    return out


def parse_algos(text: str) -> list[str]:
    algos = csv_list(text)
    if not algos:
        raise ConfigError("--algo: give at least one algorithm (`bench list`)")
    if len(set(algos)) != len(algos):
        raise ConfigError(f"--algo {text}: an algorithm is repeated")
    for a in algos:
        get_algo(a)
    return algos


# -- the grid ----------------------------------------------------------------------------------

@dataclass
class Cell:
    """One run of the grid: ``bench run`` with ``argv`` writes the folder ``out``."""

    name: str  # e.g. "pbrs c=0.3 hopper-medium-replica s1"
    argv: list[str]  # arguments of `bench`
    out: Path  # the run folder: the cell's key
    log: Path  # <runs-dir>/logs/<task>.<folder>.seed<k>.log
    task: str = ""
    algo: str = ""
    label: str = ""
    seed: int = 0
    total_updates: int = 0  # pretraining + main steps
    expected: dict = field(default_factory=dict)  # config.json fields this cell's run must have
    schedule: bool = False  # a learning-rate schedule over the run's steps: steps may not change
    state: str = "new"
    done_updates: int = 0
    reason: str = ""

    @property
    def failure_path(self) -> Path:
        return self.log.with_suffix(".failed.json")


@dataclass
class Protocol:
    steps: int
    eval_every: int
    eval_episodes: int
    log_every: int


@dataclass
class GridSpec:
    """What a grid runs. Each entry of ``groups`` is (algos, tasks, seeds, sweep, set items); the
    protocol, preset and run options are shared by all."""

    groups: list[dict]
    preset: str = "paper"
    runs_dir: str = "runs"
    steps: int | None = None
    eval_every: int | None = None
    eval_episodes: int | None = None
    log_every: int | None = None
    device: str = "cpu"
    precision: str = "fp32"
    logger: str = "jsonl"
    clip_actions: bool = False
    dataset: str | None = None  # one dataset file instead of registry tasks (its label is the task)
    env: str | None = None
    source: str = "flags"  # "flags" or the TOML file's path


_GROUP_KEYS = {"algo", "task", "seeds", "sweep", "set"}
_TOP_KEYS = {"preset", "runs_dir", "steps", "eval_every", "eval_episodes", "log_every", "device", "precision",
             "logger", "clip_actions", "dataset", "env", "executor", "grid"} | _GROUP_KEYS
EXECUTOR_KEYS = {"name", "jobs", "address", "cpus_per_cell", "gpus_per_cell"}


def _as_csv(v, key: str, where: str) -> str:
    if isinstance(v, list):
        return ",".join(str(x) for x in v)
    if isinstance(v, str | int):
        return str(v)
    raise ConfigError(f"{where}: '{key}' must be a list or a comma-separated string, not {type(v).__name__}")


def read_grid_file(path: str | Path) -> tuple[GridSpec, dict]:
    """A grid file (README, Sweeps): top-level keys are defaults, each ``[[grid]]`` table one group
    of cells; ``[executor]`` gives the executor's settings. Returns (spec, executor settings)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such grid file") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise ConfigError(f"{path}: unknown key(s) {', '.join(sorted(unknown))}; a grid file takes "
                          f"{', '.join(sorted(_TOP_KEYS))}")
    ex = data.get("executor", {})
    if not isinstance(ex, dict) or set(ex) - EXECUTOR_KEYS:
        raise ConfigError(f"{path}: [executor] takes {', '.join(sorted(EXECUTOR_KEYS))}")
    tables = data.get("grid", [{}])
    if not isinstance(tables, list) or not all(isinstance(t, dict) for t in tables):
        raise ConfigError(f"{path}: 'grid' must be an array of tables ([[grid]])")
    groups = []
    for i, t in enumerate(tables):
        where = f"{path} [[grid]] #{i + 1}"
        bad = set(t) - _GROUP_KEYS
        if bad:
            raise ConfigError(f"{where}: unknown key(s) {', '.join(sorted(bad))}; a [[grid]] table takes "
                              f"{', '.join(sorted(_GROUP_KEYS))}")
        g = {k: t.get(k, data.get(k)) for k in _GROUP_KEYS}
        if g["algo"] is None:
            raise ConfigError(f"{where}: no 'algo' (here or at the top of the file)")
        groups.append({"algo": _as_csv(g["algo"], "algo", where),
                       "task": _as_csv(g["task"], "task", where) if g["task"] is not None else None,
                       "seeds": _as_csv(g["seeds"] if g["seeds"] is not None else [0], "seeds", where),
                       "sweep": g["sweep"], "set": list(g["set"] or [])})
    spec = GridSpec(groups=groups, source=str(path),
                    **{k: data[k] for k in ("preset", "runs_dir", "steps", "eval_every", "eval_episodes",
                                            "log_every", "device", "precision", "logger", "clip_actions",
                                            "dataset", "env") if k in data})
    return spec, ex


def _dataset_task(spec: GridSpec) -> tuple[str, str]:
    """(task label, env id) of ``spec.dataset``."""
    ds, env_id = load_path(spec.dataset, spec.env, clip_actions=spec.clip_actions)
    return dataset_label(ds, spec.dataset)[0], env_id


def build_cells(spec: GridSpec, absolute: bool = False) -> tuple[list[Cell], Protocol]:
    """Every cell of the grid, seed-major within each group (every algorithm's first seed before
    any second seed, so that a grid cut short still compares all algorithms). Settings are
    resolved (and so checked) for every cell before anything runs. ``absolute``: paths in each
    cell's arguments are absolute (for executors whose workers start elsewhere)."""
    preset = load_preset(spec.preset)

    def pick(v, key: str) -> int:
        v = preset[key] if v is None else v  # 0 is a value, not "unset"
        if not isinstance(v, int) or v < 1:
            raise ConfigError(f"--{key.replace('_', '-')} {v}: must be an integer >= 1")
        return v

    protocol = Protocol(steps=pick(spec.steps, "steps"), eval_every=pick(spec.eval_every, "eval_every"),
                        eval_episodes=pick(spec.eval_episodes, "eval_episodes"),
                        log_every=pick(spec.log_every, "log_every"))
    runs_dir = Path(spec.runs_dir).resolve() if absolute else Path(spec.runs_dir)
    dataset = str(Path(spec.dataset).resolve()) if (spec.dataset and absolute) else spec.dataset
    budget = preset.get("overrides", {})
    common = ["--preset", spec.preset, "--runs-dir", str(runs_dir), "--device", spec.device, "--threads", "1",
              "--precision", spec.precision, *(["--clip-actions"] if spec.clip_actions else []),
              "--logger", spec.logger, "--steps", str(protocol.steps), "--eval-every", str(protocol.eval_every),
              "--eval-episodes", str(protocol.eval_episodes), "--log-every", str(protocol.log_every)]
    if spec.env:
        common += ["--env", spec.env]
    cells, seen = [], {}
    for g in spec.groups:
        algos = parse_algos(g["algo"])
        seeds = parse_seeds(g["seeds"])
        overrides = split_overrides(g["set"], algos)
        variants = sweep_variants(g["sweep"], algos, overrides)
        sweep_key = g["sweep"].split("=", 1)[0] if g["sweep"] else None
        if dataset:
            if g["task"] and len(csv_list(g["task"])) > 1:
                raise ConfigError("--dataset: give one task name (the label of the dataset's runs), not several")
            task_names = [check_name(g["task"], "--task")] if g["task"] else [_dataset_task(spec)[0]]
        else:
            task_names = [get_task(t).id for t in (csv_list(g["task"]) if g["task"] else [default_task()])]
        for task in task_names:
            for a, _label, over in variants:  # settings checked before anything runs
                layers = [(f"preset {spec.preset}", budget.get(a, {}))] if budget.get(a) else []
                resolve(get_algo(a).Config, a, task, over, layers=layers)
            where = ["--dataset", dataset, "--task", task] if dataset else ["--task", task]
            for seed in seeds:
                for algo, label, over in variants:
                    layers = [(f"preset {spec.preset}", budget.get(algo, {}))] if budget.get(algo) else []
                    cfg, _ = resolve(get_algo(algo).Config, algo, task, over, layers=layers)
                    sets = [f"{algo}.{k}={toml_literal(v)}" for k, v in over.items() if k != sweep_key]
                    extra = ["--sweep", f"{sweep_key}={label.split('=', 1)[1]}"] if label else []
                    out = run_folder(runs_dir, task, algo, label, seed)
                    if out in seen:
                        raise ConfigError(f"the grid holds the run {out} twice ({seen[out]} and again in "
                                          f"{spec.source}); each cell must be distinct")
                    seen[out] = f"{label or algo} {task} s{seed}"
                    log = runs_dir / "logs" / f"{task}.{out.parent.name}.seed{seed}.log"
                    argv = ["run", "--algo", algo, "--seeds", str(seed), *where, *common, *extra,
                            *(x for item in sets for x in ("--set", item))]
                    expected = {"algo": algo, "task": task, "seed": seed, "eval_every": protocol.eval_every,
                                "eval_episodes": protocol.eval_episodes, "precision": spec.precision,
                                "hparams": json.loads(json.dumps(dataclasses.asdict(cfg))), "steps": protocol.steps}
                    cells.append(Cell(seen[out], argv, out, log, task=task, algo=algo, label=label, seed=seed,
                                      total_updates=cfg.pretrain_steps + protocol.steps, expected=expected,
                                      schedule=getattr(cfg, "actor_lr_schedule", "constant") != "constant"))
    return cells, protocol


def classify(cell: Cell) -> Cell:
    """Set ``cell.state`` (module docstring) from what its folder and failure record hold."""
    cfg_path = cell.out / "config.json"
    if cell.failure_path.exists():
        try:
            rec = json.loads(cell.failure_path.read_text())
            cell.state, cell.reason = "failed", str(rec.get("reason", ""))
        except (OSError, ValueError):
            cell.state, cell.reason = "failed", f"{cell.failure_path} (unreadable)"
        return cell
    if not cfg_path.exists():
        cell.state = "new"
        return cell
    try:
        old = json.loads(cfg_path.read_text())
        if not isinstance(old, dict):
            raise ValueError("not a JSON object")
    except (OSError, ValueError) as e:
        cell.state, cell.reason = "mismatch", f"{cfg_path}: damaged ({e}); move the folder aside or rerun with --restart"
        return cell
    diff = [k for k, v in cell.expected.items() if k not in ("steps", "hparams") and old.get(k) != v]
    oh, nh = old.get("hparams") or {}, cell.expected["hparams"]
    diff += [f"{k} ({oh.get(k)!r} there, {nh.get(k)!r} here)" for k in sorted(set(oh) | set(nh)) if oh.get(k) != nh.get(k)]
    if old.get("steps") != cell.expected["steps"] and cell.schedule:
        diff.append("steps (its learning-rate schedule runs over the run's steps)")
    if diff:
        cell.state, cell.reason = "mismatch", f"{cell.out} holds a run with a different {', '.join(diff)}"
        return cell
    if old.get("status") == "diverged":
        cell.state, cell.reason = "diverged", str(old.get("status_reason", ""))
        return cell
    recs = read_records(cell.out / "metrics.jsonl")
    cell.done_updates = max((r["update"] for r in recs), default=0)
    evals = [r for r in recs if r.get("type") == "eval"]
    finished = bool(evals) and evals[-1]["step"] >= cell.expected["steps"]  # with or without its checkpoint
    cell.state = "done" if finished else "partial"
    if finished:
        cell.done_updates = cell.total_updates
    return cell


# -- cost estimates ------------------------------------------------------------------------------

def measured_rates(runs_dir: Path, preset: str) -> dict[str, float]:
    """Wall-clock updates per second (evaluations included) per algorithm, from the run folders
    already under ``runs_dir`` with the same preset (median of their last train records), else the
    preset's ``[<preset>.measured]`` table (algorithms/presets.toml: where it was measured)."""
    rates: dict[str, list[float]] = {}
    for cfg_path in Path(runs_dir).glob("*/*/seed*/config.json"):
        try:
            cfg = json.loads(cfg_path.read_text())
        except (OSError, ValueError):
            continue
        if cfg.get("preset") != preset:
            continue
        train = [r for r in read_records(cfg_path.parent / "metrics.jsonl") if r.get("type") == "train"]
        if train and train[-1].get("steps_per_s"):
            rates.setdefault(cfg["algo"], []).append(float(train[-1]["steps_per_s"]))
    out = {a: statistics.median(v) for a, v in rates.items()}
    shipped = load_presets().get(preset, {}).get("measured", {}).get("steps_per_s", {})
    return {**{a: float(v) for a, v in shipped.items()}, **out}


def will_run(cell: Cell, retry_failed: bool) -> bool:
    return cell.state in ("new", "partial") or (retry_failed and cell.state in ("failed", "diverged"))


def remaining_seconds(cell: Cell, rates: dict[str, float], retry_failed: bool = False) -> float:
    """Estimated wall-clock seconds left for a cell (nan when no rate is known for its algorithm)."""
    if not will_run(cell, retry_failed):
        return 0.0
    left = cell.total_updates - (cell.done_updates if cell.state == "partial" else 0)
    rate = rates.get(cell.algo)
    return left / rate if rate else math.nan


def cell_result(cell: Cell) -> dict | None:
    try:
        return folder_result(cell.out)
    except (OSError, ValueError, KeyError):
        return None
