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
- ``mismatch``: the folder holds a run with other settings, or damaged records (or another run's):
  an error, before anything runs.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import statistics
import tomllib
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

from offline_rl_bench.algos import base_algo, check_settings, get_algo
from offline_rl_bench.core.config import coerce_field, load_presets, parse_override, preset_layers, resolve
from offline_rl_bench.data.dataset import file_sha256
from offline_rl_bench.data.registry import (
    check_env_for_task,
    check_task_name_for_data,
    dataset_label,
    default_task,
    get_task,
    load_path,
)
from offline_rl_bench.errors import ConfigError, RunError
from offline_rl_bench.eval import run_eval_seed
from offline_rl_bench.loggers import parse_loggers
from offline_rl_bench.records import (
    PRECISIONS,
    config_differences,
    config_problem,
    folder_result,
    loads_config,
    read_records,
    recorded_precision,
    run_folder,
)
from offline_rl_bench.runfolder import RunFolder
from offline_rl_bench.runner import Protocol, resolve_device
from offline_rl_bench.stack import PRECISION_CHOICES, resolve_precision

#: The most runs one sweep takes: a grid beyond it is refused at once (600,000 cells gave no
#: --dry-run answer within 150 s), with a message that says how to split it.
MAX_CELLS = 20_000


def csv_list(text: str, top_level: bool = False) -> list[str]:
    """The items of a comma-separated option value; an empty item between commas ("bc,,td3bc") is
    refused (ConfigError), not dropped. A trailing comma is allowed. ``top_level``: commas inside
    brackets or quotes do not split (``[64,64],[128,128]`` is two items)."""
    items = [t.strip() for t in (_top_level_split(text) if top_level else text.split(","))]
    if items and items[-1] == "":
        items.pop()
    if "" in items:
        raise ConfigError(f"{text!r}: an empty item between commas")
    return items


def _top_level_split(text: str) -> list[str]:
    """``text`` split at the commas outside brackets and quotes."""
    out, depth, quote, start = [], 0, None, 0
    for i, ch in enumerate(text):
        if quote:
            quote = None if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth = max(depth - 1, 0)
        elif ch == "," and depth == 0:
            out.append(text[start:i])
            start = i + 1
    return [*out, text[start:]]


def preset_budget(preset: dict, algo: str) -> dict:
    """A preset's overrides for ``algo`` (a variant ``algo+name`` takes its base algorithm's)."""
    return preset.get("overrides", {}).get(base_algo(algo), {})


def load_preset(name: str) -> dict:
    presets = load_presets()
    if name not in presets:
        raise ConfigError(f"unknown preset '{name}'; known: {', '.join(presets)} (algorithms/presets.toml)")
    return presets[name]


def parse_seeds(text: str) -> list[int]:
    """``0,1,2`` -> [0, 1, 2]; each a non-negative integer, no repeats."""
    out = []
    if any(not t.strip() for t in text.split(",")) and text.strip():
        raise ConfigError(f"--seeds {text}: an empty entry between commas")
    for t in csv_list(text):
        if not t.isdigit():
            raise ConfigError(f"--seeds {text}: '{t}' is not a non-negative integer")
        out.append(check_seed(int(t), f"--seeds {text}"))
    if not out:
        raise ConfigError(f"--seeds '{text}': give at least one seed, e.g. --seeds 0,1,2")
    if len(set(out)) != len(out):
        raise ConfigError(f"--seeds {text}: a seed is repeated")
    return out


def check_name(name: str, what: str, hint: str = "; pass --task NAME to choose one") -> str:
    """A label that becomes (part of) a folder name: no path separators, no '..', nothing absolute."""
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._+-]*", name) or ".." in name:
        raise ConfigError(f"{what} '{name}': it may hold only ASCII letters, digits and . _ + - (no path separators "
                          f"or '..'), since it names a run folder{hint}")
    if len(name) > MAX_NAME:
        raise ConfigError(f"{what} '{name[:40]}...': {len(name)} characters, more than the {MAX_NAME} a run folder's "
                          f"name may have here (file systems allow 255 bytes, and logs add to it){hint}")
    return name


#: The longest task or label name: it names a folder, and a log file name adds to it.
MAX_NAME = 150


def resolve_variant(algo: str, task: str, over: dict, preset: str, budget: dict | None, swept: str | None):
    """(config, sources) of one run variant, as the run resolves it: the TOML, the preset's budget,
    the swept field as its own ``--sweep`` layer (so an error names --sweep, not --set), then --set."""
    over = dict(over)
    layers = preset_layers(preset, budget)
    if swept and swept in over:
        layers = [*layers, ("--sweep", {swept: over.pop(swept)})]
    cls = get_algo(algo)
    cfg, sources = resolve(cls.Config, algo, task, over, layers=layers)
    check_settings(cls, cfg, algo)
    return cfg, sources


