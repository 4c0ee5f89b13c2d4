"""The dataset as tensors on the training device, with a seeded minibatch sampler."""

from __future__ import annotations

import numpy as np
import torch

from offline_rl_bench.data.dataset import Dataset
from offline_rl_bench.data.transforms import RewardTransform, StateNormalizer


class TensorBuffer:
    """All transitions on ``device``; ``sample`` draws indices with its own torch Generator, so
    the batch sequence depends on the seed alone and is saved / restored with the run."""

    def __init__(self, dataset: Dataset, normalizer: StateNormalizer, reward: RewardTransform,
                 device: torch.device, seed: int, next_actions: bool = False):
        def t(x: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(np.ascontiguousarray(x), dtype=torch.float32, device=device)

        self.obs = t(normalizer(dataset.observations))
        self.next_obs = t(normalizer(dataset.next_observations))
        self.act = t(dataset.actions)
        self.rew = t(reward(dataset.rewards))
        # TD targets stop at true terminals only; timeouts bootstrap (see data/dataset.py).
        self.done = t(dataset.terminals.astype(np.float32))
        self.size = len(dataset)
        # The dataset's action at s' (ReBRAC): the next row's within an episode. At an episode's last
        # row there is none in the data: terminals do not bootstrap, and a timeout's successor was
        # never acted in, so the row's own action stands in (DEVIATION, noted in algos/rebrac.py).
        self.next_act = None
        if next_actions:
            nxt = np.concatenate([dataset.actions[1:], dataset.actions[-1:]])
            last = np.zeros(len(dataset), bool)
            last[dataset.episode_ends - 1] = True
            nxt[last] = dataset.actions[last]
            self.next_act = t(nxt)
        self.device = device
        self.generator = torch.Generator(device=device)
        self.generator.manual_seed(seed)

    def sample(self, batch_size: int) -> dict[str, torch.Tensor]:
        return self.take(torch.randint(0, self.size, (batch_size,), device=self.device, generator=self.generator))

    def take(self, idx: torch.Tensor) -> dict[str, torch.Tensor]:
        out = {"obs": self.obs[idx], "act": self.act[idx], "rew": self.rew[idx],
               "next_obs": self.next_obs[idx], "done": self.done[idx]}
        if self.next_act is not None:
            out["next_act"] = self.next_act[idx]
        return out
