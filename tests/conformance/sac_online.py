"""Same-seed online learning curves: the suite's behaviour SAC against a straightforward SAC
(issue "Evidence": is the suite's SAC slower to learn, or was its 699 at 120k steps seed luck?).

    python tests/conformance/sac_online.py --seeds 0,1,2 --steps 120000 --jobs 2
    python tests/conformance/sac_online.py --report-only        # rebuild the report from the JSON

Two implementations, the same settings (D4RL's behaviour SAC, Fu et al. 2020: 2x256, lr 3e-4
for actor, critics and temperature, batch 256, tau 5e-3, gamma 0.99, automatic entropy with
target -|A|, 5k uniform start steps, one update per env step, episodes reset with seed + episode,
done = termination only):

- ``suite``: ``offline_rl_bench.replicas.behavior.train_behavior``, the trainer of the shipped
  behaviour policies (the suite's SAC backbone: one backward pass for critic, actor and
  temperature from the same pre-step parameters, the DEVIATION in ``core/sac.py``);
- ``reference``: written here as CleanRL's ``sac_continuous_action.py`` is written (separate Q
  networks, log-std squashed into [-5, 2] by tanh; the critic step first, then the actor against
  the updated critic, then the temperature, then Polyak), with the settings above instead of
  CleanRL's defaults (q_lr 1e-3, policy_frequency 2). It shares no code with the trainer it
  checks, on purpose: its env-step loop repeats ``behavior.py``'s (``duplicates`` lists the pair).

Both are evaluated by the suite's one evaluation loop at the same points: 10 deterministic
episodes (reset seeds 20,000 + i, as the behaviour trainer does) every 10k steps. One process per
(implementation, seed), one torch thread each. Each run saves its full state (networks,
optimisers, replay, RNGs) at every evaluation under ``--state-dir`` and resumes from it (a finished
run is left as it is); each run's evaluations are written there as they come, and
``reports/sac-online/`` (``results.md``, ``curves.json``, ``curves.png``) is rebuilt from them at the
end, or at once with ``--report-only``. Not in CI: about 25 minutes per 120k-step run on one core.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ENV_ID = "Hopper-v4"
OUT = Path("reports/sac-online")
EVAL_EVERY, EVAL_EPISODES, EVAL_SEED = 10_000, 10, 20_000
START_STEPS, BATCH, LR, GAMMA, TAU = 5_000, 256, 3e-4, 0.99, 5e-3
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


# -- the reference SAC (one file's worth, as CleanRL writes it) ------------------------------------
def _reference_modules(obs_dim: int, act_dim: int):
    import torch
    from torch import nn

    class SoftQ(nn.Module):
        def __init__(self):
            super().__init__()
            self.fc1, self.fc2, self.fc3 = nn.Linear(obs_dim + act_dim, 256), nn.Linear(256, 256), nn.Linear(256, 1)

        def forward(self, x, a):
            h = torch.relu(self.fc2(torch.relu(self.fc1(torch.cat([x, a], 1)))))
            return self.fc3(h)

    class Actor(nn.Module):
        def __init__(self):
            super().__init__()
            self.fc1, self.fc2 = nn.Linear(obs_dim, 256), nn.Linear(256, 256)
            self.fc_mean, self.fc_logstd = nn.Linear(256, act_dim), nn.Linear(256, act_dim)

        def forward(self, x):
            h = torch.relu(self.fc2(torch.relu(self.fc1(x))))
            log_std = torch.tanh(self.fc_logstd(h))
            return self.fc_mean(h), LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1)

        def get_action(self, x):
            mean, log_std = self(x)
            normal = torch.distributions.Normal(mean, log_std.exp())
            x_t = normal.rsample()
            y_t = torch.tanh(x_t)
            log_prob = (normal.log_prob(x_t) - torch.log(1 - y_t.pow(2) + 1e-6)).sum(1)
            return y_t, log_prob, torch.tanh(mean)

    return SoftQ, Actor


def train_reference(out_dir: Path, steps: int, seed: int, progress) -> None:
    """Train (or resume) the reference SAC; every EVAL_EVERY steps calls progress(step, eval)."""
    import torch
    import torch.nn.functional as F

    from offline_rl_bench.envs import make_env
    from offline_rl_bench.eval import evaluate
    from offline_rl_bench.fsutil import atomic_torch_save, safe_load

    env = make_env(ENV_ID)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    torch.manual_seed(seed)
    SoftQ, Actor = _reference_modules(obs_dim, act_dim)
    actor, qf1, qf2 = Actor(), SoftQ(), SoftQ()
    qf1_t, qf2_t = SoftQ(), SoftQ()
    qf1_t.load_state_dict(qf1.state_dict())
    qf2_t.load_state_dict(qf2.state_dict())
    q_opt = torch.optim.Adam(list(qf1.parameters()) + list(qf2.parameters()), lr=LR)
    a_opt = torch.optim.Adam(actor.parameters(), lr=LR)
    target_entropy = -float(act_dim)
    log_alpha = torch.zeros(1, requires_grad=True)  # alpha starts at 1, as the suite's init_alpha
    al_opt = torch.optim.Adam([log_alpha], lr=LR)
    buf = {k: np.zeros((steps, d), np.float32) for k, d in
           (("obs", obs_dim), ("act", act_dim), ("next_obs", obs_dim), ("rew", 1), ("done", 1))}
    rng = np.random.default_rng(seed)
    nets = {"actor": actor, "qf1": qf1, "qf2": qf2, "qf1_t": qf1_t, "qf2_t": qf2_t,
            "q_opt": q_opt, "a_opt": a_opt, "al_opt": al_opt}
    state_path = out_dir / "state.pt"
    size = step = episode = 0
    if state_path.exists():
        st = safe_load(state_path)
        for k, m in nets.items():
            m.load_state_dict(st[k])
        with torch.no_grad():
            log_alpha.copy_(st["log_alpha"])
        size, step, episode = st["size"], st["step"], st["episode"]
        for k in buf:
            buf[k][:size] = st["buf"][k].numpy()
        rng.bit_generator.state = st["np_rng"]
        torch.set_rng_state(st["torch_rng"])
    obs, _ = env.reset(seed=seed + episode)
    ep_len = 0

    def act_det(o):
        with torch.no_grad():
            return torch.tanh(actor(torch.as_tensor(o))[0]).numpy()  # draws no random numbers

    while step < steps:
        if step < START_STEPS:
            act = rng.uniform(-1, 1, act_dim).astype(np.float32)
        else:
            with torch.no_grad():
                act = actor.get_action(torch.as_tensor(obs, dtype=torch.float32)[None])[0][0].numpy()
        nxt, rew, term, trunc, _ = env.step(act)
        for k, v in (("obs", obs), ("act", act), ("next_obs", nxt), ("rew", rew), ("done", float(term))):
            buf[k][size] = v
        size += 1
        ep_len += 1
        if term or trunc:
            episode += 1
            obs, _ = env.reset(seed=seed + episode)
            ep_len = 0
        else:
            obs = nxt
        step += 1
        if step >= START_STEPS:
            idx = rng.integers(0, size, BATCH)
            o, a, o2, r, d = (torch.as_tensor(buf[k][idx]) for k in ("obs", "act", "next_obs", "rew", "done"))
            alpha = log_alpha.exp().item()
            with torch.no_grad():
                a2, logp2, _ = actor.get_action(o2)
                q_next = torch.min(qf1_t(o2, a2), qf2_t(o2, a2)) - alpha * logp2[:, None]
                y = r + (1 - d) * GAMMA * q_next
            q_loss = F.mse_loss(qf1(o, a), y) + F.mse_loss(qf2(o, a), y)
            q_opt.zero_grad()
            q_loss.backward()
            q_opt.step()
            pi, logp, _ = actor.get_action(o)
            actor_loss = (alpha * logp - torch.min(qf1(o, pi), qf2(o, pi))[:, 0]).mean()
            a_opt.zero_grad()
            actor_loss.backward()
            a_opt.step()
            with torch.no_grad():
                _, logp, _ = actor.get_action(o)
            alpha_loss = (-log_alpha.exp() * (logp + target_entropy)).mean()
            al_opt.zero_grad()
            alpha_loss.backward()
            al_opt.step()
            with torch.no_grad():
                for net, targ in ((qf1, qf1_t), (qf2, qf2_t)):
                    for p, pt in zip(net.parameters(), targ.parameters(), strict=True):
                        pt.mul_(1 - TAU).add_(TAU * p)
        if step % EVAL_EVERY == 0 or step == steps:
            ev = evaluate(act_det, ENV_ID, EVAL_EPISODES, seed=EVAL_SEED)
            progress(step, ev)  # the curve first: a resumed run re-evaluates the points after its state
            keep = size - ep_len  # the replay up to the last finished episode, as the suite's trainer
            atomic_torch_save({**{k: m.state_dict() for k, m in nets.items()}, "log_alpha": log_alpha.detach(),
                               "size": keep, "step": step - ep_len, "episode": episode,
                               "buf": {k: torch.from_numpy(v[:keep].copy()) for k, v in buf.items()},
                               "np_rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state()}, state_path)


# -- one run, in its own process -------------------------------------------------------------------
def read_curve(out_dir: Path, impl: str) -> list[dict]:
    """A run's evaluations so far: the reference's curve.json, the suite trainer's checkpoints.json."""
    path = out_dir / ("suite/checkpoints.json" if impl == "suite" else "curve.json")
    if not path.exists():
        return []
    return [{k: e[k] for k in ("step", "return_mean", "return_std", "wall_s")} for e in json.loads(path.read_text())]


