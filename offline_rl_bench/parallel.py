"""``bench run --jobs N``: the (algorithm, task, seed) grid in N processes, one torch thread each.

Each cell is its own ``bench run`` subprocess (one algorithm, one seed, ``--threads 1``), so a cell
that crashes or is killed stops nothing else, and each resumes from its own checkpoint when the
command is run again (a finished cell is only re-read). Each cell's output goes to
``<runs-dir>/logs/<task>.<algo>.seed<k>.log``. One line is printed per finished cell.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from offline_rl_bench.records import folder_result


@dataclass
class Cell:
    name: str  # e.g. "pbrs c=0.3 hopper-medium-replica s1"
    argv: list[str]  # arguments of `bench`
    out: Path  # the run folder
    log: Path


def run_cells(cells: list[Cell], jobs: int, echo=print, poll_s: float = 0.5) -> dict[str, int]:
    """Run every cell, ``jobs`` at a time; returns cell name -> exit status (a killed cell gives a
    negative status). Ctrl-C stops the children (each keeps its last checkpoint) and re-raises."""
    pending, running, status = list(cells), {}, {}
    t0 = time.perf_counter()
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    try:
        while pending or running:
            while pending and len(running) < jobs:
                cell = pending.pop(0)
                cell.log.parent.mkdir(parents=True, exist_ok=True)
                f = open(cell.log, "a")
                proc = subprocess.Popen([sys.executable, "-m", "offline_rl_bench.cli", *cell.argv],
                                        stdout=f, stderr=subprocess.STDOUT, env=env)
                running[cell.name] = (proc, cell, f, time.perf_counter())
            for name, (proc, cell, f, start) in list(running.items()):
                rc = proc.poll()
                if rc is None:
                    continue
                f.close()
                del running[name]
                status[name] = rc
                echo(_line(len(status), len(cells), cell, rc, time.perf_counter() - start, time.perf_counter() - t0))
            time.sleep(poll_s)
    except KeyboardInterrupt:
        for proc, *_ in running.values():
            proc.terminate()
        for proc, _, f, _ in running.values():
            proc.wait()
            f.close()
        raise
    return status


def _line(done: int, total: int, cell: Cell, rc: int, wall: float, elapsed: float) -> str:
    head = f"[{done}/{total}] {cell.name}"
    if rc == 3:
        return f"{head}: DIVERGED (non-finite values; the run stopped there); see {cell.log}"
    if rc != 0:
        return f"{head}: FAILED (exit {rc}); see {cell.log}"
    try:
        r = folder_result(cell.out)
    except (OSError, ValueError, KeyError) as e:
        return f"{head}: finished, but its folder cannot be read ({e}); see {cell.log}"
    own = f" (own refs {r['final_score_own']:.1f})" if r.get("final_score_own") is not None else ""
    eta = elapsed / done * (total - done)
    return (f"{head}: score {r['final_score']:.1f}{own} at {r['steps']:,} steps, {wall / 60:.1f} min; "
            f"{done}/{total} cells in {elapsed / 60:.1f} min, about {eta / 60:.0f} min left")
