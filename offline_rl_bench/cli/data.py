"""``bench data`` (make, ship, check and export datasets) and ``bench list`` (algorithms, tasks and
presets)."""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path

from offline_rl_bench.cli import expert
from offline_rl_bench.errors import (
    ConfigError,
)


def cmd_list(args) -> int:
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    from offline_rl_bench.algos import ALGORITHMS, get_algo
    from offline_rl_bench.core.config import algo_toml, algo_variants, describe
    from offline_rl_bench.data.registry import all_tasks, default_task
    from offline_rl_bench.paths import cache_dir, d4rl_dir
    from offline_rl_bench.progress import summary_line, table_width
    from offline_rl_bench.replicas.policies import how_made
    from offline_rl_bench.sweep.spec import load_presets, toml_literal

    out = Console(width=table_width())
    if args.fields:
        cls = get_algo(args.fields)
        path = algo_toml(args.fields)
        data = tomllib.loads(path.read_text())
        base, _, variant = args.fields.partition("+")
        own = data.get("variants", {}).get(variant, {}) if variant else {}
        t = Table(title=f"{args.fields} hyperparameters ({path.relative_to(path.parent.parent)}; a preset's "
                        f"departures are in algorithms/presets.toml)")
        for col in ("field", "type", "default", "per task", "meaning"):
            t.add_column(col, overflow="fold")
        for name, typ, doc in describe(cls.Config):
            default = own.get(name, data.get("defaults", {}).get(name))
            per_task = "; ".join(f"{pat}: {toml_literal(tab[name])}" for pat, tab in data.get("tasks", {}).items()
                                 if name in tab)
            t.add_row(name, typ, escape(toml_literal(default) + (f" [variants.{variant}]" if name in own else "")),
                      escape(per_task), escape(doc))
        out.print(t)
        return 0
    t = Table(title="algorithms")
    t.add_column("name")
    t.add_column("backbone")
    t.add_column("summary")
    for name, cls in ALGORITHMS.items():
        base = next((b.name for b in cls.__mro__[1:] if getattr(b, "name", "") in ("sac", "td3")), "-")
        t.add_row(name, base if name not in ("sac", "td3") else "(is the backbone)", summary_line(sys.modules[cls.__module__].__doc__))
        for v, meta in algo_variants(name).items():
            t.add_row(f"{name}+{v}", base, escape(f"{meta.get('label', v)}: {meta.get('follows', '')} "
                                                  f"(algorithms/{name}.toml [variants.{v}])"))
    out.print(t)
    t = Table(title=f"tasks (default: {default_task()})")
    t.add_column("task", no_wrap=True)
    t.add_column("kind")
    t.add_column("env", no_wrap=True)
    t.add_column("file present", no_wrap=True)
    for task in all_tasks():
        if task.path.exists():
            how = "yes"
        elif task.suite != "replica":
            how = "no"
        else:
            how = how_made(task.env, task.dataset)
        t.add_row(task.id, task.kind, task.gym_id, how)
    out.print(t)
    out.print(f"D4RL files are looked for in {d4rl_dir()} (set D4RL_DATASET_DIR), named like "
              f"hopper_medium_replay-v2.hdf5.\nReplicas are generated into {cache_dir() / 'replicas'} "
              f"(set OFFLINE_RL_BENCH_CACHE).")
    presets = load_presets()
    t = Table(title="presets (algorithms/presets.toml)")
    for col in ("preset", "steps", "eval_every", "eval_episodes"):
        t.add_column(col)
    for name, p in presets.items():
        t.add_row(name, f"{p['steps']:,}", f"{p['eval_every']:,}", str(p["eval_episodes"]))
    out.print(t)
    return 0


def cmd_data_random(args) -> int:
    from offline_rl_bench.data.registry import env_families, get_task
    from offline_rl_bench.replicas import load_task
    from offline_rl_bench.replicas.generate import D4RL_SIZE, make_random

    env_id = env_families().get(args.env, args.env)
    if args.out:
        path = Path(args.out)
        if path.exists() and not args.force:
            raise ConfigError(f"{path}: exists; remove it first, or pass --force to replace it")
        make_random(env_id, path, size=D4RL_SIZE if args.size is None else args.size,
                    seed=0 if args.seed is None else args.seed, progress=not args.no_progress)
        print(path)
        return 0
    family = next((f for f, g in env_families().items() if g == env_id), None)
    if family is None:
        raise ConfigError(f"--env {args.env}: give --out for an env outside the registry")
    task = get_task(f"{family}-random-replica")
    if args.size is not None or args.seed is not None:
        raise ConfigError(f"--size/--seed: the default output is task {task.id}'s file, which is made by the task's own "
                          f"recipe (its size and seed; `bench list` shows it); give --out for another dataset")
    if task.path.exists():
        if not args.force:
            raise ConfigError(f"{task.path}: task {task.id}'s file exists (runs record its sha256); pass --force to "
                              f"make it again")
        task.path.unlink()
    load_task(task, progress=not args.no_progress)  # made as every run of the task would make it
    print(task.path)
    return 0


