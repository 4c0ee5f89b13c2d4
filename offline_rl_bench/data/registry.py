"""The task registry (``datasets/tasks.toml``) and loading a dataset by task id or by path. (The one
reference-score table, ``datasets/ref_scores.csv``, is read by ``eval/scores.py``.)"""

from __future__ import annotations

import functools
import tomllib
from dataclasses import dataclass
from pathlib import Path

from offline_rl_bench.data.d4rl import env_from_filename, read_d4rl
from offline_rl_bench.data.dataset import Dataset, check_actions, check_fits_env
from offline_rl_bench.data.minari import is_minari, read_minari
from offline_rl_bench.errors import ConfigError, DatasetError
from offline_rl_bench.paths import DATASETS_DIR, cache_dir, d4rl_dir


@functools.cache
def _registry() -> dict:
    with open(DATASETS_DIR / "tasks.toml", "rb") as f:
        return tomllib.load(f)


def default_task() -> str:
    return _registry()["default_task"]


def env_families() -> dict[str, str]:
    """env family (``hopper``) -> gymnasium id (``Hopper-v4``)."""
    return {name: e["gym_id"] for name, e in _registry()["envs"].items()}


def replica_targets(family: str) -> dict:
    """The data levels a replica of this env family aims at (``datasets/tasks.toml``)."""
    e = _registry()["envs"][family]
    return {k: e[k] for k in ("d4rl_medium_return", "d4rl_expert_return", "medium_data_return", "expert_min_return")
            if k in e}


def family_of(env_id: str) -> str | None:
    """``Hopper-v4`` / ``Hopper-v5`` / ``hopper`` -> ``hopper``; None if not a known family."""
    base = env_id.split("-")[0].lower()
    return base if base in env_families() else None


@dataclass(frozen=True)
class Task:
    id: str
    env: str  # family, e.g. "hopper"
    dataset: str  # e.g. "medium-replay"
    suite: str  # "d4rl" or "replica"
    gym_id: str

    @property
    def path(self) -> Path:
        if self.suite == "d4rl":
            version = _registry()["suites"]["d4rl"]["version"]
            return d4rl_dir() / f"{self.env}_{self.dataset.replace('-', '_')}-{version}.hdf5"
        return cache_dir() / "replicas" / f"{self.env}_{self.dataset.replace('-', '_')}-replica.hdf5"

    @property
    def kind(self) -> str:
        return "d4rl" if self.suite == "d4rl" else "replica"


def all_tasks() -> list[Task]:
    reg = _registry()
    out = []
    for suite, spec in reg["suites"].items():
        suffix = spec["version"] if suite == "d4rl" else "replica"
        for env, gym_id in env_families().items():
            for ds in spec["datasets"]:
                out.append(Task(f"{env}-{ds}-{suffix}", env, ds, suite, gym_id))
    return out


def get_task(task_id: str) -> Task:
    for t in all_tasks():
        if t.id == task_id:
            return t
    near = [t.id for t in all_tasks() if t.env in task_id or t.dataset in task_id][:6]
    raise ConfigError(
        f"unknown task '{task_id}'. Known tasks look like hopper-medium-v2 (D4RL) or "
        f"hopper-random-replica (generated here)"
        + (f"; close matches: {', '.join(near)}" if near else "")
        + ". `bench list` shows them all."
    )


def check_task_name_for_data(task_name: str, env_id: str, source: str | Path, ds: Dataset | None = None) -> None:
    """``--task NAME`` with ``--dataset``: NAME labels the results. A registry task's name is
    refused for data of another env (another family or version): the results would be filed,
    normalised and set against published numbers as that task's."""
    known = next((t for t in all_tasks() if t.id == task_name), None)
    if known is not None and env_id != known.gym_id:
        raise ConfigError(f"--task {task_name} is a registry task on {known.gym_id}, but {source} is {env_id} data: "
                          f"its results would be filed, normalised and compared as {task_name}'s. Leave --task out "
                          f"(the file's name is used) or give a name that is not a registry task's")
    if known is not None and ds is not None and (ds.kind == "replica") != (known.kind == "replica"):
        what = "one of this suite's replicas" if ds.kind == "replica" else f"a {ds.kind} file, not that replica"
        raise ConfigError(f"--task {task_name} is a {known.kind} task, but {source} is {what}: its results would be "
                          f"filed and normalised as {task_name}'s, and every other command would then read the run as "
                          f"damaged. Leave --task out (the file's name is used), give a name that is not a registry "
                          f"task's" + (f", or run the replica itself with --task {task_name} alone"
                                       if known.kind == "replica" else ""))
    if known is not None and known.suite == "d4rl" and ds is not None and (why := d4rl_mismatch(ds, known)):
        raise ConfigError(f"--task {task_name} is D4RL's task, but {source} is not D4RL's file ({why}): its results "
                          f"would be set against published D4RL scores. Give a name that is not a registry task's")


