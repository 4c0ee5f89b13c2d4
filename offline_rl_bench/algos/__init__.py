"""The algorithm registry: name -> Agent class. Each has ``algorithms/<name>.toml``."""

from __future__ import annotations

from offline_rl_bench.algos.bc import BC
from offline_rl_bench.algos.sac import SACAgent
from offline_rl_bench.algos.td3bc import TD3BC
from offline_rl_bench.errors import ConfigError

ALGORITHMS = {cls.name: cls for cls in (BC, TD3BC, SACAgent)}


def get_algo(name: str):
    try:
        return ALGORITHMS[name]
    except KeyError:
        raise ConfigError(f"unknown algorithm '{name}'; known: {', '.join(ALGORITHMS)}") from None
