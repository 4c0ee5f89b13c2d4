"""The software stack and the CPU a result was made on: what defines a replica's bytes and a run's
numbers, compared with the pinned stack (``constraints.txt`` at the repository root).

A replica's bytes depend on mujoco (the dynamics), gymnasium (the env classes), numpy (the
sampling noise), h5py (the file's layout) and torch (the behaviour policy's forward pass): a
different version of any of them makes another dataset, and a run's numbers another run. The
suite says so once per process, with the command that installs the pinned stack, at the start of
a data generation and of a run; ``config.json`` records the versions and the CPU, and
``bench report`` marks runs whose stack is not the pinned one.
"""

from __future__ import annotations

import functools
import importlib.metadata
import platform
import re
import sys

from offline_rl_bench import __version__
from offline_rl_bench.errors import ConfigError
from offline_rl_bench.paths import ROOT

#: The packages whose versions define a replica's bytes and a run's numbers.
STACK = ("mujoco", "gymnasium", "numpy", "h5py", "torch")
CONSTRAINTS = ROOT / "constraints.txt"
#: What installs the pinned stack (from the repository root).
FIX = 'pip install torch==2.13.0 && pip install -e ".[dev]" -c constraints.txt'
#: The CPU flags that decide matmul speed and precision (``/proc/cpuinfo`` spelling).
MATMUL_FLAGS = ("avx2", "fma", "avx512f", "avx512_bf16", "avx512_fp16", "amx_bf16", "amx_tile")

_warned: set[str] = set()


def _base(version: str) -> str:
    """A version without its local label (torch's ``2.13.0+cpu`` is ``2.13.0``)."""
    return version.split("+", 1)[0]


@functools.cache
def pinned() -> dict[str, str]:
    """The pinned versions of :data:`STACK` from ``constraints.txt`` ({} when it is absent)."""
    try:
        text = CONSTRAINTS.read_text()
    except OSError:
        return {}
    pins = {}
    for line in text.splitlines():
        m = re.match(r"^\s*([A-Za-z0-9_.-]+)\s*==\s*([^\s;#]+)", line)
        if m and m.group(1).lower() in STACK:
            pins[m.group(1).lower()] = m.group(2)
    return pins


def installed() -> dict[str, str | None]:
    """The installed versions of :data:`STACK` (None for a package that is not installed)."""
    out = {}
    for name in STACK:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def differences(versions: dict | None = None) -> list[tuple[str, str | None, str]]:
    """``(package, installed, pinned)`` for each package of :data:`STACK` whose version (``versions``,
    default the installed ones) is not the pinned one; local labels (``+cpu``) are ignored."""
    versions = installed() if versions is None else versions
    out = []
    for name, pin in pinned().items():
        have = versions.get(name)
        if have is None or _base(str(have)) != _base(pin):
            out.append((name, have, pin))
    return out


def describe(diffs: list[tuple[str, str | None, str]]) -> str:
    return ", ".join(f"{n} {h or 'missing'} (pinned {p})" for n, h, p in diffs)


def describe_installed() -> str:
    return ", ".join(f"{n} {v or 'missing'}" for n, v in installed().items())


def warn_if_unpinned(what: str) -> list[tuple[str, str | None, str]]:
    """Say once per process, on stderr, that the installed stack is not the pinned one, what that
    means for ``what`` ("data", "run") and the command that fixes it. Returns the differences."""
    diffs = differences()
    if diffs and what not in _warned:
        _warned.add(what)
        means = {"data": "replicas made here will not match the shipped digests (the check will fail)",
                 "run": "this run's numbers will not reproduce the committed records"}.get(what, "results differ")
        print(f"warning: the installed stack is not the pinned one ({describe(diffs)}): {means}. "
              f"Install the pinned stack from the repository root: {FIX}", file=sys.stderr)
    return diffs


