"""Table 1 style: rows are tasks, columns algorithms; reported columns beside them.

A cell is mean ± sample std over seeds (n - 1; the mean alone for one seed) of each seed's final score, the mean of its
last 10 evaluations. Missing data is labelled, never a number: ``no run``, ``running (k/n
steps)`` (with how many seeds have finished, when some have), ``diverged``. A cell with fewer
steps than the paper's 1M is marked ``†``.
"""

from __future__ import annotations

import csv
import io
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from offline_rl_bench import stack
from offline_rl_bench.core.config import algo_variants
from offline_rl_bench.data.registry import all_tasks
from offline_rl_bench.paths import DATASETS_DIR
from offline_rl_bench.policyfile import FILENAME as POLICY_FILE
from offline_rl_bench.records import HPARAMS_ADDED
from offline_rl_bench.report.runs import PAPER_STEPS, RunData
from offline_rl_bench.report.stats import STD_NOTE, pm, sample_std

ALGO_ORDER = ["bc", "td3bc", "cql", "iql", "td3cvae", "uwac", "mopo", "rebrac", "sacn", "edac", "brs", "pbrs", "sac"]
#: suite algorithm -> name in the published tables
PUBLISHED_NAME = {"bc": "BC", "td3bc": "TD3+BC", "cql": "CQL", "iql": "IQL", "td3cvae": "TD3-CVAE", "pbrs": "PBRS",
                  "sacn": "SAC-N", "edac": "EDAC", "rebrac": "ReBRAC", "uwac": "UWAC", "mopo": "MOPO"}
SOURCES = {"pbrs_paper_table1": "PBRS paper Table 1", "corl_last": "CORL (last)", "rebrac_paper": "ReBRAC paper"}
ENV_ORDER = ["halfcheetah", "hopper", "walker2d"]
DATA_ORDER = ["random", "medium", "medium-replay", "medium-expert", "expert"]


@dataclass
class Cell:
    status: str  # "ok", "no run", "running", "diverged", "no evaluations"
    mean: float | None = None
    std: float | None = None
    own_mean: float | None = None
    own_std: float | None = None
    seeds: int = 0
    steps: int = 0
    detail: str = ""
    best: bool = False

    @property
    def short(self) -> bool:
        return self.status == "ok" and self.steps < PAPER_STEPS


@dataclass
class Table:
    tasks: list[str]
    algos: list[str]
    cells: dict[tuple[str, str], Cell]
    kinds: dict[str, str]
    reported: dict[tuple[str, str, str], tuple[float, float]] = field(default_factory=dict)  # (task, source, algo)
    reported_cols: list[tuple[str, str]] = field(default_factory=list)  # (source, algo)
    totals: dict[str, Cell] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    presets: dict[str, str] = field(default_factory=dict)  # task -> preset(s) of its runs


def _task_key(task: str):
    parts = task.split("-")
    env = parts[0]
    rest = "-".join(parts[1:]).rsplit("-", 1)[0]
    return (ENV_ORDER.index(env) if env in ENV_ORDER else 99, env,
            DATA_ORDER.index(rest) if rest in DATA_ORDER else 99, task)


def _algo_key(a: str):
    base = a.split()[0].split("[")[0].split("+")[0]
    return (ALGO_ORDER.index(base) if base in ALGO_ORDER else 99, a)


def d4rl_task_of(task: str) -> str | None:
    """``task`` when it is one of the registry's D4RL tasks (whose published scores apply), else None:
    a custom file's row (named after its file, ``hopper_medium_replay-v2``) has none."""
    return task if any(t.id == task and t.suite == "d4rl" for t in all_tasks()) else None


def load_published() -> dict[tuple[str, str, str], tuple[float, float]]:
    out = {}
    for src in SOURCES:
        with open(DATASETS_DIR / "published" / f"{src}.csv", newline="") as f:
            for r in csv.DictReader(f):
                out[(r["task"], src, r["algo"])] = (float(r["mean"]), float(r["std"]) if r["std"] else float("nan"))
    return out


