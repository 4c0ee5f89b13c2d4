"""Networks shared by every algorithm: MLPs, vectorised ensembles, actors, critics."""

from offline_rl_bench.nets.actors import DeterministicActor, GaussianPolicy, TanhGaussianActor
from offline_rl_bench.nets.critics import EnsembleCritic, ValueNet
from offline_rl_bench.nets.cvae import CVAE
from offline_rl_bench.nets.layers import MLP, EnsembleLinear, EnsembleMLP, td_in_fp32

__all__ = [
    "MLP",
    "CVAE",
    "EnsembleLinear",
    "EnsembleMLP",
    "EnsembleCritic",
    "ValueNet",
    "TanhGaussianActor",
    "GaussianPolicy",
    "DeterministicActor",
    "td_in_fp32",
]
