"""Train and evaluate one (algorithm, dataset, seed) run in its own folder, resumably.

``runs/<task>/<algo>/seed<k>/`` holds:

- ``config.json``: algorithm, effective hyperparameters (and which file/table set each one),
  protocol, dataset provenance (path, sha256, kind), env, device, library versions;
- ``transforms.json``: the state normaliser and reward transform fitted on the dataset;
- ``metrics.jsonl``: one JSON record per line, ``{"type": "train" | "eval", "step": ...}``,
  appended and flushed as they happen;
- ``checkpoint.pt``: written atomically after every evaluation.

Running again on an existing folder resumes from the checkpoint: records after the checkpoint's
step are dropped first (they are recomputed identically), so no record is duplicated or lost.
"""

from __future__ import annotations

import dataclasses
import json
import math
import operator
import platform
import re
import signal
import sys
import threading
import time
import uuid
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from offline_rl_bench import __version__, stack
from offline_rl_bench.algos import check_settings, get_algo
from offline_rl_bench.core.agent import CompileUnsupported, compile_mode
from offline_rl_bench.core.buffer import TensorBuffer
from offline_rl_bench.core.config import preset_layers, resolve
from offline_rl_bench.core.seedstack import COMPILE_REFUSAL, SeedStack, check_vectorizable
from offline_rl_bench.data.dataset import Dataset, file_sha256
from offline_rl_bench.data.registry import get_task, load_path, load_task
from offline_rl_bench.data.transforms import RewardTransform, StateNormalizer
from offline_rl_bench.errors import ConfigError, DatasetError, RunError
from offline_rl_bench.eval import evaluate, run_eval_seed
from offline_rl_bench.eval.evaluate import MAX_ENVS
from offline_rl_bench.eval.scores import normalize, normalized_score, ref_scores_for
from offline_rl_bench.fsutil import atomic_write_json, atomic_write_text
from offline_rl_bench.loggers import Loggers
from offline_rl_bench.policyfile import FILENAME as POLICY_FILE
from offline_rl_bench.policyfile import actor_arrays, load_into, load_policy, save_policy, weights_digest
from offline_rl_bench.records import (
    HPARAMS_ADDED,
    PRECISIONS,
    check_precision,
    config_problem,
    dumps,
    folder_result,
    loads_config,
    read_records,
    run_folder,
    run_id,
)
from offline_rl_bench.runfolder import FolderLock, RecordLog, RunFolder, move_aside, read_transforms

#: States used for the property metrics, and how many per-state action distances each
#: evaluation record keeps for the Figure 1 histograms.
DIAG_BATCH = 1024
HIST_SAMPLES = 256



#: The most gradient steps (and evaluation or logging interval) a run takes: 1,000x the paper's 1M.
MAX_STEPS = 10**9
#: The most evaluation episodes a run or bench eval takes.
MAX_EPISODES = 10**6


@dataclass
class Protocol:
    steps: int
    eval_every: int
    eval_episodes: int
    log_every: int

    def __post_init__(self):
        # far above the paper's protocol (1M steps, 10 episodes), and what a record's counts hold
        for name, most in (("steps", MAX_STEPS), ("eval_every", MAX_STEPS), ("log_every", MAX_STEPS),
                           ("eval_episodes", MAX_EPISODES)):
            v = getattr(self, name)
            try:
                whole = not isinstance(v, bool) and operator.index(v) == v
            except TypeError:
                whole = False
            if not whole or not 1 <= v <= most:
                raise ConfigError(f"--{name.replace('_', '-')} {v}: a whole number from 1 to {most:,}")


@dataclass
class RunSpec:
    algo: str
    task: str
    seed: int
    dataset: Dataset
    env_id: str
    protocol: Protocol
    runs_dir: Path = Path("runs")
    device: str = "cpu"
    overrides: dict = field(default_factory=dict)
    preset: str = ""
    preset_overrides: dict = field(default_factory=dict)
    label: str = ""
    """Column name in reports for a sweep member, e.g. ``pbrs c=0.3`` (folder ``pbrs-c0.3``)."""
    swept: str | None = None
    """The field ``--sweep`` sets in this run (its value is in ``overrides``): its source in
    config.json's ``hparam_sources`` is ``--sweep``, not ``--set``."""
    precision: str = "fp32"
    """``fp32``, or ``bf16``: the losses under bfloat16 autocast, the backward pass outside it
    (``Agent.forward``; what stays fp32: ``PRECISIONS``)."""
    loggers: tuple[str, ...] = ("jsonl",)
    """Extra record sinks besides metrics.jsonl: ``tensorboard``, ``wandb`` (loggers.py)."""
    compile: bool = False
    """``torch.compile`` the update (``Agent.compile_update``); eager where it cannot."""

    @property
    def out(self) -> Path:
        return run_folder(self.runs_dir, self.task, self.algo, self.label, self.seed)


