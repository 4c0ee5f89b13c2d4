"""A run folder and its rules, in one place: the lock (one writer), the record log, the
checkpoint's identity, and what a folder may hold for a run to be resumed (or reported) rather
than refused. The run loop (runner.py) asks; nothing here trains.

A folder ``<runs-dir>/<task>/<algo or label>/seed<k>`` holds ``config.json`` (what the run is),
``metrics.jsonl`` (its records), ``transforms.json`` and, while it can go on, ``checkpoint.pt``.
Refused, with the folder named and nothing changed: records or a checkpoint without a config; a
damaged config; a config of another run (:data:`MUST_MATCH`); a longer run onto a schedule that
spans the run; a checkpoint of another run (:meth:`RunFolder.check_identity`); records that are
damaged, duplicated or out of order; evaluations without the checkpoint to continue them.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import math
import os
import sys
import time
from contextlib import contextmanager
from pathlib import Path

from offline_rl_bench.data.dataset import file_sha256
from offline_rl_bench.data.transforms import REWARD_KINDS
from offline_rl_bench.errors import DatasetError, FolderLocked, RunError
from offline_rl_bench.fsutil import atomic_write_json, named, safe_load
from offline_rl_bench.policyfile import FILENAME as POLICY_FILE
from offline_rl_bench.policyfile import load_policy
from offline_rl_bench.policyfile import missing_problem as missing_policy_problem
from offline_rl_bench.policyfile import records_problem as policy_records_problem
from offline_rl_bench.records import (
    HPARAMS_ADDED,
    DamagedRecords,
    config_differences,
    config_problem,
    dumps,
    folder_result,
    loads_config,
    read_records,
    recorded_precision,
    run_records_problem,
)

#: Beside checkpoint.pt: the sha256 of each checkpoint as written (RunFolder.write_checkpoint).
DIGEST_FILE = "checkpoint.json"

#: The state normaliser and reward transform a run fitted on its data (evaluation applies them).
TRANSFORMS_FILE = "transforms.json"


def layout_problem(folder: Path, config: dict) -> str | None:
    """Where ``folder`` is not the folder of the run its config.json describes, in words, or None:
    a link (a run keeps its files in a folder of its own, which every command reads alike), or a
    path that does not end in the config's run id (``<task>/<algo or label>/seed<k>``: the folder
    was renamed, or another run's files were copied into it, as ``bench run`` refuses too)."""
    folder = Path(folder)
    if folder.is_symlink():
        return (f"a link (to {os.readlink(folder)}), not a run folder: a run keeps its files in a folder of its "
                f"own; copy the folder rather than link it")
    rid = config.get("run_id")
    if isinstance(rid, str) and rid:
        want = tuple(rid.split("/"))
        have = Path(os.path.abspath(folder)).parts[-len(want):]
        if have != want:
            return (f"config.json is run {rid}'s, but the folder is .../{'/'.join(have)}: a run's folder is <runs "
                    f"dir>/<run id>, so the folder was renamed or another run's files were copied into it")
    return None


def read_transforms(folder: Path) -> tuple[dict | None, str | None]:
    """A run folder's transforms.json, read once: ``(its dict, None)``, or ``(None, what is wrong,
    as "transforms.json: ...")``: missing, not JSON, or not the two transforms the runner writes (a
    state normaliser of as many means as stds, all numbers, stds positive; a reward transform of a
    known kind)."""
    path = Path(folder) / TRANSFORMS_FILE
    try:
        t = json.loads(path.read_text())
    except FileNotFoundError:
        return None, f"{TRANSFORMS_FILE}: missing: the run's state normaliser is lost, so its policy cannot be evaluated"
    except (OSError, ValueError) as e:
        return None, f"{TRANSFORMS_FILE}: cannot be read ({type(e).__name__}: {e})"
    sn = t.get("state_normalizer") if isinstance(t, dict) else None
    rt = t.get("reward_transform") if isinstance(t, dict) else None
    if not isinstance(sn, dict) or not isinstance(rt, dict):
        return None, f"{TRANSFORMS_FILE}: not a run's transforms (an object with a state_normalizer and a reward_transform)"

    def numbers(x) -> bool:
        return isinstance(x, list) and all(isinstance(v, int | float) and not isinstance(v, bool)
                                           and math.isfinite(v) for v in x)

    if set(sn) != {"mean", "std"} or not (numbers(sn["mean"]) and numbers(sn["std"])) \
            or len(sn["mean"]) != len(sn["std"]) or not all(v > 0 for v in sn["std"]):
        return None, (f"{TRANSFORMS_FILE}: its state_normalizer is not a normaliser (mean and std, lists of finite "
                      f"numbers of one length, every std positive)")
    if rt.get("kind") not in REWARD_KINDS or not all(isinstance(rt.get(k), int | float) and not isinstance(rt.get(k), bool)
                                                     and math.isfinite(rt[k]) for k in ("scale", "shift")):
        return None, (f"{TRANSFORMS_FILE}: its reward_transform is not one ({', '.join(REWARD_KINDS)}, with finite "
                      f"scale and shift)")
    return t, None


