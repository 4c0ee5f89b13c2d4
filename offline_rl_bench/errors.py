"""The suite's user-facing errors. The CLI prints them as one clear line and exits 2."""


class BenchError(Exception):
    """Base class: an error caused by the user's input (file, task, config), not a bug."""


class DatasetError(BenchError):
    """A dataset file is missing, unreadable, malformed or does not fit its environment."""


class ConfigError(BenchError):
    """An unknown algorithm, task, preset or config field, or a value of the wrong type."""


class RunError(BenchError):
    """A run folder that cannot be resumed as asked (for example, a different config)."""


class FolderLocked(RunError):
    """Another process holds a run folder's lock. Not a failure of the run: ``bench run`` exits
    with :data:`EXIT_CUT`, and a sweep counts such a cell as cut (resumed by the next run)."""


class Terminated(KeyboardInterrupt):
    """SIGTERM (``timeout``, a cluster scheduler, a sweep stopping its cells), raised where the
    process is, so that it ends as an interrupt does: records closed, the folder's lock released."""


#: Exit statuses of ``bench run`` for a run that was cut, not failed: interrupted (Ctrl-C),
#: terminated (SIGTERM, a preemption) or refused because another process holds its folder. A
#: sweep records none of them as a failure; the next run of the same command resumes the cell.
EXIT_INTERRUPTED, EXIT_TERMINATED, EXIT_CUT = 130, 143, 75
CUT_EXITS = (EXIT_INTERRUPTED, EXIT_TERMINATED, EXIT_CUT, -2, -15)
