"""Datasets this suite makes itself by D4RL's recipe (replicas): the behaviour SAC, the five
datasets, the shipped policy folders. A layer above ``data/`` (readers) and ``eval/``
(rollouts), which it uses; neither imports it."""

from __future__ import annotations

import fcntl

from offline_rl_bench.data import registry
from offline_rl_bench.data.dataset import Dataset
from offline_rl_bench.replicas.generate import make_replica, set_aside_if_stale


def load_task(task: registry.Task, progress: bool = True, clip_actions: bool = False) -> Dataset:
    """A task's dataset; a replica that is not on this machine yet is made first (from the
    shipped policies, or those made by ``bench data make``), and a cached one that is not the
    replica its shipped manifest names is set aside and made again. Processes that need the same missing
    replica (the cells of a sweep) make it once: the others wait on a lock beside the file."""
    if task.suite == "replica":
        task.path.parent.mkdir(parents=True, exist_ok=True)
        with open(task.path.with_name(task.path.name + ".lock"), "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes, or the process dies
            set_aside_if_stale(task)
            if not task.path.exists():
                make_replica(task, task.path, progress=progress)
    return registry.load_task(task, progress=progress, clip_actions=clip_actions)


__all__ = ["load_task", "make_replica"]