def make_cell(runs: list[RunData], which: str = "last") -> Cell:
    if not runs:
        return Cell("no run")
    broken = [r for r in runs if r.status == "damaged"]
    if broken:
        where = "/".join(broken[0].path.parts[-3:])
        return Cell("damaged", seeds=len(runs), detail=f"damaged: {where}: {broken[0].damage}")
    bad = [r for r in runs if r.status == "diverged"]
    if bad:
        return Cell("diverged", seeds=len(runs), detail=f"{len(bad)}/{len(runs)} seeds diverged (NaN)")
    # an unfinished cell shows no number, but says how far it is: one seed's steps, and, when some
    # of its seeds have finished, how many (a cell of seeds 0 done and 1 just begun is not "no run")
    done = sum(r.status == "complete" for r in runs)
    finished = [f"{done} of {len(runs)} seeds finished"] if done else []
    going = [r for r in runs if r.status == "running"]
    if going:
        r = going[0]
        seed_tag = f"s{r.seed} " if done or len(going) > 1 else ""
        at = f"{seed_tag}{r.steps_done:,}/{r.target_steps:,} steps"
        if not (r.path / "checkpoint.pt").exists():  # a run goes on from its checkpoint: without one it cannot
            return Cell("running", seeds=len(runs), detail=f"stopped ({'; '.join([at, *finished])}; no checkpoint.pt "
                                                           f"to go on from, so `bench run` cannot resume it)")
        return Cell("running", seeds=len(runs), detail=f"running ({'; '.join([at, *finished])})")
    if any(r.status == "no evaluations" for r in runs):
        return Cell("no evaluations", seeds=len(runs),
                    detail=" ".join(["no evaluation yet", *(f"({f})" for f in finished)]))
    score = RunData.final if which == "last" else RunData.best
    finals = np.array([score(r) for r in runs], dtype=float)
    own = [score(r, "score_own_mean") for r in runs]
    own = np.array(own, dtype=float) if all(o is not None for o in own) else None
    return Cell("ok", float(finals.mean()), sample_std(finals),
                None if own is None else float(own.mean()), None if own is None else sample_std(own),
                seeds=len(runs), steps=min(r.steps_done for r in runs))


#: config.json fields that must agree for the seeds of one cell to be one experiment
_CELL_KEYS = ("steps", "preset", "precision", "compile", "env_id", "dataset_sha256", "eval_episodes", "eval_every")
#: what a run recorded before the field existed ran with (``compile`` was added as False: eager)
_CELL_DEFAULTS = {"precision": "fp32", "compile": False}


def _seed_list(seeds: list[int]) -> str:
    """``seeds 0-2, 4`` / ``seed 3``: consecutive seeds as ranges."""
    seeds = sorted(set(seeds))
    parts, start = [], None
    for i, s in enumerate(seeds):
        if start is None:
            start = s
        if i + 1 == len(seeds) or seeds[i + 1] != s + 1:
            parts.append(str(start) if start == s else f"{start}-{s}")
            start = None
    return ("seeds " if len(seeds) > 1 else "seed ") + ", ".join(parts)


def made_on(r: RunData) -> str:
    """The CPU and code of one run, in words: ``AMD EPYC (avx2 fma; torch AVX2), commit 1a2b3c4d5e``;
    ``CPU not recorded`` / ``code not recorded`` for runs made before these were, and every
    stretch of a run resumed elsewhere (config.json's ``made_by``)."""
    def one(machine, code) -> str:
        return f"{stack.cpu_label(machine) if machine else 'CPU not recorded'}, {stack.code_label(code)}"

    stretches = [s for s in r.config.get("made_by") or [] if isinstance(s, dict)]
    if len(stretches) > 1:
        recorded = [s["versions"] for s in stretches if isinstance(s.get("versions"), dict)]
        differ = sorted({k for vs in recorded for k in vs if len({str(v.get(k)) for v in recorded}) > 1})

        def versions(s) -> str:  # the packages whose versions differ between the stretches
            vs = s.get("versions")
            if not differ:
                return ""
            if not isinstance(vs, dict):
                return ", versions not recorded"
            return ", " + ", ".join(f"{k} {vs.get(k) or 'not installed'}" for k in differ)

        return " then ".join(f"{one(s.get('machine'), s.get('code'))}{versions(s)} (from update "
                             f"{s.get('from_update', 0):,})" for s in stretches)
    return one(r.config.get("machine"), r.config.get("code"))


def provenance_notes(groups: dict) -> list[str]:
    """Where and with which code the runs were made: one note for the whole table when every run
    agrees, else one for each cell that mixes machines or code versions, seed by seed, and one
    listing what the table holds."""
    everything = defaultdict(int)
    per_cell = []
    for (t, a), members in sorted(groups.items()):
        by = defaultdict(list)
        for r in members:
            by[made_on(r)].append(r.seed)
            everything[made_on(r)] += 1
        if len(by) > 1:
            per_cell.append(f"{t} / {a} mixes machines or code: " + "; ".join(
                f"{_seed_list(ss)}: {what}" for what, ss in sorted(by.items(), key=lambda kv: min(kv[1]))))
    if not everything:
        return []
    if len(everything) == 1:
        return [f"made on: {next(iter(everything))} (every run)"]
    head = "made on: " + "; ".join(f"{what} ({n} run{'s' if n > 1 else ''})" for what, n in
                                   sorted(everything.items(), key=lambda kv: -kv[1]))
    return [head, *per_cell]