def resolve_device(device: str, here: bool = True) -> torch.device:
    """``--device``: ``cpu``, ``cuda`` or ``cuda:N`` (the suite runs on nothing else). ``here``: the
    device must exist on this machine (False for cells that run elsewhere, on a Ray cluster)."""
    if not re.fullmatch(r"cpu|cuda(:\d+)?", str(device)):
        raise ConfigError(f"--device {device}: choose cpu, cuda or cuda:N (the suite runs on CPUs and CUDA GPUs)")
    if here and device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ConfigError(f"--device {device}: CUDA is not available on this machine (torch {torch.__version__})")
        index = int(device.split(":")[1]) if ":" in device else 0
        if index >= torch.cuda.device_count():
            raise ConfigError(f"--device {device}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return torch.device(device)


def dataset_provenance(ds: Dataset) -> dict:
    return {"path": ds.source, "sha256": file_sha256(ds.source) if Path(ds.source).exists() else None,
            "kind": ds.kind, **ds.summary(), "dropped_transitions": ds.meta.get("dropped_transitions", 0),
            "clipped_actions": ds.meta.get("clipped_actions", 0), "task_from": ds.meta.get("task_from", "--task")}


class Run:
    def __init__(self, spec: RunSpec, provenance: dict | None = None):
        check_precision(spec.precision)  # before anything is read or written
        self.spec = spec
        self._noise_gen: torch.Generator | None = None  # a stack seed's own (noise_generator)
        self.compiled = False
        attrs = spec.dataset.meta.get("attrs", {})
        lo, hi = attrs.get("ref_random_return"), attrs.get("ref_expert_return")
        #: A replica's own measured reference returns (random, expert), when its file has them.
        self.own_refs = (float(lo), float(hi)) if lo is not None and hi is not None and hi > lo else None
        self.Algo = get_algo(spec.algo)
        layers = preset_layers(spec.preset, spec.preset_overrides)
        overrides = dict(spec.overrides)
        if spec.swept:  # never also in --set (sweep_variants refuses that), so the order is free
            layers.append(("--sweep", {spec.swept: overrides.pop(spec.swept)}))
        self.cfg, self.sources = resolve(self.Algo.Config, spec.algo, spec.task, overrides, layers=layers)
        check_settings(self.Algo, self.cfg, spec.algo)
        if len(spec.dataset) < self.cfg.batch_size:
            raise DatasetError(f"{spec.dataset.source}: {len(spec.dataset):,} transition(s), fewer than one batch of "
                               f"{spec.algo} (batch_size {self.cfg.batch_size}); nothing to train on")
        self.device = resolve_device(spec.device)
        self.out = spec.out
        prov = provenance or dataset_provenance(spec.dataset)
        p = spec.protocol
        self.config = {
            "algo": spec.algo,
            "label": spec.label or spec.algo,
            "task": spec.task,
            "seed": spec.seed,
            "env_id": spec.env_id,
            "steps": p.steps,
            "eval_every": p.eval_every,
            "eval_episodes": p.eval_episodes,
            "log_every": p.log_every,
            "preset": spec.preset,
            "eval_seed": run_eval_seed(spec.seed),
            "precision": spec.precision,
            "precision_detail": PRECISIONS[spec.precision],
            "compile": spec.compile,
            # what --compile compiles for this algorithm (Agent.compile_update); null without it
            "compile_detail": compile_mode(self.Algo) if spec.compile else None,
            # float32 denormals read and written as zero during the gradient updates (updates_flushing_denormals)
            "flush_denormals": flushes_denormals(self.device),
            "run_id": run_id(spec.task, spec.algo, spec.label, spec.seed),
            "loggers": list(spec.loggers),
            "hparams": dataclasses.asdict(self.cfg),
            "hparam_sources": self.sources,
            "dataset": prov,
            "dataset_sha256": prov["sha256"],
            "dataset_kind": prov["kind"],
            "own_reference_returns": self.own_refs,
            "device": str(self.device),
            "versions": {
                "offline_rl_bench": __version__, "torch": torch.__version__, "numpy": np.__version__,
                "python": platform.python_version(), **_lib_versions(),
            },
            # the CPU (model, matmul flags, torch's kernels): float rounding and speed depend on it
            "machine": stack.cpu(),
            # the code (git commit and local changes, or package version and tree digest)
            "code": stack.code_version(),
            # every checkpoint.pt has its sha256 in checkpoint.json (RunFolder.write_checkpoint)
            "checkpoint_digest": True,
            # packages of the pinned stack (constraints.txt) installed at other versions: [] = pinned
            "stack_differences": [f"{n} {h} (pinned {p})" for n, h, p in stack.differences()],
        }
        stack.warn_if_unpinned("run")
        self.folder = RunFolder(self.out, self.config, spec.seed,
                                schedule=getattr(self.cfg, "actor_lr_schedule", "constant") != "constant")

    # -- folder ------------------------------------------------------------------------------
    @property
    def metrics_path(self) -> Path:
        return self.folder.metrics_path

    @property
    def ckpt_path(self) -> Path:
        return self.folder.ckpt_path

    def eval_records(self) -> list[dict]:
        return [r for r in read_records(self.metrics_path) if r.get("type") == "eval"]

    # -- training ----------------------------------------------------------------------------
    def execute(self, progress=None, restart: bool = False) -> dict:
        """Train and evaluate (or resume), holding the folder's lock: one writer per run folder."""
        if restart and self.out.exists():
            with FolderLock(self.out):
                move_aside(self.out)
        with self.folder.opened(self.spec.protocol.steps) as finished:
            return finished or self._execute(progress)

    def _execute(self, progress=None) -> dict:
        """Drive :meth:`steps` with the agent's own update (the single-run loop)."""
        steps = self.steps(progress)
        try:
            return _drive(self, steps, next(steps))
        except StopIteration as done:  # finished (or refused as diverged) before any update
            return done.value
        finally:
            steps.close()  # an exception in an update: the run's records are closed at once

    def steps(self, progress=None):
        """The run as a generator: sets up (or resumes) the run, then yields each minibatch and
        takes back that update's metrics (``send``), writing records, evaluations and checkpoints
        as they fall due; its return value is the run's result. :meth:`_execute` drives it with
        ``agent.update``; a seed stack (core/seedstack.py) drives several in lockstep. The agent
        is ``self.agent`` from the first yield on; checkpoints save the global torch generator's
        state, or a stack seed's own (:meth:`noise_generator`)."""
        spec, cfg, p = self.spec, self.cfg, self.spec.protocol
        old = self.folder.check_existing()
        if old and old.get("status") == "diverged":  # finished, as diverged: reported, never resumed
            return {**folder_result(self.out, old), "status": "diverged", "reason": old.get("status_reason", "")}
        if old and not self.ckpt_path.exists():
            done = self.folder.records_without_checkpoint(p.steps)
            if done:
                return done
        torch.manual_seed(spec.seed)
        np.random.seed(spec.seed)
        ds = spec.dataset
        normalizer, reward, buffer = training_data(ds, cfg, self.Algo, self.device, spec.seed)
        self._normalizer = normalizer
        agent = self.agent = self.Algo(cfg, ds.obs_dim, ds.act_dim).to(self.device)
        # --precision: the losses under bf16 autocast, their backward pass outside it (Agent.forward)
        agent.autocast_dtype = torch.bfloat16 if self.spec.precision == "bf16" else None
        self.compiled = spec.compile and agent.compile_update(self.device)
        agent.horizon = p.steps  # learning-rate schedules run over the main phase
        agent.attach_data(buffer)
        total = cfg.pretrain_steps + p.steps

        if self.ckpt_path.exists():
            ckpt = self.folder.read_checkpoint("resumed", required=bool((old or {}).get("checkpoint_digest")))
            try:
                if not isinstance(ckpt, dict):
                    raise TypeError(f"it holds a {type(ckpt).__name__}, not a checkpoint's dict")
                self.folder.check_identity(ckpt)
                checkpoint_step(ckpt)
                agent.load_full_state(ckpt["agent"])
                buffer.generator.set_state(ckpt["buffer_rng"])
                torch.set_rng_state(ckpt["torch_rng"])
            except (KeyError, IndexError, RuntimeError, ValueError, TypeError, AttributeError) as e:
                raise RunError(f"{self.ckpt_path}: does not hold this run's state ({str(e).splitlines()[0]}). "
                               f"Use --restart to move the folder aside and start again.") from None
            if self.device.type == "cuda" and ckpt.get("cuda_rng") is not None:
                torch.cuda.set_rng_state(ckpt["cuda_rng"])
            recs = self.folder.records_to_resume()
            keep = [r for r in recs if r["update"] <= agent.num_updates]
            main_step = ckpt.get("main_step", 0)
            if main_step > 0 and not any(r["type"] == "eval" and r["step"] == main_step for r in keep):
                raise RunError(f"{self.metrics_path}: has no evaluation record at step {main_step:,}, where "
                               f"checkpoint.pt was written after one: records are missing, so the run is not resumed. "
                               f"Use --restart to move the folder aside and start again.")
            atomic_write_text(self.metrics_path, "".join(dumps(r) + "\n" for r in keep))
            if agent.num_updates < total:
                print(f"{spec.algo} {spec.task} s{spec.seed}: {_resume_text(agent.num_updates, cfg.pretrain_steps, p.steps)} "
                      f"({self.ckpt_path})", file=sys.stderr)
            elif agent.num_updates > total:
                print(f"{spec.algo} {spec.task} s{spec.seed}: already trained for {main_step:,} steps, more than "
                      f"--steps {p.steps:,}; its result is reported as it is ({self.out})", file=sys.stderr)
        elif self.metrics_path.exists():
            self.metrics_path.unlink()  # records without a checkpoint cannot be continued
        if agent.num_updates < total:  # a finished run's records describe how it was made: left as they are
            self.config["seed_stack"] = self.stack_seeds  # how this start trains it (train records: each update)
            # one id per run, kept across its resumes (a W&B run's id; --restart starts a new one)
            self.config["run_uid"] = (old or {}).get("run_uid") or uuid.uuid4().hex[:12]
            self.config["made_by"] = made_by(old, agent.num_updates, self.config)
            atomic_write_json(self.out / "config.json", self.config, indent=2, sort_keys=True)
            atomic_write_json(self.out / "transforms.json",
                              {"state_normalizer": normalizer.to_dict(), "reward_transform": reward.to_dict()},
                              indent=2, sort_keys=True)

        # A fixed set of dataset states for the property metrics (Figure 1), drawn and used
        # without touching the training RNG streams.
        diag_idx = torch.randint(0, buffer.size, (DIAG_BATCH,), generator=torch.Generator().manual_seed(spec.seed + 1))
        diag_batch = buffer.take(diag_idx.to(self.device))

        def diagnostics(step: int) -> dict:
            with torch.random.fork_rng(devices=[self.device.index or 0] if self.device.type == "cuda" else []):
                torch.manual_seed(spec.seed * 1_000_003 + step)
                return agent.diagnostics(diag_batch)

        scores = [_shown_score(r) for r in self.eval_records()]
        score_name = "D4RL score" if ref_scores_for(spec.env_id) else "return"
        print(f"{spec.algo} {spec.task} s{spec.seed}: run folder {self.out}", file=sys.stderr)
        task_id = pre_id = None

        def main_task():
            return progress.add_task(f"{spec.algo} {spec.task} s{spec.seed}", total=p.steps,
                                     completed=max(agent.num_updates - cfg.pretrain_steps, 0),
                                     score=_score_text(scores, score_name))

        if progress is not None:
            # the pretraining phase (extra models: MOPO's dynamics, PBRS's behaviour policy) has a bar of
            # its own; the main bar starts with the main phase, so its rate and ETA are the policy updates'
            if agent.num_updates < cfg.pretrain_steps:
                pre_id = progress.add_task(f"{spec.algo} {spec.task} s{spec.seed} pretraining",
                                           total=cfg.pretrain_steps, completed=agent.num_updates, score="")
            else:
                task_id = main_task()
        # the extra sinks only for a run that will train: a finished one has nothing to log (and
        # a W&B run opened for it would be an empty one)
        log = RecordLog(self.metrics_path, self.config,
                        Loggers(list(spec.loggers) if agent.num_updates < total else [], self.out,
                                self.config["run_id"], self.config, agent.num_updates if agent.num_updates else None))
        clock, n0 = self.clock or Clock(), agent.num_updates
        # Every update's losses are checked for non-finite values without a host sync: a flag per
        # loss, accumulated on the device and read at records and evaluations. An inf loss
        # at an update between two records (its Adam state then holds inf, and the weights it
        # touches stop moving) ends the run as diverged as surely as one at a record.
        watch = FiniteWatch(start=agent.num_updates)
        try:
            while agent.num_updates < total:
                metrics = yield buffer.sample(cfg.batch_size)
                n = agent.num_updates
                watch.add(metrics, n)
                main_step = n - cfg.pretrain_steps
                pre = main_step <= 0
                if n % p.log_every == 0 or (pre and main_step == 0) or n == total:  # always a record at the end
                    values = {k: float(v) for k, v in metrics.items()}  # the one host sync, at log points
                    now = time.perf_counter()
                    rate = (n - n0) / max(now - clock.t0, 1e-9)
                    update_rate = (n - n0) / max(now - clock.t0 - clock.other_s, 1e-9)
                    diag = {} if pre else diagnostics(n)
                    diag.pop("policy/action_dist_values", None)
                    values.update({k: float(v) for k, v in diag.items()})
                    rec = {"type": "train", "step": max(main_step, 0), "update": n,
                           "phase": "pretrain" if pre else "main", "steps_per_s": round(rate, 2),
                           "update_steps_per_s": round(update_rate, 2), **values}
                    if self.stack_seeds:
                        rec["seed_stack"] = self.stack_seeds
                    log.write(rec)
                    clock.other_s += time.perf_counter() - now
                    bad = [k for k, v in values.items() if not math.isfinite(v)]
                    if bad:
                        return self._diverged(log, n, main_step, f"{bad[0]} = {values[bad[0]]} at update {n:,}")
                    if (reason := watch.check()) is not None:
                        return self._diverged(log, n, main_step, reason)
                if pre and (main_step == 0 or n % p.eval_every == 0):  # a long pretraining resumes too
                    if (reason := watch.check()) is not None:  # never checkpoint a state that holds inf
                        return self._diverged(log, n, main_step, reason)
                    self._checkpoint(agent, buffer, 0)
                if not pre and (main_step % p.eval_every == 0 or main_step == p.steps):
                    te = time.perf_counter()
                    ev = evaluate(agent.act, spec.env_id, p.eval_episodes, seed=run_eval_seed(spec.seed),
                                  obs_transform=normalizer, own_refs=self.own_refs)
                    hist = diagnostics(n)["policy/action_dist_values"][:HIST_SAMPLES]
                    rec = {"type": "eval", "step": main_step, "update": n, **ev,
                           "action_dist_sample": [round(float(x), 5) for x in hist.cpu()],
                           # the weights this evaluation saw, which policy.npz keeps: a policy put
                           # back from an earlier step (its __meta__ relabelled) is told by them
                           "policy_sha256": weights_digest(actor_arrays(agent))}
                    with _signals_held():  # the evaluation's record and its checkpoint, or neither
                        log.write(rec)
                        if not math.isfinite(ev["return_mean"]):
                            return self._diverged(log, n, main_step, f"evaluation return {ev['return_mean']} at "
                                                                     f"step {main_step:,}")
                        if (reason := watch.check()) is not None:  # at any update since the last check
                            return self._diverged(log, n, main_step, reason)
                        scores.append(_shown_score(ev))
                        self._checkpoint(agent, buffer, main_step)
                    clock.other_s += time.perf_counter() - te
                if pre_id is not None and pre:
                    progress.update(pre_id, completed=n)
                elif progress is not None:
                    if task_id is None:
                        task_id = main_task()
                    progress.update(task_id, completed=main_step,
                                    score=_score_text(scores, score_name))
        finally:
            log.close()
        return self.result()

    def _diverged(self, log, update: int, main_step: int, reason: str) -> dict:
        """End the run: a status record, ``status: diverged`` in config.json, and a result that says so.
        (Every update's losses are watched (:class:`FiniteWatch`), read at every train record, evaluation
        and checkpoint.)"""
        log.write({"type": "status", "step": max(main_step, 0), "update": update, "status": "diverged",
                   "reason": reason})
        self.config.update(status="diverged", status_reason=reason)
        atomic_write_json(self.out / "config.json", self.config, indent=2, sort_keys=True)
        return {**self.result(), "status": "diverged", "reason": reason}

    #: The wall-clock behind the records' rates; a seed stack gives its seeds one shared clock.
    clock: Clock | None = None
    #: The seeds trained together with this one (a seed stack), recorded in config.json and in
    #: each train record; None: trained alone.
    stack_seeds: list[int] | None = None

    def preflight(self) -> None:
        """The checks that refuse a folder (other settings, damaged config, records or checkpoint
        pairing), made without writing anything: a seed stack makes them for every seed before it
        sets up any, so that one refused seed leaves the others' folders as they were."""
        if self.folder.check_existing() and self.ckpt_path.exists():
            self.folder.records_to_resume()

    def noise_generator(self) -> torch.Generator:
        """A generator that continues where this run's global torch generator stands now (the
        device's: CUDA's on a GPU), for a seed stack to draw this seed's update noise from; from
        then on the run's checkpoints save its state instead of the global one."""
        cuda = self.device.type == "cuda"
        self._cpu_rng = torch.get_rng_state()
        g = torch.Generator(device=self.device)
        g.set_state(torch.cuda.get_rng_state(self.device) if cuda else self._cpu_rng)
        self._noise_gen = g
        return g

    def _checkpoint(self, agent, buffer, main_step: int) -> None:
        g, cuda = self._noise_gen, self.device.type == "cuda"
        if g is None:  # one run: the global generators
            torch_rng, cuda_rng = torch.get_rng_state(), (torch.cuda.get_rng_state() if cuda else None)
        else:  # a seed of a stack: its own generator (the CPU one does not move during training on a GPU)
            torch_rng, cuda_rng = (self._cpu_rng, g.get_state()) if cuda else (g.get_state(), None)
        state = {
            "agent": agent.full_state(),
            "buffer_rng": buffer.generator.get_state(),
            "torch_rng": torch_rng,
            "cuda_rng": cuda_rng,
            "main_step": main_step,
            "identity": self.folder.identity(),
            "state_normalizer": self._normalizer.to_dict(),  # what bench eval checks transforms.json against
        }
        self.folder.write_checkpoint(state)
        # the actor alone, kept when checkpoint.pt is dropped (a finished run's final policy)
        save_policy(agent, self.out / POLICY_FILE, state["identity"], main_step,
                    {"state_normalizer": self._normalizer.to_dict(), "env_id": self.spec.env_id})

    def result(self) -> dict:
        return folder_result(self.out, self.config)


def execute_seed_stack(runs: list[Run], progress=None, restart: bool = False) -> list[dict]:
    """Train the seeds ``runs`` of one algorithm, task and setting as one batched program
    (``--vectorize-seeds``; core/seedstack.py), each in its own run folder with its own records,
    evaluations and checkpoints, as if run one by one. Runs that are finished, or at another
    update than the rest when resumed, are driven alone. Returns the results in ``runs``' order."""
    if len({(r.spec.algo, r.spec.task, r.spec.label, r.spec.device, r.spec.precision) for r in runs}) > 1:
        raise ConfigError("--vectorize-seeds: a stack holds seeds of one algorithm, task and setting")
    check_vectorizable(runs[0].Algo, runs[0].spec.algo)
    if any(r.spec.compile for r in runs):
        raise ConfigError(COMPILE_REFUSAL)
    results: dict[int, dict] = {}
    with ExitStack() as locks:
        if restart:  # every existing folder locked before any is moved aside: a busy one moves none
            with ExitStack() as held:
                busy = [r for r in runs if r.out.exists()]
                for r in busy:
                    held.enter_context(FolderLock(r.out))
                for r in busy:
                    move_aside(r.out)
        for i, r in enumerate(runs):  # a finished run in a read-only folder is read, not locked
            finished = locks.enter_context(r.folder.opened(r.spec.protocol.steps))
            if finished:
                results[i] = finished
        todo = [(i, r) for i, r in enumerate(runs) if i not in results]  # the seeds this stack trains
        for _, r in todo:  # every seed's folder checked before any is set up (and written)
            r.preflight()
        clock, seeds = Clock(), [r.spec.seed for _, r in todo]
        for _, r in todo:
            r.clock, r.stack_seeds = clock, seeds
        live = []  # [index, run, its steps generator, its next batch, its noise generator]
        try:
            for i, r in todo:
                steps = r.steps(progress)
                try:
                    batch = next(steps)
                except StopIteration as done:
                    results[i] = done.value
                    continue
                live.append([i, r, steps, batch, r.noise_generator()])
            clock.t0 = time.perf_counter()  # the stack's training starts now, every seed set up
            at = {r.agent.num_updates for _, r, *_ in live}
            if len(at) > 1:  # resumed from checkpoints of different updates: no common step to stack at
                print(f"--vectorize-seeds: the runs resume from different updates ({sorted(at)}); training them one "
                      f"by one", file=sys.stderr)
                while live:
                    i, r, steps, batch, g = live[0]
                    results[i] = _drive(r, steps, batch, g)
                    live.pop(0)
            while live:
                stack = SeedStack([r.agent for _, r, *_ in live], [x[4] for x in live])
                while live:
                    with updates_flushing_denormals(live[0][1].device):
                        metrics = stack.update([x[3] for x in live])
                    ended = False
                    for x, m in zip(list(live), metrics, strict=True):
                        try:
                            x[3] = x[2].send(m)
                        except StopIteration as done:
                            results[x[0]] = done.value
                            live.remove(x)
                            ended = True
                    if ended:  # finished or diverged: the others go on in a smaller stack
                        break
        finally:
            for x in live:  # an exception (an interrupt): every seed's records closed at once
                x[2].close()
    return [results[i] for i in range(len(runs))]


@contextmanager
def _signals_held():
    """Ctrl-C (SIGINT) and SIGTERM held back inside, and handled as it ends, by the handlers they
    had (``bench``'s SIGTERM handler and Python's SIGINT one raise there): an evaluation's record
    and the checkpoint written after it are kept together. A signal between the two left an
    evaluation without its checkpoint, a folder that is not resumed (the first evaluation's
    checkpoint is a run's first: a SIGTERM sent as soon as the first evaluation appeared in
    metrics.jsonl hit that window). Handlers, not a signal mask: a process-directed signal is
    delivered to any thread that does not block it (torch's worker threads), and Python runs its
    handlers in the main thread. Only in the main thread, where handlers can be set."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held: list[int] = []
    before = {sig: signal.signal(sig, lambda signum, frame: held.append(signum))
              for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in before.items():
            signal.signal(sig, handler)
        for sig in held[:1]:  # the first one, as its handler would have taken it
            handler = before[sig]
            if callable(handler):
                handler(sig, None)
            elif handler == signal.SIG_DFL:
                signal.raise_signal(sig)


@contextmanager
def updates_flushing_denormals(device: torch.device):
    """On the CPU, float32 denormals (magnitudes below 1.2e-38) are read and written as zero
    inside (``torch.set_flush_denormal``: the CPU's flush-to-zero and denormals-are-zero modes, for
    the thread that runs the update: all of it at ``--threads 1``); the runner wraps each gradient
    update in it, and nothing else (evaluation, the simulator, data generation run as before).

    Why: Adam's first moments of units whose gradients have died out decay by beta1 = 0.9 at
    every update, through the denormal range, where this CPU's float arithmetic is many times
    slower. A TD3+BC run on hopper-medium-replica held 20,400 denormal first moments of its
    209,413 after 5,000 updates, and its update took 5.96 ms eager and 4.87 ms compiled, against
    5.19 and 3.94 ms with denormals flushed (the same checkpoint and batch). What flushing
    changes: values below 1.2e-38 become 0, which moves a parameter by at most lr times such a
    value over sqrt(v) + eps, below float32's resolution of any weight."""
    if not flushes_denormals(device) or _CPU_FLUSH["already"]:
        yield
        return
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(False)


#: This process's CPU: whether it can flush denormals (``supported``), and whether it did before
#: the runner asked (``already``: then the runner leaves the mode as it found it). Read once.
_CPU_FLUSH: dict[str, bool] = {}


def flushes_denormals(device: torch.device) -> bool:
    """Whether a run on ``device`` has its updates' denormals flushed to zero
    (:func:`updates_flushing_denormals`; config.json's ``flush_denormals``)."""
    if device.type != "cpu":
        return False
    if not _CPU_FLUSH:
        already = bool((torch.tensor([1e-39]) * 1.0).item() == 0.0)
        supported = torch.set_flush_denormal(True)
        torch.set_flush_denormal(already)
        _CPU_FLUSH.update(supported=bool(supported or already), already=already)
    return _CPU_FLUSH["supported"]


def _compile_failure(e: Exception) -> bool:
    """Whether ``e`` is a compiled update's refusal to compile: dynamo's or inductor's errors, or
    ``CompileUnsupported``. Asked only of a compiled run's errors, since naming
    ``torch._dynamo.exc`` imports torch._dynamo (and sympy): in an ``except`` clause it ran for
    every exception, a Ctrl-C or SIGTERM included, and a signal that landed inside torch's own
    import of sympy then ended an eager run in an AttributeError traceback (exit 1, a sweep cell
    recorded as failed) instead of exit 130/143."""
    return isinstance(e, CompileUnsupported) or isinstance(e, torch._dynamo.exc.TorchDynamoException)


def _drive(run: Run, steps, batch, generator: torch.Generator | None = None) -> dict:
    """Drive :meth:`Run.steps` from its first ``batch`` with the agent's own update, to the run's
    result: a run alone (update noise from the global generator), or one seed of a stack going on
    by itself (from its own ``generator``). A compiled agent that fails to compile, at whichever
    update a graph is first compiled (dynamo's or inductor's errors, or what the agent cannot
    compile: ``CompileUnsupported``; all raised before the update changed anything), goes on
    eager: that update again, from the random state it started from, so the run continues as an
    eager run of the seed would. Other errors (one raised while a compiled update runs) end the
    run as they would end an eager one."""
    own = {} if generator is None else {"generator": generator}
    rng = generator or (torch.cuda.default_generators[run.device.index or torch.cuda.current_device()]
                        if run.device.type == "cuda" else torch.default_generator)
    try:
        while True:
            state = rng.get_state() if run.compiled else None
            try:
                with updates_flushing_denormals(run.device):
                    metrics = run.agent.update(batch, **own)
            except Exception as e:  # (not a bare tuple of dynamo's classes: see _compile_failure)
                if not (run.compiled and _compile_failure(e)):
                    raise
                run.compiled = False
                run.agent.eager_update()
                rng.set_state(state)
                print(f"--compile: compiling failed ({type(e).__name__}: {str(e).splitlines()[0][:200]}); "
                      f"continuing eager", file=sys.stderr)
                with updates_flushing_denormals(run.device):
                    metrics = run.agent.update(batch, **own)
            batch = steps.send(metrics)
    except StopIteration as done:
        return done.value


def read_run_config(run: Path) -> dict:
    """A run folder's config.json, or a RunError that names it and says what is wrong."""
    path = Path(run) / "config.json"
    try:
        config = loads_config(path.read_text())
    except FileNotFoundError:
        raise RunError(f"{run}: no config.json: not a run folder of `bench run`") from None
    except (OSError, ValueError) as e:
        raise RunError(f"{path}: damaged ({e})") from None
    if not isinstance(config, dict) or not {"algo", "seed", "run_id", "hparams", "env_id"} <= config.keys():
        raise RunError(f"{path}: not a run's config (algo, seed, run_id, hparams and env_id expected)")
    problem = config_problem(config)
    if problem:
        raise RunError(f"{path}: damaged: {problem}")
    return config


def built_agent(config: dict):
    """(the algorithm's class, its config, a fresh agent) as config.json describes the run, with the
    state and action sizes it recorded for its dataset."""
    cls = get_algo(config["algo"])
    fields = {f.name for f in dataclasses.fields(cls.Config)}  # a run recorded before a field existed
    try:
        cfg = cls.Config(**{**{k: v for k, v in HPARAMS_ADDED.items() if k in fields}, **config["hparams"]})
        obs_dim, act_dim = int(config["dataset"]["obs_dim"]), int(config["dataset"]["act_dim"])
    except (TypeError, KeyError, ValueError) as e:
        raise RunError(f"config.json of {config.get('run_id')}: cannot rebuild its agent ({type(e).__name__}: {e})") from None
    agent = cls(cfg, obs_dim, act_dim)
    agent.horizon = config.get("steps")  # as the run set them: its learning-rate schedules
    return cls, cfg, agent


def recorded_dataset(config: dict) -> Dataset:
    """The dataset a run recorded, read from the path config.json names and checked against the
    sha256 it recorded (a registry task whose file has moved is looked up by its task id)."""
    rec = config.get("dataset") or {}
    path, want = rec.get("path"), rec.get("sha256")
    if path and Path(path).exists():
        ds = load_path(path, env=config["env_id"], clip_actions=rec.get("clipped_actions", 0) > 0)[0]
    else:
        try:
            ds = load_task(get_task(config["task"]), progress=False)
        except ConfigError:
            raise DatasetError(f"{path}: the dataset run {config.get('run_id')} was trained on is not there") from None
    have = file_sha256(ds.source) if Path(ds.source).is_file() else None
    if want and have and have != want:
        raise DatasetError(f"{ds.source}: sha256 {have[:12]}... is not the {want[:12]}... run {config.get('run_id')} "
                           f"recorded: another dataset than the one it was trained on")
    return ds


def load_trained(run: Path, ckpt: dict | None = None):
    """A run folder's agent as its checkpoint left it, for scripts that study trained agents
    (``tests/benchmarks/precision_grads.py``, ``tests/benchmarks/denormals.py``): (config.json's
    dict, the agent's class, its config, the run's dataset as a ``TensorBuffer`` normalised as the
    run trains, seeded 0, and the agent). ``ckpt``: the checkpoint's contents, when the caller has
    read them already. The dataset is the one config.json records, checked by its sha256."""
    if not (run / "checkpoint.pt").exists() or not (run / "config.json").exists():
        raise ConfigError(f"{run}: no checkpoint.pt and config.json (a run folder of `bench run`, finished or partial)")
    config = read_run_config(run)
    cls, cfg, agent = built_agent(config)
    ds = recorded_dataset(config)
    *_, buf = training_data(ds, cfg, cls, torch.device("cpu"), seed=0)
    agent.attach_data(buf)
    ckpt = ckpt if ckpt is not None else checked_checkpoint(run, config)
    agent.load_full_state(ckpt["agent"])
    return config, cls, cfg, buf, agent


def checkpoint_step(ckpt: dict) -> int:
    """A checkpoint's main step, or a ValueError when it is not a count."""
    step = ckpt.get("main_step", 0)
    if not isinstance(step, int) or isinstance(step, bool) or step < 0:
        raise ValueError(f"its main_step is {step!r}, not a count of steps")
    return step


def checked_checkpoint(run: Path, config: dict, doing: str = "used", fix: str | None = None) -> dict:
    """checkpoint.pt of ``run``, refused (a RunError naming it) when it is not this run's: the same
    identity check as a resume (:meth:`RunFolder.check_identity`). ``fix``: what the refusal
    advises (default: a resume's)."""
    path = Path(run) / "checkpoint.pt"
    ckpt = RunFolder(run, config, int(config["seed"])).read_checkpoint(doing, required=bool(config.get("checkpoint_digest")),
                                                                       fix=fix)
    if not isinstance(ckpt, dict) or not isinstance(ckpt.get("agent"), dict):
        raise RunError(f"{path}: not a checkpoint of `bench run` (no agent state)")
    try:
        checkpoint_step(ckpt)
    except ValueError as e:
        raise RunError(f"{path}: damaged: {e}") from None
    ident = ckpt.get("identity")
    problem = RunFolder(run, config, int(config["seed"])).identity_problem(ident) if ident is not None else None
    if problem:
        raise RunError(f"{path}: {problem}, so it is not {doing} as this run's")
    return ckpt


def kept_policy(run: Path, config: dict) -> tuple[dict, dict]:
    """(meta, arrays) of ``run``'s policy.npz, refused when it is not this run's (its identity, as
    a checkpoint's) or its weights are not the ones it was written with."""
    path = Path(run) / POLICY_FILE
    meta, arrays = load_policy(path)
    problem = RunFolder(run, config, int(config["seed"])).identity_problem(meta.get("identity"))
    if problem:
        raise RunError(f"{path}: {problem}, so it is not evaluated as this run's")
    return meta, arrays


#: what to do about a damaged run folder that ``bench eval`` refuses (not --restart: eval trains nothing)
EVAL_FIX = ("bench eval evaluates only a folder whose records, config and policy agree: put back the run's own files "
            "(for a committed run, `git checkout` of its folder), or train it again with `bench run ... --restart`")


def evaluate_run(run: Path, episodes: int | None = None, seed: int | None = None, frames: list | None = None,
                 source: str = "auto", on_episodes=None) -> dict:
    """``bench eval``: a run folder's policy evaluated again with the state normaliser the run
    recorded (transforms.json): ``episodes`` (default: the run's) from evaluation seed ``seed``
    (default: the run's own, so that a policy saved at an evaluation reproduces that evaluation's
    record). ``source``: ``checkpoint`` (checkpoint.pt), ``policy`` (the kept policy.npz, all a
    finished committed run has) or ``auto`` (the checkpoint where there is one, else the policy).
    Either is checked to be this run's, as a resume checks a checkpoint. The dataset is not read.
    ``frames``: the first episode rendered into it; ``on_episodes(done, total)``: called as batches of
    episodes finish (see :func:`~offline_rl_bench.eval.evaluate.evaluate`)."""
    run = Path(run)
    config = read_run_config(run)
    if source == "auto":
        source = "checkpoint" if (run / "checkpoint.pt").exists() else "policy"
    recs = RunFolder(run, config, int(config["seed"])).checked_records(", so the run is not evaluated", fix=EVAL_FIX)
    if source == "checkpoint" and not (run / "checkpoint.pt").exists():
        raise RunError(f"{run}: no checkpoint.pt (a finished run keeps its policy only" +
                       (f": `bench eval --from policy` evaluates its {POLICY_FILE})" if (run / POLICY_FILE).exists()
                        else ")"))
    if source == "policy" and not (run / POLICY_FILE).exists():
        raise RunError(f"{run}: no checkpoint.pt and no {POLICY_FILE}: nothing to evaluate (runs made before "
                       f"policies were kept have their records only)")
    evals = {r["step"]: r for r in recs if r["type"] == "eval"}
    _cls, _cfg, agent = built_agent(config)
    if source == "checkpoint":
        ckpt = checked_checkpoint(run, config, "evaluated", fix=(
            f"`bench eval --from policy` evaluates the run's kept {POLICY_FILE} instead." if (run / POLICY_FILE).exists()
            else "Put back an undamaged copy of checkpoint.pt (one whose sha256 checkpoint.json records)."))
        try:
            agent.load_state_dict(ckpt["agent"]["model"])
        except (KeyError, RuntimeError, TypeError, AttributeError, ValueError) as e:
            raise RunError(f"{run / 'checkpoint.pt'}: does not fit this run's agent "
                           f"({type(e).__name__}: {(str(e).splitlines() or [''])[0]})") from None
        step = checkpoint_step(ckpt)
        bad = [k for k, v in agent.state_dict().items() if k.startswith("actor.") and v.is_floating_point()
               and not torch.isfinite(v).all()]
        if bad:
            raise RunError(f"{run / 'checkpoint.pt'}: its actor's weights are not finite ({', '.join(bad[:3])} hold "
                           f"NaN or infinity): no policy to evaluate")
    else:
        meta, arrays = kept_policy(run, config)
        load_into(agent, arrays, run / POLICY_FILE)  # (checked_records held it to the records above)
        step = meta["main_step"]  # a count: load_policy checks its meta's types
    transforms, problem = read_transforms(run)  # (checked_records checked it already where the run has records)
    if problem:
        raise RunError(f"{run}/{problem}")
    recorded_norm = transforms["state_normalizer"]
    norm = StateNormalizer(**recorded_norm)
    if source == "checkpoint":  # the normaliser the checkpoint was written with, or its policy file's
        trained_with, what = ckpt.get("state_normalizer"), "checkpoint.pt"
        if trained_with is None and (run / POLICY_FILE).exists():
            try:
                pmeta, _ = kept_policy(run, config)
            except RunError:
                pmeta = {}
            if pmeta.get("main_step") == step:
                trained_with, what = pmeta.get("state_normalizer"), f"{POLICY_FILE} of the same step"
    else:
        trained_with, what = meta.get("state_normalizer"), POLICY_FILE
    if trained_with is not None and trained_with != recorded_norm:
        raise RunError(f"{run / 'transforms.json'}: its state normaliser is not the one the policy was trained "
                       f"with (recorded in {what}): the folder was changed")
    own = config.get("own_reference_returns")
    n = episodes or int(config["eval_episodes"])
    first = run_eval_seed(int(config["seed"])) if seed is None else seed
    ev = evaluate(agent.act, config["env_id"], n, seed=first, obs_transform=norm,
                  own_refs=tuple(own) if own else None, frames=frames, on_episodes=on_episodes)
    bad = [i for i, x in enumerate(ev["returns"]) if not math.isfinite(x)]
    if bad:  # training keeps a policy only after an evaluation with finite returns (else: diverged)
        raise RunError(f"{run / ('checkpoint.pt' if source == 'checkpoint' else POLICY_FILE)}: evaluated to a "
                       f"non-finite return in episode {bad[0] + 1} of {n} (its weights are finite, but its actions "
                       f"or the env's state are not). A run keeps a policy only after an evaluation with finite "
                       f"returns, so this is not the policy the run kept; nothing is recorded")
    recorded = evals.get(step)
    # The run's own protocol (its first evaluation seed and episode count) gives its record back. So
    # does the start of a longer evaluation from the same seed, where the run's episodes fill whole
    # batches of MAX_ENVS (evaluate() runs the first batches of N episodes as it runs them alone):
    # a 100-episode final evaluation is then held to the run's 10-episode record too.
    m = int(config["eval_episodes"])
    same_protocol = first == run_eval_seed(int(config["seed"])) and (n == m or (n > m and m % MAX_ENVS == 0))
    difference = None  # against the record of the run's own protocol (a record without lengths: returns only)
    what = [k for k in ("returns", "lengths") if k in recorded and recorded[k] != ev[k][:m]] \
        if recorded and same_protocol else []
    if what:
        i = next(j for j in range(m) if any(recorded[k][j] != ev[k][j] for k in what)) if \
            all(len(recorded[k]) == m for k in what) else None
        head = f"its {' and '.join(what)}" if n == m else f"its first {m} episodes' {' and '.join(what)}"
        mean = float(np.mean(ev["returns"][:m]))
        difference = (f"{head} differ" + (f", first in episode {i + 1} of {m}" if i is not None else "") +
                      f"; return {mean:.1f} against {recorded['return_mean']:.1f}")
    problem = stack.made_here_problem(config)
    return {"run": config["run_id"], "run_uid": config.get("run_uid"), "step": step, "source": source, "episodes": n,
            "eval_seed": first, **ev, "made_here": not problem, "not_made_here": problem or None,
            "made_on": sorted({stack.machine_label(m) for m in stack.run_machines(config)}),
            "recorded_return_mean": recorded["return_mean"] if recorded else None,
            "matches_record": difference is None if recorded and same_protocol else None, "difference": difference,
            # whether transforms.json's normaliser is the policy's: named by the policy or checkpoint (newer
            # runs), or borne out by the run's own record (the evaluation above starts with its episodes)
            "normaliser_checked": trained_with is not None or bool(recorded and same_protocol and difference is None),
            "own_episodes": m}


def record_evaluation(run: Path, result: dict) -> Path:
    """Keep an :func:`evaluate_run` result in the run folder, episode by episode, as
    ``evals/<episodes>ep-seed<first seed>-<source>-step<step>.json`` (written atomically; the same
    evaluation again writes the same file, one of another step or source another, and a file there
    that holds other episodes is refused, not replaced): the returns, lengths and D4RL-normalised
    scores of each episode
    (and the replica's own normalisation where the run has its references), the step and what
    was evaluated, and the code and CPU that evaluated it."""
    config = read_run_config(run)
    m = result.get("own_episodes")
    hint = f"at least its {m:,}" if isinstance(m, int) and m % MAX_ENVS == 0 else f"its {m}"
    if result.get("normaliser_checked") is False:
        if result.get("matches_record") is False:
            why = f"this evaluation's first episodes are not the run's recorded ones ({result.get('difference')})"
            fix = ("On the CPU kind and stack that made the run they would be, unless the policy or transforms.json "
                   "changed")
        else:
            why = "this evaluation does not begin with the run's own recorded episodes"
            fix = (f"Evaluate from the run's own seed (leave --seed out) with {hint} episodes, whose first ones are "
                   f"then checked against its record")
        raise RunError(f"{run}: its {result.get('source', 'policy')} does not name the state normaliser it was trained "
                       f"with (made before policies did), and {why}, so nothing shows that transforms.json is the "
                       f"run's: it is not kept. {fix}")
    if result.get("matches_record") is False and result.get("made_here"):  # its own seeds, other episodes
        raise RunError(f"{run}: this evaluation of step {result['step']:,} (from the run's own seeds) is not the "
                       f"one the run recorded there ({result.get('difference') or 'other episodes'}), so it is not "
                       f"kept: on the CPU kind and stack that made the run it is the same episode for episode, so "
                       f"the policy, its state normaliser (transforms.json) or the env changed")
    scores = normalized_score(config["env_id"], result["returns"])
    own = config.get("own_reference_returns")
    rec = {"run": result["run"], "run_uid": result.get("run_uid"), "step": result["step"], "source": result["source"],
           "episodes": result["episodes"],
           "eval_seed": result["eval_seed"], "returns": result["returns"], "lengths": result["lengths"],
           "scores": None if scores is None else [float(x) for x in scores],
           "scores_own": [float(x) for x in normalize(result["returns"], *own)] if own else None,
           "return_mean": result["return_mean"], "score_mean": result["score_mean"],
           "code": stack.code_version(), "machine": stack.cpu()}
    if result.get("matches_record") is False:  # made elsewhere: float32 rounding may part the episodes
        rec["record_difference"] = f"{result.get('difference')} ({result.get('not_made_here') or 'made elsewhere'})"
    evals = Path(run) / "evals"
    if evals.is_symlink() or (evals.exists() and evals.resolve().parent != Path(run).resolve()):
        raise RunError(f"{evals}: a link to another folder; a run keeps its evaluations in its own folder, so none "
                       f"is written there")
    out = evals / f"{result['episodes']}ep-seed{result['eval_seed']}-{result['source']}-step{result['step']}.json"
    if out.exists():  # the same evaluation again gives the same episodes; anything else is not replaced
        try:
            old = json.loads(out.read_text())
            same = isinstance(old, dict) and all(old.get(k) == rec[k] for k in ("step", "source", "returns", "lengths"))
        except (OSError, ValueError):
            same = False
        if not same:
            raise RunError(f"{out}: holds another evaluation (other episodes, or damaged) than this one; it is not "
                           f"replaced. Move it aside to keep this one")
    with FolderLock(run):  # not while a run writes the folder; and it is still the run that was evaluated
        now = read_run_config(run)
        if now.get("run_uid") != result.get("run_uid") or now["run_id"] != result["run"]:
            raise RunError(f"{run}: holds another run (run uid {now.get('run_uid')}) than the one evaluated (run uid "
                           f"{result.get('run_uid')}): it was restarted or replaced during the evaluation, so the "
                           f"evaluation is not kept there")
        try:
            out.parent.mkdir(exist_ok=True)
            atomic_write_text(out, dumps(rec) + "\n")
        except OSError as e:
            raise RunError(f"{out}: could not be written ({e.strerror or e})") from None
    return out


def data_transforms(ds: Dataset, cfg) -> tuple[StateNormalizer, RewardTransform]:
    """(state normaliser, reward transform) fitted on ``ds`` with the run's settings."""
    return (StateNormalizer.fit(ds.observations, enabled=cfg.normalize_states),
            RewardTransform.fit(ds, cfg.reward_transform, cfg.reward_scale, cfg.reward_shift))


def training_data(ds: Dataset, cfg, algo: type, device: torch.device, seed: int):
    """(state normaliser, reward transform, buffer): the transforms fitted on ``ds`` with the
    run's settings (:func:`data_transforms`), and the dataset through them on ``device`` as
    minibatches are drawn from it (with the next actions where the algorithm asks for them),
    sampled from its own generator seeded ``seed``."""
    normalizer, reward = data_transforms(ds, cfg)
    buffer = TensorBuffer(ds, normalizer, reward, device, seed=seed, next_actions=algo.needs_next_actions)
    return normalizer, reward, buffer


class Clock:
    """Wall-clock of a run's updates: the start, and the time spent in evaluations, diagnostics
    and logging (left out of ``update_steps_per_s``). The seeds of a stack share one, started
    when the stack starts, so each seed's rates are the stack's, whichever seed was evaluating."""

    def __init__(self):
        self.t0 = time.perf_counter()
        self.other_s = 0.0


class FiniteWatch:
    """Whether any update's losses were non-finite, kept on the metrics' device (a few small ops an
    update, no host sync) and read at :meth:`check`, which the runner calls at train records,
    evaluations and checkpoints. A non-finite value anywhere in an update reaches its losses, so
    the metrics named ``*loss*`` are the ones watched (all metrics if none is). Updates that log
    different losses (TD3's actor loss every ``policy_freq`` updates) each keep a flag vector of
    their own set of names."""

    def __init__(self, start: int = 0):
        self.flags: dict[tuple[str, ...], torch.Tensor] = {}
        self.since = self.last = start  # the updates checked so far

    def add(self, metrics: dict, update: int) -> None:
        keys = tuple(k for k in metrics if "loss" in k) or tuple(metrics)
        if keys:
            vals = torch.stack([metrics[k].float() if metrics[k].numel() == 1
                                else torch.where(metrics[k].isfinite().all(), 0.0, torch.inf) for k in keys])
            bad = ~torch.isfinite(vals.reshape(len(keys)))
            self.flags[keys] = bad if keys not in self.flags else self.flags[keys] | bad
        self.last = update

    def check(self) -> str | None:
        """None if every watched value was finite at every update since the last check; else why not."""
        for keys, bad in self.flags.items():
            hit = bad.nonzero().flatten().tolist()  # the host sync
            if hit:
                first, last = self.since + 1, self.last
                when = f"update {last:,}" if first == last else f"an update between {first:,} and {last:,}"
                return f"{keys[hit[0]]} was not finite at {when}"
        self.since = self.last
        return None


#: What names a stretch of a run's updates: the code, the CPU and the package versions that made it.
STRETCH_KEYS = ("code", "machine", "versions")


def made_by(old: dict | None, update: int, config: dict) -> list[dict]:
    """config.json's ``made_by``: the code, machine and package versions of each stretch of a run's
    updates, one entry per (re)start whose code, machine or versions differ from the one before
    (``from_update``: the update it started from). A run begun before this was recorded starts
    with an entry of its old config's machine and ``code`` None (not recorded). A stretch recorded
    before stretches named their versions takes the old config's ``versions``: those of the
    (re)start that wrote it last, which began that stretch or continued it unchanged."""
    now = {"from_update": update, **{k: config[k] for k in STRETCH_KEYS}}
    if update == 0:  # a start from scratch: nothing before it
        return [now]
    before = [dict(s) for s in (old or {}).get("made_by") or []]
    if old and not before:
        before = [{"from_update": 0, "code": old.get("code"), "machine": old.get("machine")}]
    if before and "versions" not in before[-1] and isinstance((old or {}).get("versions"), dict):
        before[-1]["versions"] = old["versions"]
    if before and {k: before[-1].get(k) for k in STRETCH_KEYS} == {k: now[k] for k in STRETCH_KEYS}:
        return before
    return [*before, now]


def _resume_text(n: int, pretrain: int, steps: int) -> str:
    """Where a resumed run goes on, in the progress bar's terms: its main-phase steps. A run with a
    pretraining phase (PBRS's behaviour policy, MOPO's dynamics) counts those updates too, and says so,
    so that "update 64,000 of 110,000" is not read against a bar that shows 54,000 of 100,000."""
    if not pretrain:
        return f"resuming from update {n:,} of {steps:,}"
    if n < pretrain:
        return f"resuming in pretraining, from update {n:,} of its {pretrain:,} (then {steps:,} steps)"
    return (f"resuming from step {n - pretrain:,} of {steps:,} (update {n:,} of {pretrain + steps:,}, "
            f"counting {pretrain:,} pretraining updates)")


def _shown_score(rec: dict) -> float:
    """The progress bar's number: the normalised score, or the raw return without references;
    nan for what is not a finite number (a record's "inf", or null, as records.jsonable writes them)."""
    v = rec.get("score_mean")
    v = rec.get("return_mean") if v is None else v
    try:
        v = float(v)
    except (TypeError, ValueError):
        return math.nan
    return v


def _score_text(scores: list[float], name: str = "D4RL score") -> str:
    """The progress bar's last evaluation, named by what it is: the D4RL-normalised score (D4RL's
    reference returns), or the raw return for an env without reference scores."""
    return f"{name} {scores[-1]:.1f}" if scores and math.isfinite(scores[-1]) else f"{name} --"


def _lib_versions() -> dict:
    out = {}
    for mod in ("gymnasium", "mujoco", "h5py"):
        try:
            out[mod] = __import__(mod).__version__
        except Exception:  # noqa: BLE001 - versions are informational
            out[mod] = None
    return out
