"""Run records without torch: reading ``metrics.jsonl`` and a finished run folder's result. The
runner writes them; ``bench report``, ``bench run --jobs`` and the tests read them here."""

from __future__ import annotations

import json
import math
from pathlib import Path

from offline_rl_bench.core.config import base_algo, load_presets, parse_override
from offline_rl_bench.data.registry import recorded_task_problem
from offline_rl_bench.envs import episode_limit
from offline_rl_bench.errors import ConfigError
from offline_rl_bench.eval.scores import final_score, normalize, normalized_score


def run_id(task: str, algo: str, label: str | None, seed: int) -> str:
    """A run's id, ``<task>/<algo or label>/seed<k>``, which is also its folder under the runs dir;
    a sweep member's label ``pbrs c=0.3`` gives ``pbrs-c0.3``."""
    folder = label.replace(" ", "-").replace("=", "") if label else algo
    return f"{task}/{folder}/seed{seed}"


def run_folder(runs_dir: str | Path, task: str, algo: str, label: str, seed: int) -> Path:
    """``<runs_dir>/<run id>`` (:func:`run_id`)."""
    return Path(runs_dir) / run_id(task, algo, label, seed)


class DamagedRecords(ValueError):
    """metrics.jsonl holds a line that is not a record, before its last line."""


#: Larger integers than any count or score a run writes (a float64 holds them): a record with
#: one, e.g. a score of 10**400, is damaged, not a result that float() would overflow on.
_INT_LIMIT = 2**63


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and abs(v) < _INT_LIMIT


def _is_number(v) -> bool:
    """A number as records hold it: an int or float, or a non-finite one as records.jsonable
    writes it (None for NaN, "inf" / "-inf")."""
    return _is_int(v) or isinstance(v, float) or v is None or v in ("inf", "-inf")


def _finite(v) -> bool:
    return _is_int(v) or (isinstance(v, float) and math.isfinite(v))


def _no_bare_constants(token: str):
    raise ValueError(f"a bare {token} (records write NaN as null and infinities as \"inf\")")


def _unique_keys(pairs: list) -> dict:
    """A JSON object's pairs as a dict, refusing a key given twice (json keeps the last silently)."""
    out = {}
    for k, v in pairs:
        if k in out:
            raise ValueError(f"the key {k!r} twice")
        out[k] = v
    return out


def loads_config(text: str):
    """A config.json's text parsed as the runner writes it: JSON with no key given twice (a
    ValueError names one)."""
    return json.loads(text, object_pairs_hook=_unique_keys)


def record_problem(rec) -> str | None:
    """Why ``rec`` (one parsed line of metrics.jsonl) is not a run record, or None when it is: an
    object with a string ``type`` and integer ``step`` and ``update`` (not negative); numbers where
    the runner writes numbers; an evaluation's ``returns`` a list of numbers; and no non-finite
    score beside a finite return (what a diverged evaluation records is a non-finite return)."""
    if not isinstance(rec, dict) or not {"type", "step", "update"} <= rec.keys():
        return "is not a run record (type, step, update)"
    if not isinstance(rec["type"], str):
        return f"has a type of {type(rec['type']).__name__} ({rec['type']!r}), not a string"
    for k in ("step", "update"):
        if not _is_int(rec[k]) or rec[k] < 0:
            return f"has {k} {rec[k]!r}, not a whole number of steps"
    if rec["update"] < rec["step"]:  # updates count every gradient step: the main ones and any before them
        return f"has update {rec['update']:,} below its step {rec['step']:,}"
    for k, v in rec.items():  # metrics ("critic/loss") and the evaluation's means are numbers
        if ("/" in k or k.endswith(("_mean", "_std", "_per_s"))) and not _is_number(v):
            return f"has {k} {v!r}, not a number"
    if rec["type"] == "eval":
        for k in ("return_mean", "returns"):  # what every evaluation record holds, and readers use
            if k not in rec:
                return f"is an evaluation without {k}"
        for k in ("returns", "lengths"):
            v = rec.get(k)
            if v is not None and not (isinstance(v, list) and all(_is_number(x) for x in v)):
                return f"has {k} that is not a list of numbers"
        if not rec["returns"]:
            return "is an evaluation of no episodes (returns is empty)"
        digest = rec.get("policy_sha256")
        if digest is not None and not (isinstance(digest, str) and len(digest) == 64
                                       and all(c in "0123456789abcdef" for c in digest)):
            return f"has policy_sha256 {digest!r}, not a sha256 in hex"
        if rec.get("lengths") is not None and len(rec["lengths"]) != len(rec["returns"]):
            return f"has {len(rec['lengths'])} episode lengths for {len(rec['returns'])} returns"
        if _finite(rec["return_mean"]) and all(_finite(x) for x in rec["returns"]):
            mean = math.fsum(rec["returns"]) / len(rec["returns"])
            if abs(mean - rec["return_mean"]) > 1e-6 * max(1.0, abs(mean)):
                return f"has return_mean {rec['return_mean']!r}, not the mean of its returns ({mean!r})"
            std = math.sqrt(math.fsum((x - mean) ** 2 for x in rec["returns"]) / len(rec["returns"]))
            if "return_std" in rec and not (_finite(rec["return_std"])
                                            and abs(std - rec["return_std"]) <= 1e-6 * max(1.0, std)):
                return f"has return_std {rec['return_std']!r}, not the std of its returns ({std!r})"
        if _finite(rec.get("return_mean")):
            for k in ("score_mean", "score_own_mean"):
                if k in rec and rec[k] is not None and not _finite(rec[k]):
                    return f"has {k} {rec[k]!r} beside a finite return_mean {rec['return_mean']!r}"
    return None


