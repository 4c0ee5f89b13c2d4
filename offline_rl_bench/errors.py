"""The suite's user-facing errors. The CLI prints them as one clear line and exits 2."""


class BenchError(Exception):
    """Base class: an error caused by the user's input (file, task, config), not a bug."""


class DatasetError(BenchError):
    """A dataset file is missing, unreadable, malformed or does not fit its environment."""


class ConfigError(BenchError):
    """An unknown algorithm, task, preset or config field, or a value of the wrong type."""


class RunError(BenchError):
    """A run folder that cannot be resumed as asked (for example, a different config)."""
