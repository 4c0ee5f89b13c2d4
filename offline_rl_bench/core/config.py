"""Hyperparameters as data: one config dataclass per algorithm (a docstring per field, in
``metadata['doc']``), with values read from ``algorithms/<algo>.toml``.

Resolution order, later wins:
1. ``[defaults]`` of ``algorithms/<algo>.toml`` (the paper's settings, cited there);
2. every ``[tasks."<pattern>"]`` table whose pattern matches the task id (``fnmatch``: an exact
   id such as ``"hopper-medium-v2"`` or a glob such as ``"*-expert-v2"``), in file order. A
   replica (``hopper-medium-replica``) also matches the patterns of the D4RL task it is made
   to stand for (``hopper-medium-v2``), so per-task settings from the sources apply to it;
3. the preset's budget overrides for this algorithm (``[<preset>.overrides.<algo>]`` in
   ``algorithms/presets.toml``; only the short presets have any);
4. for a variant ``<algo>+<name>``, the ``[variants.<name>]`` table (its ``label`` and
   ``follows`` describe it), over the preset: a preset shortens a method, never changes it;
5. command-line overrides, ``--set key=value`` (the value is a TOML literal).

Every field must be given by the TOML file: there are no hidden code defaults.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path

from offline_rl_bench.errors import ConfigError
from offline_rl_bench.paths import ALGORITHMS_DIR, ROOT


def doc(text: str, **kw):
    """A dataclass field with its documentation attached."""
    return field(metadata={"doc": text}, **kw)


@dataclass
class CommonConfig:
    hidden: list[int] = doc("Hidden layer sizes of every actor and critic MLP.")
    batch_size: int = doc("Minibatch size.")
    normalize_states: bool = doc("Standardise observations with the dataset's mean and std.")
    reward_transform: str = doc("none | affine (scale * r + shift) | return_range (IQL's 1000 / return spread).")
    reward_scale: float = doc("Scale for reward_transform = affine.")
    reward_shift: float = doc("Shift for reward_transform = affine.")
    pretrain_steps: int = doc("Updates of the extra models before the main phase (0: none).")


def algo_toml(algo: str) -> Path:
    """The hyperparameter file of ``algo`` (of its base algorithm, for a variant ``algo+name``)."""
    return ALGORITHMS_DIR / f"{algo.partition('+')[0]}.toml"


#: Keys of a ``[variants.<name>]`` table that describe the variant rather than set a field.
VARIANT_META = ("label", "follows")


def algo_variants(algo: str) -> dict[str, dict]:
    """The ``[variants]`` tables of ``algorithms/<algo>.toml`` (name -> table), {} if it has none."""
    try:
        with open(algo_toml(algo), "rb") as f:
            return tomllib.load(f).get("variants", {})
    except (FileNotFoundError, tomllib.TOMLDecodeError):
        return {}  # resolve() names the file and the problem


def parse_override(text: str) -> tuple[str, object]:
    """``key=value`` with value a TOML literal (``1e-4``, ``[256, 256]``, ``true``); a bare
    word is taken as a string."""
    if "=" not in text:
        raise ConfigError(f"--set '{text}': expected key=value")
    key, raw = text.split("=", 1)
    key, raw = key.strip(), raw.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key, value


def coerce_field(cls, name: str, value, source: str):
    """``value`` as field ``name`` of ``cls`` takes it (an int for a float field), or a ConfigError
    naming ``source``."""
    hint = typing.get_type_hints(cls)[name]
    origin = typing.get_origin(hint) or hint
    ok = True
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    elif origin is list:
        ok = isinstance(value, list)
    elif hint in (int, str, bool):
        ok = isinstance(value, hint) and not (hint is int and isinstance(value, bool))
    elif hint is float:
        ok = isinstance(value, float)
    if not ok:
        raise ConfigError(f"{source}: field '{name}' must be {getattr(hint, '__name__', hint)}, got {value!r}")
    return value


def match_ids(task_id: str) -> list[str]:
    """The ids a task's per-task tables are matched against: itself, and for a replica the D4RL
    -v2 task it replicates (``hopper-medium-replica`` -> ``hopper-medium-v2``)."""
    if task_id.endswith("-replica"):
        return [task_id, task_id.removesuffix("-replica") + "-v2"]
    return [task_id]


def _shown_path(path: Path) -> str:
    """A hyperparameter file as config.json's ``hparam_sources`` names it: the suite's own
    (``algorithms/cql.toml``) relative to the checkout, so that records made from two checkouts
    read the same; any other file by its full path."""
    try:
        return Path(path).resolve().relative_to(ROOT).as_posix()
    except ValueError:
        return str(path)


#: ``<algo>+<variant>`` names a variant of an algorithm: its ``[variants.<variant>]`` table in
#: ``algorithms/<algo>.toml`` (settings, a ``label`` and the sentence of its source it ``follows``)
#: applied over the algorithm's defaults. Its runs are their own column (``pbrs+cql``).
VARIANT_SEP = "+"


def split_variant(name: str) -> tuple[str, str | None]:
    """``"pbrs+cql"`` -> ``("pbrs", "cql")``; ``"pbrs"`` -> ``("pbrs", None)``."""
    base, sep, variant = name.partition(VARIANT_SEP)
    return base, (variant if sep else None)


def base_algo(name: str) -> str:
    return split_variant(name)[0]


def preset_layers(preset: str, overrides: dict | None) -> list[tuple[str, dict]]:
    """A preset's departures for one algorithm as :func:`resolve`'s ``layers`` (none if it has none)."""
    return [(f"preset {preset}", overrides)] if overrides else []


def resolve(cls, algo: str, task_id: str, overrides: dict | None = None, toml_path: Path | None = None,
            layers: list[tuple[str, dict]] | None = None):
    """Build ``cls`` from the TOML defaults, the matching task overrides and ``overrides``.

    Returns ``(config, sources)`` where ``sources`` names where each field's value came from."""
    path = toml_path or algo_toml(algo)
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no hyperparameter file for algorithm '{algo}'") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    names = {f.name for f in dataclasses.fields(cls)}
    values: dict = {}
    sources: dict = {}
    shown = _shown_path(path)

    def apply(table: dict, where: str, source: str | None = None):
        """``where`` names the table in errors (the file in full); ``source`` in config.json's
        sources (the suite's own file by its place in the checkout; default ``where``)."""
        source = source or where
        for k, v in table.items():
            if k not in names:
                raise ConfigError(
                    f"{where}: unknown field '{k}' for {algo}; fields are: {', '.join(sorted(names))}"
                )
            values[k] = coerce_field(cls, k, v, where)
            sources[k] = source

    apply(data.get("defaults", {}), f"{path} [defaults]", f"{shown} [defaults]")
    ids = match_ids(task_id)
    for pattern, table in data.get("tasks", {}).items():
        if any(fnmatch.fnmatchcase(i, pattern) for i in ids):
            apply(table, f'{path} [tasks."{pattern}"]', f'{shown} [tasks."{pattern}"]')
    for where, table in layers or []:
        apply(table, where)
    _, _, variant = algo.partition("+")
    if variant:  # after the preset's budget: a preset shortens a method, it never changes which one it is
        table = data.get("variants", {}).get(variant)
        if table is None:
            raise ConfigError(f"{path}: no [variants.{variant}] table (for --algo {algo})")
        apply({k: v for k, v in table.items() if k not in VARIANT_META}, f"{path} [variants.{variant}]",
              f"{shown} [variants.{variant}]")
    apply(overrides or {}, "--set")
    missing = sorted(names - values.keys())
    if missing:
        raise ConfigError(f"{path}: [defaults] lacks field(s) {', '.join(missing)}")
    cfg = cls(**values)
    check_ranges(cfg, sources)
    unused = [(f, d) for f, d in (("reward_scale", 1.0), ("reward_shift", 0.0))
              if getattr(cfg, f, d) != d and getattr(cfg, "reward_transform", "affine") != "affine"]
    if unused:
        f = unused[0][0]
        raise ConfigError(f"{sources.get(f, '')}: {f} = {getattr(cfg, f)!r} has no effect with reward_transform = "
                          f"'{cfg.reward_transform}' ({sources.get('reward_transform', '')}); it applies only with "
                          f"reward_transform = affine (--set reward_transform=affine)")
    if hasattr(cfg, "check"):  # an algorithm's own constraints between fields
        cfg.check()
    return cfg, sources