def check_env_for_task(env: str, task: Task) -> None:
    """``--env`` beside a registry ``--task`` (no ``--dataset``) must name the task's own env."""
    if env_families().get(env, env) != task.gym_id:
        raise ConfigError(f"--env {env} does not fit --task {task.id}, whose env is {task.gym_id} "
                          f"(--env is for --dataset files)")


def load_task(task: Task, progress: bool = True, clip_actions: bool = False) -> Dataset:
    """Read a task's dataset file. A missing D4RL file is an error that says where it looked;
    a missing replica is made by ``offline_rl_bench.replicas.load_task``, which calls this."""
    path = task.path
    if not path.exists():
        if task.suite == "d4rl":
            raise DatasetError(
                f"task {task.id}: dataset file not found at {path} "
                f"(looked in $D4RL_DATASET_DIR, else ~/.d4rl/datasets). D4RL files cannot be "
                f"downloaded on this machine: copy {path.name} there, or set D4RL_DATASET_DIR "
                f"to the folder that holds it, or run on any D4RL-layout file with "
                f"`bench run --dataset PATH --env {task.gym_id}`, or on a replica made here: "
                f"`bench run --task {task.env}-random-replica`. No other dataset is substituted."
            )
        raise DatasetError(f"task {task.id}: replica not found at {path}")
    ds = read_d4rl(path, kind=task.kind)
    if task.suite == "d4rl" and (why := d4rl_mismatch(ds, task)):
        raise DatasetError(f"{path}: not D4RL's {task.id} file: {why}. Run it as a dataset of your own: "
                           f"`bench run --dataset {path} --task NAME` (its results are then not compared with "
                           f"published D4RL scores)")
    ds.kind = task.kind
    ds.env_id = task.gym_id
    check_fits_env(ds, task.gym_id)
    ds.meta["clipped_actions"] = check_actions(ds, task.gym_id, clip_actions)
    return ds


def resolve_env(dataset: Dataset, env: str | None) -> str:
    """The gymnasium env for a dataset given by path: ``--env``, else what the file says. A file
    that names another env family than ``--env`` is refused (walker2d and halfcheetah data have
    the same sizes, so only the name can tell them apart)."""
    declared = dataset.env_id or env_families().get(env_from_filename(dataset.source) or "", None)
    if env:
        env_id = env_families().get(env, env)  # `hopper` -> Hopper-v4; a gymnasium id as given
        if declared and family_of(declared) and family_of(env_id) and family_of(declared) != family_of(env_id):
            raise DatasetError(
                f"{dataset.source}: the file is for {declared} (its "
                f"{'metadata' if dataset.env_id else 'D4RL file name'} says so) but --env is {env_id}. "
                f"Pass the matching --env, or rename the file if its name is wrong."
            )
        if dataset.env_id and dataset.env_id != env_id and family_of(dataset.env_id) == family_of(env_id):
            # recorded on another version of the env (Minari's env_spec, a replica's attributes):
            # v4 and v5 differ in rewards and physics, so its results would be for another env
            raise DatasetError(
                f"{dataset.source}: the data was recorded on {dataset.env_id} (its metadata says so) but --env is "
                f"{env_id}, another version of that env (their rewards and dynamics differ). Drop --env, or pass "
                f"--env {dataset.env_id}.")
        return env_id
    if dataset.env_id:
        return dataset.env_id
    fam = env_from_filename(dataset.source)
    if fam and fam in env_families():
        return env_families()[fam]
    raise DatasetError(
        f"{dataset.source}: the file does not say which env it belongs to; pass --env "
        f"(for example --env Hopper-v4)"
    )


def load_path(path: str | Path, env: str | None = None, clip_actions: bool = False) -> tuple[Dataset, str]:
    """Read a D4RL-layout file or a Minari dataset (directory or id) and check it fits its env."""
    p = Path(path).expanduser()
    if p.exists() and not (p.is_file() or p.is_dir()):  # a FIFO or a device: reading it would block or never end
        raise DatasetError(f"{p}: not a regular file or a folder (a pipe, socket or device); give a dataset file")
    if p.name == "main_data.hdf5" and (p.parent / "metadata.json").is_file():  # a Minari dataset's episode file
        p = p.parent
    if is_minari(p) or (not p.exists() and not p.suffix):
        ds = read_minari(p if p.exists() else path)
    else:
        ds = read_d4rl(p)
    env_id = resolve_env(ds, env)
    check_fits_env(ds, env_id)
    ds.meta["clipped_actions"] = check_actions(ds, env_id, clip_actions)
    ds.env_id = env_id
    return ds, env_id
