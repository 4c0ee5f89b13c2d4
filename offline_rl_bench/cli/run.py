"""``bench run`` (train and evaluate, print the score table) and ``bench eval`` (a run's policy
evaluated again), each parser beside its handler."""

from __future__ import annotations

import os
import sys
from pathlib import Path

from offline_rl_bench.cli.common import _apply_wandb_flags, _Once, _preset_help, _wandb_flags
from offline_rl_bench.errors import (
    BenchError,
    ConfigError,
)
from offline_rl_bench.stack import PRECISION_CHOICES


def cmd_run(args) -> int:
    _apply_wandb_flags(args)
    from offline_rl_bench.algos import get_algo
    from offline_rl_bench.data.registry import (
        check_env_for_task,
        check_task_name_for_data,
        dataset_label,
        default_task,
        get_task,
        load_path,
    )
    from offline_rl_bench.loggers import parse_loggers
    from offline_rl_bench.progress import console, run_progress
    from offline_rl_bench.replicas import load_task
    from offline_rl_bench.report.summary import print_summary
    from offline_rl_bench.runner import Protocol, Run, RunSpec, dataset_provenance, resolve_device
    from offline_rl_bench.stack import resolve_precision
    from offline_rl_bench.sweep.spec import (
        check_name,
        load_preset,
        parse_algos,
        parse_seeds,
        preset_budget,
        resolve_variant,
        split_overrides,
        sweep_field,
        sweep_variants,
    )
    from offline_rl_bench.threads import choose_threads

    threads, threads_why = choose_threads(args.threads)
    algos = parse_algos(args.algo)
    seeds = parse_seeds(args.seeds)
    preset = load_preset(args.preset)
    resolve_device(args.device)  # before a dataset is read or a folder made
    for a in algos:
        resolve_precision(args.precision, args.device, a, args.force_precision)

    def pick(flag: str, key: str) -> int:
        v = getattr(args, flag)
        v = preset[key] if v is None else v  # 0 is a value, not "unset"
        if v < 1:
            raise ConfigError(f"--{flag.replace('_', '-')} {v}: must be >= 1")
        return v

    protocol = Protocol(steps=pick("steps", "steps"), eval_every=pick("eval_every", "eval_every"),
                        eval_episodes=pick("eval_episodes", "eval_episodes"), log_every=pick("log_every", "log_every"))
    if args.jobs < 1:
        raise ConfigError(f"--jobs {args.jobs}: must be >= 1")
    overrides = split_overrides(args.set or [], algos)
    loggers = parse_loggers(args.logger)
    if args.task:
        check_name(args.task, "--task", hint="")
    variants = sweep_variants(args.sweep, algos, overrides)

    def check_settings(task_name: str) -> None:
        for a, label, over in variants:  # every variant's settings checked before anything runs
            resolve_variant(a, task_name, over, args.preset, preset_budget(preset, a), sweep_field(args.sweep) if label else None)

    # --set values checked before a dataset is read (or a replica made, which takes minutes)
    check_settings(args.task or (Path(args.dataset).name if args.dataset else default_task()))
    if args.dataset:
        ds, env_id = load_path(args.dataset, args.env, clip_actions=args.clip_actions)
        if args.task:
            task_name, task_why = args.task, "--task"
            check_task_name_for_data(args.task, env_id, args.dataset, ds)
        else:
            task_name, task_why = dataset_label(ds, args.dataset)
            check_name(task_name, "the dataset's name")
        ds.meta["task_from"] = task_why
    else:
        task = get_task(args.task or default_task())
        if args.env:
            check_env_for_task(args.env, task)
        ds = load_task(task, progress=not args.no_progress, clip_actions=args.clip_actions)
        env_id, task_name = task.gym_id, task.id
    console.print(f"[bold]dataset[/] {ds.source} ({ds.kind}, {len(ds):,} transitions, env {env_id}); "
                  f"{threads} torch thread{'s' if threads > 1 else ''} ({threads_why})")
    if ds.meta.get("clipped_actions"):
        console.print(f"  --clip-actions: {ds.meta['clipped_actions']:,} action values outside the env's action space "
                      f"were clipped to it")
    if ds.meta.get("dropped_transitions"):
        console.print(f"  the file has no next_observations: {ds.meta['dropped_transitions']} timeout "
                      f"transitions without a successor state were dropped")
    check_settings(task_name)  # again, under the task's own name (its per-task table)
    if args.vectorize_seeds:
        from offline_rl_bench.core.seedstack import COMPILE_REFUSAL, check_vectorizable

        if args.jobs > 1:
            raise ConfigError("--vectorize-seeds trains an algorithm's seeds in one process and --jobs runs them in "
                              "separate processes: choose one")
        if args.compile:
            raise ConfigError(COMPILE_REFUSAL)
        for a in algos:
            check_vectorizable(get_algo(a), a)
    if args.jobs > 1:
        return _run_parallel(args, task_name)
    prov = dataset_provenance(ds)
    # Seed-major: every algorithm's first seed before any second seed, so that a grid cut short
    # still compares all algorithms.
    runs = [Run(RunSpec(algo=a, task=task_name, seed=s, dataset=ds, env_id=env_id, protocol=protocol,
                        runs_dir=Path(args.runs_dir), device=args.device, overrides=over,
                        preset=args.preset, preset_overrides=preset_budget(preset, a), label=label,
                        swept=sweep_field(args.sweep) if label else None,
                        precision=resolve_precision(args.precision, args.device, a, args.force_precision),
                        loggers=tuple(loggers), compile=args.compile), prov)
            for s in seeds for a, label, over in variants]
    results = []
    with run_progress(not args.no_progress, "score") as prog:
        if args.vectorize_seeds:  # one stack per (algorithm, setting): all its seeds at once
            from offline_rl_bench.runner import execute_seed_stack

            for a, label, _ in variants:
                group = [r for r in runs if (r.spec.algo, r.spec.label) == (a, label)]
                results += execute_seed_stack(group, progress=prog, restart=args.restart)
        else:
            for run in runs:
                results.append(run.execute(progress=prog, restart=args.restart))
    diverged = [r for r in results if r.get("status") == "diverged"]
    for r in diverged:
        console.print(f"[bold red]diverged[/]: {r['algo']} {r['task']} s{r['seed']}: {r['reason']}; the run stopped "
                      f"there (status in {r['out']}/config.json)")
    print_summary(results, protocol)
    if args.report:
        from offline_rl_bench.report.build import build_report

        res = build_report([args.runs_dir], Path("reports") / Path(args.runs_dir).resolve().name)
        print(f"report: {res['out'] / 'index.html'}")
    return 3 if diverged else 0


