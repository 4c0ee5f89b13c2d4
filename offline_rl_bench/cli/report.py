"""``bench report`` (Table 1, aggregates, figures) and ``bench export`` (every evaluation as one
long table)."""

from __future__ import annotations

import sys
from pathlib import Path

from offline_rl_bench.errors import (
    ConfigError,
)
from offline_rl_bench.fsutil import check_output_folder, run_folder_at_or_above


def _first_missing(folder: Path) -> Path | None:
    """The outermost of ``folder`` and its parents that does not exist yet (None: it exists)."""
    if folder.exists():
        return None
    top = folder
    while not top.parent.exists() and top.parent != top:
        top = top.parent
    return top


def _remove_empty_chain(folder: Path, top: Path | None) -> None:
    """Remove ``folder`` and its parents up to ``top``, each only while it is empty."""
    if top is None:
        return
    here = folder
    while True:
        if not here.is_dir() or any(here.iterdir()):
            return
        here.rmdir()
        if here == top:
            return
        here = here.parent


def cmd_report(args) -> int:
    from offline_rl_bench.report.build import interval_caveat
    from offline_rl_bench.report.summary import print_table1

    missing = [r for r in args.runs if not Path(r).exists()]
    if missing:
        raise ConfigError(f"{', '.join(missing)}: no such folder")
    if args.out == "":
        raise ConfigError("--out '': an empty path; give a folder (default: reports/<name of the first RUNS>)")
    out = args.out or str(Path("reports") / Path(args.runs[0]).resolve().name)
    check_output_folder(Path(out), "--out", reads=args.runs)
    compare = None
    if args.compare:
        from offline_rl_bench.sweep.spec import csv_list

        compare = tuple(csv_list(args.compare))
        if len(compare) != 2 or compare[0] == compare[1]:
            raise ConfigError(f"--compare {args.compare}: give two different algorithms, X,Y (P(X > Y))")
    draw = None
    if args.algos:
        from offline_rl_bench.sweep.spec import csv_list

        draw = csv_list(args.algos)
    from offline_rl_bench import api
    from offline_rl_bench.runfolder import FolderLock

    made = _first_missing(Path(out))  # the outermost folder this report would create
    try:
        with FolderLock(Path(out), "report folder"):  # two reports into one --out would mix their files
            res = api.report(args.runs, out, committed=args.committed, compare=compare, draw=draw,
                             pdf_titles=not args.no_titles, curves=args.curves, baseline=args.baseline)
    except BaseException:
        _remove_empty_chain(Path(out), made)  # refused before anything was written: its folders go too
        raise
    if args.markdown:
        print(res["markdown"])
    else:
        print_table1(res["table"])
        print(f"table: {res['out'] / 'table.md'} (markdown; also table.tex, table.csv, table_best.md, scores.csv)")
    for (x, a), (p, lo, hi) in res["prob_improvement"].items():
        note = res.get("prob_improvement_caveats", {}).get((x, a))
        print(f"P({x} > {a}) = {p:.2f} [{lo:.2f}, {hi:.2f}] (95% stratified bootstrap over seeds, exact where the "
              f"seeds allow: see vs_*.md" + (f"; {note})" if note else ")"))
    if res["vs_baseline"]:
        base = res["vs_baseline"][0]["base"]
        print(f"P(X > {base}) [95% CI] (seeds of X vs {base}), task by task; IQMs in {res['out'] / f'vs_{base}.md'}:")
        by_algo: dict = {}
        for r in res["vs_baseline"]:
            p, lo, hi = r["p"]
            one = f", {c}" if (c := interval_caveat(r)) else ""
            by_algo.setdefault(r["algo"], []).append(f"{r['task']} {p:.2f} [{lo:.2f}, {hi:.2f}] ({r['seeds']} vs "
                                                     f"{r['base_seeds']}{one})")
        for algo, cells in by_algo.items():
            print(f"  {algo}: " + "; ".join(cells))
    print(f"report: {res['out'] / 'index.html'} ({', '.join(res['figures']) or 'no figures'})")
    for path, why in res.get("damaged", []):  # labelled in the table, counted nowhere: as export leaves them out
        print(f"bench report: damaged, labelled in the table and not counted: {path}: {why}", file=sys.stderr)
    if res.get("damaged"):
        print(f"bench report: {len(res['damaged'])} damaged run folder(s) (above); the report was written without "
              f"them", file=sys.stderr)
        return 1
    return 0


