"""Behaviour cloning: the floor every offline algorithm should beat.

A deterministic tanh actor regressed onto the dataset's actions by mean squared error, the BC
baseline of TD3+BC (Fujimoto and Gu 2021, sec. 6) and CORL's ``any_percent_bc``.
"""

from __future__ import annotations

from dataclasses import dataclass

from offline_rl_bench.core.agent import Agent
from offline_rl_bench.core.config import CommonConfig, doc
from offline_rl_bench.nets import DeterministicActor


@dataclass
class BCConfig(CommonConfig):
    actor_lr: float = doc("Actor learning rate (Adam).")


class BC(Agent):
    name = "bc"
    Config = BCConfig
    vectorizable = True  # no random draws

    def __init__(self, cfg: BCConfig, obs_dim: int, act_dim: int):
        super().__init__(cfg, obs_dim, act_dim)
        self.actor = DeterministicActor(obs_dim, act_dim, cfg.hidden)

    def owners(self):
        return {"actor": (list(self.actor.parameters()), self.cfg.actor_lr)}

    def losses(self, batch):
        # min_pi E_(s,a)~D ||pi(s) - a||^2
        mse = ((self.actor(batch["obs"])[0] - batch["act"]) ** 2).mean()
        return {"actor": mse}, {"actor/loss": mse, "actor/bc_mse": mse}

    def policy(self, obs):
        return self.actor(obs)[0]