def _run_parallel(args, task_name: str) -> int:
    """``bench run --jobs N``: the grid as one ``bench run`` subprocess per cell on the local
    executor (sweep/), failed cells tried again by the next run of the same command."""
    from offline_rl_bench.sweep.driver import run_grid
    from offline_rl_bench.sweep.executors import LocalExecutor
    from offline_rl_bench.sweep.spec import GridSpec

    spec = GridSpec(groups=[{"algo": args.algo, "task": task_name, "seeds": args.seeds, "sweep": args.sweep,
                             "set": args.set or []}],
                    preset=args.preset, runs_dir=args.runs_dir, steps=args.steps, eval_every=args.eval_every,
                    eval_episodes=args.eval_episodes, log_every=args.log_every, device=args.device,
                    precision=args.precision, force_precision=args.force_precision, logger=args.logger,
                    clip_actions=args.clip_actions, compile=args.compile, dataset=args.dataset, env=args.env)
    return run_grid(spec, LocalExecutor(args.jobs), report=args.report, restart=args.restart,
                    progress=not args.no_progress, record_failures=False)


def cmd_eval(args) -> int:
    import json

    from rich.console import Console
    from rich.table import Table

    from offline_rl_bench import api
    from offline_rl_bench.progress import console, table_width

    if args.episodes is not None and args.episodes < 1:
        raise ConfigError(f"--episodes {args.episodes}: must be >= 1")
    from offline_rl_bench.runner import MAX_EPISODES

    if args.episodes is not None and args.episodes > MAX_EPISODES:
        raise ConfigError(f"--episodes {args.episodes}: at most {MAX_EPISODES:,}")
    if args.seed is not None and not 0 <= args.seed < 2**31:
        raise ConfigError(f"--seed {args.seed}: an evaluation seed is a whole number from 0 to 2**31 - 1")
    folders, given = [], set()
    for r in args.runs:  # each folder once, however it is spelled
        if (key := os.path.abspath(r)) in given:
            print(f"bench eval: {r}: given twice, evaluated once", file=sys.stderr)
            continue
        given.add(key)
        folders.append(Path(r))
    for f in folders:  # every folder checked before any is evaluated
        if not (f / "config.json").is_file():
            raise ConfigError(f"{f}: no config.json: bench eval takes run folders of `bench run`, e.g. "
                              f"reports/cpu-walker-cheetah/runs/walker2d-medium-replica/cql/seed0")
    if args.video is not None:
        from offline_rl_bench.fsutil import check_output_folder

        runs_dirs = []  # the runs dir above each folder laid out as <runs dir>/<run id> (its config's)
        for f in folders:
            try:
                rid = json.loads((f / "config.json").read_text()).get("run_id")
            except (OSError, ValueError, AttributeError):
                rid = None
            parts = f.resolve().parts
            if isinstance(rid, str) and "/".join(parts[-3:]) == rid:
                runs_dirs.append(f.resolve().parents[2])
        check_output_folder(Path(args.video), "--video", reads=runs_dirs)
    if args.video:
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering
        Path(args.video).mkdir(parents=True, exist_ok=True)
    rows, failed = [], []
    from offline_rl_bench.eval.evaluate import MAX_ENVS
    from offline_rl_bench.progress import run_progress

    for f in folders:
        frames = [] if args.video else None
        bar, tid = None, None

        def on_episodes(done, total, f=f):  # a bar where the evaluation takes more than one batch
            nonlocal bar, tid
            if total <= MAX_ENVS or args.no_progress:
                return
            if bar is None:
                bar = run_progress(True, unit="episodes").__enter__()
                tid = bar.add_task(f"eval {f}", total=total)
            bar.update(tid, completed=done)

        try:
            r = api.evaluate(f, args.episodes, args.seed, source=args.source, record=args.record, frames=frames,
                             on_episodes=on_episodes)
        except BenchError as e:  # the other folders are still evaluated, and this one named at the end
            if bar is not None:
                bar.__exit__(None, None, None)
                bar = None
            if len(folders) == 1:
                raise
            failed.append(str(e))
            print(f"bench eval: {f}: not evaluated: {e}", file=sys.stderr)
            continue
        finally:
            if bar is not None:
                bar.__exit__(None, None, None)
        if frames:
            from PIL import Image

            path = Path(args.video) / (r["run"].replace("/", ".") + ".gif")
            images = [Image.fromarray(x) for x in frames[::2]]  # every second step: 62.5 frames/s of sim time
            images[0].save(path, save_all=True, append_images=images[1:], duration=32, loop=0)
            r["video"] = str(path)
            console.print(f"video: {path} (the first episode, {len(frames)} steps)")
        r["folder"] = str(f)
        rows.append(r)
    if args.json:
        from offline_rl_bench.records import jsonable  # strict JSON: a diverged policy's NaN return is null

        print(json.dumps(jsonable(rows), indent=1, default=str, allow_nan=False))
        return _eval_status(folders, rows, failed)
    t = Table(title="bench eval", width=table_width())
    for col in ("run", "step", "from", "episodes", "return", "score (D4RL refs)", "score (own refs)", "recorded"):
        t.add_column(col, overflow="fold")  # run names in full, folded over lines where the table is narrow
    for r in rows:
        score = "—" if r["score_mean"] is None else f"{r['score_mean']:.1f} ± {r['score_std']:.1f}"
        own = f"{r['score_own_mean']:.1f} ± {r['score_own_std']:.1f}" if "score_own_mean" in r else "—"
        rec = ("—" if r["recorded_return_mean"] is None else
               f"{r['recorded_return_mean']:.1f}" + {True: " (identical)", False: " (differs)", None: ""}[
                   r["matches_record"]])
        t.add_row(r["run"], f"{r['step']:,}", r["source"], str(r["episodes"]), f"{r['return_mean']:.1f} ± {r['return_std']:.1f}",
                  score, own, rec)
    if rows:
        Console(width=table_width()).print(t)
    return _eval_status(folders, rows, failed)


