"""A run's kept policy: ``policy.npz`` in its folder, the actor's weights only.

Written by the runner beside every checkpoint (so a finished run's file is its final policy) and
committed with the run's records, so that any committed result can be evaluated again after its
checkpoint.pt is gone (``bench eval``). The file is a plain NumPy ``.npz`` archive of float
arrays named as in the agent's ``state_dict`` (``actor.*``) plus one string array ``__meta__``
(JSON): it loads with ``numpy.load(allow_pickle=False)``, which runs no code, and needs neither
torch nor this package to read. ``__meta__`` names the run (``identity``: the run id, seed and
config digest a checkpoint carries, checked against the folder's config.json), the step it was
written at, and the sha256 of the weights (:func:`weights_digest`), checked on every load.
"""

from __future__ import annotations

import hashlib
import json
import math
import zipfile
from pathlib import Path

import numpy as np

from offline_rl_bench.errors import RunError
from offline_rl_bench.fsutil import _replace_or_clean

FILENAME = "policy.npz"
FORMAT = "offline-rl-bench policy 1"
#: The agent's parts a policy needs: every algorithm's ``policy()`` reads ``self.actor`` only.
PREFIX = "actor."


def weights_digest(arrays: dict[str, np.ndarray]) -> str:
    """sha256 over each array's name, dtype, shape and bytes (little-endian, C order), in name order."""
    h = hashlib.sha256()
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(json.dumps([k, a.dtype.str, list(a.shape)]).encode())
        h.update(a.astype(a.dtype.newbyteorder("<"), copy=False).tobytes())
    return h.hexdigest()


def actor_arrays(agent) -> dict[str, np.ndarray]:
    """The actor's entries of ``agent.state_dict()`` as NumPy arrays (on the host)."""
    out = {k: v.detach().cpu().numpy() for k, v in agent.state_dict().items() if k.startswith(PREFIX)}
    if not out:
        raise RunError(f"{type(agent).__name__}: no '{PREFIX}*' weights to keep as its policy")
    return out


def save_policy(agent, path: Path, identity: dict, main_step: int, extra: dict | None = None) -> dict:
    """Write ``agent``'s actor to ``path`` atomically (a complete file or the previous one);
    returns the file's meta."""
    arrays = actor_arrays(agent)
    meta = {"format": FORMAT, "identity": identity, "main_step": int(main_step), "update": int(agent.num_updates),
            "algo": getattr(agent, "name", ""), "obs_dim": int(agent.obs_dim), "act_dim": int(agent.act_dim),
            "weights_sha256": weights_digest(arrays), **(extra or {})}

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            np.savez(f, __meta__=np.array(json.dumps(meta, sort_keys=True)), **arrays)

    try:
        _replace_or_clean(path.with_name(path.name + ".tmp"), path, write)
    except OSError as e:
        raise RunError(f"{path}: could not be written ({e.strerror or e}); the previous file, if any, is kept") from None
    return meta


def meta_problem(meta: dict) -> str | None:
    """What is wrong with the types of a policy file's ``__meta__`` (None when nothing is)."""
    def count(v) -> bool:
        return isinstance(v, int) and not isinstance(v, bool) and v >= 0

    if not isinstance(meta.get("identity"), dict):
        return "identity is not an object"
    for key in ("main_step", "update", "obs_dim", "act_dim"):
        if key in meta and not count(meta[key]):
            return f"{key} is {meta[key]!r}, not a count"
    if not count(meta.get("main_step")):
        return "no main_step"
    if not isinstance(meta.get("weights_sha256"), str):
        return "no weights_sha256"
    if meta.get("state_normalizer") is not None and not isinstance(meta["state_normalizer"], dict):
        return "state_normalizer is not an object"
    return None


