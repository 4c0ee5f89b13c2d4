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
from offline_rl_bench.core.agent import Agent
from offline_rl_bench.core.config import VARIANT_SEP, algo_variants, base_algo, split_variant  # noqa: F401 (re-exported)
from offline_rl_bench.errors import ConfigError

ALGORITHMS = {cls.name: cls for cls in (BC, TD3BC, CQL, IQL, TD3CVAE, ReBRAC, SACN, EDAC, UWAC, MOPO, BRS, PBRS, SACAgent)}



def get_algo(name: str):
    base, variant = split_variant(name)
    try:
        cls = ALGORITHMS[base]
    except KeyError:
        raise ConfigError(f"unknown algorithm '{name}'; known: {', '.join(ALGORITHMS)}") from None
    if variant is not None:
        known = algo_variants(base)
        if variant not in known:
            raise ConfigError(f"unknown variant '{variant}' of {base} (in --algo {name}); "
                              + (f"{base}'s variants: {', '.join(f'{base}+{v}' for v in known)}" if known
                                 else f"algorithms/{base}.toml defines none"))
    return cls


def check_settings(cls, cfg, name: str) -> None:
    """Settings a class cannot run: a pretraining phase for an algorithm that has none (its
    ``pretrain_losses`` is the base class's), which ended in a NotImplementedError at the first
    update."""
    steps = getattr(cfg, "pretrain_steps", 0)
    if steps and cls.pretrain_losses is Agent.pretrain_losses:
        have = ", ".join(sorted(n for n, c in ALGORITHMS.items() if c.pretrain_losses is not Agent.pretrain_losses))
        raise ConfigError(f"{name}: pretrain_steps = {steps:,}, but {name} has no pretraining phase (only {have} "
                          f"pretrain a model); leave pretrain_steps at 0")