#: How far a file's transition count may be from D4RL's for the task it is named after.
SIZE_TOLERANCE = 0.005


def d4rl_mismatch(ds: Dataset, task: Task) -> str | None:
    """Why ``ds`` is not D4RL's file of ``task`` (None when its layout and size are D4RL's): D4RL's
    -v2 files hold infos/qpos and infos/qvel and a known number of transitions
    (datasets/tasks.toml, [suites.d4rl.transitions])."""
    if not ds.meta.get("d4rl_infos", False):
        return f"it has no infos/qpos and infos/qvel, which D4RL's {task.id} file has"
    return _d4rl_size_mismatch(ds.meta.get("rows", len(ds)), task)


def _d4rl_size_mismatch(rows: int, task: Task) -> str | None:
    """Why a file of ``rows`` transitions is not D4RL's ``task`` by its size, or None (within
    SIZE_TOLERANCE of datasets/tasks.toml's [suites.d4rl.transitions], or no count known)."""
    known = _registry()["suites"]["d4rl"].get("transitions", {}).get(f"{task.env}-{task.dataset}")
    if known and abs(rows - known) > SIZE_TOLERANCE * known:
        return f"it holds {rows:,} transitions, where D4RL's {task.id} has {known:,}"
    return None


def recorded_task_problem(config: dict) -> str | None:
    """Where a run's config.json contradicts the registry task it names, or None: another env, a
    dataset kind other than the task's (a replica reported as D4RL's file, or the reverse), or, for
    a D4RL task, a dataset whose size is not D4RL's (a custom file passed off as the task). Runs on
    names that are not registry tasks are not checked."""
    known = next((t for t in all_tasks() if t.id == config.get("task")), None)
    if known is None:
        return None
    if config.get("env_id") is not None and config["env_id"] != known.gym_id:
        return f"env_id is {config['env_id']!r}, but registry task {known.id} is {known.gym_id}"
    ds = config.get("dataset") or {}
    kind = config.get("dataset_kind", ds.get("kind"))
    # a replica task's data is a replica; a D4RL task's is not (read by --dataset it is "d4rl-layout")
    if kind is not None and (kind == "replica") != (known.kind == "replica"):
        return f"dataset_kind is {kind!r}, but registry task {known.id} is a {known.kind} task"
    rows = ds.get("transitions")
    if known.suite == "d4rl" and isinstance(rows, int):  # the file's rows: its transitions and those dropped
        why = _d4rl_size_mismatch(rows + ds.get("dropped_transitions", 0), known)
        if why:
            return f"its dataset: {why}: not D4RL's file"
    return None


def dataset_label(ds: Dataset, given: str | Path) -> tuple[str, str]:
    """The task name a ``--dataset`` is reported under, and why:

    - a Minari dataset: its id with the namespace kept (``mujoco/hopper/medium-v0`` ->
      ``mujoco-hopper-medium-v0``), so that two envs' ``medium-v0`` do not share a label;
    - a file named as a registry task's (``hopper_medium-v2.hdf5``, ``hopper_medium-replica.hdf5``):
      that task, so its per-task settings and published columns apply (its sizes and env were
      already checked against the task's env);
    - otherwise the file's name."""
    if ds.kind == "minari" and ds.meta.get("dataset_id"):
        return str(ds.meta["dataset_id"]).replace("/", "-"), f"Minari id {ds.meta['dataset_id']}"
    name = Path(given).name.removesuffix(".hdf5")
    for t in all_tasks():
        if t.path.name.removesuffix(".hdf5") == name and (t.kind == "replica") == (ds.kind == "replica"):
            if ds.env_id and family_of(ds.env_id) != t.env:
                break
            if ds.env_id and ds.env_id != t.gym_id:  # the same family, another version (--env Hopper-v5)
                raise ConfigError(
                    f"{given}: the file is named as registry task {t.id}, whose env is {t.gym_id}, but it is run as "
                    f"{ds.env_id} data: its results would be filed, normalised and compared as {t.id}'s. Drop "
                    f"--env (or pass --env {t.gym_id}), or give --task NAME with a name that is not a registry task's")
            if t.suite == "d4rl" and (why := d4rl_mismatch(ds, t)):
                return name, (f"the file's name: it is named like D4RL's {t.id}, but {why}, so it is a custom "
                              f"dataset (no published scores beside it)")
            return t.id, f"the file name {Path(given).name} is registry task {t.id}'s"
    return name, "the file's name"
