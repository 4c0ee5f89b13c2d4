"""PBRS's behaviour model: the unsquashed Gaussian against the actor's own family (tanh-Gaussian).

    python tests/benchmarks/behavior_model.py [--task T ...] [--preset cpu] [--run RUN_DIR ...]

For each task, four behaviour models are fitted by PBRS's own pretraining (``PBRS.update`` in its
pretraining phase, Eq. 11, with the preset's ``pretrain_steps`` and settings), on nine in ten of
the dataset's episodes: a Gaussian pi_beta (``behavior_model = "gaussian"``) and a tanh-Gaussian
one (``tanh_gaussian``) from seed 0, and the same two from seed 1. States are normalised as a run
normalises them (over the whole dataset). Printed, on the held-out tenth of the episodes (every
tenth episode):

- the negative log-likelihood of the data's actions under each seed-0 pi_beta (nats per action
  vector; median, mean, and the mean over the actions with every component inside
  [-0.999, 0.999], since a tanh-Gaussian's density grows without bound at the action bounds);
- PBRS's KL estimate D_KL[pi || pi_beta] with the estimator a run uses (``pbrs.mc_kl``,
  N = ``kl_samples``) and the shift b_k(s) = c g(clip(KL, 0, u)) it gives (Eq. 5), for
  pi = the seed-1 fit of each family (a policy that has learned the data's behaviour; against
  the seed-0 fit of its own family the KL is the seed-to-seed floor) and for pi = the actor of
  each ``--run`` (a run folder of that task with its checkpoint.pt, such as a PBRS run in
  progress).

One torch thread.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np
import torch

from offline_rl_bench.algos import get_algo
from offline_rl_bench.algos.pbrs import adaptive_shift, mc_kl
from offline_rl_bench.core.buffer import TensorBuffer
from offline_rl_bench.core.config import preset_layers, resolve
from offline_rl_bench.data.dataset import ARRAY_KEYS, Dataset
from offline_rl_bench.data.registry import get_task, load_task
from offline_rl_bench.nets import TanhGaussianActor
from offline_rl_bench.runner import data_transforms, load_trained
from offline_rl_bench.stack import cpu_label
from offline_rl_bench.sweep.spec import load_preset, preset_budget

FAMILIES = ("gaussian", "tanh_gaussian")
INSIDE = 0.999


def split(ds: Dataset) -> tuple[Dataset, Dataset]:
    """(nine in ten episodes, every tenth episode) of ``ds``."""
    starts, ends = ds.episode_starts, ds.episode_ends
    held = np.zeros(len(ds), bool)
    for i in range(9, len(ends), 10):
        held[starts[i]:ends[i]] = True
    part = {True: held, False: ~held}
    return tuple(dataclasses.replace(ds, **{k: getattr(ds, k)[part[h]] for k in ARRAY_KEYS})
                 for h in (False, True))


def pbrs_config(task_id: str, preset: str, family: str):
    """PBRS's config on ``task_id`` under ``preset``, with pi_beta of ``family``."""
    cls = get_algo("pbrs")
    cfg, _ = resolve(cls.Config, "pbrs", task_id, {"behavior_model": family},
                     layers=preset_layers(preset, preset_budget(load_preset(preset), "pbrs")))
    return cfg


def fitted(cfg, seed: int, transforms, train: Dataset):
    """pi_beta of a PBRS agent that has finished its pretraining on ``train``, through the
    ``transforms`` a run fits on the whole dataset (``runner.data_transforms``)."""
    torch.manual_seed(seed)
    buf = TensorBuffer(train, *transforms, torch.device("cpu"), seed=seed)
    agent = get_algo("pbrs")(cfg, train.obs_dim, train.act_dim)
    agent.attach_data(buf)
    while agent.num_updates < cfg.pretrain_steps:
        agent.update(buf.sample(cfg.batch_size))
    return agent.behavior


def stats(x: torch.Tensor) -> str:
    return f"median {x.median():7.3f}  mean {x.mean():7.3f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", nargs="+", default=["hopper-medium-replica", "hopper-medium-replay-replica"])
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--run", nargs="*", type=Path, default=[], help="run folders whose actors are compared too")
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(f"CPU: {cpu_label()}; torch {torch.__version__}; preset {args.preset}")
    actors = {}
    for run in args.run:
        config, *_, agent = load_trained(run)
        actors.setdefault(config["task"], []).append((f"{config['run_id']} at {agent.num_updates:,} updates", agent.actor))
    for task_id in args.task:
        full = load_task(get_task(task_id), progress=False)
        train, held = split(full)
        t0 = time.perf_counter()
        cfgs = {fam: pbrs_config(task_id, args.preset, fam) for fam in FAMILIES}
        cfg = cfgs["gaussian"]  # the families' configs differ in behavior_model only
        normalizer, reward = data_transforms(full, cfg)
        fits = {(fam, seed): fitted(cfgs[fam], seed, (normalizer, reward), train)
                for fam in FAMILIES for seed in (0, 1)}
        print(f"\n{task_id}: {cfg.pretrain_steps:,} pretraining updates per fit, batch {cfg.batch_size}, hidden "
              f"{list(cfg.hidden)}, lr {cfg.behavior_lr:g}, on {len(train):,} transitions "
              f"({time.perf_counter() - t0:.0f} s for the four); {len(held):,} held out")
        obs = torch.as_tensor(normalizer(held.observations), dtype=torch.float32)
        act = torch.as_tensor(held.actions, dtype=torch.float32)
        inside = (act.abs() <= INSIDE).all(-1)
        print(f"  NLL of the held-out actions ({float(inside.float().mean()):.1%} of them inside +-{INSIDE}):")
        pis = [(f"{fam} fit, seed 1", fits[fam, 1]) for fam in FAMILIES] + actors.get(task_id, [])
        torch.manual_seed(0)
        with torch.no_grad():
            for fam in FAMILIES:
                nll = -fits[fam, 0].log_prob(obs, act)
                print(f"    pi_beta {fam:14s} {stats(nll)}  mean inside {nll[inside].mean():7.3f}")
            print(f"  KL[pi || pi_beta] and b_k = {cfg.c:g} {cfg.g}(clip(KL, 0, {cfg.kl_clip:g})), held-out states:")
            for name, pi in pis:
                for fam in FAMILIES:
                    beta = fits[fam, 0]
                    if isinstance(beta, TanhGaussianActor) and not isinstance(pi, TanhGaussianActor):
                        continue  # mc_kl's tanh branch reads pi as a tanh-Gaussian: not this pi
                    kl = mc_kl(pi, beta, obs, cfg.kl_samples)
                    b = adaptive_shift(kl, cfg.c, cfg.g, cfg.kl_clip)
                    print(f"    pi = {name}, pi_beta {fam:14s} KL {stats(kl)}  at u {float((kl >= cfg.kl_clip).float().mean()):5.1%}"
                          f"   b_k {stats(b)}")


if __name__ == "__main__":
    main()