#: Fields of config.json that must match for a folder to be resumed (steps may grow).
MUST_MATCH = ("algo", "task", "seed", "env_id", "hparams", "eval_every", "eval_episodes", "dataset_sha256",
               "eval_seed", "precision", "precision_detail")


#: The run folders this process has opened (made or locked) for writing, in order: what an
#: interrupted command may have left to resume (``bench run``'s Ctrl-C message reads it).
OPENED: list[Path] = []


class RunFolder:
    """The folder ``out`` of the run whose config.json would be ``config`` (the dict the run
    writes, kept by reference), of training seed ``seed``; ``schedule``: whether its learning-rate
    schedule spans the run's steps (its steps may then not change)."""

    def __init__(self, out: Path, config: dict, seed: int, schedule: bool = False):
        self.out, self.config, self.seed, self.schedule = Path(out), config, seed, schedule

    @property
    def metrics_path(self) -> Path:
        return self.out / "metrics.jsonl"

    @property
    def ckpt_path(self) -> Path:
        return self.out / "checkpoint.pt"

    @property
    def digest_path(self) -> Path:
        """``checkpoint.json``: the sha256 of the checkpoint as it was written (and of the one
        before it), which every reader of checkpoint.pt checks (:meth:`read_checkpoint`)."""
        return self.out / DIGEST_FILE

    def write_checkpoint(self, state: dict) -> None:
        """checkpoint.pt, atomically, with its sha256 recorded: the file is written aside, its
        digest recorded in checkpoint.json (keeping the digest of the checkpoint it replaces, so a
        crash between the two moves leaves a pair that still checks), then moved into place."""
        import torch

        tmp = self.ckpt_path.with_name("checkpoint.pt.tmp")
        try:
            torch.save(state, tmp)
            digest = file_sha256(tmp)
            previous = self._recorded().get("sha256") if self.ckpt_path.exists() else None
            atomic_write_json(self.digest_path, {"sha256": digest, "previous": previous,
                                                 "main_step": state.get("main_step")}, indent=1)
            os.replace(tmp, self.ckpt_path)
        except BaseException as e:
            try:
                tmp.unlink()
            except OSError:
                pass
            if isinstance(e, RuntimeError):  # torch's writer reports a full disk as a RuntimeError
                raise RunError(f"{self.ckpt_path}: could not be written ({(str(e).splitlines() or [''])[0]}; a full "
                               f"disk?); the previous checkpoint, if any, is kept") from None
            raise

    def _recorded(self) -> dict:
        try:
            rec = json.loads(self.digest_path.read_text())
            return rec if isinstance(rec, dict) else {}
        except (OSError, ValueError):
            return {}

    def read_checkpoint(self, doing: str = "resumed", required: bool = False, fix: str | None = None) -> dict:
        """checkpoint.pt's contents, once its bytes are checked against checkpoint.json: a file
        whose sha256 is neither the one written last nor the one before it is damaged (or was
        replaced) and is refused, as is a missing checkpoint.json where the run's config says its
        checkpoints have one (``required``). Checkpoints written before digests were recorded
        (no checkpoint.json, and a config that does not ask for one) are read as before."""
        fix = fix or ("Use --restart to move the folder aside and start again, or put back an undamaged copy of "
                      "checkpoint.pt (one whose sha256 checkpoint.json records).")
        if self.ckpt_path.exists() and not self.ckpt_path.is_file():
            raise RunError(f"{self.ckpt_path}: not a file (a directory or a device), so it is not {doing}. {fix}")
        rec = self._recorded()
        if not rec and self.digest_path.exists():
            raise RunError(f"{self.digest_path}: damaged (not the JSON the runner writes), so checkpoint.pt cannot be "
                           f"checked and is not {doing}. {fix}")
        if not rec and required:
            raise RunError(f"{self.digest_path}: missing, though this run records the digest of every checkpoint: "
                           f"checkpoint.pt cannot be checked, so it is not {doing}. {fix}")
        if rec:
            have = file_sha256(self.ckpt_path)
            if have not in {rec.get("sha256"), rec.get("previous")} - {None}:
                raise RunError(f"{self.ckpt_path}: its bytes (sha256 {have[:12]}...) are not those the run wrote "
                               f"({str(rec.get('sha256'))[:12]}..., checkpoint.json): the file is damaged or was "
                               f"replaced, so it is not {doing}. {fix}")
        try:
            return safe_load(self.ckpt_path)
        except DatasetError as e:
            raise RunError(f"{e}. {fix}") from None

    def check_existing(self) -> dict | None:
        """The folder's config.json when it holds this run (to resume or report), None when the
        folder holds nothing yet; a RunError for anything else (records or a checkpoint without
        a config, a damaged config, another run's config, a schedule the new steps would change)."""
        path = self.out / "config.json"
        fix = "Use --restart to move this folder aside and start the run again, or another --runs-dir."
        if not path.exists():
            if self.ckpt_path.exists():
                raise RunError(f"{self.out}: checkpoint.pt without config.json: what it was trained with is unknown, "
                               f"so it is not resumed. {fix}")
            if read_records(self.metrics_path):
                raise RunError(f"{self.metrics_path}: run records without config.json: what they were trained with "
                               f"is unknown, so they are not replaced. {fix}")
            return None
        try:
            old = loads_config(path.read_text())
            problem = config_problem(old)
            if problem:
                raise ValueError(problem)
        except (ValueError, OSError) as e:
            raise RunError(f"{path}: damaged ({e}); the run is not resumed. {fix}") from None
        diff = config_differences(recorded_precision(old), self.config, MUST_MATCH)
        if diff:
            raise RunError(f"{self.out}: this folder holds a run with a different {', '.join(diff)}; it is not "
                           f"overwritten. Use another --runs-dir, or --restart to move the folder aside and start again.")
        if old.get("steps") != self.config["steps"] and self.schedule:
            raise RunError(f"{self.out}: this run's learning-rate schedule runs over its {old.get('steps'):,} steps; "
                           f"a run of {self.config['steps']:,} steps would follow another schedule, so it is not "
                           f"extended. Use another --runs-dir for the longer run.")
        return old

    def records_without_checkpoint(self, steps: int) -> dict | None:
        """A folder with records but no checkpoint.pt (a committed run: records kept, checkpoint
        not): finished at ``steps`` -> its result, read, not retrained; evaluations that stop
        short -> an error, since nothing can continue them and retraining would overwrite them;
        no evaluation yet -> None (the run starts again)."""
        recs = self.checked_records()
        evals = [r for r in recs if r["type"] == "eval"]
        if not evals:
            return None
        if evals[-1]["step"] >= steps:
            return folder_result(self.out, self.config)
        raise RunError(f"{self.out}: evaluations up to step {evals[-1]['step']:,} of {steps:,} but no checkpoint.pt "
                       f"to continue from (a run copied without its checkpoint); it is not retrained over its "
                       f"records. Use --restart to move the folder aside and start again, or another --runs-dir.")

    def finished_result(self, steps: int) -> dict | None:
        """The result of a run that is already finished at ``steps`` (its config matches and its
        evaluations reach ``steps``, or it diverged), read without writing anything; None otherwise."""
        old = self.check_existing()
        if old is None:
            return None
        try:
            evals = [r for r in read_records(self.metrics_path, strict=True) if r["type"] == "eval"]
        except DamagedRecords:
            return None
        if old.get("status") == "diverged" or (evals and evals[-1]["step"] >= steps):
            return folder_result(self.out, old)
        return None

    @contextmanager
    def opened(self, steps: int):
        """The folder, made if missing and locked for the run's one writer, for the block's length.
        Yields None, or, where the folder cannot be written (a read-only file system, another
        user's files) but holds the run finished at ``steps``, that run's result (reading it
        writes nothing). A folder made here that is still empty when the block ends (a run that
        failed before writing anything) is removed."""
        made = not self.out.exists()
        self.out.mkdir(parents=True, exist_ok=True)
        OPENED.append(self.out)
        lock, done = FolderLock(self.out), None
        try:
            lock.__enter__()
        except OSError as e:
            if e.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
                done = self.finished_result(steps)
            if not done:
                self._remove_if_empty(made)
                raise
        if done:  # yielded outside the except: the block's own errors do not carry this one
            yield done
            return
        try:
            yield None
        finally:
            try:
                lock.__exit__(None, None, None)
            finally:
                self._remove_if_empty(made)

    def _remove_if_empty(self, made: bool) -> None:
        """The folder, if made by this process and still empty (a run that failed before writing)."""
        try:
            if made and self.out.is_dir() and not any(self.out.iterdir()):
                self.out.rmdir()
        except OSError:
            pass  # another process's folder by now, or one that cannot be removed: left as it is

    def records_to_resume(self) -> list[dict]:
        """The records of a run about to resume from its checkpoint; damaged ones, or another
        run's, refuse the resume."""
        return self.checked_records(", so the run is not resumed")

    def records_behind_checkpoint(self, recs: list[dict]) -> str | None:
        """Records cut back (or deleted) behind a checkpoint that was written after an evaluation
        (checkpoint.json names its step), in words; or None."""
        try:
            ckpt_step = json.loads(self.digest_path.read_text()).get("main_step")
        except (OSError, ValueError, AttributeError):
            ckpt_step = None
        if isinstance(ckpt_step, int) and ckpt_step > 0 and not any(
                r["type"] == "eval" and r["step"] == ckpt_step for r in recs):
            return (f"no evaluation at step {ckpt_step:,}, where checkpoint.json says the run's checkpoint was "
                    f"written after one: records are missing")
        return None

    def checked_records(self, so: str = "", fix: str | None = None) -> list[dict]:
        """The run's records, read strictly and checked against its config.json
        (:func:`~offline_rl_bench.records.run_records_problem`, its steps aside: a finished run
        asked for fewer steps reports what it has). Damaged records, or another run's, are a
        RunError naming the file and line; ``so`` says what is then not done, ``fix`` what to do
        about it (default: --restart, for the commands that train)."""
        given, fix = fix, fix or "Use --restart to move the folder aside and start again."
        try:
            recs = read_records(self.metrics_path, strict=True)
        except DamagedRecords as e:
            raise RunError(f"{e}. The records cannot be trusted{so}. {fix}") from None
        problem = run_records_problem(recs, {**self.config, "steps": None}) or self.records_behind_checkpoint(recs)
        if problem:
            raise RunError(f"{self.metrics_path}: {problem}{so}. {fix}")
        problem = self.folder_problem(recs)  # "policy.npz: ...", "transforms.json: ..." or "folder: ..."
        if problem:
            where = f"{self.out}: {problem.removeprefix('folder: ')}" if problem.startswith("folder: ") else \
                f"{self.out}/{problem}"
            raise RunError(f"{where}{so}" + (f". {given}" if given else ""))
        return recs

    def folder_problem(self, recs: list[dict]) -> str | None:
        """What is wrong with the folder beside its records, or None, named by file (``folder: ``
        for the folder itself): its place (:func:`layout_problem`), its transforms.json (where it
        has records: :func:`read_transforms`) and its kept policy (:meth:`kept_policy_problem`).
        Every command that reads a run (run, sweep, eval, report, export, reproduce) checks it here."""
        problem = layout_problem(self.out, self.config)
        if problem:
            return f"folder: {problem}"
        transforms, problem = read_transforms(self.out)
        if recs and problem:
            return problem
        return self.kept_policy_problem(recs, transforms)

    def kept_policy_problem(self, recs: list[dict], transforms: dict | None = None) -> str | None:
        """What is wrong with the folder's kept policy against this run, as ``"policy.npz: ..."``,
        or None: a file that is not a policy or whose weights are not the ones it was written with
        (:func:`~offline_rl_bench.policyfile.load_policy`), another run's (its identity), one that
        contradicts the records (:func:`~offline_rl_bench.policyfile.records_problem`), or none
        where the run's code keeps one (:func:`~offline_rl_bench.policyfile.missing_problem`, held
        to the folder's own config.json). Every command that reads a run checks it here."""
        path = self.out / POLICY_FILE
        if not path.exists():
            try:
                recorded = loads_config((self.out / "config.json").read_text())
            except (OSError, ValueError):
                recorded = self.config
            return missing_policy_problem(self.out, recorded if isinstance(recorded, dict) else self.config, recs)
        try:
            meta, _ = load_policy(path)
        except RunError as e:
            return f"{POLICY_FILE}: {str(e).removeprefix(f'{path}: ')}"
        problem = self.identity_problem(meta.get("identity"))
        if problem:
            return (f"{POLICY_FILE}: the run's policy {problem}: config.json was edited after the run, or the "
                    f"policy is another run's")
        evals = [r["step"] for r in recs if r.get("type") == "eval"]
        step = meta.get("main_step")
        if isinstance(step, int) and step > 0 and (not evals or step > max(evals)):  # records cut, not the policy
            held = f"end at step {max(evals):,} (their last evaluation)" if evals else \
                ("hold no evaluation" if recs else "are missing or empty")
            return (f"metrics.jsonl: its records {held}, but {POLICY_FILE} was kept at step {step:,}, after an "
                    f"evaluation there: the records were cut short or lost (put them back: git checkout), or the "
                    f"policy is a later one")
        problem = policy_records_problem(meta, self.config, recs)
        if problem:
            return f"{POLICY_FILE}: {problem}"
        trained_with = meta.get("state_normalizer")
        if trained_with is not None and transforms is not None:  # (folder_problem names a damaged transforms.json)
            if transforms["state_normalizer"] != trained_with:
                return (f"{TRANSFORMS_FILE}: its state normaliser is not the one the policy was trained with "
                        f"(recorded in {POLICY_FILE}): the folder was changed")
        return None

    def identity(self) -> dict:
        """What a checkpoint says of the run it belongs to: run id, seed, and a digest of the
        config.json fields a resume must match (so a checkpoint copied from another seed's or
        another setting's folder is refused)."""
        return {"run_id": self.config["run_id"], "seed": self.seed, "config_sha256": self._digest(self.config)}

    @staticmethod
    def _digest(config: dict) -> str:
        fields = {k: config.get(k) for k in MUST_MATCH}
        return hashlib.sha256(json.dumps(fields, sort_keys=True, default=str).encode()).hexdigest()

    def _older_digests(self) -> set[str]:
        """The digests this config had before the hyperparameters of HPARAMS_ADDED existed (each
        later one dropped in turn while it holds its old value), so that a checkpoint written then
        still resumes."""
        out, hp = set(), dict(self.config.get("hparams") or {})
        for k in reversed(list(HPARAMS_ADDED)):
            if k not in hp or hp[k] != HPARAMS_ADDED[k]:
                break
            hp.pop(k)
            out.add(self._digest({**self.config, "hparams": hp}))
        return out

    def identity_problem(self, ident) -> str | None:
        """None when ``ident`` (a checkpoint's or a kept policy's ``identity``) is this run's;
        else what differs, in words."""
        if not isinstance(ident, dict):
            return f"its identity is a {type(ident).__name__}, not a run's"
        mine = self.identity()
        if ident != mine and not (ident.get("config_sha256") in self._older_digests()
                                  and {k: ident.get(k) for k in ("run_id", "seed")} == {k: mine[k] for k in ("run_id", "seed")}):
            what = [k for k in ("run_id", "seed", "config_sha256") if ident.get(k) != mine[k]]
            differ = (f"its {', '.join(what)} differ from this folder's config.json" if what else
                      f"it holds fields a run's identity does not ({', '.join(sorted(set(ident) - set(mine)))})")
            return f"belongs to another run (run {ident.get('run_id')}, seed {ident.get('seed')}; {differ})"
        return None

    def check_identity(self, ckpt: dict) -> None:
        ident = ckpt.get("identity")
        if ident is None:  # checkpoints written before they carried an identity: trusted as before
            return
        problem = self.identity_problem(ident)
        if problem:
            raise RunError(f"{self.ckpt_path}: {problem}, so it is not resumed. Use --restart to move the folder "
                           f"aside and start again.")