#: The fields of config.json that commands read, and the types the runner writes them with
#: (None allowed where marked): a config.json with another type in one is damaged.
_CONFIG_TYPES = {"algo": str, "task": str, "run_id": str, "env_id": str, "hparams": dict, "label": (str, None),
                 "preset": (str, None), "status": (str, None), "dataset": (dict, None), "dataset_kind": (str, None),
                 "machine": (dict, None), "code": (dict, None), "made_by": (list, None), "versions": (dict, None),
                 "precision": (str, None), "checkpoint_digest": (bool, None), "run_uid": (str, None),
                 "hparam_sources": (dict, None)}
_CONFIG_COUNTS = ("seed", "steps", "eval_episodes", "eval_every")


def config_problem(config) -> str | None:
    """Why ``config`` (a parsed config.json) is not one the runner writes, or None: an object whose
    fields that commands read have the runner's types (strings, objects, whole numbers of steps
    and seeds, a pair of finite reference returns). Fields it does not know are left alone."""
    if not isinstance(config, dict):
        return f"holds a {type(config).__name__}, not an object"
    for k, kinds in _CONFIG_TYPES.items():
        kinds = kinds if isinstance(kinds, tuple) else (kinds,)
        if k in config and not any(config[k] is None if t is None else isinstance(config[k], t) for t in kinds):
            return f"{k} is {config[k]!r}, not {' or '.join('null' if t is None else t.__name__ for t in kinds)}"
    for k in _CONFIG_COUNTS:
        if k in config and not (_is_int(config[k]) and config[k] >= 0):
            return f"{k} is {config[k]!r}, not a whole number"
    for k in ("obs_dim", "act_dim"):
        v = (config.get("dataset") or {}).get(k)
        if v is not None and not (_is_int(v) and v > 0):
            return f"dataset.{k} is {v!r}, not a positive whole number"
    own = config.get("own_reference_returns")
    if own is not None and _own_references(config) is None:
        return f"own_reference_returns is {own!r}, not a pair of two different finite returns"
    bad = [k for k, v in (config.get("hparam_sources") or {}).items() if not isinstance(v, str)]
    if bad:
        return f"hparam_sources.{bad[0]} is {config['hparam_sources'][bad[0]]!r}, not the name of a source"
    why = _fields_problem("machine", config.get("machine"), _MACHINE_TYPES) or \
        _fields_problem("code", config.get("code"), _CODE_TYPES)
    if why:
        return why
    for i, stretch in enumerate(config.get("made_by") or []):  # the machine and code of each stretch of updates
        where = f"made_by[{i}]"
        if not isinstance(stretch, dict):
            return f"{where} is {stretch!r}, not an object"
        why = (_fields_problem(f"{where}.machine", stretch.get("machine"), _MACHINE_TYPES)
               or _fields_problem(f"{where}.code", stretch.get("code"), _CODE_TYPES))
        if why:
            return why
        start = stretch.get("from_update")
        if start is not None and not (_is_int(start) and start >= 0):
            return f"{where}.from_update is {start!r}, not a whole number"
        versions = stretch.get("versions")
        if versions is not None and not (isinstance(versions, dict) and
                                         all(isinstance(k, str) and isinstance(v, (str, type(None))) for k, v in versions.items())):
            return f"{where}.versions is {versions!r}, not an object of package names and versions"
    ds = config.get("dataset") or {}
    for mine, theirs in (("dataset_kind", "kind"), ("dataset_sha256", "sha256")):
        if config.get(mine) is not None and ds.get(theirs) is not None and config[mine] != ds[theirs]:
            return f"{mine} is {config[mine]!r}, but dataset.{theirs} is {ds[theirs]!r}"
    label, algo, hp = config.get("label"), config.get("algo"), config.get("hparams")
    if isinstance(label, str) and label and isinstance(algo, str) and label != algo:
        head, _, swept = label.partition(" ")  # a sweep member's: "pbrs c=0.3"
        if head != algo or "=" not in swept:
            return f"label is {label!r}: neither its algo {algo!r} nor a sweep member's ('{algo} key=value')"
        key, value = parse_override(swept)
        if isinstance(hp, dict) and (key not in hp or hp[key] != value):
            return (f"label is {label!r}, but its hparams have {key} = {hp.get(key, 'no such field')!r}: the label "
                    f"or the hyperparameters were edited")
    if all(isinstance(config.get(k), str) for k in ("run_id", "task", "algo")) and _is_int(config.get("seed")):
        want = run_id(config["task"], config["algo"], config.get("label"), config["seed"])
        if config["run_id"] != want:
            return (f"run_id is {config['run_id']!r}, not {want!r} (its task, algo or label and seed): "
                    f"a field was edited")
    why = recorded_task_problem(config) or _preset_problem(config)
    if why:
        return why
    return None


