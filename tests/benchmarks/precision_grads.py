"""How far bf16 moves a trained agent's critic gradient, term by term, against fp32.

    python tests/benchmarks/precision_grads.py RUN_DIR [RUN_DIR ...]

RUN_DIR is a finished or partial run folder, of an algorithm on the SAC backbone (SAC, CQL,
BRS, PBRS, SAC-N, EDAC, UWAC, MOPO), with its ``checkpoint.pt`` (for example one made by
``bench run --algo cql --task hopper-medium-replica --preset cpu --seeds 0``). The agent is
rebuilt from ``config.json`` and the checkpoint, and on minibatches of the run's own dataset
(normalised as the run trains) the critic's gradient is taken three ways, from the same random
draws: fp32; ``--precision bf16`` as the suite runs it (the TD term, i.e. Bellman targets and
Q-values of dataset actions, in fp32: ``nets.td_in_fp32``); and bf16 everywhere (what the suite
did before). Printed per term: the relative error ||g_bf16 - g_fp32|| / ||g_fp32|| of the TD
term's gradient, of the rest of the critic loss (CQL's penalty, BRS/PBRS's OOD term), and of the
whole critic gradient, with its cosine. A freshly initialised agent of the same config is shown
beside it: at initialisation bf16 looks harmless, after training it is not.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from pathlib import Path
from unittest import mock

import torch

from offline_rl_bench.core.sac import SACAgent
from offline_rl_bench.runner import load_trained

MODES = ("fp32", "bf16", "bf16_everywhere")


def bf16_everywhere() -> contextlib.ExitStack:
    """The TD term back in bf16: ``td_in_fp32`` made a no-op in every module that imported it."""
    stack = contextlib.ExitStack()
    for name, mod in list(sys.modules.items()):
        if name.startswith("offline_rl_bench") and hasattr(mod, "td_in_fp32"):
            stack.enter_context(mock.patch.object(mod, "td_in_fp32", lambda x: contextlib.nullcontext()))
    return stack


def critic_grads(agent, batch, mode: str) -> dict[str, torch.Tensor]:
    """The critic's gradient of its TD term, of the rest of its loss and of the whole, flattened."""
    out = {}
    params = list(agent.critic.parameters())
    for part in ("td", "rest", "total"):
        torch.manual_seed(7)  # the same sampled actions in every mode and part
        with (bf16_everywhere() if mode == "bf16_everywhere" else contextlib.nullcontext()), \
                torch.autocast("cpu", dtype=torch.bfloat16, enabled=mode != "fp32"):
            losses, metrics = agent.losses(batch)
        td = metrics["critic/td_loss"]
        loss = {"td": td, "rest": losses["critic"] - td, "total": losses["critic"]}[part]
        out[part] = torch.cat([g.flatten() for g in torch.autograd.grad(loss, params)]).float()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--batches", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(1)
    for run in args.runs:
        config, cls, cfg, buf, trained = load_trained(run)
        if not issubclass(cls, SACAgent):
            raise SystemExit(f"{run}: {config['algo']} is not on the SAC backbone, whose metrics split the critic loss "
                             f"into its TD term (critic/td_loss) and the rest; this script reads that split")
        torch.manual_seed(0)
        fresh = cls(cfg, trained.obs_dim, trained.act_dim)
        fresh.num_updates = trained.num_updates  # the same phase (past any BC warm-up)
        print(f"{run} ({config['algo']}, {trained.num_updates:,} updates)")
        for label, agent in (("trained", trained), ("fresh", fresh)):
            for i in range(args.batches):
                torch.manual_seed(100 + i)
                batch = buf.sample(cfg.batch_size)
                ref = critic_grads(agent, batch, "fp32")
                for mode in MODES[1:]:
                    got = critic_grads(agent, batch, mode)
                    rel = {k: float((got[k] - ref[k]).norm() / ref[k].norm()) for k in ref}
                    cos = float(torch.nn.functional.cosine_similarity(got["total"], ref["total"], dim=0))
                    print(f"  {label:7s} batch {i} {mode:15s} relative error: TD {rel['td']:.4f}  rest "
                          f"{rel['rest']:.4f}  whole {rel['total']:.4f} (cosine {cos:.5f}); |g| TD "
                          f"{ref['td'].norm():.3g}, rest {ref['rest'].norm():.3g}")


if __name__ == "__main__":
    main()
