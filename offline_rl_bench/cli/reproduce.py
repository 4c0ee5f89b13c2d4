"""``bench reproduce``: committed runs trained again here and compared with their records."""

from __future__ import annotations

import sys
from pathlib import Path

from offline_rl_bench.errors import (
    ConfigError,
)


def cmd_reproduce(args) -> int:
    from offline_rl_bench.fsutil import check_output_folder
    from offline_rl_bench.report import reproduce as rp
    from offline_rl_bench.report.runs import load_runs
    from offline_rl_bench.runfolder import FolderLock
    from offline_rl_bench.sweep.spec import csv_list, parse_seeds

    if not Path(args.runs).is_dir():
        raise ConfigError(f"{args.runs}: no such folder of run records")
    if args.steps is not None and args.steps < 1:
        raise ConfigError(f"--steps {args.steps}: must be >= 1")
    if args.jobs < 1:
        raise ConfigError(f"--jobs {args.jobs}: must be >= 1")
    committed = load_runs([args.runs])
    chosen = rp.select(committed, csv_list(args.cells) if args.cells else None,
                       parse_seeds(args.seeds) if args.seeds else None)
    if args.out == "":
        raise ConfigError("--out '': an empty path; give a folder (default: reports/reproduce/<name of RUNS>)")
    out = Path(args.out or Path("reports") / "reproduce" / Path(args.runs).resolve().name)
    check_output_folder(out, "--out", reads=[args.runs])
    fresh = out / "runs"
    longer = []  # runs that --steps asks more of than they made: re-run whole
    for r in chosen:  # a capped re-run compares up to an evaluation both runs made
        every, total = r.config.get("eval_every"), r.config.get("steps")
        whole = args.steps is not None and isinstance(total, int) and args.steps >= total
        if args.steps is not None and isinstance(every, int) and every > 0 and args.steps % every and not whole:
            raise ConfigError(f"--steps {args.steps}: {r.path} evaluates every {every:,} steps; give a multiple of "
                              f"{every:,}, so that the re-run stops at an evaluation the committed run made")
        if whole and args.steps > total:
            longer.append(r)
    if longer:  # a re-run compares with what the committed run made: never more than its steps
        print(f"bench reproduce: --steps {args.steps:,} is more than {len(longer)} of the chosen runs made (e.g. "
              f"{longer[0].path}: {longer[0].config['steps']:,} steps); they are re-run whole, to their own steps",
              file=sys.stderr)
    if fresh.resolve() == Path(args.runs).resolve():
        raise ConfigError(f"--out {out}: its runs/ is the committed runs dir; choose another --out")
    argvs = [rp.run_argv(r, fresh, args.steps, args.force_precision) for r in chosen]  # refusals before any write
    with FolderLock(out, "reproduction folder"):  # two reproductions into one --out would mix their runs
        return _reproduce(args, chosen, argvs, committed, out)


def _reproduce(args, chosen, argvs, committed, out) -> int:
    import json
    import shlex

    from offline_rl_bench.fsutil import atomic_write_text
    from offline_rl_bench.progress import console
    from offline_rl_bench.report import reproduce as rp
    from offline_rl_bench.sweep.executors import LocalExecutor
    from offline_rl_bench.sweep.spec import Cell

    fresh = out / "runs"
    if fresh.is_dir() and any(fresh.iterdir()):
        raise ConfigError(f"--out {out}: its runs/ holds runs already (an earlier reproduction?), which would be "
                          f"taken for this one's: give another --out, or move {fresh} aside")
    cells = [Cell(f"{r.task}/{r.algo}/seed{r.seed}", argv, out=fresh / r.path.relative_to(Path(args.runs)),
                  log=out / "logs" / f"{r.task}.{r.path.parent.name}.seed{r.seed}.log") for r, argv in zip(chosen, argvs, strict=True)]
    console.print(f"re-running {len(cells)} committed run(s) from {args.runs} into {fresh} "
                  f"({args.jobs} at a time, one torch thread each; logs in {out / 'logs'})")

    def on_done(cell, rc: int, wall: float, host: str) -> None:
        console.print(f"  {cell.name}: {'done' if rc == 0 else f'exit {rc}'} in {wall:.0f} s")

    # the local executor: Ctrl-C or SIGTERM stops every re-run (each keeps its last checkpoint)
    codes = list(LocalExecutor(args.jobs).run(cells, on_done).values())
    pairs = rp.compare(chosen, fresh, args.steps)
    verdicts = rp.cell_verdicts(pairs, committed)
    command = "bench reproduce " + " ".join(shlex.quote(a) for a in sys.argv[2:]) if sys.argv[1:2] == ["reproduce"] \
        else f"bench reproduce {args.runs}"
    md = rp.to_markdown(pairs, verdicts, command, args.runs)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "reproduce.md", md)
    atomic_write_text(out / "reproduce.json", json.dumps(rp.to_json(pairs, verdicts), indent=1, default=str))
    print(md)
    print(f"written: {out / 'reproduce.md'}, {out / 'reproduce.json'}")
    broken = [p for p in pairs if p.same_stack and p.identical is False]
    for p in broken:
        console.print(f"[bold red]not reproduced[/]: {p.committed.path} was made on this CPU and stack, and its "
                      f"re-run differs from {p.difference}")
    return 1 if broken or any(codes) else 0


def add_reproduce(sub) -> None:
    """``bench reproduce``'s parser."""
    rr = sub.add_parser("reproduce", help="train committed runs again here and compare them with their records "
                                          "(record by record, and per cell with bootstrap intervals)")
    rr.add_argument("runs", help="a folder of committed run records, e.g. reports/cpu-hopper/runs")
    rr.add_argument("--cells", help="task/algorithm glob patterns, comma-separated (default: every run), e.g. "
                                    "'hopper-medium-replica/cql,*/pbrs'")
    rr.add_argument("--seeds", help="comma-separated seeds (default: every committed seed)")
    rr.add_argument("--steps", type=int, help="re-run only this many steps and compare up to there (a quick check)")
    rr.add_argument("--jobs", type=int, default=1, help="runs at a time (one torch thread each; default 1)")
    rr.add_argument("--out", help="where reproduce.md, reproduce.json and the fresh runs go "
                                  "(default: reports/reproduce/<name of RUNS>)")
    rr.add_argument("--force-precision", action="store_true", help="re-run bf16 runs even where the CPU emulates bf16")
    rr.set_defaults(func=cmd_reproduce)