def kept_policy_note(groups: dict) -> list[str]:
    """How many of the table's runs keep their final policy (policy.npz), so that their scores can be
    evaluated again; the rest (made before runs kept one) can only be trained again."""
    runs = [r for members in groups.values() for r in members]
    kept = sum(r.path is not None and (r.path / POLICY_FILE).is_file() for r in runs)
    if not runs:
        return []
    if kept == len(runs):
        return ["kept policies: every run keeps its policy (policy.npz, that of its last evaluation; `bench eval "
                "RUN` evaluates it again)"]
    n = len(runs) - kept
    made = f"{'was' if n == 1 else 'were'} made before runs kept their policy, so {'its' if n == 1 else 'their'}"
    rest = f"{n} {made} scores can be checked only by training again (`bench reproduce`)"
    return [f"kept policies: {kept} of {len(runs)} runs keep their policy (policy.npz, that of their last "
            f"evaluation; `bench eval RUN` evaluates it again); the other {rest}" if kept
            else f"kept policies: none; {'the run' if n == 1 else f'all {n} runs'} {made} scores can be checked only "
                 f"by training again (`bench reproduce`)"]


def mixed_settings(runs: list[RunData]) -> list[str]:
    """What differs between the runs averaged into one cell (hyperparameters field by field, and
    the protocol fields above), as ``field: value (seeds), value (seeds)``; [] when they agree."""
    out = []

    def values(get) -> dict:
        by: dict = defaultdict(list)
        for r in runs:
            by[repr(get(r))].append(r.seed)
        return by

    keys = [(k, lambda r, k=k: r.config.get(k, _CELL_DEFAULTS.get(k))) for k in _CELL_KEYS]
    names = sorted({h for r in runs for h in (r.config.get("hparams") or {})})
    # a field added since some runs were recorded reads as the value they ran with (HPARAMS_ADDED)
    keys += [(h, lambda r, h=h: (r.config.get("hparams") or {}).get(h, HPARAMS_ADDED.get(h))) for h in names]
    for name, get in keys:
        by = values(get)
        if len(by) > 1:
            out.append(f"{name}: " + ", ".join(f"{v} (seed{'s' if len(ss) > 1 else ''} "
                                                 f"{', '.join(map(str, sorted(ss)))})" for v, ss in by.items()))
    return out


