"""Atomic writes: a file appears complete or not at all, so an interrupted command never leaves
a half-written config, log or checkpoint behind."""

from __future__ import annotations

import json
import os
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

    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        raise DatasetError(f"{path}: refused to load: it holds objects other than tensors and plain values "
                        f"(only weights are loaded, never code): {str(e).splitlines()[0]}") from None
    except (RuntimeError, EOFError, OSError) as e:
        raise DatasetError(f"{path}: cannot be read as a checkpoint (damaged or cut short?): "
                        f"{str(e).splitlines()[0]}") from None