def check_seed(seed: int, where: str = "--seeds") -> int:
    """Seeds seed numpy (below 2^32), the env resets and the evaluation seeds (10,000 + 1,000 x
    seed): at most :data:`MAX_SEED`."""
    if not 0 <= seed <= MAX_SEED:
        raise ConfigError(f"{where}: seed {seed} is out of range: seeds are integers from 0 to {MAX_SEED:,}")
    return seed


#: The largest seed: its evaluation seeds (10,000 + 1,000 x seed + episode) stay below 2^32.
MAX_SEED = 4_000_000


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


def sweep_field(sweep: str | None) -> str | None:
    """The field a ``--sweep FIELD=V1,V2`` sets (None without a sweep): read here only, so the
    variants, a grid cell's ``--set`` list and a run's recorded source agree on its name."""
    return sweep.split("=", 1)[0].strip() if sweep else None


def sweep_variants(sweep: str | None, algos: list[str], overrides: dict) -> list[tuple[str, str, dict]]:
    """(algo, label, overrides) per run variant. ``--sweep c=0.3,0.5`` makes one variant per value
    for each selected algorithm that has the field (label ``pbrs c=0.3``)."""
    if not sweep:
        return [(a, "", overrides[a]) for a in algos]
    if "=" not in sweep:
        raise ConfigError(f"--sweep {sweep}: expected field=v1,v2,...")
    key, values = sweep_field(sweep), sweep.split("=", 1)[1]
    if "." in key:
        raise ConfigError(f"--sweep {sweep}: give the field without an algorithm ('{key.split('.', 1)[1]}=...'); "
                          f"the sweep applies to every selected algorithm that has it")
    raws = csv_list(values, top_level=True)
    if not raws:
        raise ConfigError(f"--sweep {sweep}: no values; give them as field=v1,v2,...")
    parsed = [parse_override(f"{key}={raw}")[1] for raw in raws]
    for i, v in enumerate(parsed):
        if v in parsed[:i]:
            raise ConfigError(f"--sweep {sweep}: '{raws[i]}' is the same value as '{raws[parsed.index(v)]}'; each "
                              f"value would be a run folder of the same settings")
    out = []
    for a in algos:
        cls = get_algo(a).Config
        if key not in {f.name for f in dataclasses.fields(cls)}:
            raise ConfigError(f"--sweep {sweep}: algorithm '{a}' has no field '{key}'")
        parsed_a = [coerce_field(cls, key, v, f"--sweep {sweep}") for v in parsed]
        if key in overrides[a]:  # the sweep's value would silently replace the --set one
            raise ConfigError(f"--sweep {sweep}: --set also sets {a}'s '{key}' (to {overrides[a][key]!r}); give the "
                              f"field in one of them")
        for raw, v in zip(raws, parsed_a, strict=True):
            if isinstance(v, list | dict):  # its value would have to name the run's folder
                raise ConfigError(f"--sweep {sweep}: '{raw}' is a list; a swept value names its run folder, so only "
                                  f"numbers and words can be swept. Make one run per value with --set {key}={raw} "
                                  f"and its own --runs-dir, or a variant in algorithms/{base_algo(a)}.toml")
            check_name(f"{key}{raw}", f"--sweep value '{raw}'", hint=" (sweep over numbers or words)")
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
    data_path: str = ""  # the dataset file (its sha256 must match an existing run's)
    state: str = "new"
    done_updates: int = 0
    reason: str = ""

    @property
    def failure_path(self) -> Path:
        return self.log.with_suffix(".failed.json")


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
    force_precision: bool = False
    logger: str = "jsonl"
    clip_actions: bool = False
    compile: bool = False  # torch.compile the update (bench run --compile)
    dataset: str | None = None  # one dataset file instead of registry tasks (its label is the task)
    env: str | None = None
    report_out: str | None = None  # where bench report of the grid goes (default: reports/<runs-dir name>)
    source: str = "flags"  # "flags" or the TOML file's path


_GROUP_KEYS = {"algo", "task", "seeds", "sweep", "set"}
_TOP_KEYS = {"preset", "runs_dir", "steps", "eval_every", "eval_episodes", "log_every", "device", "precision",
             "logger", "clip_actions", "compile", "dataset", "env", "report_out", "executor", "grid"} | _GROUP_KEYS
