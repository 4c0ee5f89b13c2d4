"""Atomic writes: a file appears complete or not at all, so an interrupted command never leaves
a half-written config, log or checkpoint behind."""

from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path

from offline_rl_bench.errors import DatasetError


def atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def atomic_write_json(path: Path, obj, **kw) -> None:
    atomic_write_text(path, json.dumps(obj, **kw))


def atomic_torch_save(obj, path: Path) -> None:
    import torch

    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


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