def _eval_status(folders, rows, failed) -> int:
    """0 when every folder was evaluated and none differs from its record where it must not; else
    1, after saying which were not evaluated, and which differ.

    A run's own seeds and episodes at an evaluated step give its record back episode for episode
    on the CPU kernels and stack that made it, so a difference there says the policy, the env or
    the folder changed: that is an error. Made on another CPU (or stack), float32 rounding may
    change an episode, so a difference is reported, with both CPUs, and is not an error."""
    bad = 0
    for r in rows:
        if r.get("matches_record") is not False:
            continue
        made_on = ", ".join(r.get("made_on") or ["an unrecorded CPU"])
        what = f" ({r['difference']})" if r.get("difference") else ""
        if r.get("made_here"):
            bad += 1
            print(f"bench eval: {r.get('folder', r['run'])}: step {r['step']:,} evaluated with the run's own seeds and "
                  f"episodes differs from the run's record{what}, on the CPU kind and stack that made it ({made_on}), "
                  f"where it is the same episode for episode: the policy, the env or the folder changed", file=sys.stderr)
        else:
            print(f"bench eval: {r.get('folder', r['run'])}: step {r['step']:,} differs from the run's record{what}; "
                  f"the run was {r.get('not_made_here') or 'made elsewhere'}: float32 rounding may differ between "
                  f"the two and change episodes, so this is not an error", file=sys.stderr)
    if failed:
        print(f"bench eval: {len(rows)} of {len(folders)} run folder(s) evaluated; {len(failed)} not (above)",
              file=sys.stderr)
    return 1 if failed or bad else 0


