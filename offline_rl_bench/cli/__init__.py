"""``bench``: the command line, one module per command family (run and eval, sweep, data and list,
report and export, reproduce, verify), each holding its parsers beside its handlers; this module
assembles the parser and runs a command with the suite's exit codes. ``bench --help`` and ``bench COMMAND --help`` explain each command.

argparse (standard library) rather than typer/tyro: the commands are few, the per-algorithm
hyperparameters are data (TOML), not Python signatures, and ``--set key=value`` reaches every
field of every algorithm without generating flags.
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import threading

from offline_rl_bench.cli import data, report, reproduce, run, sweep, verify
from offline_rl_bench.errors import (
    EXIT_CUT,
    EXIT_INTERRUPTED,
    EXIT_TERMINATED,
    BenchError,
    ConfigError,
    FolderLocked,
    Terminated,
)


def build_parser() -> argparse.ArgumentParser:
    from offline_rl_bench import __version__

    p = argparse.ArgumentParser(prog="bench", description="offline-rl-bench: train, evaluate and compare offline RL algorithms.")
    p.add_argument("--version", action="version", version=f"offline-rl-bench {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    # the order of `bench --help` (and of docs/cli.md)
    run.add_run(sub)
    sweep.add_sweep(sub)
    data.add_list(sub)
    report.add_report(sub)
    report.add_export(sub)
    run.add_eval(sub)
    reproduce.add_reproduce(sub)
    verify.add_verify(sub)
    data.add_data(sub)
    return p


def _raise_terminated(signum, frame):
    raise Terminated()


@contextlib.contextmanager
def _sigterm_as_interrupt():
    if threading.current_thread() is not threading.main_thread():  # handlers live in the main thread
        yield
        return
    before = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, before)


def _empty_value(args) -> str | None:
    """The first option given as an empty string (``--dataset ''``), which would otherwise read
    as 'not given' and fall back to a default (the default task, the current directory)."""
    for k, v in vars(args).items():
        if v == "" and k not in ("func", "command"):
            return "--" + k.replace("_", "-")
        if isinstance(v, list) and "" in v:
            return k.replace("_", " ")
    return None


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except KeyboardInterrupt:  # Ctrl-C while the parser is built: before any command started
        print("interrupted: nothing was started", file=sys.stderr)
        return EXIT_INTERRUPTED
    try:
        with _sigterm_as_interrupt():
            empty = _empty_value(args)
            if empty:
                raise ConfigError(f"{empty} '': an empty value (leave the option out for its default)")
            return args.func(args)
    except FolderLocked as e:  # not a failure of the run: a sweep resumes the cell later
        print(f"error: {e}", file=sys.stderr)
        return EXIT_CUT
    except BenchError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except (NotADirectoryError, FileExistsError, IsADirectoryError, PermissionError, FileNotFoundError) as e:
        # a path the readers and writers did not name themselves: a file where a folder goes
        # (--runs-dir, a report's --out), a folder that does not exist, one that is not writable
        if e.filename is None:
            print(f"error: {e}", file=sys.stderr)
            return 2
        where = e.filename if e.filename2 is None else f"{e.filename} -> {e.filename2}"
        hint = {NotADirectoryError: " (a file stands where a folder is needed)",
                FileExistsError: " (a file stands where a folder is needed)",
                IsADirectoryError: " (a folder stands where a file is needed)"}.get(type(e), "")
        print(f"error: {where}: {e.strerror}{hint}", file=sys.stderr)
        return 2
    except (MemoryError, RuntimeError) as e:
        # the allocator's refusal (networks or a dataset larger than memory): one line, not torch's
        # traceback; any other RuntimeError is a bug and keeps its traceback
        text = str(e).splitlines()[0] if str(e) else type(e).__name__
        if not isinstance(e, MemoryError) and "DefaultCPUAllocator" not in text and "out of memory" not in text:
            raise
        print(f"error: not enough memory ({text}); use smaller networks (--set hidden=[...]) or a smaller "
              f"batch_size; a run folder that was still empty is removed", file=sys.stderr)
        return 2
    except OSError as e:
        # what the OS refuses (a full disk, a read-only file system, a name too long, a quota):
        # one line naming the file; the atomic writers removed their partial files
        if e.errno is None:  # not the OS's (an OSError raised by a library with a message of its own)
            raise
        where = e.filename if e.filename2 is None else f"{e.filename} -> {e.filename2}"
        print(f"error: {where or 'a file'}: {e.strerror or e}; nothing was left half-written", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:
        how = "terminated (SIGTERM)" if isinstance(e, Terminated) else "interrupted"
        from offline_rl_bench.runfolder import OPENED

        if args.command in ("run", "reproduce") and not OPENED:  # before a folder: nothing to resume
            print(f"{how} before any run folder was made or opened: nothing was written, so nothing is left to "
                  f"resume; the same command starts afresh", file=sys.stderr)
        elif args.command in ("run", "sweep", "reproduce"):  # the commands that train, and resume
            print(f"{how}: run the same command again to resume; each run goes on from its last checkpoint "
                  f"(one cut before its first checkpoint starts again)", file=sys.stderr)
        else:
            print(f"{how}: bench {args.command} stopped before it finished; run it again to redo it (it has "
                  f"nothing to resume)", file=sys.stderr)
        return EXIT_TERMINATED if isinstance(e, Terminated) else EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