def cmd_export(args) -> int:
    from offline_rl_bench import api
    from offline_rl_bench.report.export import export

    runs = api.load_runs(*args.runs)
    if not runs:
        raise ConfigError(f"no run folders under {', '.join(args.runs)}")
    if args.out == "":
        raise ConfigError("--out '': an empty path; give a file, or - for standard output")
    to_stdout = args.out == "-"
    fmt = args.format if not to_stdout else (args.format or "csv")
    if to_stdout and fmt != "csv":
        raise ConfigError("--out -: standard output takes csv (parquet is a binary file: give --out FILE.parquet)")
    by_ext = {".csv": "csv", ".parquet": "parquet", ".pq": "parquet"}.get(Path(args.out).suffix.lower()) if args.out else None
    if fmt and by_ext and fmt != by_ext:
        raise ConfigError(f"--out {args.out} names a {by_ext} file and --format is {fmt}: choose one")
    if args.out and not to_stdout and fmt is None:  # the format from the file's extension
        fmt = by_ext
        if fmt is None:
            raise ConfigError(f"--out {args.out}: the extension names no format this writes (.csv or .parquet); "
                              f"give --format")
    fmt = fmt or "csv"
    left_out = [r for r in runs if r.damage]
    kept = [r for r in runs if not r.damage]
    for r in left_out:
        print(f"bench export: left out {r.path}: {r.damage}", file=sys.stderr)
    if not kept:  # to a file or to standard output alike: nothing, not an empty table
        raise ConfigError(f"no run could be read under {', '.join(args.runs)} ({len(left_out)} damaged, named "
                          f"above); nothing written")
    if to_stdout:
        export(kept, None, fmt)
        return 1 if left_out else 0
    out = Path(args.out or f"runs.{fmt}")
    if out.is_dir():
        raise ConfigError(f"--out {out}: is a directory; give a file name")
    target = out.resolve()
    inside = next((r.path for r in runs if target.is_relative_to(r.path.resolve())), None)
    inside = inside or run_folder_at_or_above(target.parent)  # any run folder, read here or not
    inside = inside or next((Path(d) for d in args.runs if target.is_relative_to(Path(d).resolve())), None)
    if inside is not None or out.name in ("config.json", "metrics.jsonl", "transforms.json", "checkpoint.pt",
                                          "checkpoint.json", "policy.npz"):
        raise ConfigError(f"--out {out}: inside {inside or out.parent}, a run folder or a runs dir it reads (or named "
                          f"like a run's file); bench export writes only outside the runs it reads: give a path "
                          f"elsewhere")
    export(kept, out, fmt)
    print(f"wrote {out}: one row per (task, algorithm, seed, evaluation step) of {len(kept)} run(s)"
          + (f"; {len(left_out)} left out (named above)" if left_out else ""))
    return 1 if left_out else 0


def add_report(sub) -> None:
    """``bench report``'s parser."""
    rp = sub.add_parser("report", help="Table 1, aggregates and figures from run folders")
    rp.add_argument("runs", nargs="+", help="run directories (searched recursively for config.json)")
    rp.add_argument("--out", help="output folder (default: reports/<name of the first runs dir>)")
    rp.add_argument("--committed", action="store_true",
                    help="read only the run records git tracks (the committed ones), not runs still going in the "
                         "working tree: how the committed reports are made, and what their test rebuilds")
    rp.add_argument("--algos", metavar="A,B,...", help="the algorithms the learning curves, aggregates and profile "
                                                      "draw (default: all; the table keeps every one)")
    rp.add_argument("--compare", metavar="X,Y", help="report P(X > Y) for this pair (default: PBRS against each other "
                                                    "algorithm)")
    rp.add_argument("--baseline", metavar="ALGO", help="compare every algorithm with this one, task by task: IQM and "
                                                       "P(X > ALGO) with 95%% CIs, in vs_ALGO.md (default: cql, "
                                                       "where it has complete runs)")
    rp.add_argument("--markdown", action="store_true", help="print table.md (all columns, notes) instead of the "
                                                           "compact terminal table")
    rp.add_argument("--curves", choices=["band", "iqm"], default="band",
                    help="learning curves over seeds: band (mean ± std, default) or iqm (IQM with its 95%% "
                         "bootstrap CI)")
    rp.add_argument("--no-titles", action="store_true", help="leave the figures' titles out of their PDFs (for a "
                                                            "paper's own captions; the PNGs keep them)")
    rp.set_defaults(func=cmd_report)



def add_export(sub) -> None:
    """``bench export``'s parser."""
    ex = sub.add_parser("export", help="every evaluation of run folders as one long table (csv or parquet)")
    ex.add_argument("runs", nargs="+", help="run directories (searched recursively)")
    ex.add_argument("--format", choices=["csv", "parquet"], help="default: from --out's extension, else csv")
    ex.add_argument("--out", help="output file outside the runs it reads (default: runs.csv / runs.parquet; - for "
                                  "csv on standard output). Runs that cannot be read are named and left out, "
                                  "and the exit status is then 1")
    ex.set_defaults(func=cmd_export)