def _replica_path(family: str, kind: str, version: str) -> Path:
    from offline_rl_bench.data.registry import get_task
    from offline_rl_bench.paths import cache_dir

    if version == "v4":
        return get_task(f"{family}-{kind}-replica").path
    return cache_dir() / "replicas" / f"{family}_{kind.replace('-', '_')}-{version}-replica.hdf5"


def _make_one(family: str, args) -> dict:

    from offline_rl_bench.data.registry import env_families
    from offline_rl_bench.replicas.make import PRESETS, make_all
    from offline_rl_bench.replicas.policies import made_dir
    from offline_rl_bench.threads import choose_threads

    choose_threads(1 if args.jobs > 1 and not args.threads else args.threads)
    budget = PRESETS[args.preset]
    gym_id = env_families()[family].replace("-v4", f"-{args.env_version}")
    steps = args.train_steps or budget["train_steps"]
    every = args.checkpoint_every or budget["checkpoint_every"]
    command = (f"bench data make --env {family} --preset {args.preset} --train-steps {steps} --checkpoint-every "
               f"{every} --seed {args.seed}" + (f" --expert-step {args.expert_step}" if args.expert_step else "")
               + (f" --medium-step {args.medium_step}" if args.medium_step else "")
               + (f" --env-version {args.env_version}" if args.env_version != "v4" else "")
               + (f" --size {args.size}" if args.size else ""))
    return make_all(family, gym_id, train_steps=steps, size=args.size or budget["size"], checkpoint_every=every,
                    seed=args.seed, device=args.device, progress=args.jobs == 1 and not args.no_progress,
                    dataset_path=lambda kind: _replica_path(family, kind, args.env_version),
                    out_dir=made_dir(family if args.env_version == "v4" else f"{family}-{args.env_version}", args.seed),
                    expert_step=args.expert_step, medium_step=args.medium_step, command=command)


def cmd_data_make(args) -> int:
    from offline_rl_bench.data.registry import env_families
    from offline_rl_bench.replicas.make import PRESETS
    from offline_rl_bench.sweep.spec import csv_list

    families = csv_list(args.env)
    for f in families:
        if f not in env_families():
            raise ConfigError(f"--env {f}: unknown env family; choose from {', '.join(env_families())}")
    if args.preset not in PRESETS:
        raise ConfigError(f"--preset {args.preset}: choose from {', '.join(PRESETS)}")
    if args.jobs > 1:
        import concurrent.futures as cf
        import multiprocessing as mp

        with cf.ProcessPoolExecutor(max_workers=args.jobs, mp_context=mp.get_context("spawn")) as pool:
            results = dict(zip(families, pool.map(_make_one, families, [args] * len(families)), strict=True))
    else:
        results = {f: _make_one(f, args) for f in families}
    for fam, r in results.items():
        m, e, ref = r["medium_checkpoint"], r["expert_checkpoint"], r["references"]
        print(f"{fam}: medium policy = step {m['step']:,} (return {m['return_mean']:.1f}), expert policy = step "
              f"{e['step']:,} (return {e['return_mean']:.1f}); own references: random "
              f"{ref['random_return_mean']:.1f}, expert {ref['expert_return_mean']:.1f} (10 episodes)")
        print(f"  medium rule: {r['manifest']['medium']['rule']}")
        for kind, path in r["files"].items():
            print(f"  {kind:<14} {path}")
        print(f"  policy folder {r['behavior_dir']} (`bench data ship --env {fam} --seed {args.seed}` ships it)")
    return 0


