"""Where a run's records go besides ``metrics.jsonl`` (always written, the source of truth):
``--logger jsonl,tensorboard,wandb``.

- ``tensorboard``: event files in ``<run folder>/tensorboard/`` (the ``tensorboard`` package,
  ``pip install -e ".[tensorboard]"``); every numeric train metric under its own name
  (``critic/loss``), evaluations as ``eval/score``, ``eval/return``, ``eval/score_own``. A resumed
  run purges the events after its checkpoint, as metrics.jsonl drops its records. A text entry
  ``run`` names the run (run id, algorithm, task, seed, preset) in TensorBoard's Text tab.
- ``wandb``: one W&B run per run folder, named by the run id, the config attached; offline unless
  ``WANDB_MODE`` says otherwise (no network is assumed), files under ``<run folder>/wandb/``
  (``pip install -e ".[wandb]"``).
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

from offline_rl_bench.errors import ConfigError

KNOWN = ("jsonl", "tensorboard", "wandb")


def parse_loggers(text: str) -> list[str]:
    names = [t.strip() for t in text.split(",") if t.strip()]
    bad = [n for n in names if n not in KNOWN]
    if bad:
        raise ConfigError(f"--logger {text}: unknown logger(s) {', '.join(bad)}; choose from {', '.join(KNOWN)}")
    for name, module, extra in (("tensorboard", "tensorboard", "tensorboard"), ("wandb", "wandb", "wandb")):
        if name in names:
            try:
                __import__(module)
            except ImportError:
                raise ConfigError(f"--logger {name}: the '{module}' package is not installed; "
                                  f'pip install -e ".[{extra}]"') from None
    return ["jsonl", *[n for n in names if n != "jsonl"]]


def _scalars(rec: dict) -> dict[str, float]:
    if rec.get("type") == "eval":
        out = {"eval/return": rec.get("return_mean"), "eval/score": rec.get("score_mean"),
               "eval/score_own": rec.get("score_own_mean")}
    else:
        out = {k: v for k, v in rec.items() if "/" in k or k in ("steps_per_s", "update_steps_per_s")}
    return {k: float(v) for k, v in out.items() if isinstance(v, int | float) and not isinstance(v, bool)}


class TensorBoardLogger:
    def __init__(self, folder: Path, resume_update: int | None, run_id: str = "", config: dict | None = None):
        from torch.utils.tensorboard import SummaryWriter
        from torch.utils.tensorboard.summary import hparams

        self.w = SummaryWriter(log_dir=str(folder / "tensorboard"), purge_step=resume_update)
        cfg = config or {}
        who = {"run": run_id, "algo": cfg.get("label") or cfg.get("algo"), "task": cfg.get("task"),
               "seed": cfg.get("seed"), "preset": cfg.get("preset")}
        self.w.add_text("run", "  \n".join(f"**{k}**: {v}" for k, v in who.items()), resume_update or 0)
        # the config in the HParams plugin, in this run's own event file (add_hparams would make a
        # second run folder): who it is and every hyperparameter, against its evaluation scores
        hp = {**{k: v for k, v in who.items() if v is not None}, **{f"hp/{k}": v for k, v in cfg.get("hparams", {}).items()}}
        hp = {k: v if isinstance(v, bool | int | float | str) else str(v) for k, v in hp.items()}
        for summary in hparams(hp, {"eval/score": 0.0, "eval/return": 0.0}):
            self.w.file_writer.add_summary(summary)

    def log(self, rec: dict) -> None:
        for k, v in _scalars(rec).items():
            self.w.add_scalar(k, v, rec["update"])

    def close(self) -> None:
        self.w.close()


class WandbLogger:
    def __init__(self, folder: Path, run_id: str, config: dict):
        import wandb

        os.environ.setdefault("WANDB_MODE", "offline")
        os.environ.setdefault("WANDB_SILENT", "true")
        # the id is unique to this run folder's run (its run_uid, kept across resumes), so a resume
        # continues its W&B run while another experiment's run of the same task, algorithm and seed
        # (another runs dir, or after --restart) is a run of its own
        uid = config.get("run_uid") or hashlib.sha256(str(Path(folder).resolve()).encode()).hexdigest()[:12]
        group = os.environ.get("WANDB_RUN_GROUP") or f"{config.get('task')}.{config.get('label') or config.get('algo')}"
        self.run = wandb.init(project=os.environ.get("WANDB_PROJECT", "offline-rl-bench"), group=group, name=run_id,
                              id=f"{run_id}-{uid}", config=config, dir=str(folder), resume="allow", reinit=True)

    def log(self, rec: dict) -> None:
        self.run.log(_scalars(rec), step=rec["update"])

    def close(self) -> None:
        self.run.finish()


class Loggers:
    """The extra loggers of one run (``jsonl`` is the runner's own metrics.jsonl)."""

    def __init__(self, names: list[str], folder: Path, run_id: str, config: dict, resume_update: int | None):
        self.sinks = []
        if "tensorboard" in names:
            self.sinks.append(TensorBoardLogger(folder, resume_update, run_id, config))
        if "wandb" in names:
            self.sinks.append(WandbLogger(folder, run_id.replace("/", "."), config))

    def log(self, rec: dict) -> None:
        for s in self.sinks:
            s.log(rec)

    def close(self) -> None:
        for s in self.sinks:
            s.close()
