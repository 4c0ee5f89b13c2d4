"""TD3+BC (Fujimoto and Gu 2021, "A Minimalist Approach to Offline Reinforcement Learning").

TD3 with one changed hook, the actor objective (Eq. 3 of the paper):

    pi = argmax_pi E_(s,a)~D [ lambda Q_1(s, pi(s)) - (pi(s) - a)^2 ],
    lambda = alpha / ( (1/N) sum_(s_i,a_i) |Q(s_i, a_i)| )                    (Eq. 4-5)

with alpha = 2.5 and states normalised by the dataset's mean and std (Eq. 6, eps 1e-3).
As in the authors' code, Q is the first critic and lambda's denominator is detached and taken
over the minibatch.
"""

from __future__ import annotations

from dataclasses import dataclass

from offline_rl_bench.core.config import doc
from offline_rl_bench.core.td3 import TD3Agent, TD3Config


@dataclass
class TD3BCConfig(TD3Config):
    alpha: float = doc("Weight of the Q term relative to the BC term (paper: 2.5).")


class TD3BC(TD3Agent):
    name = "td3bc"
    Config = TD3BCConfig
    vectorizable = True  # its one draw, the target smoothing noise, up front (TD3.noise_shapes)

    def actor_objective(self, batch, ctx, pi_act):
        q = self.critic(batch["obs"], pi_act, detach_params=True, members=slice(0, 1))[0]  # (B,) Q_1(s, pi(s))
        lmbda = self.cfg.alpha / q.abs().mean().detach()  # Eq. 5
        bc_mse = ((pi_act - batch["act"]) ** 2).mean()
        loss = -lmbda * q.mean() + bc_mse  # Eq. 3, as a loss to minimise
        return loss, {"actor/q_pi": q.mean(), "actor/bc_mse": bc_mse, "actor/lambda": lmbda}
