"""SAC-N (An et al. 2021, "Uncertainty-Based Offline Reinforcement Learning with Diversified
Q-Ensemble", arXiv 2110.01548, sec. 3.1): SAC with N critics, the Bellman target and the actor
using the minimum over all N (Eq. 2). Nothing else changes, so on the backbone it is SAC with
``n_critics = N``: all N critics run as one batched ensemble (one bmm per layer).

Defaults: CORL's reproduction (``algorithms/sacn.toml`` cites the configs): 3x256 actor and
critics, lr 3e-4 for actor, critics and temperature, batch 256, tau 5e-3, entropy in the backup,
N per task.
DEVIATION: CORL (after the authors) initialises hidden biases to 0.1 and the output layers
uniformly in +-3e-3 (critics) and +-1e-3 (actor heads); here the backbone's initialisation.
"""

from __future__ import annotations

from dataclasses import dataclass

from offline_rl_bench.core.sac import SACAgent, SACConfig


@dataclass
class SACNConfig(SACConfig):
    pass


class SACN(SACAgent):
    name = "sacn"
    Config = SACNConfig