#: Allowed ranges of shared field names (checked for every algorithm, whatever set the value).
_POSITIVE_INT = {"batch_size", "n_critics", "n_actions", "n_ood_actions", "kl_samples", "policy_freq", "mc_samples",
                 "target_actions", "mmd_samples", "n_models", "n_elites", "model_batch_size", "model_holdout",
                 "rollout_length", "rollout_batch_size", "rollout_every", "model_retain_epochs"}
_NONNEG_INT = {"pretrain_steps", "bc_warmup_steps", "latent_dim", "mmd_warmup_steps"}
_UNIT_OPEN = {"expectile"}  # (0, 1)


#: The widest hidden layer (two of them hold 268M float32 weights, 1 GB).
MAX_LAYER = 16_384

#: Text fields and the values they take (checked when a config is resolved, not when training starts).
CHOICES = {"g": ("softplus", "identity"), "ood_actions": ("policy", "cql"), "bc_warmup_until": ("steps", "kl"),
           "behavior_model": ("gaussian", "tanh_gaussian"), "actor_style": ("default", "corl"),
           "reward_transform": ("none", "affine", "return_range"), "actor_lr_schedule": ("constant", "cosine"),
           "weight_form": ("exp", "inverse"), "mmd_kernel": ("gaussian", "laplacian")}


