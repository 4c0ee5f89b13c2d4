"""PBRS's behaviour model: the unsquashed Gaussian against the actor's own family (tanh-Gaussian).

    python tests/benchmarks/behavior_model.py [--task T ...] [--preset cpu] [--states 20000]

For each task, three behaviour models are fitted by PBRS's own pretraining (``PBRS.update`` in
its pretraining phase, Eq. 11, with the preset's ``pretrain_steps`` and settings): a Gaussian
pi_beta (``behavior_model = "gaussian"``, seed 0), a tanh-Gaussian pi_beta (``tanh_gaussian``,
seed 0), and a second tanh-Gaussian from seed 1 that stands in for a policy pi that has learned
the data's behaviour in the actor's family. Printed, on ``--states`` states drawn from the
dataset (normalised as a run normalises them):

- the negative log-likelihood of the dataset's actions under each pi_beta (in-sample: the
  states the models were fitted on; mean and median, nats per action vector);
- PBRS's KL estimate D_KL[pi || pi_beta] for that data-matching pi, with the same estimator a
  run uses (``pbrs.mc_kl``, N = ``kl_samples``), and the shift b_k(s) = c g(clip(KL, 0, u)) it
  gives (Eq. 5): mean, median, and the share of states at the clip u.

A pi that matches the data should get a small KL and a small shift; a family mismatch shows as a
KL that is large for such a pi. One torch thread.
"""

from __future__ import annotations

import argparse
import time

import torch

from offline_rl_bench.algos import get_algo
from offline_rl_bench.algos.pbrs import adaptive_shift, mc_kl
from offline_rl_bench.core.config import preset_layers, resolve
from offline_rl_bench.data.registry import get_task, load_task
from offline_rl_bench.runner import training_data
from offline_rl_bench.stack import cpu_label
from offline_rl_bench.sweep.spec import load_preset, preset_budget


def fitted(task_id: str, preset: str, behavior_model: str, seed: int, ds):
    """A PBRS agent whose behaviour model has finished its pretraining, and its config."""
    cls = get_algo("pbrs")
    cfg, _ = resolve(cls.Config, "pbrs", task_id, {"behavior_model": behavior_model},
                     layers=preset_layers(preset, preset_budget(load_preset(preset), "pbrs")))
    torch.manual_seed(seed)
    *_, buf = training_data(ds, cfg, cls, torch.device("cpu"), seed=seed)
    agent = cls(cfg, ds.obs_dim, ds.act_dim)
    agent.attach_data(buf)
    while agent.num_updates < cfg.pretrain_steps:
        agent.update(buf.sample(cfg.batch_size))
    return agent, cfg, buf


def summary(x: torch.Tensor) -> str:
    return f"mean {x.mean():7.3f}  median {x.median():7.3f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", nargs="+", default=["hopper-medium-replica", "hopper-medium-replay-replica"])
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--states", type=int, default=20_000)
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(f"CPU: {cpu_label()}; torch {torch.__version__}; preset {args.preset}")
    for task_id in args.task:
        ds = load_task(get_task(task_id), progress=False)
        t0 = time.perf_counter()
        gauss, cfg, buf = fitted(task_id, args.preset, "gaussian", 0, ds)
        tanh, _, _ = fitted(task_id, args.preset, "tanh_gaussian", 0, ds)
        pi, _, _ = fitted(task_id, args.preset, "tanh_gaussian", 1, ds)
        print(f"\n{task_id}: {cfg.pretrain_steps:,} pretraining updates each, batch {cfg.batch_size}, "
              f"hidden {list(cfg.hidden)}, lr {cfg.behavior_lr:g} ({time.perf_counter() - t0:.0f} s for the three)")
        torch.manual_seed(0)
        batch = buf.sample(args.states)
        obs, act = batch["obs"], batch["act"]
        with torch.no_grad():
            for name, agent in (("gaussian", gauss), ("tanh_gaussian", tanh)):
                nll = -agent.behavior.log_prob(obs, act)
                kl = mc_kl(pi.behavior, agent.behavior, obs, cfg.kl_samples)
                b = adaptive_shift(kl, cfg.c, cfg.g, cfg.kl_clip)
                at_clip = float((kl >= cfg.kl_clip).float().mean())
                print(f"  pi_beta {name:14s} NLL of the data's actions: {summary(nll)}")
                print(f"  {'':23s} KL[pi_data || pi_beta]:     {summary(kl)}  at the clip u={cfg.kl_clip:g}: {at_clip:.1%}")
                print(f"  {'':23s} b_k = {cfg.c:g} {cfg.g}(clip KL):      {summary(b)}")


if __name__ == "__main__":
    main()
