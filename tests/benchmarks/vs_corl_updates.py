"""The suite's update against CORL's, interleaved in one process (issue 29).

    python tests/benchmarks/vs_corl_updates.py --peer-venv /tmp/peer-venv [--algos cql,td3bc,iql]
                                               [--steps 8] [--rounds 7] [--out FILE]

``vs_corl.py`` runs the two programs side by side, whole, as a user would: data loading, the
training loop and its logging included. This one isolates the update. It re-runs itself in the
peers' venv (which has CORL's dependencies; the suite is put on its path), builds CORL's trainer
(``ContinuousCQL``, ``TD3_BC``, ``ImplicitQLearning``) by starting CORL's own ``train()`` on the
hopper-medium replica and taking the trainer and its first minibatch at its first update, builds
the suite's agent at the paper's settings for the same sizes, and then alternates: ``--steps``
updates of the suite's agent, ``--steps`` of CORL's ``train(batch)``, ``--rounds`` times, on that
same minibatch, one torch thread, the side that goes first alternating. Both sides see the same
load at nearly the same moment, so the paired ratio holds up on a busy machine better than two
processes started side by side. Prints a row per round and the median ratio; the CPU heads the
output.

Both sides run what CORL's script runs with its defaults: the suite's IQL with a Gaussian actor
(:data:`AS_CORL_SCRIPT`; its hopper settings, CORL's per-task config, use a deterministic one).
What differs per call: CORL's ``train`` turns its logged values into floats (``.item()``, about
24 for CQL: a device sync on a GPU, a fraction of a percent of an update on this CPU); the
suite's ``update`` returns tensors, and its run loop's per-update work (the finite-value watch,
flushing denormals) is not in this timing.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

PEERS = Path(__file__).resolve().parents[3] / "shared" / "peers"
REPO = Path(__file__).resolve().parents[2]
#: suite algorithm -> (CORL script, its trainer class)
PAIRS = {"cql": ("cql", "ContinuousCQL"), "td3bc": ("td3_bc", "TD3_BC"), "iql": ("iql", "ImplicitQLearning")}
sys.path.insert(0, str(Path(__file__).resolve().parent))
from vs_corl import AS_CORL_SCRIPT, paired  # noqa: E402  (the settings that match CORL's script defaults)


class _Taken(Exception):
    pass


def corl_trainer(script: str, cls_name: str, task: str):
    """CORL's trainer and its first minibatch, as its own ``train()`` builds them."""
    sys.path.insert(0, str(PEERS / "corl"))
    mod = __import__(script)
    cls = getattr(mod, cls_name)
    update, taken = cls.train, {}

    def take(self, batch):
        taken["trainer"], taken["batch"] = self, batch
        raise _Taken

    cls.train = take
    argv, sys.argv = sys.argv, [f"{script}.py", "--env", task, "--max_timesteps", "5", "--eval_freq", "10000000",
                                "--device", "cpu"]
    try:
        mod.train()
    except _Taken:
        pass
    finally:
        sys.argv, cls.train = argv, update
    return taken["trainer"], taken["batch"], update


def suite_agent(algo: str, task: str, obs_dim: int, act_dim: int, horizon: int):
    import torch

    from offline_rl_bench.algos import get_algo
    from offline_rl_bench.core.config import resolve

    cls = get_algo(algo)
    cfg, _ = resolve(cls.Config, algo, task, overrides=AS_CORL_SCRIPT.get(algo))
    torch.manual_seed(0)
    agent = cls(cfg, obs_dim, act_dim)
    agent.horizon = horizon  # as the runner sets it: learning-rate schedules (IQL's cosine) run
    return agent, cfg


def check_same_sizes(algo: str, cfg, trainer) -> None:
    """The two sides time the same sizes: hidden layers (and CQL's sampled actions)."""
    import torch

    widths = sorted({m.out_features for m in trainer.actor.modules() if isinstance(m, torch.nn.Linear)} - {0})
    if max(widths) != max(cfg.hidden):
        raise SystemExit(f"{algo}: hidden widths differ (suite {cfg.hidden}, CORL's actor {widths})")
    if algo == "cql" and cfg.n_actions != trainer.cql_n_actions:
        raise SystemExit(f"cql: sampled actions differ (suite {cfg.n_actions}, CORL {trainer.cql_n_actions})")


