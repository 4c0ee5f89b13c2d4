"""Pinned metrics of a short, seeded sequence of updates for every algorithm (issue "Field":
refactors keep behaviour unchanged). ``python -m tests.pin_metrics [ALGO ...]`` rewrites
``tests/pinned_metrics.json`` (only the named algorithms' pins, or all); do that only for a
change meant to alter the numbers, and say so."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from offline_rl_bench.algos import ALGORITHMS
from offline_rl_bench.core.config import resolve
from tests.conftest import random_batch, tiny_buffer, tiny_extra

PINS = Path(__file__).with_name("pinned_metrics.json")
OBS, ACT = 11, 3
TINY = {"hidden": [32, 32], "batch_size": 16}



def _batch(i: int, n: int = 16) -> dict:
    return random_batch(n, 1000 + i, next_act=True, obs_dim=OBS, act_dim=ACT)


def run(name: str, updates: int = 8) -> list[dict]:
    cls = ALGORITHMS[name]
    cfg, _ = resolve(cls.Config, name, "hopper-medium-replay-v2", {**TINY, **tiny_extra(cls)})
    if cfg.pretrain_steps:
        cfg.pretrain_steps = 3
    if getattr(cfg, "bc_warmup_steps", 0):
        cfg.bc_warmup_steps = 2
    torch.manual_seed(0)
    agent = cls(cfg, OBS, ACT)
    agent.attach_data(tiny_buffer(seed=1))  # MOPO's model data; a no-op for the others
    agent.horizon = 10
    out = []
    for i in range(updates):
        m = agent.update(_batch(i))
        out.append({k: float(v) for k, v in sorted(m.items())})
    return out


def main(names: list[str]) -> None:
    """Re-pin ``names`` (all algorithms when empty), keeping the other pins as they are."""
    torch.set_num_threads(1)
    pins = json.loads(PINS.read_text()) if names and PINS.exists() else {}
    unknown = sorted(set(names) - set(ALGORITHMS))
    if unknown:
        raise SystemExit(f"unknown algorithm(s): {', '.join(unknown)}")
    pins.update({name: run(name) for name in (names or ALGORITHMS)})
    PINS.write_text(json.dumps(pins, indent=1, sort_keys=True))
    print(f"wrote {PINS} ({', '.join(names) if names else 'every algorithm'})")


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