def run_one(impl: str, seed: int, steps: int, state_dir: Path) -> None:
    import torch

    from offline_rl_bench.fsutil import atomic_write_json

    torch.set_num_threads(1)
    out_dir = state_dir / f"{impl}-seed{seed}"
    out_dir.mkdir(parents=True, exist_ok=True)
    curve = read_curve(out_dir, impl)
    if curve and curve[-1]["step"] >= steps:  # finished: a rerun does not train it further
        print(f"{impl} seed {seed}: done ({curve[-1]['step']:,} steps)", flush=True)
        return
    if impl == "suite":
        from offline_rl_bench.replicas.behavior import train_behavior

        train_behavior(ENV_ID, out_dir / "suite", steps, seed=seed, start_steps=START_STEPS,
                       checkpoint_every=EVAL_EVERY, eval_episodes=EVAL_EPISODES, progress=False)
        return
    t0 = time.perf_counter() - (curve[-1]["wall_s"] if curve else 0.0)

    def progress(step, ev):
        curve[:] = [c for c in curve if c["step"] < step]
        curve.append({"step": step, "return_mean": ev["return_mean"], "return_std": ev["return_std"],
                      "wall_s": round(time.perf_counter() - t0, 1)})
        atomic_write_json(out_dir / "curve.json", curve, indent=1)
        print(f"{impl} seed {seed}: step {step:,} return {ev['return_mean']:.0f}", flush=True)

    train_reference(out_dir, steps, seed, progress)


