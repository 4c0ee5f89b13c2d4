"""Atomic writes: a file appears complete or not at all, so an interrupted command never leaves
a half-written config, log or checkpoint behind; and the check that an output folder is not a
run folder's (:func:`check_output_folder`)."""

from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path

from offline_rl_bench.errors import ConfigError, DatasetError, RunError


def _replace_or_clean(tmp: Path, path: Path, write) -> None:
    """``write(tmp)`` then move it over ``path``; a failed write (a full disk: ENOSPC) removes the
    partial ``tmp`` and leaves ``path`` as it was."""
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException as e:
        try:
            tmp.unlink()
        except OSError:
            pass
        if isinstance(e, OSError) and e.errno is not None and (e.filename is None or str(e.filename) == str(tmp)):
            raise named(e, path) from None  # the file the caller meant, not its temporary twin
        raise


def named(e: OSError, path) -> OSError:
    """``e`` as the same OSError naming ``path`` (an error from a write to an open file names no
    file: "No space left on device" alone)."""
    out = type(e)(e.errno, e.strerror or os.strerror(e.errno), str(path))
    out.__traceback__ = e.__traceback__
    return out


def atomic_write_text(path: Path, text: str) -> None:
    _replace_or_clean(path.with_name(path.name + ".tmp"), path, lambda t: t.write_text(text))


def atomic_write_with(path: Path, write) -> None:
    """``write(tmp)`` for any writer (an open-and-save), moved over ``path`` when complete."""
    _replace_or_clean(path.with_name(path.name + ".tmp"), path, write)


def atomic_write_json(path: Path, obj, **kw) -> None:
    atomic_write_text(path, json.dumps(obj, **kw))


def atomic_torch_save(obj, path: Path) -> None:
    import torch

    try:
        _replace_or_clean(path.with_name(path.name + ".tmp"), path, lambda t: torch.save(obj, t))
    except RuntimeError as e:  # torch's writer reports a full disk as a RuntimeError
        raise RunError(f"{path}: could not be written ({(str(e).splitlines() or [''])[0]}; a full disk?); the "
                       f"previous file, if any, is kept") from None


def safe_load(path: Path, map_location="cpu"):
    """``torch.load`` with ``weights_only=True``: tensors, numbers, strings and containers only, so
    a crafted file cannot run code. A damaged or foreign file raises a :class:`DatasetError` that
    names it."""
    import pickle

    import torch

    if Path(path).is_file() and not zipfile.is_zipfile(path):  # torch.save has written zip archives since torch 1.6
        raise DatasetError(f"{path}: cannot be read as a checkpoint (damaged, cut short or not a torch file): "
                           f"it is not the zip archive that torch.save writes")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        raise DatasetError(f"{path}: refused to load: it holds objects other than tensors and plain values "
                        f"(only weights are loaded, never code): {str(e).splitlines()[0]}") from None
    except Exception as e:  # noqa: BLE001 - torch.load fails in many ways on a file that is not one of its own
        # (RuntimeError, EOFError on a cut zip; KeyError or ValueError from the unpickler on a text file)
        first = (str(e).splitlines() or [""])[0]
        raise DatasetError(f"{path}: cannot be read as a checkpoint (damaged, cut short or not a torch file?): "
                           f"{type(e).__name__}: {first}") from None


def run_folder_at_or_above(path: Path) -> Path | None:
    """The run folder that ``path`` is or lies in (the first of it and its parents, symbolic links
    resolved, that holds a config.json beside run records or a checkpoint), or None."""
    target = Path(path).resolve()
    for d in (target, *target.parents):
        if (d / "config.json").is_file() and ((d / "metrics.jsonl").exists() or (d / "checkpoint.pt").exists()):
            return d
    return None


def check_output_folder(out: Path, flag: str, reads=()) -> None:
    """Refuse (ConfigError) an output folder ``out`` (named by ``flag``) that is or lies in a run
    folder, or in one of the run folders or runs dirs ``reads`` the command reads, or that holds
    symbolic links, which writing its files would follow into other files (a run's records)."""
    if str(out) == "":
        raise ConfigError(f"{flag} '': an empty path; give a folder")
    target = Path(out).resolve()
    inside = run_folder_at_or_above(out) or next(
        (Path(r) for r in reads if target == Path(r).resolve() or Path(r).resolve() in target.parents), None)
    if inside is not None:
        raise ConfigError(f"{flag} {out}: inside {inside}, which holds runs it reads or is a run folder; it writes "
                          f"only outside them: give a folder elsewhere")
    if target.is_dir():
        links = sorted(p.name for p in target.iterdir() if p.is_symlink())
        if links:
            raise ConfigError(f"{flag} {out}: holds symbolic links ({', '.join(links[:3])}), which writing its files "
                              f"would follow into the files they point to: give a folder without them")
        shared = sorted(p.name for p in target.iterdir() if p.is_file() and p.stat().st_nlink > 1)
        if shared:  # a hard link: writing the file in place writes the other name's file too
            raise ConfigError(f"{flag} {out}: holds files with other names elsewhere (hard links: "
                              f"{', '.join(shared[:3])}), which writing its files would overwrite: give a folder "
                              f"without them")