def _preset_problem(config: dict) -> str | None:
    """Where config.json's ``preset`` contradicts the sources of its hyperparameters (the preset
    is not in the identity digest; the hyperparameters it set are): a source naming another
    preset, or one of the preset's departures for this algorithm (``algorithms/presets.toml``)
    taken from a layer below the preset, as if the preset had not been applied."""
    preset, sources, algo = config.get("preset"), config.get("hparam_sources"), config.get("algo")
    if not isinstance(sources, dict) or not isinstance(algo, str):
        return None
    named = sorted({v.removeprefix("preset ") for v in sources.values()
                    if isinstance(v, str) and v.startswith("preset ")} - {preset})
    if named:
        return (f"preset is {preset!r}, but hparam_sources name preset {named[0]!r}: the preset or the sources "
                f"were edited")
    if not isinstance(preset, str) or preset == "":  # "": a run of the Python API, given no preset
        return None
    presets = load_presets()
    if preset not in presets:
        return f"preset is {preset!r}, not a preset of algorithms/presets.toml ({', '.join(presets)})"
    budget = presets.get(preset, {}).get("overrides", {}).get(base_algo(algo), {})
    for key in sorted(budget):
        src = sources.get(key)
        if isinstance(src, str) and (src.endswith("[defaults]") or " [tasks." in src):
            return (f"preset is {preset!r}, which sets {algo}'s {key}, but hparam_sources say {key} came from "
                    f"{src!r}: the run was not made under that preset (the preset was edited)")
    return None


def _own_references(config: dict) -> list | None:
    """The run's own reference returns (random, expert) when config.json holds a usable pair: two
    different finite returns; else None."""
    own = config.get("own_reference_returns")
    ok = isinstance(own, list) and len(own) == 2 and all(_finite(x) for x in own) and own[0] != own[1]
    return own if ok else None


#: The fields of a machine record (stack.cpu) and a code record (stack.code_version).
_MACHINE_TYPES = {"model": (str, None), "arch": (str, None), "flags": (list, None), "torch_capability": (str, None)}
_CODE_TYPES = {"commit": (str, None), "dirty": (bool, None), "package_version": (str, None),
               "tree_sha256": (str, None), "dirty_files": (list, None)}


def _fields_problem(where: str, d, kinds: dict) -> str | None:
    if d is None:
        return None
    if not isinstance(d, dict):
        return f"{where} is {d!r}, not an object"
    for k, allowed in kinds.items():
        v = d.get(k)
        if not any(v is None if t is None else isinstance(v, t) for t in allowed):
            return f"{where}.{k} is {v!r}, not {' or '.join('null' if t is None else t.__name__ for t in allowed)}"
        if isinstance(v, list) and not all(isinstance(x, str) for x in v):
            return f"{where}.{k} is {v!r}, not a list of strings"
    return None


