"""Plain SAC trained offline, no regulariser: the backbone alone.

It shows what the other algorithms correct: with no constraint the critic extrapolates to
out-of-distribution actions and the policy exploits the error (Kumar et al. 2020, sec. 1).
"""

from offline_rl_bench.core.sac import SACAgent

__all__ = ["SACAgent"]
