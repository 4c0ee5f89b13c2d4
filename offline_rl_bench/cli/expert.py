"""``bench data expert``: a separate, longer behaviour SAC for an env's expert policy (resumable,
its state small enough to commit), and its adoption as the env's expert."""

from __future__ import annotations

from pathlib import Path

from offline_rl_bench.errors import ConfigError


def cmd_data_expert(args) -> int:
    from offline_rl_bench.data.registry import env_families
    from offline_rl_bench.replicas.make import expert_run_dir, train_expert
    from offline_rl_bench.threads import choose_threads

    if args.env not in env_families():
        raise ConfigError(f"--env {args.env}: unknown env family; choose from {', '.join(env_families())}")
    choose_threads(args.threads)
    out = Path(args.dir) if args.dir else expert_run_dir(args.env, args.seed)
    if args.adopt:
        return _adopt_expert(args, out)
    if args.step is not None:
        raise ConfigError("--step names the checkpoint to adopt: give it with --adopt")
    command = (f"bench data expert --env {args.env} --train-steps {args.train_steps} --seed {args.seed}"
               + (f" --checkpoint-every {args.checkpoint_every}" if args.checkpoint_every != 10_000 else "")
               + (f" --start-steps {args.start_steps}" if args.start_steps != 5_000 else ""))
    r = train_expert(args.env, env_families()[args.env], args.train_steps, args.seed, out,
                     checkpoint_every=args.checkpoint_every, device=args.device, progress=not args.no_progress,
                     command=command, start_steps=args.start_steps)
    b, f, t = r["best"], r["final"], r["targets"]
    print(f"{args.env} expert SAC, seed {args.seed}: {f['step']:,} of {args.train_steps:,} steps; final checkpoint "
          f"returns {f['return_mean']:.0f}, best {b['return_mean']:.0f} at step {b['step']:,} (5 deterministic "
          f"episodes each)")
    if t:
        met = "met" if b["return_mean"] >= t["expert_min_return"] else "not met yet"
        print(f"  target: an expert returning at least {t['expert_min_return']:,} ({met}); D4RL's expert level "
              f"{t['d4rl_expert_return']:,}")
    print(f"  folder {out}: checkpoints.json (the curve), run.json, the best and latest actors, state/ (resumable: "
          f"run the same command again to go on)")
    return 0


def _adopt_expert(args, run_dir: Path) -> int:
    from offline_rl_bench.replicas.make import adopt_expert
    from offline_rl_bench.replicas.policies import shipped_dir

    if not run_dir.is_dir():
        raise ConfigError(f"{run_dir}: no expert run there; train one first (bench data expert --env {args.env})")
    pdir = Path(args.policies) if args.policies else shipped_dir(args.env)
    if not (pdir / "manifest.json").exists():
        raise ConfigError(f"{pdir}: not a policy folder (no manifest.json)")
    r = adopt_expert(args.env, run_dir, pdir, step=args.step)
    if r["unchanged"]:
        print(f"{args.env}: {run_dir.name} step {r['pick']['step']:,} is the expert policy already "
              f"({r['return_mean']:.0f} over 10 deterministic episodes); nothing changed")
        return 0
    print(f"{args.env}: expert policy = {run_dir.name} step {r['pick']['step']:,}, {r['return_mean']:.0f} over 10 "
          f"deterministic episodes ({', '.join(f'step {st:,}: {ret:.0f}' for st, ret in r['scored'])})")
    print(f"  written: {pdir / 'expert.pt'} and {pdir / 'manifest.json'} (the replaced expert is kept in its "
          f"expert_history; the env's own reference returns keep their values, and references.json says whose "
          f"they are)")
    for a in r["aside"]:
        print(f"  moved aside: {a}")
    if r["replicas_from"] is None or r["replicas_from"].resolve() != pdir.resolve():
        print(f"  the cached {args.env} replicas are made from {r['replicas_from']}, not from {pdir}: left alone")
    print(f"  next: bench data digests --env {args.env} --write  (regenerates the expert and medium-expert "
          f"replicas, records their digests, and shows the other kinds' digests unchanged)")
    return 0


def add_expert(dsub) -> None:
    dx = dsub.add_parser("expert", help="train (or resume) a separate, longer behaviour SAC for an env's expert "
                                        "policy; its resumable state is small enough to commit")
    dx.add_argument("--env", required=True, help="env family (hopper, halfcheetah, walker2d)")
    dx.add_argument("--train-steps", type=int, default=1_000_000, help="online SAC steps in all (default 1M, as "
                    "D4RL's); a larger number later goes on from where the run stopped")
    dx.add_argument("--seed", type=int, default=1, help="default 1 (seed 0 made the shipped medium policy)")
    dx.add_argument("--dir", help="training folder (default datasets/policies/<env>/expert-run-seed<seed>)")
    dx.add_argument("--checkpoint-every", type=int, default=10_000,
                    help="evaluate (5 episodes) and save the resumable state every N steps (default 10,000)")
    dx.add_argument("--start-steps", type=int, default=5_000,
                    help="uniform-random steps before the policy acts (default 5,000, as the shipped runs)")
    dx.add_argument("--adopt", action="store_true", help="make the run's better kept actor (10 deterministic "
                    "episodes) the env's expert policy, instead of training")
    dx.add_argument("--step", type=int, help="with --adopt: the kept checkpoint at this step instead")
    dx.add_argument("--policies", help="with --adopt: the policy folder (default datasets/policies/<env>)")
    dx.add_argument("--device", default="cpu")
    dx.add_argument("--threads", type=int, help="torch CPU threads (default: torch's)")
    dx.add_argument("--no-progress", action="store_true")
    dx.set_defaults(func=cmd_data_expert)
