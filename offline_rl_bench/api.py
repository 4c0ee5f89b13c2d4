"""The suite from Python, for notebooks and scripts (docs/api.md): train a run, read run records,
build a report, evaluate a kept policy. ``bench eval``, ``bench report`` and ``bench export`` are
built on these functions, and ``bench run`` on the same pieces (:func:`train` is one run of it),
so each behaves as its command does: the same checks, the same errors (``BenchError``
subclasses that name the file and the problem), the same run folders.

    from offline_rl_bench import api

    result = api.train("cql", task="hopper-medium-replica", preset="cpu", seed=0)
    rows = api.evaluations("runs")          # one dict per (run, evaluation step)
    api.report(["runs"], out="reports/mine")
    api.evaluate("runs/hopper-medium-replica/cql/seed0", episodes=20)
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["evaluate", "evaluations", "load_runs", "report", "train"]


def train(algo: str, task: str | None = None, *, dataset: str | Path | None = None, env: str | None = None,
          seed: int = 0, preset: str = "paper", steps: int | None = None, eval_every: int | None = None,
          eval_episodes: int | None = None, log_every: int | None = None, overrides: dict | None = None,
          runs_dir: str | Path = "runs", device: str = "cpu", precision: str = "fp32", progress: bool = False,
          restart: bool = False) -> dict:
    """Train and evaluate one run (``bench run --algo ALGO --seeds SEED``), or resume it from its
    folder ``<runs_dir>/<task>/<algo>/seed<seed>``; returns its result (``final_score``, ``out``,
    ...). ``task``: a registry task (default: the registry's default, hopper-medium-replica), or
    with ``dataset`` (a D4RL-layout file or a Minari dataset) the name to file it under.
    ``overrides``: hyperparameters, as ``--set`` gives them (``{"hidden": [256, 256]}``)."""
    from offline_rl_bench.algos import check_settings, get_algo
    from offline_rl_bench.core.config import preset_layers, resolve
    from offline_rl_bench.data.registry import (
        check_task_name_for_data,
        dataset_label,
        default_task,
        get_task,
        load_path,
    )
    from offline_rl_bench.progress import run_progress
    from offline_rl_bench.replicas import load_task
    from offline_rl_bench.runner import Protocol, Run, RunSpec, resolve_device
    from offline_rl_bench.stack import resolve_precision
    from offline_rl_bench.sweep.spec import check_seed, load_preset, preset_budget

    resolve_device(device)
    table = load_preset(preset)
    protocol = Protocol(steps=steps or table["steps"], eval_every=eval_every or table["eval_every"],
                        eval_episodes=eval_episodes or table["eval_episodes"], log_every=log_every or table["log_every"])
    overrides = dict(overrides or {})
    name = task or default_task()
    cls = get_algo(algo)  # the algorithm and its settings, checked before any data is read
    cfg, _ = resolve(cls.Config, algo, name, overrides, layers=preset_layers(preset, preset_budget(table, algo)))
    check_settings(cls, cfg, algo)
    check_seed(seed, "seed")
    if dataset is not None:
        ds, env_id = load_path(dataset, env)
        if task:
            check_task_name_for_data(task, env_id, dataset, ds)
            why = "--task"
        else:
            name, why = dataset_label(ds, dataset)
        ds.meta["task_from"] = why
    else:
        t = get_task(name)
        ds = load_task(t, progress=progress)
        env_id, name = t.gym_id, t.id
    spec = RunSpec(algo=algo, task=name, seed=seed, dataset=ds, env_id=env_id, protocol=protocol,
                   runs_dir=Path(runs_dir), device=device, overrides=overrides, preset=preset,
                   preset_overrides=preset_budget(table, algo),
                   precision=resolve_precision(precision, device, algo))
    with run_progress(progress, "score") as bars:
        return Run(spec).execute(progress=bars if progress else None, restart=restart)


def load_runs(*paths: str | Path):
    """Every run folder under ``paths`` as ``RunData`` (config, evaluations, train records; a
    damaged folder is kept with ``damage`` saying why, as reports keep it)."""
    from offline_rl_bench.report.runs import load_runs as _load

    return _load([str(p) for p in paths])


def evaluations(*paths: str | Path, as_frame: bool = False, damaged: list | None = None):
    """Every evaluation of the run folders under ``paths``, one row per (run, step), as
    ``bench export`` writes them: a list of dicts, or a pandas DataFrame with ``as_frame``.
    Damaged runs are left out; pass a list as ``damaged`` to receive them (path, why)."""
    from offline_rl_bench.report.export import EVAL_COLUMNS, eval_rows

    runs = load_runs(*paths)
    if damaged is not None:
        damaged.extend((r.path, r.damage) for r in runs if r.damage)
    rows = eval_rows([r for r in runs if not r.damage])
    if not as_frame:
        return rows
    import pandas as pd

    return pd.DataFrame(rows, columns=list(EVAL_COLUMNS))


def report(paths: list[str | Path], out: str | Path, committed: bool = False, **kw) -> dict:
    """``bench report PATHS --out OUT``: Table 1, aggregates, figures and the comparisons into
    ``out``; with ``committed``, from the run records git tracks only. ``kw``: ``compare``,
    ``draw``, ``pdf_titles``, ``curves``, ``baseline`` (as the command's flags)."""
    from offline_rl_bench.report.build import build_committed_report, build_report

    roots = [str(p) for p in paths]
    return build_committed_report(roots, out, **kw) if committed else build_report(roots, out, **kw)


def evaluate(run: str | Path, episodes: int | None = None, seed: int | None = None, source: str = "auto",
             record: bool = False, frames: list | None = None, on_episodes=None) -> dict:
    """``bench eval RUN``: a run's checkpoint or kept policy evaluated again (checked to be the
    run's), by default with the run's own episodes and evaluation seeds; with ``record``, kept in
    the run folder episode by episode (the result's ``recorded_to`` names the file).
    ``on_episodes(done, total)`` is called as each batch of episodes finishes (progress)."""
    from offline_rl_bench.errors import ConfigError
    from offline_rl_bench.runner import evaluate_run, record_evaluation

    if episodes is not None and episodes < 1:
        raise ConfigError(f"episodes {episodes}: must be >= 1")
    if source not in ("auto", "checkpoint", "policy"):
        raise ConfigError(f"source {source!r}: choose auto, checkpoint or policy")
    result = evaluate_run(Path(run), episodes, seed, frames, source=source, on_episodes=on_episodes)
    if record:
        result["recorded_to"] = str(record_evaluation(Path(run), result))
    return result