def measure(algo: str, task: str, steps: int, rounds: int) -> dict:
    script, cls_name = PAIRS[algo]
    trainer, cb, corl_update = corl_trainer(script, cls_name, task)
    obs, act, rew, nobs, done = cb[:5]
    b = {"obs": obs, "act": act, "rew": rew.reshape(-1), "next_obs": nobs, "done": done.reshape(-1)}
    agent, cfg = suite_agent(algo, task, obs.shape[1], act.shape[1], horizon=10**6)
    if cfg.batch_size != obs.shape[0]:
        raise SystemExit(f"{algo}: batch sizes differ (suite {cfg.batch_size}, CORL {obs.shape[0]})")
    check_same_sizes(algo, cfg, trainer)
    for _ in range(3):  # warm both (allocator, first-call paths)
        agent.update(b)
        corl_update(trainer, cb)

    def timed(fn, *args) -> float:
        t = time.perf_counter()
        for _ in range(steps):
            fn(*args)
        return time.perf_counter() - t

    suite, corl = [], []
    for r in range(rounds):  # which side goes first alternates, so that a drift of the VM hits both alike
        if r % 2 == 0:
            ts, tc = timed(agent.update, b), timed(corl_update, trainer, cb)
        else:
            tc, ts = timed(corl_update, trainer, cb), timed(agent.update, b)
        suite.append(steps / ts)
        corl.append(steps / tc)
        print(f"  {algo} round {r}: suite {steps / ts:8.2f}  CORL {steps / tc:8.2f} updates/s  ratio {tc / ts:5.2f}",
              flush=True)
    suite_median, corl_median, ratio, ratios = paired(suite, corl)
    return {"algo": algo, "corl": f"{script}.py {cls_name}.train", "suite_updates_per_s": suite_median,
            "corl_updates_per_s": corl_median, "ratio": ratio, "ratios": ratios, "steps_per_round": steps}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--peer-venv", required=True, help="the peers' venv (make_peer_venv.sh)")
    p.add_argument("--algos", default="cql,td3bc,iql")
    p.add_argument("--dataset", default=None, help="D4RL-layout file (default: the cached hopper-medium replica)")
    p.add_argument("--task", default="hopper-medium-v2", help="CORL's --env, and the suite's task for its settings")
    p.add_argument("--steps", type=int, default=0, help="updates per side per round (default: cql 8, others 200)")
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--out", help="write the rows as JSON here")
    p.add_argument("--inside", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args()
    if not a.inside:  # re-run in the peers' venv, which has CORL's dependencies
        from offline_rl_bench import stack
        from offline_rl_bench.paths import cache_dir

        data = a.dataset or str(cache_dir() / "replicas" / "hopper_medium-replica.hdf5")
        if not Path(data).is_file():
            raise SystemExit(f"{data}: no such file (run the task once, or bench data make)")
        py = Path(a.peer_venv) / "bin" / "python"
        if not py.is_file():
            raise SystemExit(f"{py}: no such file (../shared/peers/make_peer_venv.sh {a.peer_venv})")
        print(f"CPU: {stack.cpu_label()}; one torch thread; updates interleaved in one process; fp32", flush=True)
        env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "SHIM_DATASET": data,
               "PYTHONPATH": os.pathsep.join([str(PEERS / "corl_shim"), str(REPO)])}
        args = [str(py), __file__, "--inside", *sys.argv[1:]]
        return subprocess.run(args, env=env, cwd=PEERS / "corl").returncode
    import torch

    torch.set_num_threads(1)
    rows = []
    for algo in a.algos.split(","):
        steps = a.steps or (8 if algo == "cql" else 200)
        row = measure(algo, a.task, steps, a.rounds)
        rows.append(row)
        print(f"{algo:6s} suite {row['suite_updates_per_s']:8.2f} updates/s   CORL {row['corl_updates_per_s']:8.2f}   "
              f"ratio {row['ratio']:5.2f}x (range {min(row['ratios']):.2f}-{max(row['ratios']):.2f}, "
              f"{a.rounds} rounds)", flush=True)
    if a.out:
        from offline_rl_bench import stack

        Path(a.out).write_text(json.dumps({"cpu": stack.cpu(), "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
