"""Reader and writer for the D4RL -v2 HDF5 layout, with h5py (D4RL itself does not install here).

Layout (Fu et al. 2020, ``d4rl/offline_env.py``): top-level datasets ``observations (N, obs)``,
``actions (N, act)``, ``rewards (N,)`` or ``(N, 1)``, ``terminals (N,)``, ``timeouts (N,)``,
usually ``next_observations (N, obs)``, plus ``infos/*`` and ``metadata/*`` groups that this
reader ignores. Arrays may be float32 or float64 (medium-replay files are float64).

Unlike D4RL's ``qlearning_dataset``, which drops every transition that ends in a timeout, the
reader keeps them: with ``next_observations`` stored, a timeout transition is a normal
transition whose TD target bootstraps (done = terminal, not timeout). Only a file without
``next_observations`` loses its timeout transitions, since their successor state is not in the
file; the reader says how many it dropped (``meta['dropped_transitions']``).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from offline_rl_bench.data.dataset import Dataset, as_flags, as_numbers, check_float32_range
from offline_rl_bench.data.hdf5links import check_node
from offline_rl_bench.errors import DatasetError

REQUIRED_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts")

# `<env>_<dataset>-v2.hdf5`, e.g. hopper_medium_replay-v2.hdf5 (D4RL's own naming).
_FILENAME = re.compile(r"^(?P<env>[a-z0-9]+)_(?P<dataset>[a-z_]+)-(?P<version>v\d+)")


def _open(path: Path):
    import h5py

    if not path.exists():
        raise DatasetError(f"{path}: no such file")
    if path.is_dir():
        raise DatasetError(f"{path}: is a directory, and neither a D4RL .hdf5 file nor a Minari dataset (no "
                           f"metadata.json in it or in its data/ folder, where Minari keeps one)")
    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise DatasetError(f"{path}: not a readable HDF5 file (truncated, or not HDF5 at all): {e}") from None


def _read(f, key: str, path: Path) -> np.ndarray:
    import h5py

    try:
        node = f[key]
        if not isinstance(node, h5py.Dataset):
            link = f.get(key, getlink=True)
            via = f" (a soft link to '{link.path}')" if isinstance(link, h5py.SoftLink) else ""
            raise DatasetError(f"{path}: key '{key}'{via} is a group, not an array: the D4RL layout keeps "
                               f"{', '.join(REQUIRED_KEYS)} as arrays (datasets) at the file's top level")
        return np.asarray(node[()])
    except KeyError:
        raise DatasetError(
            f"{path}: missing key '{key}' (the D4RL layout needs {', '.join(REQUIRED_KEYS)}; "
            f"this file has {_listed(f.keys())})"
            + (". It looks like a Minari episode file: pass the Minari dataset's directory (the one holding "
               "metadata.json) with --dataset" if any(k.startswith("episode_") for k in f.keys()) else "")
        ) from None
    except (OSError, ValueError, TypeError) as e:
        raise DatasetError(f"{path}: key '{key}' cannot be read (truncated or corrupt file?): {e}") from None


def _listed(keys, most: int = 12) -> str:
    keys = sorted(keys)
    if not keys:
        return "no keys"
    return ", ".join(keys[:most]) + (f" and {len(keys) - most:,} more" if len(keys) > most else "")


def _flat(arr: np.ndarray, key: str, path: Path) -> np.ndarray:
    if arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.ndim != 1:
        raise DatasetError(f"{path}: key '{key}' has shape {arr.shape}, expected (N,) or (N, 1)")
    return arr


def env_from_filename(path: str | Path) -> str | None:
    """``hopper_medium_replay-v2.hdf5`` -> ``hopper`` (the D4RL env family), else None."""
    m = _FILENAME.match(Path(path).name)
    return m.group("env") if m else None


#: Refuse to read a file whose arrays would take more than this share of physical memory.
MAX_MEMORY_SHARE = 0.5


def _check_sizes(f, path: Path) -> None:
    """Shapes and memory before any array is read: a file that declares 10^9 rows is refused
    with its shapes named, not met with a MemoryError."""
    shapes, need = {}, 0
    for key in (*REQUIRED_KEYS, "next_observations"):
        if key in f and hasattr(f[key], "shape"):
            shapes[key] = f[key].shape
            # as read (its stored type), its float32 copy, and the training buffer's copy
            need += int(np.prod(f[key].shape)) * (f[key].dtype.itemsize + 4 + 4)
    try:
        phys = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # pragma: no cover - non-POSIX
        return
    if need > MAX_MEMORY_SHARE * phys:
        listed = ", ".join(f"{k} {tuple(s)}" for k, s in shapes.items())
        raise DatasetError(f"{path}: reading and training on the arrays would need about {need / 2**30:.1f} GiB, more "
                           f"than half of this "
                           f"machine's {phys / 2**30:.1f} GiB ({listed}); is the file's shape declaration right?")


def read_d4rl(path: str | Path, kind: str = "d4rl-layout") -> Dataset:
    path = Path(path).expanduser()
    with _open(path) as f:
        for key in (*REQUIRED_KEYS, "next_observations", "metadata", "metadata/env_id"):
            check_node(f, key, path)  # one file: no external links, virtual datasets or broken soft links
        _check_sizes(f, path)
        raw = {k: _read(f, k, path) for k in REQUIRED_KEYS}
        has_next = "next_observations" in f
        if has_next:
            raw["next_observations"] = _read(f, "next_observations", path)
        attrs = {}
        if "metadata" in f and hasattr(f["metadata"], "attrs"):
            attrs = {k: _attr(v) for k, v in f["metadata"].attrs.items()}
        for k, v in f.attrs.items():
            attrs.setdefault(k, _attr(v))
        if "metadata/env_id" in f:
            attrs["env_id"] = _attr(f["metadata/env_id"][()])
        # D4RL's own files keep the simulator state beside the arrays (infos/qpos, infos/qvel)
        d4rl_infos = all(check_node(f, k, path) for k in ("infos/qpos", "infos/qvel"))

    for key in ("rewards", "terminals", "timeouts"):
        raw[key] = _flat(raw[key], key, path)
    as_numbers(raw["rewards"], "rewards", str(path))  # terminals and timeouts: as_flags below
    for key in ("observations", "actions") + (("next_observations",) if has_next else ()):
        if raw[key].ndim != 2:
            raise DatasetError(f"{path}: key '{key}' has shape {raw[key].shape}, expected (N, dim)")
        as_numbers(raw[key], key, str(path))

    n = raw["observations"].shape[0]
    for key, arr in raw.items():
        if arr.shape[0] != n:
            raise DatasetError(
                f"{path}: lengths don't match: '{key}' has {arr.shape[0]} rows, 'observations' has {n}"
            )
    if n == 0:
        raise DatasetError(f"{path}: the dataset is empty (0 transitions)")

    for key in ("observations", "actions", "rewards", "next_observations"):
        if key in raw:
            check_float32_range(raw[key], key, str(path))
    obs = raw["observations"].astype(np.float32)
    terminals = as_flags(raw["terminals"], "terminals", str(path))
    timeouts = as_flags(raw["timeouts"], "timeouts", str(path))
    meta: dict = {"dropped_transitions": 0, "has_next_observations": has_next, "attrs": attrs,
                  "rows": int(n), "d4rl_infos": d4rl_infos}
    if has_next:
        next_obs = raw["next_observations"].astype(np.float32)
        keep = np.ones(n, dtype=bool)
    else:
        # The successor of transition i is row i+1 unless the episode ended there by timeout
        # (then row i+1 is the next episode's reset) or i is the file's last row.
        next_obs = np.concatenate([obs[1:], obs[-1:]], axis=0)
        keep = ~(timeouts & ~terminals)  # a terminal row needs no successor, even if also a timeout
        keep[-1] = keep[-1] and bool(terminals[-1])
        # A dropped timeout transition still ends its episode: move the boundary back one row.
        ends_dropped = ~keep
        prev = np.flatnonzero(ends_dropped) - 1
        prev = prev[prev >= 0]
        timeouts = timeouts.copy()
        timeouts[prev] |= ~terminals[prev]
        meta["dropped_transitions"] = int((~keep).sum())

    env_id = attrs.get("env_id")
    if env_id is not None and not isinstance(env_id, str):
        raise DatasetError(f"{path}: its env_id attribute is {env_id!r}, not the name of a gymnasium env (a string "
                           f"such as 'Hopper-v4')")
    return Dataset(
        observations=obs[keep],
        actions=raw["actions"].astype(np.float32)[keep],
        rewards=raw["rewards"].astype(np.float32)[keep],
        next_observations=next_obs[keep],
        terminals=terminals[keep],
        timeouts=timeouts[keep],
        source=str(path),
        kind=_kind(attrs, kind),
        env_id=str(env_id) if env_id else None,
        meta=meta,
    )


def _kind(attrs: dict, default: str) -> str:
    """What the file is recorded as: ``replica`` only for a file this suite's generator wrote (its
    ``dataset_kind`` and ``generator`` attributes); never ``d4rl`` from an attribute (a registry D4RL
    task's file is marked so by the registry, which knows where it came from); else ``default``."""
    if attrs.get("dataset_kind") == "replica" and attrs.get("generator") == "offline-rl-bench":
        return "replica"
    return default


def _attr(v):
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    return v


def write_d4rl(
    path: str | Path,
    arrays: dict[str, np.ndarray],
    infos: dict[str, np.ndarray] | None = None,
    metadata: dict[str, np.ndarray] | None = None,
    attrs: dict | None = None,
) -> Path:
    """Write arrays in the D4RL -v2 layout. Atomic: the file appears complete or not at all.

    ``arrays`` holds the top-level keys (observations, actions, rewards, next_observations,
    terminals, timeouts); ``infos`` and ``metadata`` become the ``infos/*`` and ``metadata/*``
    datasets; ``attrs`` become attributes of the ``metadata`` group (strings and numbers).
    """
    import h5py

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with h5py.File(tmp, "w") as f:
        for k, v in arrays.items():
            f.create_dataset(k, data=v, compression="gzip", compression_opts=4)
        for group, values in (("infos", infos or {}), ("metadata", metadata or {})):
            g = f.require_group(group)
            for k, v in values.items():
                g.create_dataset(k, data=v)
        g = f.require_group("metadata")
        for k, v in (attrs or {}).items():
            g.attrs[k] = v
    os.replace(tmp, path)
    return path