def cmd_data_ship(args) -> int:
    from offline_rl_bench.data.registry import env_families
    from offline_rl_bench.replicas.make import ship
    from offline_rl_bench.replicas.policies import made_dir

    if args.env not in env_families():
        raise ConfigError(f"--env {args.env}: ship takes an env family ({', '.join(env_families())}); only v4 "
                          f"folders are shipped, since the replicas are v4 tasks")
    bdir = made_dir(args.env, args.seed)
    if not (bdir / "manifest.json").exists():
        raise ConfigError(f"{bdir}: no made policy folder (manifest.json) for --env {args.env} --seed {args.seed}; "
                          f"run `bench data make --env {args.env} --seed {args.seed}` first")
    out = ship(args.env, bdir)
    print(f"shipped {bdir} -> {out}; replicas of {args.env} are now regenerated from it on every machine")
    return 0


def cmd_data_digests(args) -> int:
    from rich.console import Console
    from rich.table import Table

    from offline_rl_bench import stack
    from offline_rl_bench.data.dataset import file_sha256
    from offline_rl_bench.data.registry import env_families, get_task
    from offline_rl_bench.fsutil import atomic_write_json
    from offline_rl_bench.replicas.generate import (
        array_digests,
        make_kind,
        prefix_arrays,
        replica_digests,
        set_aside_if_stale,
    )
    from offline_rl_bench.replicas.make import KINDS
    from offline_rl_bench.replicas.policies import read_manifest, shipped_dir
    from offline_rl_bench.sweep.spec import csv_list

    families = csv_list(args.env)
    for f in families:
        if f not in env_families() or not (shipped_dir(f) / "manifest.json").exists():
            raise ConfigError(f"--env {f}: not an env family with a shipped policy folder; choose from "
                              f"{', '.join(e for e in env_families() if (shipped_dir(e) / 'manifest.json').exists())}")
    diffs = stack.warn_if_unpinned("data")
    if args.write and diffs:
        raise ConfigError(f"--write records digests for every machine to reproduce, so it needs the pinned stack; "
                          f"installed: {stack.describe(diffs)}. Install it with `{stack.FIX}`")
    table = Table(title=f"replica digests on {stack.cpu_label()}")
    for col in ("replica", "sha256", "file", "prefix"):
        table.add_column(col)
    failed = 0
    for fam in families:
        pdir = shipped_dir(fam)
        man = read_manifest(pdir)
        shipped = man.get("replicas", {})
        new = {}
        for kind in KINDS:
            task = get_task(f"{fam}-{kind}-replica")
            if not args.write:
                set_aside_if_stale(task)
            if not task.path.exists():
                task.path.parent.mkdir(parents=True, exist_ok=True)
                make_kind(task.gym_id, kind, task.path, pdir, progress=not args.no_progress, verify=not args.write)
            d = replica_digests(task.gym_id, kind, task.path, pdir) if args.write else None
            sha = d["sha256"] if d else file_sha256(task.path)
            exp = shipped.get(kind, {})
            file_ok = "new" if not exp else ("matches" if exp["sha256"] == sha else "DIFFERS")
            if kind == "medium-expert":
                pre_ok = "-"
            else:
                got = d["prefix"] if d else array_digests(prefix_arrays(task.gym_id, kind, pdir, man))
                pre_ok = "new" if "prefix" not in exp else ("matches" if exp["prefix"] == got else "DIFFERS")
            failed += "DIFFERS" in (file_ok, pre_ok)
            table.add_row(task.id, sha[:16] + "...", file_ok, pre_ok)
            if d:
                new[kind] = d
        if args.write:
            man["replicas"] = new
            atomic_write_json(pdir / "manifest.json", man, indent=2)
    Console().print(table)
    if args.write:
        print(f"recorded in {', '.join(str(shipped_dir(f) / 'manifest.json') for f in families)}")
    return 1 if failed else 0


def cmd_data_export(args) -> int:
    from offline_rl_bench.data.minari import write_minari
    from offline_rl_bench.data.registry import get_task, load_path
    from offline_rl_bench.replicas import load_task

    if args.dataset:
        ds, env_id = load_path(args.dataset, args.env)
        default_id = f"offline-rl-bench/{Path(args.dataset).name.removesuffix('.hdf5').replace('_', '-')}-v0"
    else:
        task = get_task(args.task)
        ds, env_id = load_task(task), task.gym_id
        default_id = f"offline-rl-bench/{task.env}/{task.dataset}-replica-v0" if task.suite == "replica" else \
            f"offline-rl-bench/{task.env}/{task.dataset}-v0"
    path = write_minari(ds, args.id or default_id, env_id=env_id)
    print(f"wrote Minari dataset {args.id or default_id} at {path} (minari.load_dataset reads it)")
    return 0