def foreign_records(recs: list[dict], config: dict) -> str | None:
    """Where records tagged with another run (the runner tags each with its run id and seed) sit in
    ``recs``: the first such record in words, or None when every record is this run's."""
    for i, r in enumerate(recs):
        for tag, mine in (("run", config.get("run_id")), ("seed", config.get("seed")), ("algo", config.get("algo")),
                          ("task", config.get("task"))):
            if tag in r and mine is not None and r[tag] != mine:
                return (f"record {i + 1} (step {r['step']:,}) is tagged {tag} {r[tag]!r}, not this run's {mine!r}: "
                        f"the records of another run")
    return None


def records_config_problem(recs: list[dict], config: dict) -> str | None:
    """Where a run's records contradict its config.json, or None: an evaluation past the run's
    steps or of another number of episodes than it evaluates, or a missing evaluation (the runner
    evaluates at every multiple of eval_every and at the last step)."""
    evals = [r for r in recs if r["type"] == "eval"]
    steps, n, every = config.get("steps"), config.get("eval_episodes"), config.get("eval_every")
    for r in evals:
        if _is_int(steps) and r["step"] > steps:
            return f"an evaluation at step {r['step']:,}, past the run's {steps:,} steps"
        if _is_int(n) and len(r["returns"]) != n:
            return f"the evaluation at step {r['step']:,} has {len(r['returns'])} episodes, not the run's {n}"
    env, own = config.get("env_id"), _own_references(config)  # (config_problem names a malformed pair)
    limit = episode_limit(env) if isinstance(env, str) and any(r.get("lengths") for r in evals) else None
    for r in evals:  # an episode lasts at least one step and at most the env's time limit
        for x in r.get("lengths") or []:
            if not (_is_int(x) and 1 <= x <= (limit or x)):
                return (f"the evaluation at step {r['step']:,} has an episode of length {x!r}, not a whole number "
                        f"of steps from 1 to {env}'s limit of {limit or 'no'} steps")
    for r in evals:  # the scores are the run's returns normalised with its env's (and its own) reference returns
        if not _finite(r["return_mean"]):
            continue  # a diverged evaluation: its scores are not finite either
        for key, what, want in (
                ("score_mean", "D4RL score", normalized_score(env, [float(r["return_mean"])]) if isinstance(env, str) else None),
                ("score_own_mean", "score by the run's own references",
                 normalize([float(r["return_mean"])], *own) if own else None)):
            if want is None:
                continue
            want = float(want[0])
            if not _finite(r.get(key)):
                return (f"the evaluation at step {r['step']:,} has {key} {r.get(key)!r} beside a finite return "
                        f"(its {what} is {want!r})")
            if abs(want - r[key]) > 1e-6 * max(1.0, abs(want)):
                return (f"the evaluation at step {r['step']:,} has {key} {r[key]!r}, not its return's {what} "
                        f"({want!r})")
    named = [r["step"] for r in evals if r.get("policy_sha256") is not None]
    if named:  # the code that names an evaluation's weights names them all from its first (a run begun by
        # older code and resumed by this one has them from the resume on)
        bare = next((r["step"] for r in evals if r["step"] > named[0] and r.get("policy_sha256") is None), None)
        if bare is not None:
            return (f"the evaluation at step {bare:,} has no policy_sha256, though the run's evaluation at step "
                    f"{named[0]:,} has one (its code names the weights of every evaluation): a field was removed")
    if _is_int(every) and every > 0 and evals:
        have = {r["step"] for r in evals}
        missing = sorted(set(range(every, evals[-1]["step"] + 1, every)) - have)
        if missing:
            return f"no evaluation at step {missing[0]:,}, where the run evaluates (every {every:,} steps)"
    return None


def run_records_problem(recs: list[dict], config: dict) -> str | None:
    """What is wrong with a run's records against its config.json, or None: another run's records
    (:func:`foreign_records`) or records that contradict the config (:func:`records_config_problem`).
    Every command that reads a run's records checks them here."""
    return foreign_records(recs, config) or records_config_problem(recs, config)