def add_run(sub) -> None:
    """``bench run``'s parser."""
    r = sub.add_parser("run", help="train and evaluate algorithms on a task or dataset, print a score table")
    r.add_argument("--algo", default="bc,td3bc", help="comma-separated algorithms (default: bc,td3bc; `bench list`)")
    r.add_argument("--task", help="task id, e.g. hopper-medium-v2 or hopper-random-replica (default: the registry's default)")
    r.add_argument("--dataset", help="a D4RL-layout .hdf5 file, or a Minari dataset directory or id, instead of --task")
    r.add_argument("--env", help="gymnasium env for --dataset (default: what the dataset says), e.g. Hopper-v4 or hopper")
    r.add_argument("--seeds", default="0", help="comma-separated seeds (default: 0)")
    r.add_argument("--preset", default="paper", help=f"protocol: {_preset_help()}")
    r.add_argument("--steps", type=int, help="gradient steps (overrides the preset)")
    r.add_argument("--eval-every", type=int, help="evaluate every N steps (overrides the preset)")
    r.add_argument("--eval-episodes", type=int, help="episodes per evaluation (overrides the preset)")
    r.add_argument("--log-every", type=int, help="write a train record every N steps")
    r.add_argument("--device", default="cpu", help="cpu or cuda (default: cpu)")
    r.add_argument("--precision", default="fp32", choices=list(PRECISION_CHOICES),
                   help="fp32 (default), or bf16: the losses under bfloat16 autocast; output layers, losses, Adam "
                        "and the TD term (Bellman targets, Q of dataset actions; its gradient too) in fp32 (see docs, "
                        "Precision). bf16 is refused where the CPU has no native bf16 matmul (AMX, AVX512-BF16); "
                        "auto: bf16 where native and checked for the algorithm (cql, pbrs), else fp32")
    r.add_argument("--force-precision", action="store_true",
                   help="run --precision bf16 even where the CPU emulates it (about 17x slower than fp32 for CQL)")
    r.add_argument("--compile", action="store_true",
                   help="torch.compile the update: the whole update (losses, gradients, Adam, targets) as one graph "
                        "for SAC, TD3+BC, IQL and BC, each network for the others (falls back to eager, with a warning, where it cannot compile); see "
                        "docs/precision-and-compile.md, `--compile`")
    r.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a hyperparameter, e.g. --set alpha=2.5 or --set td3bc.actor_lr=1e-4 (repeatable)")
    r.add_argument("--runs-dir", default="runs", help="where run folders go (default: runs)")
    r.add_argument("--sweep", metavar="FIELD=V1,V2", action=_Once,
                   help="one run per value, e.g. --sweep c=0.3,0.5,0.7,0.9 (Figure 2)")
    r.add_argument("--report", action="store_true", help="write `bench report` of --runs-dir at the end")
    r.add_argument("--logger", default="jsonl",
                   help="record sinks, comma-separated: jsonl (always), tensorboard, wandb (offline unless WANDB_MODE)")
    _wandb_flags(r)
    r.add_argument("--clip-actions", action="store_true",
                   help="clip dataset actions outside the env's action space (default: such a dataset is an error)")
    r.add_argument("--restart", action="store_true",
                   help="move each run's existing folder aside (<folder>.old-<time>, never deleted) and start it again")
    r.add_argument("--threads", type=int,
                   help="torch CPU threads (default: the cores idle at start, i.e. cores minus the load average)")
    r.add_argument("--jobs", type=int, default=1,
                   help="run the (algorithm, seed) grid in N processes with one torch thread each (default 1)")
    r.add_argument("--vectorize-seeds", action="store_true",
                   help="train the seeds of each algorithm as one batched program in this process (bc, td3bc, iql, "
                        "sac; each seed still gets its own run folder and equals a run made alone); see "
                        "docs/precision-and-compile.md, `--vectorize-seeds`")
    r.add_argument("--no-progress", action="store_true", help="no progress bars")
    r.set_defaults(func=cmd_run)