def _violated(name: str, v) -> str | None:
    """The range ``v`` breaks for field ``name`` ("must be >= 1"), or None."""
    import math

    if name in CHOICES:
        return None if v in CHOICES[name] else f"one of {', '.join(CHOICES[name])}"
    if isinstance(v, float) and not math.isfinite(v):
        return "a finite number"
    if name == "hidden" or name.endswith("_hidden"):  # hidden, vae_hidden, model_hidden
        ok = bool(v) and all(isinstance(h, int) and not isinstance(h, bool) and h >= 1 for h in v)
        if not ok:
            return "a non-empty list of positive layer sizes"
        # a 200,000-unit layer would ask for 160 GB of weights: refused here, not by the allocator
        if not all(h <= MAX_LAYER for h in v):
            return f"a list of layer sizes of at most {MAX_LAYER:,}"
        # and in all: the hidden-to-hidden weights of one network at most one widest pair's (1 GB)
        weights = sum(a * b for a, b in zip(v, v[1:], strict=False))
        return None if weights <= MAX_LAYER ** 2 else (
            f"layers whose hidden-to-hidden weights number at most {MAX_LAYER ** 2:,} in all (1 GB of float32 per "
            f"network; these have {weights:,})")
    rules = [(name in _POSITIVE_INT, v >= 1 if name in _POSITIVE_INT else True, ">= 1"),
             (name in _NONNEG_INT, v >= 0 if name in _NONNEG_INT else True, ">= 0"),
             (name.endswith("_lr"), name.endswith("_lr") and v > 0, "> 0"),
             (name == "gamma", name == "gamma" and 0.0 <= v < 1.0, "in [0, 1)"),
             (name == "tau", name == "tau" and 0.0 < v <= 1.0, "in (0, 1]"),
             (name in _UNIT_OPEN, name in _UNIT_OPEN and 0.0 < v < 1.0, "in (0, 1)"),
             (name in _POSITIVE, name in _POSITIVE and v > 0, "> 0"),
             (name in _NONNEG, name in _NONNEG and v >= 0, ">= 0"),
             (name == "b_minus", name == "b_minus" and v <= 0, "<= 0 (a downward shift, Eq. 4)")]
    for applies, ok, rule in rules:
        if applies and not ok:
            return rule
    return None


_POSITIVE = {"temperature", "ood_temperature", "kl_clip", "max_weight", "noise_clip", "init_alpha", "beta",
             "mmd_sigma"}
_NONNEG = {"c", "cql_alpha", "alpha", "policy_noise", "behavior_entropy", "vae_beta", "bonus_scale", "eta",
           "actor_bc_coef", "critic_bc_coef", "b_plus", "clip_bottom", "clip_top", "mmd_thresh", "soft_min"}


def check_ranges(cfg, sources: dict) -> None:
    """Raise a ConfigError naming the field, where its value came from and the allowed range."""
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        rule = _violated(f.name, v)
        if rule:
            raise ConfigError(f"{sources.get(f.name, '')}: {f.name} = {v!r} is out of range: {f.name} must be {rule}")


def describe(cls) -> list[tuple[str, str, str]]:
    """(name, type, doc) for every field: what `bench list --fields ALGO` prints."""
    hints = typing.get_type_hints(cls)
    return [(f.name, getattr(hints[f.name], "__name__", str(hints[f.name])), f.metadata.get("doc", ""))
            for f in dataclasses.fields(cls)]


def _merged(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merged(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_presets() -> dict:
    """``algorithms/presets.toml``; a preset with ``inherits = "NAME"`` is NAME's tables with its
    own keys over them (``cpu-long``: the cpu preset's departures, a longer run)."""
    path = ALGORITHMS_DIR / "presets.toml"
    with open(path, "rb") as f:
        presets = tomllib.load(f)
    for name, table in list(presets.items()):
        base = table.get("inherits")
        if base is None:
            continue
        if base not in presets or "inherits" in presets[base]:
            raise ConfigError(f"{path}: [{name}] inherits '{base}', which is not a preset without inherits of its own")
        presets[name] = _merged(presets[base], {k: v for k, v in table.items() if k != "inherits"})
    return presets