# -- the report ------------------------------------------------------------------------------------
def collect(state_dir: Path, seeds, impls) -> dict:
    """{"<impl>-seed<s>": curve} of the runs asked for that have at least one evaluation."""
    runs = {f"{i}-seed{s}": read_curve(state_dir / f"{i}-seed{s}", i) for i in impls for s in seeds}
    return {k: v for k, v in runs.items() if v}


def write_report(runs: dict, out: Path, steps: int, jobs: int) -> None:
    """results.md, curves.json and curves.png of exactly these runs (a report of other runs is replaced)."""
    out.mkdir(parents=True, exist_ok=True)
    if not runs:
        raise SystemExit(f"no runs with an evaluation yet: nothing to report in {out}")
    key = lambda k: (k.rsplit("-seed", 1)[0], int(k.rsplit("-seed", 1)[1]))  # noqa: E731
    names = sorted(runs, key=key)
    impls = sorted({key(k)[0] for k in names})
    (out / "curves.json").write_text(json.dumps({"steps": steps, "runs": {k: runs[k] for k in names}}, indent=1))
    marks = sorted({c["step"] for curve in runs.values() for c in curve})
    lines = ["# Online SAC on Hopper-v4: the suite's behaviour trainer against a straightforward SAC",
             "", f"Made by `python tests/conformance/sac_online.py --steps {steps} --jobs {jobs}` (its docstring gives "
             f"both implementations and the settings). Deterministic return over {EVAL_EPISODES} episodes (reset seeds {EVAL_SEED:,} + i) "
             f"at each step mark; one torch thread per run, {jobs} runs at a time on the 2-core CPU machine of "
             "DESIGN.md. Mean and population std over the seeds that reached the mark (n).", "",
             "| step | " + " | ".join(names) + " | " + " | ".join(f"{i}: mean ± std (n)" for i in impls) + " |",
             "|---" * (1 + len(names) + len(impls)) + "|"]
    for m in marks:
        row = [f"{m:,}"]
        by_impl = {i: [] for i in impls}
        for k in names:
            v = next((c["return_mean"] for c in runs[k] if c["step"] == m), None)
            row.append("" if v is None else f"{v:,.0f}")
            if v is not None:
                by_impl[key(k)[0]].append(v)
        for i in impls:
            vals = by_impl[i]
            row.append(f"{np.mean(vals):,.0f} ± {np.std(vals):,.0f} ({len(vals)})" if vals else "")
        lines.append("| " + " | ".join(row) + " |")
    rates = {k: runs[k][-1]["step"] / runs[k][-1]["wall_s"] for k in names if runs[k][-1]["wall_s"]}
    lines += ["", f"Wall-clock rate (env steps per second, evaluations included, {jobs} runs at a time on the 2 "
              "cores): " + ", ".join(f"{k} {rates[k]:.0f}" for k in names if k in rates) + "."]
    (out / "results.md").write_text("\n".join(lines) + "\n")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, ax = plt.subplots(figsize=(7, 4))
    colours = {"suite": "tab:blue", "reference": "tab:orange"}
    for k in names:
        ax.plot([c["step"] for c in runs[k]], [c["return_mean"] for c in runs[k]],
                color=colours.get(key(k)[0], "grey"), alpha=0.8, marker=".", label=k)
    ax.set_xlabel("env steps (one update each after 5k)")
    ax.set_ylabel(f"return, {EVAL_EPISODES} deterministic episodes")
    ax.set_title("Online SAC, Hopper-v4: suite vs straightforward reference, same seeds")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(out / "curves.png", dpi=110)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--steps", type=int, default=120_000)
    p.add_argument("--impls", default="suite,reference")
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--state-dir", type=Path, default=Path.home() / ".cache" / "offline-rl-bench" / "sac-online")
    p.add_argument("--out", type=Path, default=OUT, help="report folder (default: %(default)s)")
    p.add_argument("--report-only", action="store_true")
    p.add_argument("--one", nargs=2, metavar=("IMPL", "SEED"), help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.one:
        run_one(a.one[0], int(a.one[1]), a.steps, a.state_dir)
        return
    seeds = [int(s) for s in a.seeds.split(",")]
    impls = a.impls.split(",")
    for i in impls:
        if i not in ("suite", "reference"):
            p.error(f"unknown implementation '{i}' (suite, reference)")
    if not a.report_only:
        todo = [(i, s) for s in seeds for i in impls]
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        running: list[subprocess.Popen] = []
        failed = []
        while todo or running:
            while todo and len(running) < a.jobs:
                i, s = todo.pop(0)
                cmd = [sys.executable, __file__, "--one", i, str(s), "--steps", str(a.steps),
                       "--state-dir", str(a.state_dir)]
                proc = subprocess.Popen(cmd, env=env)
                proc.tag = (i, s)
                running.append(proc)
            time.sleep(5)
            for proc in [r for r in running if r.poll() is not None]:
                running.remove(proc)
                if proc.returncode:
                    failed.append(proc.tag)
        if failed:
            print(f"failed (rerun to resume): {failed}", file=sys.stderr)
    write_report(collect(a.state_dir, seeds, impls), a.out, a.steps, a.jobs)
    print(f"wrote {a.out}/results.md")


if __name__ == "__main__":
    main()
