"""The one state normaliser and the one reward transform of the suite.

Both are fitted on the dataset once, stored with the run (``transforms.json`` and the
checkpoint), and the evaluation harness applies the same state normaliser to the env's
observations, so training and evaluation always see the same inputs.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from offline_rl_bench.data.dataset import Dataset
from offline_rl_bench.errors import ConfigError

REWARD_KINDS = ("none", "affine", "return_range")


@dataclass
class StateNormalizer:
    """``(s - mean) / std``, with TD3+BC's eps (Fujimoto and Gu 2021, sec. 5): std + 1e-3."""

    mean: list[float]
    std: list[float]

    @classmethod
    def fit(cls, obs: np.ndarray, enabled: bool = True, eps: float = 1e-3) -> StateNormalizer:
        if not enabled:
            return cls(mean=[0.0] * obs.shape[1], std=[1.0] * obs.shape[1])
        mean = obs.mean(axis=0, dtype=np.float64)
        std = obs.std(axis=0, dtype=np.float64) + eps
        return cls(mean=mean.tolist(), std=std.tolist())

    def __call__(self, obs):
        mean = np.asarray(self.mean, dtype=np.float32)
        std = np.asarray(self.std, dtype=np.float32)
        return ((obs - mean) / std).astype(np.float32)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class RewardTransform:
    """``r' = scale * r + shift``.

    - ``none``: r' = r.
    - ``affine``: the given scale and shift (the CQL reproductions' ``reward_scale`` /
      ``reward_bias``).
    - ``return_range``: IQL's locomotion normalisation (Kostrikov et al. 2022, appendix B):
      r' = 1000 r / (max episode return - min episode return), scale fitted on the dataset over
      its *finished* episodes (ending in a terminal or a timeout), as CORL's
      ``return_reward_range`` counts them: the episode cut by the file's end is left out (it is
      used only when no episode finished).
    """

    kind: str = "none"
    scale: float = 1.0
    shift: float = 0.0

    @classmethod
    def fit(cls, dataset: Dataset, kind: str, scale: float = 1.0, shift: float = 0.0) -> RewardTransform:
        if kind not in REWARD_KINDS:
            raise ConfigError(f"reward_transform '{kind}' is unknown; choose one of {', '.join(REWARD_KINDS)}")
        if kind == "none":
            return cls("none", 1.0, 0.0)
        if kind == "affine":
            return cls("affine", float(scale), float(shift))
        rets = dataset.episode_returns()
        if len(rets) > 1 and not (dataset.terminals[-1] or dataset.timeouts[-1]):
            rets = rets[:-1]  # the last episode is cut by the end of the file
        spread = float(rets.max() - rets.min())
        return cls("return_range", 1000.0 / spread if spread > 0 else 1.0, 0.0)

    def __call__(self, rewards: np.ndarray) -> np.ndarray:
        return (self.scale * rewards + self.shift).astype(np.float32)

    def to_dict(self) -> dict:
        return asdict(self)