#: the type each top-level setting must have in a grid file
_TYPES = {"preset": str, "runs_dir": str, "device": str, "precision": str, "logger": str, "dataset": str, "env": str,
          "report_out": str, "steps": int, "eval_every": int, "eval_episodes": int, "log_every": int,
          "clip_actions": bool, "compile": bool, "sweep": str}
_EXECUTOR_TYPES = {"name": str, "jobs": int, "address": str, "cpus_per_cell": (int, float),
                   "gpus_per_cell": (int, float)}
EXECUTOR_KEYS = {"name", "jobs", "address", "cpus_per_cell", "gpus_per_cell"}


def _as_csv(v, key: str, where: str) -> str:
    if isinstance(v, list):
        if not v:
            raise ConfigError(f"{where}: '{key}' is an empty list")
        return ",".join(str(x) for x in v)
    if isinstance(v, str | int) and not isinstance(v, bool):
        return str(v)
    raise ConfigError(f"{where}: '{key}' must be a list or a comma-separated string, not {type(v).__name__}")


def _typed(table: dict, types: dict, where: str) -> None:
    for k, want in types.items():
        if k in table and (not isinstance(table[k], want) or (want is not bool and isinstance(table[k], bool))):
            name = want.__name__ if isinstance(want, type) else "a number"
            raise ConfigError(f"{where}: '{k}' must be {name}, not {type(table[k]).__name__} ({table[k]!r})")