def read_records(path: Path, strict: bool = False) -> list[dict]:
    """The records of a ``metrics.jsonl``; every command reads them here. A torn *last* line (what
    a crash mid-write leaves) is dropped. A bad line before the end (not JSON, not UTF-8, or not a
    record by :func:`record_problem`: a wrong type in a field, a non-finite score beside a finite
    return), or an evaluation whose step is not after the one before it (a duplicate, or out of
    order), is damage: with ``strict`` it raises :class:`DamagedRecords` naming the file and line;
    otherwise reading stops there."""
    if not path.exists():
        return []
    try:
        raw = path.read_bytes().split(b"\n")
    except OSError as e:  # a directory in its place, unreadable
        if strict:
            raise DamagedRecords(f"{path}: cannot be read ({e.strerror or e})") from None
        return []
    out = []
    last_eval = None
    for i, data in enumerate(raw):
        try:
            line = data.decode("utf-8").strip()
        except UnicodeDecodeError as e:
            line, why = None, f"is not UTF-8 text (byte {e.start})"
        else:
            why = None
        if line == "":
            continue
        rec = None
        if line is not None:
            try:
                rec = json.loads(line, parse_constant=_no_bare_constants, object_pairs_hook=_unique_keys)
            except json.JSONDecodeError:
                why = "is not valid JSON"
            except ValueError as e:  # NaN, Infinity: JSON has no such tokens, and dumps() never writes them
                why = f"holds {e}"
            else:
                why = record_problem(rec)
        if why is None and rec["type"] == "eval":
            if last_eval is not None and not rec["step"] > last_eval:
                if strict:  # appended twice, or out of order: a report would count it again
                    raise DamagedRecords(f"{path}: line {i + 1} is an evaluation at step {rec['step']:,} after one at "
                                         f"step {last_eval:,} (a duplicate or out of order)")
                break
            last_eval = rec["step"]
        if why is None:
            out.append(rec)
            continue
        if i == len(raw) - 1 and (rec is None or line is None):
            break  # a torn final line: cut short before its newline (a complete line ends with one)
        if strict:
            shown = repr(line[:80]) if line is not None else repr(data[:80])
            raise DamagedRecords(f"{path}: line {i + 1} {why}: {shown}")
        break
    return out


