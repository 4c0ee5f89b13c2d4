"""The algorithm registry: name -> Agent class. Each has ``algorithms/<name>.toml``."""

from __future__ import annotations

from offline_rl_bench.algos.bc import BC
from offline_rl_bench.algos.brs import BRS
from offline_rl_bench.algos.cql import CQL
from offline_rl_bench.algos.edac import EDAC
from offline_rl_bench.algos.iql import IQL
from offline_rl_bench.algos.mopo import MOPO
from offline_rl_bench.algos.pbrs import PBRS
from offline_rl_bench.algos.rebrac import ReBRAC
from offline_rl_bench.algos.sac import SACAgent
from offline_rl_bench.algos.sacn import SACN
from offline_rl_bench.algos.td3bc import TD3BC
from offline_rl_bench.algos.td3cvae import TD3CVAE
from offline_rl_bench.algos.uwac import UWAC
from offline_rl_bench.errors import ConfigError

ALGORITHMS = {cls.name: cls for cls in (BC, TD3BC, CQL, IQL, TD3CVAE, ReBRAC, SACN, EDAC, UWAC, MOPO, BRS, PBRS, SACAgent)}


def get_algo(name: str):
    try:
        return ALGORITHMS[name]
    except KeyError:
        raise ConfigError(f"unknown algorithm '{name}'; known: {', '.join(ALGORITHMS)}") from None
