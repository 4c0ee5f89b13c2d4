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


class RateColumn(ProgressColumn):
    """Steps per second, measured by rich over its recent window."""

    def render(self, task) -> Text:
        speed = task.speed
        return Text(f"{speed:,.0f} steps/s" if speed else "-- steps/s")


def progress_bar(enabled: bool = True, *fields: str) -> Progress:
    """A rich Progress with steps/s and ETA; each name in ``fields`` is a task field shown last."""
    columns = [
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        RateColumn(),
        TimeElapsedColumn(),
        TextColumn("eta"),
        TimeRemainingColumn(),
        *(TextColumn("{task.fields[" + f + "]}") for f in fields),
    ]
    return Progress(*columns, console=console, disable=not enabled, refresh_per_second=2)