def add_eval(sub) -> None:
    """``bench eval``'s parser."""
    ev = sub.add_parser("eval", help="evaluate run folders' policies again: the checkpoint, or the kept final "
                                     "policy (optionally with a video)")
    ev.add_argument("runs", nargs="+", help="run folders, e.g. runs/hopper-medium-replica/cql/seed0 (with a "
                                            "checkpoint.pt or a policy.npz)")
    ev.add_argument("--from", dest="source", choices=["auto", "checkpoint", "policy"], default="auto",
                    help="what to evaluate: checkpoint.pt, the kept policy.npz, or auto (the checkpoint where there "
                         "is one, else the policy; default)")
    ev.add_argument("--record", action="store_true",
                    help="keep the result, episode by episode, in the run folder as "
                         "evals/<episodes>ep-seed<first seed>-<from>-step<step>.json (e.g. the 100-episode "
                         "final evaluations of the tuning-budget figure)")
    ev.add_argument("--episodes", type=int, help="episodes (default: the run's eval_episodes)")
    ev.add_argument("--seed", type=int, help="first evaluation seed (default: the run's own, which reproduces the "
                                             "recorded evaluation at the checkpoint's step)")
    ev.add_argument("--video", metavar="DIR", help="write the first episode as an animated GIF into DIR "
                                                   "(headless rendering: MUJOCO_GL=egl unless set)")
    ev.add_argument("--json", action="store_true", help="print the results as JSON")
    ev.add_argument("--no-progress", action="store_true",
                    help="no progress bar (shown on stderr where an evaluation has more than 10 episodes)")
    ev.set_defaults(func=cmd_eval)