def build_table(runs: list[RunData], published: bool = True, which: str = "last") -> Table:
    """Table 1 of ``runs``: each cell the seeds' "last" scores (the mean of each seed's last 10
    evaluations, the paper's protocol), or with ``which="best"`` CORL's "best" (each seed's highest
    evaluation; then without published columns, which report "last")."""
    groups: dict = defaultdict(list)
    kinds = {}
    for r in runs:
        groups[(r.task, r.algo)].append(r)
        kinds[r.task] = r.kind
    tasks = sorted({r.task for r in runs}, key=_task_key)
    algos = sorted({r.algo for r in runs}, key=_algo_key)
    cells = {(t, a): make_cell(groups.get((t, a), []), which) for t in tasks for a in algos}
    for t in tasks:
        vals = [cells[(t, a)].mean for a in algos if cells[(t, a)].status == "ok"]
        if vals:
            best = max(vals)
            for a in algos:
                c = cells[(t, a)]
                c.best = c.status == "ok" and c.mean == best
    tab = Table(tasks, algos, cells, kinds)
    for t in tasks:
        tab.presets[t] = "/".join(sorted({r.preset_label for r in runs if r.task == t}))
    for a in algos:
        col = [cells[(t, a)] for t in tasks]
        if all(c.status == "ok" for c in col):
            tab.totals[a] = Cell("ok", float(sum(c.mean for c in col)), seeds=min(c.seeds for c in col),
                                 steps=min(c.steps for c in col))
        else:
            tab.totals[a] = Cell("incomplete", detail="incomplete")
    for (t, a), members in sorted(groups.items()):
        mixed = mixed_settings([r for r in members if not r.damage])  # (a damaged run's cell says so)
        if mixed:
            tab.notes.append(f"{t} / {a} averages runs made with different settings: {'; '.join(mixed)}")
    tab.notes.append("a cell: the mean " + STD_NOTE + " of each seed's final score")
    usable = {key: [r for r in members if not r.damage] for key, members in groups.items()}
    usable = {key: members for key, members in usable.items() if members}  # (damaged runs: their cells say so)
    tab.notes.extend(provenance_notes(usable))
    tab.notes.extend(kept_policy_note(usable))
    for a in algos:  # a variant column says what it is and which sentence of its source it follows
        base, _, name = a.split()[0].partition("+")
        meta = algo_variants(base).get(name) if name else None
        if meta:
            tab.notes.append(f"{a}: {meta.get('label', a)}, algorithms/{base}.toml [variants.{name}]"
                             + (f"; follows {meta['follows']}" if meta.get("follows") else ""))
    precisions = defaultdict(set)  # columns compared across precisions (--precision auto picks per algorithm)
    for r in runs:
        if r.config:
            precisions[r.config.get("precision") or "fp32"].add(r.algo)
    if len(precisions) > 1:
        tab.notes.append("columns differ in precision: " + "; ".join(
            f"{p}: {', '.join(sorted(a, key=_algo_key))}" for p, a in sorted(precisions.items())))
    unpinned = defaultdict(list)  # runs made on a stack other than the pinned one (constraints.txt)
    for r in runs:
        diffs = stack.differences(r.config.get("versions") or {}) if r.config else []
        if diffs:
            unpinned[stack.describe(diffs)].append(f"{r.task}/{r.algo}/seed{r.seed}")
    for what, names in sorted(unpinned.items()):
        tab.notes.append(f"made on a stack other than the pinned one (constraints.txt), {what}: "
                         f"{len(names)} run{'s' if len(names) > 1 else ''} ({', '.join(names[:4])}"
                         f"{', ...' if len(names) > 4 else ''}); not reproducible as recorded")
    steps = {c.steps for c in cells.values() if c.status == "ok"}
    if len(steps) > 1:
        tab.notes.append(f"cells ran different numbers of steps ({', '.join(f'{s:,}' for s in sorted(steps))})")
    presets = sorted({r.preset for r in runs})
    if presets != ["paper"]:
        tab.notes.append(f"protocol: {'/'.join(presets)} preset{'s' if len(presets) > 1 else ''}: the departures from the "
                         f"paper's protocol are listed in algorithms/presets.toml and recorded in each run's config.json")
    if any(c.short for c in cells.values()):
        tab.notes.append(f"† fewer steps than the paper's protocol ({PAPER_STEPS:,}): not comparable to published scores")
    if any(k == "replica" for k in kinds.values()):
        tab.notes.append("replica rows are datasets generated by this suite by D4RL's recipe, not D4RL's files: "
                         "scores are normalised with D4RL's reference returns, and 'own' with the replica's own "
                         "measured random and expert returns; reported numbers are for D4RL's data and are not "
                         "comparable (n/c)")
    if which == "best":
        tab.notes.insert(0, "best: each seed's highest single evaluation (CORL's \"best\"), averaged over seeds; "
                            "optimistic by construction: table.md (\"last\") holds the paper's protocol")
    if published and which == "last" and any(d4rl_task_of(t) for t in tasks):  # replica rows alone: nothing comparable
        pub = load_published()
        for src in SOURCES:
            for a in algos:
                name = PUBLISHED_NAME.get(a.split()[0])
                if name and any((task, src, name) in pub for (task, s, _n) in pub if s == src):
                    tab.reported_cols.append((src, a))
                    for t in tasks:
                        d = d4rl_task_of(t)
                        if d and (d, src, name) in pub:
                            tab.reported[(t, src, a)] = pub[(d, src, name)]
        if tab.reported_cols:
            tab.notes.append("reported: " + "; ".join(f"{SOURCES[s]} (datasets/published/{s}.csv)" for s in SOURCES))
    return tab


# -- rendering ---------------------------------------------------------------------------------
def fmt_cell(c: Cell, bold=lambda s: f"**{s}**", own: bool = True) -> str:
    if c.status != "ok":
        return c.detail or c.status
    s = pm(c.mean, c.std)
    if c.best:
        s = bold(s)
    if own and c.own_mean is not None:
        s += f" (own {pm(c.own_mean, c.own_std)})"
    return s + (" †" if c.short else "")


def reported_cell(tab: Table, t: str, src: str, a: str) -> str:
    if tab.kinds.get(t) == "replica":
        return "n/c"
    v = tab.reported.get((t, src, a))
    return "—" if v is None else f"{v[0]:.1f} ± {v[1]:.1f}"