@functools.cache
def cpu() -> dict:
    """This machine's CPU: model name, the matmul-relevant flags it has, and torch's CPU capability
    (the kernels it dispatches to: ``AVX2``, ``AVX512``, ...)."""
    model, flags = None, set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, val = line.partition(":")
                key = key.strip()
                if key == "model name" and model is None:
                    model = val.strip()
                elif key == "flags" and not flags:
                    flags = set(val.split())
    except OSError:
        pass
    try:
        import torch

        capability = torch.backends.cpu.get_cpu_capability()
    except Exception:  # noqa: BLE001 - informational
        capability = None
    return {"model": model or platform.processor() or platform.machine(), "arch": platform.machine(), "flags": [f for f in MATMUL_FLAGS if f in flags],
            "torch_capability": capability}


def run_machines(cfg: dict) -> list:
    """The machines a run (its config.json's dict) records: config.json's ``machine`` (where it
    began) and each stretch's of ``made_by``, as recorded (a dict, or None where none is)."""
    return [cfg.get("machine"), *(s.get("machine") for s in cfg.get("made_by") or [] if isinstance(s, dict))]


def machine_label(machine) -> str:
    """:func:`cpu_label` of a recorded machine, or "an unrecorded CPU" where there is none."""
    return cpu_label(machine) if isinstance(machine, dict) and machine else "an unrecorded CPU"


def made_here_problem(cfg: dict) -> str:
    """Why a run (its config.json's dict) was not made, every stretch of it, on this machine's kind
    of CPU kernels (model, matmul flags, torch's capability) with the versions installed here, in
    words; "" when it was: where the suite is deterministic, so that its records can be expected
    to the bit."""
    here = cpu()
    versions = cfg.get("versions")
    if not isinstance(versions, dict) or not versions:
        return "its package versions are not recorded"
    stretches = [s for s in cfg.get("made_by") or [] if isinstance(s, dict)]
    diffs = []  # the versions of the last (re)start, and those of every stretch that records them
    for vs in (versions, *(s["versions"] for s in stretches if isinstance(s.get("versions"), dict))):
        diffs += [d for d in (f"{k} {vs.get(k) or 'not recorded'} against {v} here" for k, v in installed().items()
                              if _base(str(vs.get(k))) != _base(str(v or ""))) if d not in diffs]
    if diffs:
        return "made with " + ", ".join(diffs)
    other = sorted({machine_label(m) for m in run_machines(cfg)
                    if not (isinstance(m, dict) and m.get("torch_capability") == here["torch_capability"]
                            and m.get("flags") == here["flags"] and m.get("model") == here["model"])})
    if other:
        return f"made on {', '.join(other)}; this is {cpu_label()}"
    return ""


def made_here(cfg: dict) -> bool:
    """Whether :func:`made_here_problem` finds nothing: the run was made on this CPU kind and stack."""
    return not made_here_problem(cfg)


def native_bf16() -> bool:
    """Whether this CPU multiplies bf16 matrices natively (AMX or AVX512-BF16): elsewhere torch
    emulates bf16 matmuls, measured 17x slower than fp32 for CQL (AMD EPYC, AVX2)."""
    flags = set(cpu()["flags"])
    return bool(flags & {"amx_bf16", "avx512_bf16"})


def cpu_label(info: dict | None = None) -> str:
    """One line naming a CPU, for speed figures: ``AMD EPYC (avx2 fma; torch AVX2)``."""
    info = info or cpu()
    flags = " ".join(info.get("flags") or []) or "no avx2"
    cap = f"; torch {info['torch_capability']}" if info.get("torch_capability") else ""
    return f"{info.get('model') or 'unknown CPU'} ({flags}{cap})"


#: Algorithms whose bf16 runs were compared with fp32 runs over 5 seeds and came out level
#: (reports/precision/seeds-cql.md, seeds-pbrs.md): ``--precision auto`` picks bf16 only for these.
BF16_CHECKED = ("cql", "pbrs")
#: ``--precision`` values: ``auto`` resolves to one of the others per algorithm and device.
PRECISION_CHOICES = ("fp32", "bf16", "auto")


def bf16_native(device: str) -> bool:
    """Whether ``device`` multiplies bf16 matrices natively: a CUDA device that supports bf16, or
    a CPU with AMX or AVX512-BF16."""
    if str(device).startswith("cuda"):
        import torch

        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    return native_bf16()


