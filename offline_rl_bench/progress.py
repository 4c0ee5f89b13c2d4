"""Progress bars for long work (rich: one library for bars and tables, see README)."""

from __future__ import annotations

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.text import Text

console = Console(stderr=True)


def table_width() -> int | None:
    """Width for printed tables: ``$COLUMNS`` when set, the terminal's on a terminal, else 120."""
    import os
    import sys

    cols = os.environ.get("COLUMNS", "")
    if cols.isdigit() and int(cols) > 20:
        return int(cols)
    return None if sys.stdout.isatty() else 120


def summary_line(doc: str | None) -> str:
    """A module docstring's first paragraph, whole, on one line, as plain text: reST's ``code``
    marks dropped, and a paragraph that introduces what follows it (ending in ':') ended as a
    sentence."""
    para = " ".join((doc or "").strip().split("\n\n")[0].split()).replace("``", "")
    return para[:-1].rstrip() + "." if para.endswith(":") else para


class RateColumn(ProgressColumn):
    """Steps (or another ``unit``) per second, measured by rich over its recent window."""

    def __init__(self, unit: str = "steps"):
        super().__init__()
        self.unit = unit

    def render(self, task) -> Text:
        speed = task.speed
        return Text(f"{speed:,.{0 if self.unit == 'steps' else 1}f} {self.unit}/s" if speed else f"-- {self.unit}/s")


def progress_bar(enabled: bool = True, *fields: str, unit: str = "steps") -> Progress:
    """A rich Progress with ``unit``/s (steps by default) and ETA; each name in ``fields`` is a task
    field shown last."""
    columns = [
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        RateColumn(unit),
        TimeElapsedColumn(),
        TextColumn("eta"),
        TimeRemainingColumn(),
        *(TextColumn("{task.fields[" + f + "]}") for f in fields),
    ]
    return Progress(*columns, console=console, disable=not enabled, refresh_per_second=2)


class PlainProgress:
    """The same interface as a rich Progress for logs and pipes: one plain line per task every
    10% of its total or every 30 s, whichever comes first, and one at the end."""

    def __init__(self, stream=None, every_s: float = 30.0, unit: str = "steps"):
        import sys

        self.stream = stream or sys.stderr
        self.every_s = every_s
        self.unit = unit
        self.tasks: dict[int, dict] = {}

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def add_task(self, description: str, total: int, completed: int = 0, **fields) -> int:
        import time

        tid = len(self.tasks)
        now = time.perf_counter()
        self.tasks[tid] = {"desc": description, "total": total, "done": completed, "start": completed, "t0": now,
                           "last_t": now, "last_frac": completed / max(total, 1), "fields": fields}
        return tid

    def update(self, tid: int, completed: int | None = None, **fields) -> None:
        import time

        t = self.tasks[tid]
        t["fields"].update(fields)
        if completed is None:
            return
        t["done"] = completed
        now = time.perf_counter()
        frac = completed / max(t["total"], 1)
        if frac - t["last_frac"] >= 0.1 or now - t["last_t"] >= self.every_s or completed >= t["total"]:
            if completed >= t["total"] and t.get("finished"):
                return
            rate = (completed - t["start"]) / max(now - t["t0"], 1e-9)
            eta = (t["total"] - completed) / rate if rate > 0 else float("nan")
            extra = " ".join(str(v) for v in t["fields"].values())
            self.stream.write(f"{t['desc']}: {completed:,}/{t['total']:,} ({100 * frac:.0f}%), {rate:,.1f} {self.unit}/s, "
                              f"eta {eta / 60:.1f} min {extra}\n")
            self.stream.flush()
            t["last_t"], t["last_frac"] = now, frac
            t["finished"] = completed >= t["total"]


def run_progress(enabled: bool, *fields: str, unit: str = "steps"):
    """Bars on a terminal; plain lines (every 10% or 30 s) when stderr is a log or a pipe."""
    import sys

    if enabled and not sys.stderr.isatty():
        return PlainProgress(unit=unit)
    return progress_bar(enabled, *fields, unit=unit)
