"""Datasets this suite makes itself by D4RL's recipe (replicas): the behaviour SAC, the five
datasets, the shipped policy folders. A layer above ``data/`` (readers) and ``eval/``
(rollouts), which it uses; neither imports it."""

from __future__ import annotations

import fcntl

from offline_rl_bench.data import registry
from offline_rl_bench.data.dataset import Dataset
from offline_rl_bench.replicas.generate import make_replica


def load_task(task: registry.Task, progress: bool = True, clip_actions: bool = False) -> Dataset:
    """A task's dataset; a replica that is not on this machine yet is made first (from the
    shipped policies, or those made by ``bench data make``). Processes that need the same missing
    replica (the cells of a sweep) make it once: the others wait on a lock beside the file."""
    if task.suite == "replica" and not task.path.exists():
        task.path.parent.mkdir(parents=True, exist_ok=True)
        with open(task.path.with_name(task.path.name + ".lock"), "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes, or the process dies
            if not task.path.exists():
                make_replica(task, task.path, progress=progress)
    return registry.load_task(task, progress=progress, clip_actions=clip_actions)


__all__ = ["load_task", "make_replica"]
