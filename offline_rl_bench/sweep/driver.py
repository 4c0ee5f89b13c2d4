"""``bench sweep`` (and ``bench run --jobs``): classify a grid's cells, run the ones left on an
executor, record failures, print one line per finished cell, and report the whole grid.

A cell that raises or diverges does not stop the grid. A raised cell is recorded in
``<runs-dir>/logs/<cell>.failed.json`` (exit status, reason, host, time) and skipped by later
sweeps until ``--retry-failed``; a diverged cell's folder says so (config.json ``status``) and
``--retry-failed`` starts it again with ``--restart`` (the old folder is moved aside, not deleted).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from offline_rl_bench.errors import CUT_EXITS, EXIT_CUT, EXIT_INTERRUPTED, EXIT_TERMINATED, ConfigError, Terminated
from offline_rl_bench.fsutil import atomic_write_json
from offline_rl_bench.progress import console, table_width
from offline_rl_bench.records import read_records
from offline_rl_bench.report.build import build_report
from offline_rl_bench.report.summary import print_summary
from offline_rl_bench.sweep.spec import (
    Cell,
    GridSpec,
    build_cells,
    cell_result,
    classify,
    measured_rates,
    remaining_seconds,
    will_run,
)


def failure_reason(log: Path, start: int = 0, rc: int | None = None) -> str:
    """Why a cell ended: for a process killed by a signal (a negative exit status ``rc``), the
    signal, named (a SIGKILL's log ends wherever the process was, so its last line says nothing);
    else the error its log ends with (its ``error:`` line, or a traceback's last line)."""
    if rc is not None and rc < 0:
        import signal

        try:
            name = signal.Signals(-rc).name
        except ValueError:
            name = f"signal {-rc}"
        why = {"SIGKILL": ": the system ran out of memory, or it was killed by hand (kill -9)",
               "SIGSEGV": ": a crash in native code"}.get(name, "")
        return f"killed by {name} (exit {rc}){why}; a checkpoint it wrote before, if any, is kept"
    try:
        with open(log, "rb") as f:
            f.seek(start)
            lines = [x.strip() for x in f.read().decode("utf-8", "replace").splitlines() if x.strip()]
    except OSError:
        return "(no log)"
    for x in reversed(lines):
        if x.startswith("error:"):
            return x[len("error:"):].strip()
    return lines[-1][:500] if lines else "(the log is empty: the process was killed before it wrote anything)"


def _minutes(s: float) -> str:
    return "?" if math.isnan(s) else f"{s / 60:,.1f}"


def _span(s: float) -> str:
    return f"{s / 60:,.1f} min" if s < 7200 else f"{s / 3600:,.1f} h"


def print_plan(cells: list[Cell], rates: dict, slots: int, retry_failed: bool, executor: str, preset: str) -> None:
    t = Table(title=f"grid: {len(cells)} cells", width=table_width())
    for col in ("cell", "state", "updates done", "est. min left"):
        t.add_column(col, justify="right" if col != "cell" else "left")
    for c in cells:
        state = c.state + (" (retried)" if c.state in ("failed", "diverged") and retry_failed else "")
        t.add_row(c.name, state, f"{c.done_updates:,}/{c.total_updates:,}",
                  _minutes(remaining_seconds(c, rates, retry_failed)))
    out = Console(width=table_width())
    out.print(t)
    left = [remaining_seconds(c, rates, retry_failed) for c in cells]
    known = sum(x for x in left if not math.isnan(x))
    unknown = sorted({c.algo for c, x in zip(cells, left, strict=True) if math.isnan(x)})
    counts = {s: sum(c.state == s for c in cells) for s in ("done", "partial", "new", "failed", "diverged")}
    print(", ".join(f"{n} {s}" for s, n in counts.items() if n) + f"; {sum(will_run(c, retry_failed) for c in cells)}"
          f" to run on the {executor} executor, {slots} at a time")
    rated = ", ".join(f"{a} {r:,.1f}/s" for a, r in sorted(rates.items()))
    if unknown and not known:
        print(f"estimated: unknown: no measured rate for {', '.join(unknown)} (no runs of them with preset "
              f"{preset} under the runs dir, and none in algorithms/presets.toml)")
        return
    print(f"estimated: {_span(known)} of cell time, about {_span(known / max(slots, 1))} of wall-clock "
          f"(updates/s, evaluations included: {rated})"
          + (f"; not counted: {', '.join(unknown)}, with no measured rate" if unknown else ""))


def _rate(cell: Cell) -> float | None:
    train = [r for r in read_records(cell.out / "metrics.jsonl") if r.get("type") == "train"]
    return train[-1].get("steps_per_s") if train else None


def committed(folder: Path, names: list[str]) -> bool:
    """Whether git tracks any of ``names`` in ``folder`` (a committed report): False outside a
    repository or without git."""
    import subprocess

    try:
        out = subprocess.run(["git", "ls-files", "--", *names], cwd=folder, capture_output=True, text=True,
                             timeout=20)
    except (OSError, subprocess.SubprocessError):
        return False
    return out.returncode == 0 and bool(out.stdout.strip())


def run_grid(spec: GridSpec, executor, dry_run: bool = False, retry_failed: bool = False, report: bool = True,
             report_out: str | None = None, restart: bool = False, progress: bool = True,
             record_failures: bool = True, overwrite_report: bool = False) -> int:
    """Run what is left of the grid; exit status 0 (all finished), 3 (some diverged), 1 (some failed).
    ``record_failures=False`` (``bench run --jobs``): a failed cell is tried again by the next run of
    the same command, and no failure record is written."""
    if executor.name == "ray" and spec.device.startswith("cuda") and not executor.gpus:
        raise ConfigError(f"--device {spec.device} on Ray needs --gpus-per-cell above 0: Ray hides the GPUs from a "
                          f"task that declares none (e.g. --gpus-per-cell 0.25 puts four cells on one GPU)")
    cells, protocol = build_cells(spec, absolute=executor.name != "local")
    for c in cells:
        classify(c)
    bad = [c for c in cells if c.state == "mismatch"]
    if bad and not restart:
        shown = "\n  ".join(c.reason for c in bad[:10]) + (f"\n  ... and {len(bad) - 10} more" if len(bad) > 10 else "")
        raise ConfigError(f"{len(bad)} cell folder(s) hold runs with other settings; nothing was run:\n  {shown}\n"
                          f"Use another --runs-dir, or move those folders aside.")
    runs_dir = cells[0].out.parents[2] if cells else Path(spec.runs_dir)
    rates = measured_rates(runs_dir, spec.preset)
    target = Path(report_out or spec.report_out or Path("reports") / runs_dir.resolve().name)
    # a report already there (a committed one: a grid file's report_out) is written over only when asked
    # (--report-out naming a folder whose report git tracks counts too: a committed report is never
    # replaced by a typo)
    holds = [f for f in ("index.html", "table.md") if (target / f).is_file()]
    guarded = report and not overwrite_report and bool(holds) and (not report_out or committed(target, holds))
    whose = "the grid's report_out" if not report_out else "a committed one"
    guard = (f"{target} holds a report already ({whose}); "
             f"this sweep would write over it when it ends. Give --report-out DIR for a report of your own (with "
             f"--runs-dir DIR for runs of your own), --no-report, or --overwrite-report to replace it")
    if dry_run:
        print_plan(cells, rates, executor.slots, retry_failed, executor.name, spec.preset)
        if guarded:
            console.print(f"note: {guard}")
        return 0
    if guarded and any(restart or will_run(c, retry_failed) for c in cells):
        raise ConfigError(guard + "; nothing was run")
    todo = [c for c in cells if restart or will_run(c, retry_failed)]
    if todo:  # a finished grid is only read: it needs no write access
        executor.check(runs_dir / "logs")  # the logs and failure records go there; run folders beside it
    for c in todo:
        if restart or c.state == "diverged":
            c.argv = [*c.argv, "--restart"]
        c.failure_path.unlink(missing_ok=True)
    skipped = [c for c in cells if c not in todo and c.state in ("failed", "diverged")]
    console.print(f"[bold]{len(cells)} cells[/]: {sum(c.state == 'done' for c in cells)} done, {len(todo)} to run "
                  f"({sum(c.state == 'partial' for c in todo)} resume), {len(skipped)} failed or diverged earlier and "
                  f"not retried (--retry-failed); {executor.name} executor, {executor.slots} at a time, one torch "
                  f"thread each; logs in {runs_dir / 'logs'}")
    est = {c.name: remaining_seconds(c, rates, True) for c in todo}
    starts = {c.name: c.log.stat().st_size if c.log.exists() else 0 for c in todo}
    t0, spent, done_est, finished, ended = time.perf_counter(), 0.0, 0.0, [], set()
    bar = Progress(TextColumn("[bold]grid"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                   TextColumn("{task.fields[eta]}"), console=console, disable=not (progress and console.is_terminal))
    tid = bar.add_task("grid", total=len(todo), eta="")

    def on_done(cell: Cell, rc: int, wall: float, host: str) -> None:
        nonlocal spent, done_est
        finished.append(cell)
        if rc not in CUT_EXITS:  # finished, diverged or failed: not a cell cut by the interruption
            ended.add(cell.name)
        head = f"[{len(finished)}/{len(todo)}] {cell.name}"
        if rc == 0:
            r = cell_result(cell)
            rate = _rate(cell)
            own = f" (own refs {r['final_score_own']:.1f})" if r and r.get("final_score_own") is not None else ""
            line = (f"{head}: score {r['final_score']:.1f}{own} at {r['steps']:,} steps, "
                    f"{rate or float('nan'):,.1f} steps/s, {wall / 60:.1f} min on {host}" if r else
                    f"{head}: finished, but its folder cannot be read; see {cell.log}")
        elif rc == 3:
            line = f"{head}: DIVERGED (non-finite values; the run stopped there), {wall / 60:.1f} min; see {cell.log}"
        elif rc in CUT_EXITS:  # interrupted, preempted, or its folder locked by another process: not failed
            cell.reason = failure_reason(cell.log, starts[cell.name])
            line = (f"{head}: cut (exit {rc}: {cell.reason}); it keeps its last checkpoint and the next run of the "
                    f"same command resumes it")
        else:
            reason = failure_reason(cell.log, starts[cell.name], rc)
            cell.reason = reason
            if record_failures:
                atomic_write_json(cell.failure_path, {"cell": cell.name, "exit": rc, "reason": reason, "host": host,
                                                      "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                                                      "argv": cell.argv})
            line = f"{head}: FAILED (exit {rc}) on {host}: {reason}; see {cell.log}"
        if not math.isnan(est[cell.name]):
            spent += wall
            done_est += est[cell.name]
        left = sum(est[c.name] for c in todo if c not in finished and not math.isnan(est[c.name]))
        scale = spent / done_est if done_est > 0 else 1.0
        eta = f"about {scale * left / max(executor.slots, 1) / 60:,.0f} min left" if left else ""
        elapsed = (time.perf_counter() - t0) / 60
        bar.update(tid, advance=1, eta=eta)
        bar.console.print(f"{line}; {len(finished)}/{len(todo)} in {elapsed:.1f} min" + (f", {eta}" if eta else ""),
                          highlight=False, soft_wrap=True)

    try:
        with bar:
            status = executor.run(todo, on_done) if todo else {}
    except KeyboardInterrupt as e:
        how = "terminated (SIGTERM)" if isinstance(e, Terminated) else "interrupted"
        console.print(f"{how}: {len(ended)} of {len(todo)} cells ended in this sitting; every other cell keeps its last "
                      f"checkpoint (one cut before its first starts again). Run the same command again to continue "
                      f"the grid")
        return EXIT_TERMINATED if isinstance(e, Terminated) else EXIT_INTERRUPTED
    finally:
        executor.close()
    results, failed, diverged, cut = [], [], [], []
    for c in cells:
        rc = status.get(c.name)
        if rc is None:
            rc = {"done": 0, "diverged": 3, "failed": 1}.get(c.state, EXIT_CUT)
        if rc in CUT_EXITS:  # finished meanwhile by whoever held its lock, or still to resume
            rc = 0 if _finished(c) else EXIT_CUT
        r = cell_result(c) if rc in (0, 3) else None
        if r:
            results.append(r)
        (diverged if rc == 3 else cut if rc == EXIT_CUT else failed if rc != 0 else []).append(c)
    if results:
        print_summary(results, protocol)
    again = "`--retry-failed` " if record_failures else "the same command "
    for c in diverged:
        try:
            why = json.loads((c.out / "config.json").read_text()).get("status_reason", "")
        except (OSError, ValueError):
            why = c.reason
        console.print(f"diverged: {c.name}: {why}; {again}starts it again with --restart (the folder is moved "
                      f"aside, not deleted); log {c.log}")
    for c in failed:
        console.print(f"failed: {c.name}: {c.reason}; log {c.log}; {again}runs it again")
    for c in cut:
        console.print(f"cut: {c.name}: {c.reason or 'not finished'}; the same command resumes it")
    if report and results:
        res = build_report([runs_dir], target)
        print(f"report: {res['out'] / 'index.html'}")
    return 1 if failed else 3 if diverged else EXIT_CUT if cut else 0


def _finished(cell: Cell) -> bool:
    """Whether a cell's folder now holds its finished run (another driver may have finished it)."""
    try:
        return classify(cell).state == "done"
    except (OSError, ValueError):
        return False