def resolve_precision(asked: str, device: str, algo: str, force: bool = False) -> str:
    """The precision a run of ``algo`` on ``device`` runs in. ``auto``: bf16 where the device has
    native bf16 matmuls and the algorithm is one of :data:`BF16_CHECKED`, else fp32. ``bf16`` on a
    CPU without native bf16 is refused unless ``force``: torch then emulates bf16 matmuls, and a
    CQL update ran 17x slower than in fp32 (0.23 against 3.99 steps/s, AMD EPYC with AVX2, one
    thread, 3x256 networks)."""
    if asked not in PRECISION_CHOICES:
        raise ConfigError(f"--precision {asked}: choose {', '.join(PRECISION_CHOICES)}")
    native = bf16_native(device)
    if asked == "auto":
        return "bf16" if native and algo in BF16_CHECKED else "fp32"
    if asked == "bf16" and not native and not force:
        where = cpu_label() if not str(device).startswith("cuda") else f"{device} (no bf16 support)"
        raise ConfigError(
            f"--precision bf16: {where} has no native bf16 matrix multiply (AMX or AVX512-BF16), so torch emulates "
            f"it: a CQL update ran 17x slower than fp32 on such a CPU (AMD EPYC, AVX2). Use --precision fp32 (or "
            f"auto, which picks bf16 only where it is native), or add --force-precision to run bf16 here anyway")
    return asked


#: What defines a run's code: the package and the data it reads as hyperparameters and task
#: registry (the behaviour policies and replica packs are checked by their own digests).
CODE_GLOBS = ("offline_rl_bench/**/*.py", "algorithms/**/*.toml", "datasets/*.toml", "datasets/*.csv",
              "pyproject.toml", "constraints.txt")


def tree_digest(root=None) -> str:
    """sha256 over the files of :data:`CODE_GLOBS` under ``root`` (default: the checkout or
    installed source), each as its path relative to ``root`` and its bytes, in sorted order: the
    same on any machine for the same files, whether or not they are in a git repository."""
    import hashlib
    from pathlib import Path

    root = Path(root or ROOT)
    h = hashlib.sha256()
    files = sorted({p for g in CODE_GLOBS for p in root.glob(g) if p.is_file() and "__pycache__" not in p.parts})
    for p in files:
        rel = p.relative_to(root).as_posix().encode()
        data = p.read_bytes()
        h.update(len(rel).to_bytes(4, "little") + rel + len(data).to_bytes(8, "little") + data)
    return h.hexdigest()


def _git(args: list[str], root) -> str | None:
    import subprocess

    try:
        out = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout if out.returncode == 0 else None


def code_version(root=None) -> dict:
    """The code a run was made with, for config.json's ``code``: the package version and
    :func:`tree_digest` always; in a git checkout also the commit and whether the code differed
    from it (``dirty``: files of :data:`CODE_GLOBS` modified or untracked, listed in
    ``dirty_files``, at most 20). Outside git, ``commit`` is None and the digest names the code."""
    root = ROOT if root is None else root
    out = {"package_version": __version__, "tree_sha256": tree_digest(root), "commit": None, "dirty": None}
    head = _git(["rev-parse", "HEAD"], root)
    if head is None:
        return out
    status = _git(["status", "--porcelain", "--untracked-files=all", "--", "offline_rl_bench", "algorithms",
                   "datasets/tasks.toml", "datasets/ref_scores.csv", "datasets/published", "pyproject.toml",
                   "constraints.txt"], root)
    changed = sorted({line[3:].strip() for line in (status or "").splitlines()
                      if line.strip() and "__pycache__" not in line and not line.endswith(".pyc")})
    out.update(commit=head.strip(), dirty=bool(changed) if status is not None else None)
    if changed:
        out["dirty_files"] = changed[:20]
    return out


def code_label(code: dict | None) -> str:
    """One line naming a run's code: ``commit 1a2b3c4d`` (``+ local changes``), or the package
    version and tree digest outside git; ``code not recorded`` for runs made before it was."""
    if not code:
        return "code not recorded"
    if code.get("commit"):
        return f"commit {code['commit'][:10]}" + (" + local changes" if code.get("dirty") else "")
    return f"offline-rl-bench {code.get('package_version')} (tree {str(code.get('tree_sha256'))[:10]})"