def move_aside(out: Path) -> None:
    """--restart: the run folder renamed ``<name>.old-<time>`` (never deleted; ``-2``, ``-3`` ... after
    the time when a folder of that second is there already); its lock is the caller's."""
    stem = f"{out.name}.old-{time.strftime('%Y%m%d-%H%M%S')}"
    aside, k = out.with_name(stem), 1
    while aside.exists():
        k += 1
        aside = out.with_name(f"{stem}-{k}")
    out.rename(aside)
    print(f"--restart: moved {out} aside to {aside}", file=sys.stderr)


class RecordLog:
    """metrics.jsonl (appended, flushed, strict JSON), every record tagged with the run's algo,
    task, seed and id, and copied to the extra loggers."""

    def __init__(self, path: Path, config: dict, sinks):
        self.path = path
        self.f = open(path, "a")
        self.tags = {"algo": config["algo"], "label": config["label"], "task": config["task"], "seed": config["seed"],
                     "run": config["run_id"]}
        self.sinks = sinks

    def write(self, rec: dict) -> None:
        rec = {**rec, **self.tags}
        try:
            self.f.write(dumps(rec) + "\n")
            self.f.flush()
        except OSError as e:
            raise named(e, self.path) from None
        self.sinks.log(rec)

    def close(self) -> None:
        self.f.close()
        self.sinks.close()


