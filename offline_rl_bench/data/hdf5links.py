"""One dataset, one file: HDF5 links and virtual datasets checked before anything is read.

An HDF5 file can hold its arrays elsewhere: an *external link* names a node in another file, a
*virtual dataset* maps parts of other files, and a *soft link* names another path in the same
file (which may not exist, or may name itself). A run records the sha256 of the dataset file it
read, so an array that lives in another file would let that other file change under a run that
says its data did not. The readers therefore refuse external links, virtual datasets and datasets
kept in external raw files, and
follow soft links only to nodes that exist in the same file, with an error naming the file, the
key and the link, never a traceback (h5py raises KeyError or RuntimeError on a dangling or
cyclic link).
"""

from __future__ import annotations

from pathlib import Path

from offline_rl_bench.errors import DatasetError

#: How many soft links in a row a key may pass through before it counts as a cycle.
MAX_HOPS = 16


def check_node(f, key: str, path: Path) -> bool:
    """Whether ``key`` exists in the open h5py file ``f``, having checked every link on the way to
    it (and the node itself, if a dataset, for being virtual). A missing key returns False; an
    external link, a virtual dataset, or a soft link that dangles or loops raises DatasetError."""
    import h5py

    node, where = f, ""
    for part in [p for p in key.split("/") if p]:
        name, hops = part, 0
        if not isinstance(node, h5py.Group):  # 'metadata/env_id' with metadata an array, not a group
            raise DatasetError(f"{path}: '{where.rstrip('/')}' is a {type(node).__name__.lower()}, not a group, so "
                               f"'{key}' cannot be read in it (D4RL and Minari keep such keys in groups)")
        while True:
            try:
                link = node.get(name, getlink=True)
            except (KeyError, RuntimeError, OSError, ValueError) as e:
                raise DatasetError(f"{path}: '{where}{part}' cannot be read ({e})") from None
            if link is None:
                return False
            if isinstance(link, h5py.ExternalLink):
                raise DatasetError(f"{path}: '{where}{part}' is an external link to {link.filename}:{link.path}; a "
                                   f"dataset must be one file (its sha256, which a run records, covers this file "
                                   f"only). Copy the linked arrays into the file (h5py: f[key] = other[key][()])")
            if isinstance(link, h5py.SoftLink):
                hops += 1
                target = link.path
                if hops > MAX_HOPS:
                    raise DatasetError(f"{path}: '{where}{part}' is a soft link that loops (through '{target}')")
                if target.startswith("/"):
                    node, where = f, ""
                parts = [p for p in target.split("/") if p]
                if not parts:
                    raise DatasetError(f"{path}: '{where}{part}' is a soft link to the file's root")
                for p in parts[:-1]:  # the target's own path, one step at a time (its links checked)
                    if not check_node(node, p, path):
                        raise DatasetError(f"{path}: '{where}{part}' is a soft link to '{target}', which does not "
                                           f"exist in the file (a dangling link)")
                    node = node[p]
                name = parts[-1]
                if node.get(name, getlink=True) is None:
                    raise DatasetError(f"{path}: '{where}{part}' is a soft link to '{target}', which does not exist in "
                                       f"the file (a dangling link)")
                continue
            break
        try:
            node = node[name]
        except (KeyError, RuntimeError, OSError, ValueError) as e:
            raise DatasetError(f"{path}: '{where}{part}' cannot be opened ({e})") from None
        where += part + "/"
    if isinstance(node, h5py.Dataset) and node.is_virtual:
        raise DatasetError(f"{path}: '{key}' is a virtual dataset (it maps arrays of other files); a dataset must be "
                           f"one file. Write its values into the file instead")
    if isinstance(node, h5py.Dataset) and node.external:
        files = ", ".join(sorted({str(e[0]) for e in node.external}))
        raise DatasetError(f"{path}: '{key}' keeps its values in external raw storage ({files}); a dataset must be "
                           f"one file (its sha256, which a run records, covers this file only). Write its values "
                           f"into the file instead")
    return True