def read_grid_file(path: str | Path) -> tuple[GridSpec, dict]:
    """A grid file (docs/sweeps.md, Grid files): top-level keys are defaults, each ``[[grid]]`` table one group
    of cells; ``[executor]`` gives the executor's settings. Returns (spec, executor settings)."""
    path = Path(path)
    if path.exists() and not path.is_file():  # a folder, a FIFO (which would block the read), a device
        raise ConfigError(f"{path}: not a regular file; a grid file is a TOML file (docs/sweeps.md)")
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such grid file") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not a UTF-8 text file (byte {e.start}: {e.reason}); a grid file is TOML") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: a folder, not a grid file") from None
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise ConfigError(f"{path}: unknown key(s) {', '.join(sorted(unknown))}; a grid file takes "
                          f"{', '.join(sorted(_TOP_KEYS))}")
    _typed(data, _TYPES, str(path))
    ex = data.get("executor", {})
    if not isinstance(ex, dict) or set(ex) - EXECUTOR_KEYS:
        raise ConfigError(f"{path}: [executor] takes {', '.join(sorted(EXECUTOR_KEYS))}")
    _typed(ex, _EXECUTOR_TYPES, f"{path} [executor]")
    tables = data.get("grid", [{}])
    if not isinstance(tables, list) or not all(isinstance(t, dict) for t in tables):
        raise ConfigError(f"{path}: 'grid' must be an array of tables ([[grid]])")
    if not tables:
        raise ConfigError(f"{path}: 'grid' is empty: the grid has no cells")
    groups = []
    for i, t in enumerate(tables):
        where = f"{path} [[grid]] #{i + 1}"
        bad = set(t) - _GROUP_KEYS
        if bad:
            raise ConfigError(f"{where}: unknown key(s) {', '.join(sorted(bad))}; a [[grid]] table takes "
                              f"{', '.join(sorted(_GROUP_KEYS))}")
        g = {k: t.get(k, data.get(k)) for k in _GROUP_KEYS}
        _typed(t, {"sweep": str}, where)
        if g["algo"] is None:
            raise ConfigError(f"{where}: no 'algo' (here or at the top of the file)")
        sets = g["set"] if g["set"] is not None else []
        sets = [sets] if isinstance(sets, str) else sets
        if not isinstance(sets, list) or not all(isinstance(x, str) for x in sets):
            raise ConfigError(f"{where}: 'set' must be a list of \"key=value\" strings (or one such string)")
        groups.append({"algo": _as_csv(g["algo"], "algo", where),
                       "task": _as_csv(g["task"], "task", where) if g["task"] is not None else None,
                       "seeds": _as_csv(g["seeds"] if g["seeds"] is not None else [0], "seeds", where),
                       "sweep": g["sweep"], "set": sets})
    spec = GridSpec(groups=groups, source=str(path),
                    **{k: data[k] for k in ("preset", "runs_dir", "steps", "eval_every", "eval_episodes",
                                            "log_every", "device", "precision", "logger", "clip_actions",
                                            "dataset", "env", "report_out") if k in data})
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
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ConfigError(f"--{key.replace('_', '-')} {v!r}: must be an integer >= 1")
        return v

    if spec.precision not in PRECISION_CHOICES:
        raise ConfigError(f"--precision {spec.precision}: choose {', '.join(PRECISION_CHOICES)}")
    resolve_device(spec.device, here=False)  # its form; whether it exists: where the cells run (cmd_sweep)
    parse_loggers(spec.logger)

    protocol = Protocol(steps=pick(spec.steps, "steps"), eval_every=pick(spec.eval_every, "eval_every"),
                        eval_episodes=pick(spec.eval_episodes, "eval_episodes"),
                        log_every=pick(spec.log_every, "log_every"))
    runs_dir = Path(spec.runs_dir).resolve() if absolute else Path(spec.runs_dir)
    dataset = str(Path(spec.dataset).resolve()) if (spec.dataset and absolute) else spec.dataset
    common = ["--preset", spec.preset, "--runs-dir", str(runs_dir), "--device", spec.device, "--threads", "1",
              *(["--force-precision"] if spec.force_precision else []), *(["--clip-actions"] if spec.clip_actions else []),
              *(["--compile"] if spec.compile else []),
              "--logger", spec.logger, "--steps", str(protocol.steps), "--eval-every", str(protocol.eval_every),
              "--eval-episodes", str(protocol.eval_episodes), "--log-every", str(protocol.log_every)]
    if spec.env:
        common += ["--env", spec.env]
    cells, seen = [], {}
    total = 0
    for g in spec.groups:  # the grid's size first, before any cell is built or read
        n_tasks = 1 if spec.dataset or g["task"] is None else max(len(csv_list(g["task"])), 1)
        n_values = max(len(csv_list(g["sweep"].split("=", 1)[1])) if g["sweep"] and "=" in g["sweep"] else 1, 1)
        total += n_tasks * len(parse_algos(g["algo"])) * n_values * len(parse_seeds(g["seeds"]))
    if total > MAX_CELLS:
        raise ConfigError(f"{spec.source}: a grid of {total:,} runs, more than the {MAX_CELLS:,} a sweep takes (at the "
                          f"cpu preset's rates one CQL run takes about half an hour of a core); split it into "
                          f"grids of at most {MAX_CELLS:,} runs, or give fewer seeds, values or tasks")
    for g in spec.groups:
        algos = parse_algos(g["algo"])
        seeds = parse_seeds(g["seeds"])
        overrides = split_overrides(g["set"], algos)
        variants = sweep_variants(g["sweep"], algos, overrides)
        sweep_key = sweep_field(g["sweep"])
        if dataset:
            if g["task"] and len(csv_list(g["task"])) > 1:
                raise ConfigError("--dataset: give one task name (the label of the dataset's runs), not several")
            label, env_id = _dataset_task(spec)
            if g["task"]:
                check_task_name_for_data(check_name(g["task"], "--task", hint=""), env_id, spec.dataset)
            else:  # the file's name becomes the task folder: checked here, not by each spawned cell
                check_name(label, f"{spec.dataset}: the dataset's name")
            tasks = [(g["task"] or label, env_id, dataset)]
        else:
            names = csv_list(g["task"]) if g["task"] is not None else [default_task()]
            if not names:
                raise ConfigError(f"{spec.source}: an empty task list")
            found = [get_task(n) for n in names]
            for t in found if spec.env else []:
                check_env_for_task(spec.env, t)
            tasks = [(t.id, t.gym_id, str(t.path)) for t in found]
        for task, env_id, data_path in tasks:
            for a, label, over in variants:  # settings checked before anything runs
                resolve_variant(a, task, over, spec.preset, preset_budget(preset, a), sweep_key if label else None)
                resolve_precision(spec.precision, spec.device, a, spec.force_precision)
            where = ["--dataset", dataset, "--task", task] if dataset else ["--task", task]
            for seed in seeds:
                for algo, label, over in variants:
                    cfg, _ = resolve_variant(algo, task, over, spec.preset, preset_budget(preset, algo),
                                             sweep_key if label else None)
                    sets = [f"{algo}.{k}={toml_literal(v)}" for k, v in over.items() if k != sweep_key]
                    extra = ["--sweep", f"{sweep_key}={label.split('=', 1)[1]}"] if label else []
                    out = run_folder(runs_dir, task, algo, label, seed)
                    if out in seen:
                        raise ConfigError(f"the grid holds the run {out} twice ({seen[out]} and again in "
                                          f"{spec.source}); each cell must be distinct")
                    seen[out] = f"{label or algo} {task} s{seed}"
                    log = runs_dir / "logs" / f"{task}.{out.parent.name}.seed{seed}.log"
                    precision = resolve_precision(spec.precision, spec.device, algo, spec.force_precision)
                    argv = ["run", "--algo", algo, "--seeds", str(seed), *where, *common, "--precision", precision, *extra,
                            *(x for item in sets for x in ("--set", item))]
                    expected = {"algo": algo, "task": task, "seed": seed, "eval_every": protocol.eval_every,
                                "eval_episodes": protocol.eval_episodes, "precision": precision,
                                "precision_detail": PRECISIONS[precision],
                                "env_id": env_id, "eval_seed": run_eval_seed(seed),
                                "hparams": json.loads(json.dumps(dataclasses.asdict(cfg))), "steps": protocol.steps}
                    cells.append(Cell(seen[out], argv, out, log, task=task, algo=algo, label=label, seed=seed,
                                      total_updates=cfg.pretrain_steps + protocol.steps, expected=expected,
                                      schedule=getattr(cfg, "actor_lr_schedule", "constant") != "constant",
                                      data_path=data_path))
    if not cells:
        raise ConfigError(f"{spec.source}: the grid has no cells")
    return cells, protocol