def header(tab: Table) -> list[str]:
    cols = ["task"] + [f"{a}" for a in tab.algos]
    cols += [f"{PUBLISHED_NAME[a.split()[0]]} (reported, {SOURCES[s]})" for s, a in tab.reported_cols]
    return cols


def row_label(tab: Table, t: str) -> str:
    return f"{t} (replica)" if tab.kinds.get(t) == "replica" else t


def seeds_steps(tab: Table, t: str) -> str:
    cs = [tab.cells[(t, a)] for a in tab.algos if tab.cells[(t, a)].status == "ok"]
    if not cs:
        return ""
    seeds = sorted({c.seeds for c in cs})
    steps = sorted({c.steps for c in cs})
    plural = "" if seeds == [1] else "s"
    preset = tab.presets.get(t, "")
    return (f"{'/'.join(map(str, seeds))} seed{plural}, {'/'.join(f'{s:,}' for s in steps)} steps"
            + (f", {preset}" if preset else ""))


def to_markdown(tab: Table) -> str:
    cols = header(tab) + ["seeds, steps"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for t in tab.tasks:
        row = [row_label(tab, t)] + [fmt_cell(tab.cells[(t, a)]) for a in tab.algos]
        row += [reported_cell(tab, t, s, a) for s, a in tab.reported_cols]
        lines.append("| " + " | ".join(row + [seeds_steps(tab, t)]) + " |")
    total = ["**Total**"] + [f"{c.mean:.1f}" if c.status == "ok" else c.detail for c in (tab.totals[a] for a in tab.algos)]
    total += [reported_total(tab, s, a) for s, a in tab.reported_cols]
    lines.append("| " + " | ".join(total + [""]) + " |")
    return "\n".join(lines) + "\n\n" + "\n".join(f"- {n}" for n in tab.notes) + "\n"


def reported_total(tab: Table, src: str, a: str) -> str:
    vals = [tab.reported.get((t, src, a)) for t in tab.tasks]
    if any(tab.kinds.get(t) == "replica" for t in tab.tasks) or any(v is None for v in vals):
        return "—"
    return f"{sum(v[0] for v in vals):.1f}"


def to_latex(tab: Table) -> str:
    def esc(s: str) -> str:
        return s.replace("±", r"$\pm$").replace("_", r"\_").replace("†", r"$^\dagger$").replace("%", r"\%")

    cols = header(tab)
    out = [r"\begin{tabular}{l" + "r" * (len(cols) - 1) + "}", r"\toprule",
           " & ".join(esc(c) for c in cols) + r" \\", r"\midrule"]
    for t in tab.tasks:
        row = [row_label(tab, t)] + [fmt_cell(tab.cells[(t, a)], bold=lambda s: r"\textbf{" + s + "}")
                                     for a in tab.algos]
        row += [reported_cell(tab, t, s, a) for s, a in tab.reported_cols]
        out.append(" & ".join(esc(c) for c in row) + r" \\")
    out.append(r"\midrule")
    total = ["Total"] + [f"{c.mean:.1f}" if c.status == "ok" else c.detail for c in (tab.totals[a] for a in tab.algos)]
    total += [reported_total(tab, s, a) for s, a in tab.reported_cols]
    out += [" & ".join(esc(c) for c in total) + r" \\", r"\bottomrule", r"\end{tabular}"]
    return "\n".join(out) + "\n" + "\n".join("% " + esc(n) for n in tab.notes) + "\n"


def to_csv(tab: Table) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["task", "kind", "algo", "source", "status", "mean", "std", "own_mean", "own_std", "seeds", "steps",
                "best", "fewer_steps_than_paper"])
    for t in tab.tasks:
        for a in tab.algos:
            c = tab.cells[(t, a)]
            w.writerow([t, tab.kinds.get(t, ""), a, "this suite", c.detail or c.status, _n(c.mean), _n(c.std),
                        _n(c.own_mean), _n(c.own_std), c.seeds, c.steps, int(c.best), int(c.short)])
        for s, a in tab.reported_cols:
            v = tab.reported.get((t, s, a))
            if v and tab.kinds.get(t) != "replica":
                w.writerow([t, tab.kinds.get(t, ""), a, f"reported: {SOURCES[s]}", "reported", v[0], v[1], "", "",
                            "", "", "", ""])
    return buf.getvalue()


def _n(x):
    return "" if x is None or not np.isfinite(x) else f"{x:.4f}"


def write_tables(tab: Table, out: Path) -> None:
    (out / "table.md").write_text(to_markdown(tab))
    (out / "table.tex").write_text(to_latex(tab))
    (out / "table.csv").write_text(to_csv(tab))