def jsonable(v):
    """A value JSON can hold strictly: non-finite floats become None (NaN) or "inf"/"-inf"."""
    if isinstance(v, float) and not math.isfinite(v):
        return None if math.isnan(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, dict):
        return {k: jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [jsonable(x) for x in v]
    return v


def dumps(rec: dict) -> str:
    """One strict JSON line (no bare NaN or Infinity tokens)."""
    return json.dumps(jsonable(rec), allow_nan=False)


def folder_result(out: Path, config: dict | None = None) -> dict:
    """The summary row of one run folder: final score (mean of the last 10 evaluations), return,
    own-reference score, steps evaluated."""
    config = config if config is not None else loads_config((Path(out) / "config.json").read_text())
    recs = read_records(Path(out) / "metrics.jsonl")
    evals = [r for r in recs if r.get("type") == "eval"]
    # normalised when the env has reference scores (a diverged evaluation stores null scores)
    score_key = "score_mean" if any(e.get("score_mean") is not None for e in evals) else "return_mean"
    status = config.get("status") or ("diverged" if any(r.get("type") == "status" and r.get("status") == "diverged"
                                                        for r in recs) else "")
    return {
        "status": status or "ok",
        "algo": config.get("label") or config["algo"], "task": config["task"], "seed": config["seed"],
        "steps": evals[-1]["step"] if evals else 0,
        "final_score": final_score([e[score_key] for e in evals]) if evals else float("nan"),
        "final_return": final_score([e["return_mean"] for e in evals]) if evals else float("nan"),
        "normalized": score_key == "score_mean",
        "final_score_own": final_score([e["score_own_mean"] for e in evals])
        if evals and "score_own_mean" in evals[-1] else None,
        "kind": config.get("dataset_kind", ""),
        "out": str(out),
    }


#: What each ``--precision`` computes in which type; recorded in config.json as
#: ``precision_detail``; a folder whose config.json has none was made before the field existed
#: (:func:`recorded_precision`). A run resumes or counts as done only under the same detail.
PRECISIONS = {
    "fp32": "float32 throughout",
    "bf16": "bfloat16 autocast over the forward pass for the hidden layers, the backward pass in the forward's "
            "types; float32 for output layers, losses, log-densities, log-sum-exp, Adam and the TD term (Bellman "
            "targets and Q-values of dataset actions, and their gradient)",
}  # the text is the scheme's name, compared on resume: keep it as it is while the scheme stays
#    (docs/precision-and-compile.md, What bf16 computes in bf16, lists what stays bf16: PBRS's shift b(s), MOPO's model rollouts)
#: The bf16 of runs made before the TD term moved to float32 (their config.json has no detail).
BF16_EVERYWHERE = "bfloat16 autocast for every hidden layer, the TD term's included (before precision_detail was recorded)"
#: The name bf16 runs recorded from the TD term's move to float32 until autocast left the backward
#: pass (commit e20fffa, 2026-12-15). Compiled runs ran :data:`PRECISIONS` ``bf16`` under it (a
#: compiled network's backward graph keeps its forward's types; its bias was added before rounding,
#: an ulp apart); eager ones ran :data:`BF16_TD_BACKWARD_IN_BF16`. Which a folder was is read from
#: its config.json's ``compile``, which records what was asked: a run that asked for --compile and
#: fell back to eager (no C++ compiler, a failed compile), or an eager run resumed with --compile,
#: is taken for compiled. Its log says so ("running eager", "continuing eager"); --restart it.
BF16_NAME_BEFORE = ("bfloat16 autocast for the hidden layers; float32 for output layers, losses, log-densities, "
                    "log-sum-exp, Adam and the TD term (Bellman targets and Q-values of dataset actions)")
BF16_TD_BACKWARD_IN_BF16 = (BF16_NAME_BEFORE + " in the forward pass; every backward matmul in bf16, the TD term's "
                            "included (eager runs while autocast wrapped the backward pass, before commit e20fffa)")


def check_precision(name: str) -> None:
    """Refuse a ``--precision`` that is not one of :data:`PRECISIONS`."""
    if name not in PRECISIONS:
        raise ConfigError(f"--precision {name}: choose {' or '.join(PRECISIONS)}")


def recorded_precision(config: dict) -> dict:
    """``config`` with its ``precision_detail`` as the scheme it ran: filled in for folders made
    before the field (fp32 meant what it means now; bf16 ran the TD term in bf16 too), and the
    name :data:`BF16_NAME_BEFORE` read as what it meant with and without ``--compile``."""
    detail = config.get("precision_detail")
    if detail == BF16_NAME_BEFORE:
        return {**config, "precision_detail": PRECISIONS["bf16"] if config.get("compile") else BF16_TD_BACKWARD_IN_BF16}
    if detail is not None:
        return config
    prec = config.get("precision", "fp32")
    return {**config, "precision_detail": PRECISIONS["fp32"] if prec == "fp32" else BF16_EVERYWHERE}


#: Hyperparameters added to a config after runs were recorded without them, with the value that
#: does what those runs did: a folder without the field is read as having that value (so it
#: resumes, and a sweep counts it done), and a run asking for another value differs from it.
HPARAMS_ADDED = {"behavior_model": "gaussian", "bc_warmup_until": "steps"}


def recorded_hparams(hparams: dict, like: dict) -> dict:
    """A folder's recorded ``hparams`` with the fields of :data:`HPARAMS_ADDED` that ``like`` (the
    run asked for) has and it lacks filled in."""
    return {**{k: v for k, v in HPARAMS_ADDED.items() if k in like and k not in hparams}, **hparams}


def config_differences(old: dict, new: dict, keys) -> list[str]:
    """What differs between a run folder's config.json (``old``) and the run asked for (``new``),
    for the error messages of ``bench run`` and ``bench sweep``: each key with both values, and
    ``hparams`` field by field (``alpha (2.5 there, 3.0 here)``)."""
    out = []
    for k in keys:
        if k == "hparams":
            nh = new.get("hparams") or {}
            oh = recorded_hparams(old.get("hparams") or {}, nh)
            out += [f"{h} ({oh.get(h)!r} there, {nh.get(h)!r} here)" for h in sorted(set(oh) | set(nh))
                    if oh.get(h) != nh.get(h)]
        elif old.get(k) != new.get(k):
            out.append(f"{k} ({old.get(k)!r} there, {new.get(k)!r} here)")
    return out