@lru_cache(maxsize=64)
def _sha(path: str) -> str | None:
    return file_sha256(path) if path and Path(path).is_file() else None


def classify(cell: Cell) -> Cell:
    """Set ``cell.state`` (module docstring) from what its folder holds and, for a cell the folder
    does not show finished, from an earlier sweep's failure record (one written for other
    arguments than this cell's is stale and ignored)."""
    cfg_path = cell.out / "config.json"
    cell.state, cell.reason, cell.done_updates = "new", "", 0
    if cfg_path.exists():
        try:
            old = loads_config(cfg_path.read_text())
            if not isinstance(old, dict):
                raise ValueError("not a JSON object")
        except (OSError, ValueError) as e:
            cell.state = "mismatch"
            cell.reason = (f"{cfg_path}: damaged ({e}); move the folder aside (or run that cell alone with `bench run "
                           f"... --restart`, which does)")
            return cell
        diff = config_differences(recorded_precision(old), cell.expected, [k for k in cell.expected if k != "steps"])
        sha = _sha(cell.data_path)
        if sha and old.get("dataset_sha256") and old["dataset_sha256"] != sha:
            diff.append(f"dataset ({cell.data_path} is not the file it was trained on)")
        if old.get("steps") != cell.expected["steps"] and cell.schedule:
            diff.append("steps (its learning-rate schedule runs over the run's steps)")
        if diff:
            cell.state, cell.reason = "mismatch", f"{cell.out} holds a run with a different {', '.join(diff)}"
            return cell
        if old.get("status") == "diverged":
            cell.state, cell.reason = "diverged", str(old.get("status_reason", ""))
            return cell
        problem = config_problem(old)
        try:  # damaged records, or another run's, are refused as a resume and a report refuse them
            if problem:
                raise RunError(f"{cfg_path}: damaged: {problem}. Use --restart to move the folder aside and start "
                               f"again.")
            recs = RunFolder(cell.out, old, old.get("seed", 0)).checked_records(", so the cell is not run or counted")
        except RunError as e:  # (bench sweep has no --restart: a single `bench run` of the cell has)
            cell.state = "mismatch"
            cell.reason = str(e).replace("Use --restart to move the folder aside and start again.",
                                         "Move the folder aside (or run that cell alone with `bench run ... --restart`, "
                                         "which does).")
            return cell
        evals = [r for r in recs if r.get("type") == "eval"]
        if evals and evals[-1]["step"] >= cell.expected["steps"]:  # finished, with or without its checkpoint
            cell.state, cell.done_updates = "done", cell.total_updates
            cell.failure_path.unlink(missing_ok=True)  # an older failure record is stale now
            return cell
        if evals and not (cell.out / "checkpoint.pt").exists():
            cell.state = "mismatch"
            cell.reason = (f"{cell.out} has evaluations up to step {evals[-1]['step']:,} but no checkpoint.pt to "
                           f"continue from; move the folder aside to start that cell again")
            return cell
        cell.state = "partial" if recs else "new"
        cell.done_updates = max((r["update"] for r in recs), default=0)
    if cell.failure_path.exists():
        try:
            rec = json.loads(cell.failure_path.read_text())
        except (OSError, ValueError):
            rec = {"argv": cell.argv, "reason": f"{cell.failure_path} (unreadable)"}
        if [a for a in rec.get("argv", []) if a != "--restart"] == cell.argv:
            cell.state, cell.reason = "failed", str(rec.get("reason", ""))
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