def load_policy(path: Path) -> tuple[dict, dict[str, np.ndarray]]:
    """(meta, arrays) of a kept policy, with its weights checked against the digest it records.
    A file that is missing, not such an archive, holds objects (pickles) or damaged weights raises a
    :class:`RunError` that names it and says what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise RunError(f"{path}: no kept policy here (runs write {FILENAME} at each checkpoint since it was added)")
    if not zipfile.is_zipfile(path):
        raise RunError(f"{path}: not a policy file (it is not the .npz archive the runner writes)")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except ValueError as e:  # an object array: it would need pickle, which is never allowed
        raise RunError(f"{path}: refused: it holds objects other than arrays ({e})") from None
    except (OSError, zipfile.BadZipFile, EOFError, KeyError) as e:
        raise RunError(f"{path}: cannot be read (damaged or cut short?): {type(e).__name__}: {e}") from None
    try:
        meta = json.loads(str(data.pop("__meta__")))
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise ValueError(f"format {meta.get('format') if isinstance(meta, dict) else meta!r}, not {FORMAT!r}")
    except (KeyError, ValueError) as e:
        raise RunError(f"{path}: not a policy file of this suite ({e})") from None
    bad = [k for k, a in data.items() if not k.startswith(PREFIX) or not isinstance(a, np.ndarray)]
    if bad:  # a member that is not an .npy array comes back from np.load as raw bytes
        raise RunError(f"{path}: holds entries a policy does not ({', '.join(bad[:3])})")
    bad = [f"{k} ({a.dtype.str})" for k, a in data.items() if a.dtype != np.dtype("<f4")]
    if bad:  # save_policy writes the actor's weights as little-endian float32
        raise RunError(f"{path}: holds weights that are not little-endian float32, as a policy is written "
                       f"({', '.join(bad[:3])})")
    problem = meta_problem(meta)
    if problem:
        raise RunError(f"{path}: its __meta__ is damaged ({problem})")
    bad = [k for k, a in data.items() if a.dtype.kind == "f" and not np.isfinite(a).all()]
    if bad:
        raise RunError(f"{path}: its weights are not finite ({', '.join(bad[:3])} hold NaN or infinity): "
                       f"no policy to evaluate")
    digest = weights_digest(data)
    if digest != meta.get("weights_sha256"):
        raise RunError(f"{path}: its weights are not the ones it was written with (sha256 {digest[:12]}..., "
                       f"recorded {str(meta.get('weights_sha256'))[:12]}...): the file is damaged or was changed")
    return meta, data


def missing_problem(folder: Path, config: dict, recs: list[dict]) -> str | None:
    """Where a run folder should hold a kept policy and does not, or None. The code that records
    itself in config.json (``code``, and each stretch's in ``made_by``) keeps a policy at every
    evaluation (both came in one version), and names its weights in each evaluation record
    (``policy_sha256``), so such a run with an evaluation and no policy.npz has lost the file that
    lets its results be evaluated again. A run made before policies were kept (none of these) is
    not held to it; the report's notes count those runs."""
    if (Path(folder) / FILENAME).exists() or not any(r.get("type") == "eval" for r in recs):
        return None
    stretches = config.get("made_by") if isinstance(config.get("made_by"), list) else []
    if (config.get("code") is None and not any(isinstance(s, dict) and s.get("code") for s in stretches)
            and not any(r.get("policy_sha256") for r in recs)):  # no sign of the code that keeps policies
        return None
    return (f"{FILENAME}: missing, though the code that made the run (its config.json's code, or its "
            f"records' policy_sha256) keeps its policy at every evaluation: the file was deleted, so the run cannot be evaluated again; put it back (git "
            f"checkout) or train the run again")


def records_problem(meta: dict, config: dict, recs: list[dict]) -> str | None:
    """Where a kept policy's ``__meta__`` (checked by :func:`load_policy`) contradicts its run's
    config.json and records, or None. The runner keeps a policy at every checkpoint: at each
    evaluation (the evaluation's step and update count) and, in a pretraining phase, at step 0. So
    the policy's step must be an evaluation's, with that evaluation's update count, or 0 in a run
    that pretrains (with no more updates than its pretraining has); a finished run's policy is
    its final one; and its state and action sizes and env are config.json's."""
    dataset = config.get("dataset") or {}
    for key, mine in (("obs_dim", dataset.get("obs_dim")), ("act_dim", dataset.get("act_dim")),
                      ("env_id", config.get("env_id"))):  # (its algo is the agent's class: pbrs for pbrs+cql)
        if meta.get(key) is not None and mine is not None and meta[key] != mine:
            return f"its {key} is {meta[key]!r}, not this run's {mine!r} (config.json): the file or the folder was changed"
    evals = {r["step"]: r for r in recs if r.get("type") == "eval"}
    step, update = meta["main_step"], meta.get("update")
    pretrain = (config.get("hparams") or {}).get("pretrain_steps") or 0
    if step == 0:
        if not (isinstance(pretrain, int) and pretrain > 0):
            return ("it says it was written at step 0, but the run has no pretraining phase (its policy is kept at "
                    "each evaluation): the file was changed")
        if update is not None and update > pretrain:
            return (f"it says it was written at step 0 after {update:,} updates, more than the run's {pretrain:,} "
                    f"pretraining updates: the file was changed")
    elif step not in evals:
        return (f"it says it was written at step {step:,}, where the run has no evaluation (a policy is kept at "
                f"each evaluation): the file was changed")
    elif update is not None and evals[step].get("update") != update:
        return (f"it says it was written after {update:,} updates, but the evaluation at step {step:,} was after "
                f"{evals[step].get('update')!r}: the file was changed")
    elif evals[step].get("policy_sha256") not in (None, meta["weights_sha256"]):
        return (f"its weights (sha256 {meta['weights_sha256'][:12]}...) are not the ones evaluated at step {step:,} "
                f"(the evaluation's record says {str(evals[step]['policy_sha256'])[:12]}...): a policy of another step "
                f"or run was put back, its meta relabelled")
    last = max(evals, default=None)
    steps = config.get("steps")
    if (last is not None and isinstance(steps, int) and last >= steps and step != last
            and isinstance(evals[last].get("return_mean"), int | float) and math.isfinite(evals[last]["return_mean"])):
        return (f"it is the policy of step {step:,}, but the run finished at step {last:,}: it is not the run's "
                f"final policy (an older file was put back)")
    return None


def load_into(agent, arrays: dict[str, np.ndarray], path: Path) -> None:
    """Load a kept policy's weights into ``agent``'s actor (the rest of the agent stays as built)."""
    import torch

    mine = {k: v for k, v in agent.state_dict().items() if k.startswith(PREFIX)}
    if set(mine) != set(arrays) or any(tuple(mine[k].shape) != arrays[k].shape for k in mine):
        raise RunError(f"{path}: its weights do not fit this run's {type(agent).__name__} actor "
                       f"(names or shapes differ from config.json's hyperparameters)")
    agent.load_state_dict({k: torch.as_tensor(arrays[k]) for k in arrays}, strict=False)