def add_list(sub) -> None:
    """``bench list``'s parser."""
    ls = sub.add_parser("list", help="algorithms, tasks (and which files are present), presets")
    ls.add_argument("--fields", metavar="ALGO", help="list one algorithm's hyperparameter fields")
    ls.set_defaults(func=cmd_list)



def add_data(sub) -> None:
    """``bench data``'s parsers."""
    d = sub.add_parser("data", help="make datasets")
    dsub = d.add_subparsers(dest="data_command", required=True)
    dr = dsub.add_parser("random", help="collect a uniform-random-action dataset in D4RL layout (a replica)")
    dr.add_argument("--env", default="hopper", help="env family or gymnasium id (default: hopper)")
    dr.add_argument("--size", type=int, help="transitions (default: 1M, as D4RL; needs --out)")
    dr.add_argument("--seed", type=int, help="rollout seed (default: 0; needs --out)")
    dr.add_argument("--out", help="output file (default: the random replica task's file, made by that task's recipe, "
                                  "as a run of it would make it)")
    dr.add_argument("--force", action="store_true", help="replace an existing output file")
    dr.add_argument("--no-progress", action="store_true")
    dr.set_defaults(func=cmd_data_random)

    dm = dsub.add_parser("make", help="train the behaviour SAC online and write the five replicas with dataset cards")
    dm.add_argument("--env", default="hopper", help="env families, comma-separated (hopper,halfcheetah,walker2d)")
    dm.add_argument("--preset", default="d4rl", help="budget: d4rl (1M SAC steps, 1M transitions), small, tiny")
    dm.add_argument("--train-steps", type=int, help="online SAC steps (overrides the preset)")
    dm.add_argument("--size", type=int, help="transitions per rollout dataset (overrides the preset)")
    dm.add_argument("--checkpoint-every", type=int, help="save, evaluate and checkpoint every N steps")
    dm.add_argument("--env-version", default="v4", choices=["v4", "v5"], help="gymnasium MuJoCo version (v4 matches D4RL)")
    dm.add_argument("--seed", type=int, default=0)
    dm.add_argument("--device", default="cpu")
    dm.add_argument("--jobs", type=int, default=1, help="envs generated in parallel processes (1 torch thread each)")
    dm.add_argument("--threads", type=int, help="torch CPU threads (default: torch's; 1 with --jobs)")
    dm.add_argument("--expert-step", type=int, help="take the checkpoint at this step as the expert (default: the final one)")
    dm.add_argument("--medium-step", type=int, help="take the checkpoint at this step as the medium policy (default: the rule)")
    dm.add_argument("--no-progress", action="store_true")
    dm.set_defaults(func=cmd_data_make)

    expert.add_expert(dsub)

    ds_ = dsub.add_parser("ship", help="copy a made behaviour-policy folder into datasets/policies/<env>/")
    ds_.add_argument("--env", required=True, help="env family (hopper, halfcheetah, walker2d)")
    ds_.add_argument("--seed", type=int, default=0, help="the seed it was made with (default 0)")
    ds_.set_defaults(func=cmd_data_ship)

    dg = dsub.add_parser("digests", help="check each replica (made if missing) and its regenerated prefix against "
                                         "the sha256 its shipped manifest names; exit 1 if one differs")
    dg.add_argument("--env", default="hopper,walker2d,halfcheetah", help="env families, comma-separated")
    dg.add_argument("--write", action="store_true",
                    help="record the digests of the replicas made here into datasets/policies/<env>/manifest.json "
                         "(maintainers, after changing how replicas are made; needs the pinned stack)")
    dg.add_argument("--no-progress", action="store_true")
    dg.set_defaults(func=cmd_data_digests)

    de = dsub.add_parser("export", help="write a dataset as a local Minari dataset")
    de.add_argument("--minari", action="store_true", required=True, help="export format (Minari, hdf5 storage)")
    de.add_argument("--task", default="hopper-medium-replica", help="task to export")
    de.add_argument("--dataset", help="a D4RL-layout file to export instead of --task")
    de.add_argument("--env", help="env for --dataset")
    de.add_argument("--id", help="Minari dataset id (default offline-rl-bench/<env>/<dataset>-v0)")
    de.set_defaults(func=cmd_data_export)