class FolderLock:
    """An OS lock (``fcntl.flock``) on ``<run folder>/.lock`` for the whole run. The OS drops it
    when the holder exits, however it exits, so a stale lock from a dead process never blocks.
    A second writer gets a RunError naming the folder and the holder's pid."""

    def __init__(self, folder: Path, what: str = "run folder"):
        self.path = Path(folder) / ".lock"
        self.what = what
        self.f = None

    def __enter__(self):
        for _ in range(10):
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.f = open(self.path, "a+")
            try:
                fcntl.flock(self.f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                self.f.seek(0)
                pid, _, what = (self.f.read().strip() or "unknown").partition(" ")
                self.f.close()
                raise FolderLocked(f"{self.path.parent}: another process (pid {pid}) is writing this "
                                   f"{what or self.what}; nothing was changed. Wait for it to finish, or stop it.") from None
            try:  # the folder may have been moved aside (--restart) between open and lock: lock the new one
                same = os.stat(self.path).st_ino == os.fstat(self.f.fileno()).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            fcntl.flock(self.f, fcntl.LOCK_UN)
            self.f.close()
        try:
            self.f.seek(0)
            self.f.truncate()
            self.f.write(f"{os.getpid()} {self.what}")
            self.f.flush()
        except OSError as e:  # a full disk: the lock is released and its file removed, the error names it
            self.__exit__(None, None, None)
            raise named(e, self.path) from None
        return self

    def __exit__(self, *exc):
        # The file goes with the lock, so a finished folder holds no .lock. Removed while still
        # locked: a process that opened it before then finds it gone once it holds the lock (the
        # inode check in __enter__) and locks a new one. A folder moved aside (--restart) took
        # this file with it: the path then names another file, or none, and is left alone.
        try:
            if os.stat(self.path).st_ino == os.fstat(self.f.fileno()).st_ino:
                self.path.unlink()
        except FileNotFoundError:
            pass
        fcntl.flock(self.f, fcntl.LOCK_UN)
        try:
            self.f.close()
        except OSError:  # the pid it could not write (a full disk) fails again on close: the lock is gone anyway
            pass
        return False
