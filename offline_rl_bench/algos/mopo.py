"""MOPO (Yu et al. 2020, "MOPO: Model-based Offline Policy Optimization", arXiv 2005.13239): SAC on
a mix of dataset transitions and short rollouts of a learned dynamics ensemble, whose rewards are
penalised by the ensemble's uncertainty (Algorithm 2, Eq. 7 and sec. 4.3):

    r~(s, a) = r^(s, a) - lambda * u(s, a),   u(s, a) = max_i || Sigma_i(s, a) ||_F

with Sigma_i the predicted standard deviations of member i (the authors' ``penalty_learned_var``:
``np.amax(np.linalg.norm(stds, axis=2), axis=0)`` over all members and all outputs,
tianheyu927/mopo 3d632fc8, ``mopo/models/fake_env.py``).

Two phases on the backbone:

1. **Model pretraining** (``pretrain_steps`` updates, its own phase of the run, with its progress
   line and checkpoint): an ensemble of ``n_models`` Gaussian models
   (``nets/dynamics.py``: 4x200 swish, the authors' weight decays and log-variance bounds) fitted
   by maximum likelihood to (s' - s, r) of the dataset, less a held-out split of
   ``min(20%, model_holdout)`` transitions (MBPO/MOPO's ``holdout_ratio`` 0.2 capped at 1,000, as
   OfflineRL-Kit). Each member trains on its own bootstrap resample of the training split (as
   the authors' ``bnn.py``: ``np.random.randint(n, size=[num_nets, n])``). At the start of the main phase the
   ``n_elites`` members with the lowest held-out MSE become the elites.
2. **Policy optimisation**: every ``rollout_every`` updates, ``rollout_batch_size`` states are
   drawn from the dataset and rolled ``rollout_length`` steps under the current policy (actions
   sampled), each row through one elite drawn at random per step, its next state and reward
   sampled from that elite's Gaussian; rollouts stop where the env's termination rule says so.
   The penalised transitions go to a first-in-first-out model buffer holding
   ``model_retain_epochs`` rollout batches. Each SAC update then uses ``real_ratio`` of its batch
   from the dataset and the rest from the model buffer (the SAC hooks are the backbone's, unchanged).

Defaults: the authors' code (``examples/config/d4rl/base.py``, ``base_mopo.py`` and the per-task
files, listed in ``algorithms/mopo.toml``): 7 models, 5 elites, model lr 1e-3, batch 256;
rollouts of 50,000 states every 1,000 updates, 5 epochs retained, real ratio 0.05; SAC 2x256 with
lr 3e-4, target entropy -3, h and lambda per task.

DEVIATION (marked where they are in the code):
- the model trains for a fixed ``pretrain_steps`` updates, not "until the held-out loss has not
  improved by 1% for 5 epochs" (a run's length is fixed before it starts here; the held-out MSE
  is logged so that the budget can be checked); each update draws every member's minibatch
  uniformly from its bootstrap resample, where the authors go through it in shuffled epochs; the
  last weights are kept rather than each member's best snapshot;
- the authors' configs set ``sn: True`` (spectral normalisation of the model's hidden and mean
  layers); OfflineRL-Kit, whose MOPO reproduces the paper's D4RL-v2 numbers, does not. Default
  off. ``--set model_spectral_norm=true`` normalises each member's weight by its own largest
  singular value; the authors' TensorFlow code flattens the whole (E, in, out) ensemble weight
  and normalises it by one sigma, a different operator that is not reproduced here;
- hopper's termination rule is the env's (|s[1:]| < 100); the authors' ``static/hopper.py``
  writes ``np.abs(next_obs[:, 1:] < 100)``, which tests only the upper bound.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from offline_rl_bench.core.config import doc
from offline_rl_bench.core.sac import SACAgent, SACConfig
from offline_rl_bench.errors import ConfigError
from offline_rl_bench.nets.dynamics import GaussianEnsembleDynamics

#: holdout statistics are refreshed every this many model updates (and at the first and the last)
HOLDOUT_EVERY = 250


def _hopper_done(obs: torch.Tensor) -> torch.Tensor:
    # gymnasium Hopper-v4 is_healthy: z > 0.7, |angle| < 0.2, every other entry within (-100, 100)
    healthy = (torch.isfinite(obs).all(-1) & (obs[:, 1:].abs() < 100).all(-1)
               & (obs[:, 0] > 0.7) & (obs[:, 1].abs() < 0.2))
    return ~healthy


def _walker2d_done(obs: torch.Tensor) -> torch.Tensor:
    # gymnasium Walker2d-v4 is_healthy: 0.8 < z < 2.0 and -1 < angle < 1 (authors' static/walker2d.py)
    healthy = (obs[:, 0] > 0.8) & (obs[:, 0] < 2.0) & (obs[:, 1] > -1.0) & (obs[:, 1] < 1.0)
    return ~healthy


def _never_done(obs: torch.Tensor) -> torch.Tensor:
    return torch.zeros(obs.shape[0], dtype=torch.bool, device=obs.device)


#: termination rules on raw next observations (gymnasium's MuJoCo v4 envs, without x position)
TERMINATION = {"hopper": _hopper_done, "walker2d": _walker2d_done, "halfcheetah": _never_done, "none": _never_done}


@dataclass
class MOPOConfig(SACConfig):
    model_hidden: list[int] = doc("Hidden sizes of each dynamics model (swish).")
    n_models: int = doc("Dynamics models in the ensemble.")
    n_elites: int = doc("Models with the lowest held-out error used for rollouts.")
    model_lr: float = doc("Dynamics learning rate (Adam).")
    model_batch_size: int = doc("Minibatch size of each dynamics model's updates.")
    model_holdout: int = doc("Held-out transitions for choosing elites (at most 20% of the data).")
    model_spectral_norm: bool = doc("Spectral normalisation of the model's hidden and mean layers (the authors' sn).")
    rollout_length: int = doc("Model steps per rollout (h).")
    rollout_batch_size: int = doc("Dataset states rolled out at each rollout.")
    rollout_every: int = doc("Policy updates between rollouts.")
    model_retain_epochs: int = doc("Rollout batches kept in the model buffer (first in, first out).")
    real_ratio: float = doc("Fraction of each SAC batch drawn from the dataset; the rest from the model buffer.")
    penalty_coef: float = doc("lambda: weight of the uncertainty penalty on model rewards.")
    termination: str = doc("Termination rule of model rollouts: hopper | walker2d | halfcheetah | none.")

    def check(self) -> None:
        if self.termination not in TERMINATION:
            raise ConfigError(f"mopo: termination '{self.termination}' is unknown; choose one of "
                              f"{', '.join(TERMINATION)}")
        if self.normalize_states:
            raise ConfigError("mopo: normalize_states = true: the model and the termination rule work on the "
                              "env's raw states (set it false)")
        if not 1 <= self.n_elites <= self.n_models:
            raise ConfigError(f"mopo: n_elites = {self.n_elites} must be between 1 and n_models = {self.n_models}")
        if not 0.0 <= self.real_ratio <= 1.0:
            raise ConfigError(f"mopo: real_ratio = {self.real_ratio} must lie in [0, 1]")


class MOPO(SACAgent):
    name = "mopo"
    Config = MOPOConfig

    def __init__(self, cfg: MOPOConfig, obs_dim: int, act_dim: int):
        super().__init__(cfg, obs_dim, act_dim)
        self.dynamics = GaussianEnsembleDynamics(obs_dim, act_dim, cfg.model_hidden, cfg.n_models,
                                                 spectral_norm=cfg.model_spectral_norm)
        self.register_buffer("elites", torch.arange(cfg.n_elites))
        self.register_buffer("holdout_mse", torch.zeros(cfg.n_models))
        # the model buffer, allocated at the first rollout; its filled rows are saved with the agent
        # (extra state), so that a resumed run continues with the same data
        self.model_capacity = cfg.rollout_batch_size * cfg.rollout_length * cfg.model_retain_epochs
        self.model_buf: dict[str, torch.Tensor] | None = None
        self.model_ptr = self.model_count = 0
        # the last rollout's transitions added, rows ended by a terminal, mean penalty (logged each update)
        self.register_buffer("rollout_stats", torch.zeros(3))
        # the held-out split: a permutation from this seed (drawn from the run's seeded RNG, saved)
        self.split_seed = int(torch.randint(0, 2**31 - 1, ()).item())
        self._split_cache: tuple | None = None
        self.data = None

    def extra_owners(self):
        return {"dynamics": (list(self.dynamics.parameters()), self.cfg.model_lr)}

    # -- the dataset ---------------------------------------------------------------------------
    def attach_data(self, buffer) -> None:
        if min(int(0.2 * buffer.size), self.cfg.model_holdout) < 1:
            raise ConfigError(f"mopo: the dataset has {buffer.size:,} transition(s): its held-out split "
                              f"(min(20%, model_holdout = {self.cfg.model_holdout})) would be empty, and the elites are "
                              f"chosen on it; MOPO needs at least 5 transitions")
        self.data = buffer
        _, train, _ = self._split()
        self.dynamics.fit_scaler(buffer.obs[train], buffer.act[train])

    def _require_data(self):
        if self.data is None:
            raise RuntimeError("mopo: no dataset attached: call attach_data(buffer) before training (the runner does)")
        return self.data

    def _split(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(held-out indices, training indices, each member's bootstrap resample as (E, n_train)
        positions into the training indices) of the attached dataset, derived from ``split_seed``
        (recomputed when a loaded checkpoint brings another)."""
        data = self._require_data()
        if self._split_cache is None or self._split_cache[0] != (self.split_seed, data.size):
            n_hold = min(int(0.2 * data.size), self.cfg.model_holdout)
            perm = torch.randperm(data.size, generator=torch.Generator().manual_seed(self.split_seed))
            n_train = data.size - n_hold
            boot = torch.randint(0, n_train, (self.cfg.n_models, n_train),
                                 generator=torch.Generator().manual_seed(self.split_seed + 1))
            perm, boot = perm.to(data.obs.device), boot.to(data.obs.device)
            self._split_cache = ((self.split_seed, data.size), perm[:n_hold], perm[n_hold:], boot)
        return self._split_cache[1:]

    def _targets(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        d = self.data
        obs = d.obs[idx]
        return obs, d.act[idx], torch.cat([d.next_obs[idx] - obs, d.rew[idx].unsqueeze(-1)], -1)

    @torch.no_grad()
    def _refresh_holdout(self) -> None:
        hold, _, _ = self._split()
        self.holdout_mse.copy_(self.dynamics.mse(*self._targets(hold)))

    # -- phase 1: the dynamics ensemble ----------------------------------------------------------
    def pretrain_losses(self, batch):
        """One update of every model, each on its own minibatch of the training split (the
        runner's batch is not used: held-out rows must never be trained on)."""
        _, train, boot = self._split()
        e, b = self.cfg.n_models, self.cfg.model_batch_size
        # DEVIATION: minibatches drawn uniformly from each member's resample, a fixed number of updates
        idx = train[boot.gather(1, torch.randint(0, boot.shape[1], (e, b), device=boot.device))]
        loss, train_mse = self.dynamics.nll_loss(*self._targets(idx))
        n = self.num_updates
        if n % HOLDOUT_EVERY == 0 or n == self.cfg.pretrain_steps - 1:
            self._refresh_holdout()
        return {"dynamics": loss}, {"model/loss": loss, "model/train_mse": train_mse.mean(),
                                    "model/holdout_mse": self.holdout_mse.mean(),
                                    "model/max_logvar": self.dynamics.max_logvar.detach().mean(),
                                    "model/min_logvar": self.dynamics.min_logvar.detach().mean()}

    @torch.no_grad()
    def select_elites(self) -> None:
        self._refresh_holdout()
        self.elites.copy_(torch.argsort(self.holdout_mse)[: self.cfg.n_elites])

    # -- phase 2: rollouts and SAC on the mix ---------------------------------------------------
    @torch.no_grad()
    def step_model(self, obs: torch.Tensor, act: torch.Tensor):
        """One model step from (B, .) states: sampled next states, penalised rewards, terminals,
        and the penalty u(s, a) (B,)."""
        mean, logvar = self.dynamics(obs, act)  # (E, B, O + 1)
        std = (0.5 * logvar).exp()
        rows = torch.arange(obs.shape[0], device=obs.device)
        pick = self.elites[torch.randint(0, len(self.elites), (obs.shape[0],), device=obs.device)]
        sample = mean[pick, rows] + std[pick, rows] * torch.randn_like(mean[0])
        next_obs = obs + sample[:, :-1]
        penalty = std.norm(dim=-1).amax(0)  # max over all members of ||sigma_i||
        rew = sample[:, -1] - self.cfg.penalty_coef * penalty
        return next_obs, rew, TERMINATION[self.cfg.termination](next_obs), penalty

    def _model_buffer(self) -> dict[str, torch.Tensor]:
        if self.model_buf is None:
            cap, dev = self.model_capacity, self.log_alpha.device
            self.model_buf = {"obs": torch.zeros(cap, self.obs_dim, device=dev),
                              "act": torch.zeros(cap, self.act_dim, device=dev), "rew": torch.zeros(cap, device=dev),
                              "next_obs": torch.zeros(cap, self.obs_dim, device=dev),
                              "done": torch.zeros(cap, device=dev)}
        return self.model_buf

    def _store(self, obs, act, rew, next_obs, done) -> None:
        buf, cap, n = self._model_buffer(), self.model_capacity, obs.shape[0]
        at = (self.model_ptr + torch.arange(n, device=obs.device)) % cap
        for k, x in (("obs", obs), ("act", act), ("rew", rew), ("next_obs", next_obs), ("done", done.float())):
            buf[k][at] = x
        self.model_ptr = (self.model_ptr + n) % cap
        self.model_count = min(self.model_count + n, cap)

    @torch.no_grad()
    def rollout(self) -> None:
        """Roll the policy through the model from dataset states; store the transitions. (Dropping
        the ended rows needs their count on the host: one sync per model step, every
        ``rollout_every`` updates.)"""
        data = self._require_data()
        obs = data.obs[torch.randint(0, data.size, (self.cfg.rollout_batch_size,), device=data.obs.device)]
        dev = obs.device
        added, ended, penalty_sum = 0, torch.zeros((), device=dev), torch.zeros((), device=dev)
        for _ in range(self.cfg.rollout_length):
            act, _ = self.actor(obs)
            next_obs, rew, done, penalty = self.step_model(obs, act)
            self._store(obs, act, rew, next_obs, done)
            added += obs.shape[0]
            penalty_sum = penalty_sum + penalty.sum()
            ended = ended + done.sum()
            obs = next_obs[~done]
            if obs.shape[0] == 0:
                break
        self.rollout_stats.copy_(torch.stack([torch.tensor(float(added), device=dev), ended.float(), penalty_sum / added]))

    def mixed_batch(self, batch: dict) -> dict:
        """``real_ratio`` of the dataset batch's rows, the rest drawn from the model buffer."""
        n = batch["obs"].shape[0]
        n_real = int(n * self.cfg.real_ratio) if self.model_count else n
        if n_real == n:
            return batch
        buf = self._model_buffer()
        idx = torch.randint(0, self.model_count, (n - n_real,), device=buf["obs"].device)
        return {k: torch.cat([batch[k][:n_real], v[idx]]) for k, v in buf.items()}

    def losses(self, batch):
        main_step = self.num_updates - self.cfg.pretrain_steps
        if main_step == 0:
            self.select_elites()
        if main_step % self.cfg.rollout_every == 0:
            self.rollout()
        losses, metrics = super().losses(self.mixed_batch(batch))
        added, ended, penalty = self.rollout_stats
        metrics.update({"model/rollout_transitions": added, "model/rollout_terminals": ended,
                        "model/penalty": penalty, "model/elite_holdout_mse": self.holdout_mse[self.elites].mean()})
        return losses, metrics

    # -- state ------------------------------------------------------------------------------------
    def get_extra_state(self):
        # the filled rows only (rows [0, count) hold data: the buffer fills from 0 before it wraps)
        rows = {} if self.model_buf is None else {k: v[: self.model_count].clone() for k, v in self.model_buf.items()}
        return {**super().get_extra_state(), "split_seed": self.split_seed, "model_ptr": self.model_ptr,
                "model_count": self.model_count, "model_rows": rows}

    def set_extra_state(self, state) -> None:
        super().set_extra_state(state)
        self.split_seed = int(state["split_seed"])
        self.model_ptr, self.model_count = int(state["model_ptr"]), int(state["model_count"])
        self.model_buf = None
        if state["model_rows"]:
            buf = self._model_buffer()
            for k, v in state["model_rows"].items():
                buf[k][: self.model_count] = v.to(buf[k].device)
