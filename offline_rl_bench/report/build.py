"""``bench report RUNS_DIR... --out reports/<name>``: tables, aggregates and figures in one folder."""

from __future__ import annotations

import html
import os
from pathlib import Path
from urllib.parse import quote

import numpy as np

from offline_rl_bench.errors import BenchError
from offline_rl_bench.paths import ROOT
from offline_rl_bench.report import plots, stats
from offline_rl_bench.report.export import final_scores_rows, write_csv
from offline_rl_bench.report.runs import check_unique, load_runs, protocol_label
from offline_rl_bench.report.table import (
    build_table,
    fmt_cell,
    header,
    reported_cell,
    reported_total,
    row_label,
    seeds_steps,
    to_markdown,
    write_tables,
)


def per_algo_scores(runs) -> dict[str, dict[str, np.ndarray]]:
    """algo -> task -> final scores of its complete seeds (the input of the aggregates)."""
    out: dict = {}
    for r in runs:
        if r.status == "complete" and r.final() is not None and " " not in r.algo:
            out.setdefault(r.algo, {}).setdefault(r.task, []).append(r.final())
    return {a: {t: np.array(v) for t, v in d.items()} for a, d in out.items()}


def build_report(roots: list[str], out: str | Path, compare: tuple[str, str] | None = None,
                 draw: list[str] | None = None, pdf_titles: bool = True, curves: str = "band",
                 baseline: str | None = None) -> dict:
    """Table 1, scores.csv, figures, aggregates and P(X > Y) into ``out``. ``compare``: the pair
    (X, Y) whose probability of improvement is reported (default: PBRS against every other
    algorithm). ``prob_improvement`` maps (X, Y) to (P, low, high). ``draw``: the algorithms the
    learning curves, aggregates and performance profile show (default: all; the table keeps all).
    ``pdf_titles``: False leaves the figures' titles out of their PDFs (the PNGs keep them).
    ``curves``: the learning curves' band, ``band`` (mean ± std) or ``iqm`` (IQM with a 95% CI).
    ``baseline``: every algorithm's IQM and P(X > baseline), task by task, into ``vs_<baseline>.md``
    (default: CQL where it has complete runs; one named here must have them)."""
    import shutil
    import tempfile

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    # Built in a folder beside ``out`` (its links to the runs made relative to ``out``), then put in
    # place whole: a report that fails leaves the one in ``out`` as it was.
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.building-", dir=out.parent))
    plots.PDF_TITLES["on"] = pdf_titles
    try:
        res = _build_report(roots, staging, compare, draw, curves, baseline, page=out)
        install_report(staging, out)
    finally:
        plots.PDF_TITLES["on"] = True
        shutil.rmtree(staging, ignore_errors=True)
    return {**res, "out": out}


#: The first bytes of the pages a report writes and a later report replaces: a file of that name
#: that does not start so is someone else's, and is left where it is.
_WRITTEN_BY_REPORT = {"vs_": b"| algorithm | task | seeds | IQM", "variants.md": b"# Each variant against"}


def _report_owned(out: Path) -> list[Path]:
    """The files in ``out`` that an earlier report wrote and a new one replaces or removes: its
    Figure 1 panels (figure1_*) and comparison pages (vs_*.md, variants.md, told by their first
    bytes; a file of such a name that the report did not write is kept)."""
    owned = [*out.glob("figure1_*.png"), *out.glob("figure1_*.pdf")]
    for page in [*out.glob("vs_*.md"), out / "variants.md"]:
        marker = _WRITTEN_BY_REPORT["vs_" if page.name.startswith("vs_") else "variants.md"]
        try:
            with open(page, "rb") as f:
                if f.read(len(marker)) == marker:
                    owned.append(page)
        except OSError:
            continue
    return owned


def install_report(built: Path, out: Path) -> None:
    """Put the report files of folder ``built`` into ``out`` all or none: every file they replace,
    and every file an earlier report wrote that this one has not (:func:`_report_owned`), is moved
    aside first; if any cannot be, those moved are put back and ``out`` is as it was (an error
    names the file). Other files in ``out`` (a runs folder beside the report, a lock) are left."""
    import os
    import shutil

    out.mkdir(parents=True, exist_ok=True)
    new = sorted(p.name for p in built.iterdir() if p.is_file())

    def discard_copies() -> None:
        for m in new:
            (out / f".{m}.new").unlink(missing_ok=True)

    try:  # copied in beside their places first (``built`` may be on another file system)
        for n in new:
            shutil.copyfile(built / n, out / f".{n}.new")
    except OSError as e:
        discard_copies()
        raise BenchError(f"{out}: the report cannot be written there ({e.strerror or e}); the report in {out} is "
                         f"left as it was") from None
    old = sorted({n for n in new if (out / n).exists()} | {p.name for p in _report_owned(out)})
    aside: list[str] = []

    def put_back() -> None:
        for n in reversed(aside):
            try:
                os.replace(out / f".{n}.replaced", out / n)
            except OSError:
                pass

    try:
        for n in old:
            os.replace(out / n, out / f".{n}.replaced")
            aside.append(n)
    except OSError as e:
        put_back()
        discard_copies()
        raise BenchError(f"{out / n}: cannot be replaced ({e.strerror or e}); the report in {out} is left as it "
                         f"was") from None
    placed: list[str] = []
    try:
        for n in new:
            os.replace(out / f".{n}.new", out / n)
            placed.append(n)
    except OSError as e:
        for m in placed:
            (out / m).unlink(missing_ok=True)
        put_back()
        discard_copies()
        raise BenchError(f"{out / n}: cannot be written ({e.strerror or e}); the report in {out} is left as it "
                         f"was") from None
    for n in aside:
        (out / f".{n}.replaced").unlink(missing_ok=True)


def _tracked(rel: Path, what: str) -> list[str]:
    """The files of the last commit (HEAD) under ``rel``, relative to the repository."""
    import subprocess

    try:
        out = subprocess.run(["git", "ls-tree", "-r", "-z", "--name-only", "HEAD", "--", str(rel)], cwd=ROOT,
                             capture_output=True, check=True).stdout.decode().split("\0")
    except (OSError, subprocess.CalledProcessError) as e:
        raise BenchError(f"--committed: git cannot list the committed files of {what} ({e})") from None
    return [f for f in out if f]


def build_committed_report(roots: list[str], out: str | Path, **kw) -> dict:
    """:func:`build_report` of the run records of the last commit under ``roots`` (the committed
    runs as committed: not runs still going in the working tree, nor local changes to committed
    files), written to ``out``. The records are taken from HEAD (``git archive``) into a scratch
    tree in the same places relative to the repository (and ``out`` with them), so that the
    report's links are the ones a report built in the checkout has; errors name the checkout's
    paths, not the scratch tree's."""
    import io
    import subprocess
    import tarfile
    import tempfile

    out = Path(out).resolve()
    try:
        rel_out = out.relative_to(ROOT)
        rel_roots = [Path(r).resolve().relative_to(ROOT) for r in roots]
    except ValueError:
        raise BenchError(f"--committed: the runs and --out must lie inside the repository ({ROOT})") from None
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for rel in rel_roots:
            if not _tracked(rel, rel):
                raise BenchError(f"--committed: the last commit holds no run records under {rel}")
            try:
                tar = subprocess.run(["git", "archive", "--format=tar", "HEAD", "--", str(rel)], cwd=ROOT,
                                     capture_output=True, check=True).stdout
                with tarfile.open(fileobj=io.BytesIO(tar)) as t:
                    t.extractall(tmp, filter="data")
            except (OSError, subprocess.CalledProcessError, tarfile.TarError) as e:
                raise BenchError(f"--committed: git cannot give the committed files of {rel} ({e})") from None
        try:
            res = build_report([str(tmp / r) for r in rel_roots], tmp / rel_out, **kw)
        except BenchError as e:
            raise BenchError(str(e).replace(str(tmp), str(ROOT))) from None
        install_report(tmp / rel_out, out)
    return {**res, "out": out}


def _build_report(roots, out, compare, draw, curves="band", baseline=None, page: Path | None = None) -> dict:
    """The report's files into ``out``; ``page``: the folder they will be read from (their links
    to the runs are relative to it; default ``out``)."""
    page = Path(page or out)
    runs = load_runs(roots)
    if not runs:
        raise BenchError(f"no run folders (config.json + metrics.jsonl) under {', '.join(map(str, roots))}")
    check_unique(runs)
    main_runs = [r for r in runs if " " not in r.algo]  # sweeps ("pbrs c=0.3") go to Figure 2 only
    drawn_runs = [r for r in main_runs if not draw or r.algo in draw]
    complete = per_algo_scores(drawn_runs)  # the aggregates' and the baseline comparison's input
    if baseline is not None and baseline not in complete:  # checked before anything is written
        raise BenchError(f"--baseline {baseline}: no complete runs of it{' among --algos' if draw else ''}; "
                         f"algorithms with complete runs{' there' if draw else ''}: "
                         f"{', '.join(sorted(complete)) or 'none'}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tab = build_table(main_runs)
    write_tables(tab, out)
    (out / "table_best.md").write_text(to_markdown(build_table(main_runs, which="best")))
    write_csv(final_scores_rows(runs), out / "scores.csv")
    figures = []
    if draw:
        unknown = sorted(set(draw) - {r.algo for r in main_runs})
        if unknown:
            raise BenchError(f"--algos: no runs of {', '.join(unknown)}; algorithms here: "
                             f"{', '.join(sorted({r.algo for r in main_runs}))}")
    if plots.learning_curves(drawn_runs, out / "learning_curves.png", curves):
        figures.append(("learning_curves.png", "Learning curves: D4RL-normalised score against gradient steps, "
                                               "one panel per task, " + ("IQM over seeds with its 95% bootstrap "
                                                                         "interval." if curves == "iqm" else
                                                                         "mean ± sample std band over seeds.")))
    f1_rows = ("Top rows: mean and std of the shift b_k(s) over training (CQL: its equivalent constant "
               "alpha/2). Third row: histograms of ||a_hat - a||^2 at the last evaluation. Bottom: the value gap "
               "E[Q(s,a) - E Q(s,a_ood)], a_ood half uniform, half policy. Bands: ± the sample std over seeds.")
    for name, a, b, tasks, what in figure1_panels(main_runs):
        if plots.figure1(main_runs, out / name, a, b, tasks):
            figures.append((name, f"Figure 1 (PBRS paper){what}: {a} vs {b}. " + f1_rows))
    if plots.tuning_budget(runs, out / "tuning_budget.png"):
        figures.append(("tuning_budget.png", "What tuning costs (Unifloral's protocol): for each algorithm whose runs "
                                             "sweep a hyperparameter, the expected score of the policy a UCB bandit "
                                             "deploys after k online episodes, over all its swept policies and over "
                                             "its default setting's alone (from each run's kept final evaluation)."))
    if plots.figure2(runs, out / "figure2.png"):
        figures.append(("figure2.png", "Figure 2 (PBRS paper): each PBRS reading's final score for each c of its "
                                       "sweep, per task (its default c hatched)."))
    agg = {}
    pi, pi_notes = {}, {}
    scores, common, left_out = aggregate_selection(complete)
    if scores:
        agg = plots.aggregates(scores, out / "aggregates.png", out / "performance_profile.png",
                               label=protocol_label(main_runs))
        figures.append(("aggregates.png", "Median, IQM, mean and optimality gap over all tasks and seeds with 95% "
                                          "stratified-bootstrap confidence intervals (Agarwal et al. 2021)."))
        figures.append(("performance_profile.png", "Performance profile: fraction of runs above each score, with "
                                                   "its pointwise 95% stratified-bootstrap band."))
        if not compare and "pbrs" in scores:  # by default PBRS against each other algorithm, on the aggregates' tasks
            for a in [a for a in scores if a != "pbrs"]:
                _improvement(pi, pi_notes, "pbrs", a, scores["pbrs"], scores[a])
    if compare:  # the pair asked for, over every task both have complete runs on
        x, y = compare
        missing = [a for a in compare if a not in complete]
        if missing:
            raise BenchError(f"--compare {','.join(compare)}: no complete runs of {', '.join(missing)}; algorithms with "
                             f"complete runs: {', '.join(sorted(complete)) or 'none'}")
        shared = sorted(set(complete[x]) & set(complete[y]))
        if not shared:
            raise BenchError(f"--compare {','.join(compare)}: no task has complete runs of both ({x}: "
                             f"{', '.join(sorted(complete[x]))}; {y}: {', '.join(sorted(complete[y]))}), so P({x} > {y}) "
                             f"has nothing to compare")
        fewer = len(shared) < len(set(complete[x]) | set(complete[y]))
        _improvement(pi, pi_notes, x, y, {t: complete[x][t] for t in shared}, {t: complete[y][t] for t in shared},
                     f"over the {len(shared)} task(s) both have: {', '.join(shared)}" if fewer else "")
    vs_base = baseline_comparison(complete, baseline or "cql")
    if vs_base:
        (out / f"vs_{vs_base[0]['base']}.md").write_text(baseline_markdown(vs_base))
    # each variant (pbrs+cql, pbrs+tanh, brs+cql) against the algorithm it varies, task by task
    variants = [row for base in sorted({a.split("+")[0] for a in complete if "+" in a})
                for row in baseline_comparison(complete, base, [a for a in complete if a.split("+")[0] == base
                                                                and "+" in a])]
    if variants:
        (out / "variants.md").write_text("# Each variant against the algorithm it varies\n\n"
                                         + baseline_markdown(variants, base_column="base"))
    rel = [os.path.relpath(Path(r).resolve(), page.resolve()) for r in roots]  # no machine-specific paths
    evals = min((len(r.evals) for r in main_runs if r.evals), default=10)
    seeds = min((c.seeds for (_, a), c in tab.cells.items() if c.status == "ok" and (a in scores or not scores)),
                default=0)  # of the algorithms the aggregates keep
    drawn = {f for f, _ in figures}
    omitted = []
    if "figure1.png" not in drawn:
        omitted.append("Figure 1: it needs CQL and PBRS runs on the same task")
    if "figure2.png" not in drawn:
        omitted.append("Figure 2: it needs a PBRS sweep (bench run --algo pbrs --sweep c=0.3,0.5,0.7,0.9)")
    if "aggregates.png" not in drawn:
        omitted.append("Aggregates: they need complete runs of every algorithm on common tasks")
    if not pi:
        omitted.append("P(improvement): it needs complete runs of PBRS (or --compare's first) beside another's")
    if left_out:
        omitted.append("Aggregates and P(improvement) leave out " + ", ".join(left_out) +
                       ": aggregates need every algorithm on the same tasks")
    links = [(f"{r.task} / {r.algo} / seed {r.seed}", os.path.relpath(r.path.resolve(), page.resolve()))
             for r in sorted(runs, key=lambda r: (r.task, r.algo, r.seed)) if not r.damage]
    figures = [(f, c, _png_width(out / f)) for f, c in figures]
    (out / "index.html").write_text(_html(tab, agg, pi, figures, sorted(common), rel, protocol_label(runs),
                                          evals, seeds, omitted, links, vs_base, pi_notes))
    figures = [(f, c) for f, c, _ in figures]
    return {"table": tab, "aggregates": agg, "prob_improvement": pi, "prob_improvement_caveats": pi_notes,
            "vs_baseline": vs_base, "damaged": [(r.path, r.damage) for r in runs if r.damage],
            "figures": [f for f, _ in figures], "out": out,
            "markdown": (out / "table.md").read_text()}


#: The PBRS paper draws Figure 1 on walker2d-medium and walker2d-medium-expert.
FIGURE1_PAPER_TASKS = ("walker2d-medium", "walker2d-medium-expert")


def figure1_panels(runs) -> list[tuple[str, str, str, list[str] | None, str]]:
    """The Figure 1s a report draws, as (file, CQL's label, PBRS's label, tasks, what): on the
    paper's own tasks (walker2d medium and medium-expert, as D4RL files or replicas) when CQL and a
    PBRS reading have runs there, with the sec. 4.3 reading (pbrs+cql) where it has them, and the
    other tasks (hopper's) as a second figure with sec. 4.4's pbrs; else one figure on every task."""
    def pbrs_on(tasks):
        have = {(r.task, r.algo) for r in runs}
        for b in ("pbrs+cql", "pbrs"):
            if any((t, "cql") in have and (t, b) in have for t in tasks):
                return b
        return None

    tasks = sorted({r.task for r in runs})

    def of(kind: str) -> list[str]:
        return [t for t in tasks if t in (f"walker2d-{kind}-v2", f"walker2d-{kind}-replica")]

    paper, what = of("medium") + of("medium-expert"), " on the paper's walker2d tasks"
    if not of("medium-expert") and of("medium-replay"):  # the medium-expert runs are not there (yet)
        paper += of("medium-replay")
        what = " on walker2d (medium-replay standing in for medium-expert, which has no runs of both here)"
    b = pbrs_on(paper) if paper else None
    if not b:
        return [("figure1.png", "cql", "pbrs", None, "")]
    rest = [t for t in tasks if t not in paper]
    out = [("figure1.png", "cql", b, paper, what)]
    if pbrs_on(rest):
        out.append(("figure1_other.png", "cql", "pbrs", rest, " on the other tasks"))
    return out


def baseline_comparison(scores: dict, base: str, algos: list[str] | None = None) -> list[dict]:
    """Each algorithm against ``base`` (CQL by default), task by task and over the tasks both
    cover when an algorithm covers all of ``base``'s: its seeds, its IQM and P(X > base), each with
    a 95% stratified-bootstrap interval over seeds. Per task, so that an algorithm whose grid is
    still filling (runs on one task of two) is compared where it has runs, not left out."""
    if base not in scores:
        return []
    rows = []
    base_tasks = sorted(scores[base])
    for algo in sorted(a for a in (scores if algos is None else algos) if a != base and a in scores):
        have = [t for t in base_tasks if t in scores[algo]]
        groups = [([t], t) for t in have]
        if len(base_tasks) > 1 and len(have) == len(base_tasks):
            groups.append((have, "all tasks"))
        for tasks, name in groups:
            x = {t: scores[algo][t] for t in tasks}
            y = {t: scores[base][t] for t in tasks}
            seeds, base_seeds = min(len(v) for v in x.values()), min(len(v) for v in y.values())
            # a side with one seed on a task adds nothing to the stratified bootstrap: the interval leaves
            # out its spread, and has no width at all when every side of every task has one seed
            one_seed = [(a, t) for t in tasks for a, v in ((algo, x), (base, y)) if len(v[t]) < 2]
            p = stats.stratified_bootstrap_ci(stats.probability_of_improvement, x, y)
            reach = stats.support(stats.probability_of_improvement, x, y)
            no_interval = len(one_seed) == 2 * len(tasks)
            said = f"{seeds} seed{'' if seeds == 1 else 's'} against {base_seeds}"
            # a side with one seed on a task: the interval leaves out that side's spread (and has no
            # width at all with one seed a side everywhere), so it bears no verdict
            sides = sorted({a for a, _ in one_seed})
            if no_interval:
                text = (f"{name}: no verdict between {algo} and {base}: one seed a side, so there is no interval "
                        f"(P({algo} > {base}) = {p[0]:.2f} from one seed of each).")
            elif one_seed:
                where = "" if name != "all tasks" else " on " + ", ".join(sorted({t for _, t in one_seed}))
                text = (f"{name}: no verdict between {algo} and {base} yet: {' and '.join(sides)} "
                        f"{'has' if len(sides) == 1 else 'have'} one seed{where}, whose spread the interval leaves "
                        f"out (P({algo} > {base}) = {p[0]:.2f} [{p[1]:.2f}, {p[2]:.2f}], {said}).")
            else:
                text = stats.verdict(algo, base, name, p, reach, said)
            rows.append({"algo": algo, "base": base, "task": name, "seeds": seeds, "base_seeds": base_seeds,
                         "no_interval": no_interval, "one_seed": one_seed,
                         "iqm": stats.stratified_bootstrap_ci(stats.iqm, x),
                         "base_iqm": stats.stratified_bootstrap_ci(stats.iqm, y),
                         "p": p, "p_reach": reach,
                         "methods": {stats.ci_method(stats.iqm, x), stats.ci_method(stats.iqm, y),
                                     stats.ci_method(stats.probability_of_improvement, x, y)},
                         "verdict": text})
    return rows


def _improvement(pi: dict, notes: dict, x: str, a: str, sx: dict, sa: dict, where: str = "") -> None:
    """P(x > a) over the tasks of ``sx``/``sa`` (task -> seeds' scores) into ``pi``, and into
    ``notes`` what its interval leaves out (a side with one seed on a task, as the baseline rows
    say it) and, in ``where``, the tasks it is over when they are fewer than the report's."""
    pi[(x, a)] = stats.stratified_bootstrap_ci(stats.probability_of_improvement, sx, sa)
    ones = [(b, t) for t in sorted(sx) for b, s in ((x, sx), (a, sa)) if len(s[t]) == 1]
    said = [where] if where else []
    if ones:
        said.append(interval_caveat({"no_interval": len(ones) == 2 * len(sx), "one_seed": ones, "task": "all tasks"}))
    if said:
        notes[(x, a)] = "; ".join(said)


def interval_caveat(row: dict) -> str:
    """What a :func:`baseline_comparison` row's interval leaves out, in words ("" when nothing):
    the spread of each side that has one seed on a task."""
    if row["no_interval"]:
        return "1 seed a side: no interval"
    if not row["one_seed"]:
        return ""
    sides = [a if row["task"] != "all tasks" else f"{a} on {t}" for a, t in row["one_seed"]]
    return f"1 seed of {', '.join(sides)}: the interval leaves out {'its' if len(sides) == 1 else 'their'} spread"


def baseline_markdown(rows: list[dict], base_column: str | None = None) -> str:
    """The rows of :func:`baseline_comparison` as a markdown table (``vs_<base>.md``); with
    ``base_column``, rows against several bases, each named in a column of that title."""
    if not rows:
        return ""
    base = base_column or rows[0]["base"]
    first = f"| algorithm | {base} | task" if base_column else "| algorithm | task"
    lines = [f"{first} | seeds | IQM [95% CI] | {base} IQM [95% CI] | P(X > {base}) [95% CI] | verdict |",
             "|---|---|---|---|---|---|---|" + ("---|" if base_column else "")]
    for r in rows:
        (i, il, ih), (b, bl, bh), (p, pl, ph) = r["iqm"], r["base_iqm"], r["p"]
        one = f" ({c})" if (c := interval_caveat(r)) else ""
        who = f"| {r['algo']} | {r['base']}" if base_column else f"| {r['algo']}"
        lines.append(f"{who} | {r['task']} | {r['seeds']} vs {r['base_seeds']}{one} | "
                     f"{i:.1f} [{il:.1f}, {ih:.1f}] | {b:.1f} [{bl:.1f}, {bh:.1f}] | {p:.2f} [{pl:.2f}, {ph:.2f}] | "
                     f"{r['verdict']} |")
    methods = set().union(*(r["methods"] for r in rows))
    return "\n".join(lines) + ("\n\nComplete runs only; each seed's D4RL-normalised final score (as in Table 1); "
                               "seeds: the fewest over the row's tasks. IQM: interquartile mean over the row's runs "
                               "(all runs while there are fewer than 4; over all tasks, the runs of every task "
                               "pooled); P(X > Y): the probability that a run of X beats a run of Y (Mann-Whitney, "
                               "averaged over the tasks). Intervals: 95% percentile intervals of the stratified "
                               "bootstrap over seeds, " + BOOTSTRAP_METHOD[frozenset(methods)] + ", to which a side "
                               "with one seed on a task adds none of its spread (the row says so). Verdict: 'better' "
                               "or 'worse' where P's interval excludes 0.5, 'no evidence of a difference' where it "
                               "holds 0.5, with a note where P cannot reach 0.5 or 1 over the seeds at hand; none "
                               "while a side has one seed on a task.\n")


#: How the intervals of a table were computed, in words, by the set of methods its cells used.
BOOTSTRAP_METHOD = {
    frozenset({"exact"}): "computed exactly (every resample of the seeds enumerated with its multinomial "
                          "probability; no random draws)",
    frozenset({"drawn"}): f"from {stats.DRAWS:,} seeded draws (too many resamples to enumerate)",
    frozenset({"exact", "drawn"}): f"computed exactly where the resamples number at most {stats.EXACT_MAX:,}, "
                                   f"else from {stats.DRAWS:,} seeded draws (P(X > Y) is always exact)",
}


def aggregate_selection(scores: dict) -> tuple[dict, set, list[str]]:
    """Aggregates need every algorithm on the same tasks. When some algorithms have complete runs
    on every task and others on fewer (a grid still filling), keep all tasks and leave those
    others out, named; when no two algorithms cover every task, keep the tasks all have.
    Returns (scores restricted, the tasks, what was left out and why)."""
    if not scores:
        return {}, set(), []
    tasks = set().union(*(set(v) for v in scores.values()))
    full = {a: v for a, v in scores.items() if set(v) == tasks}
    if len(full) >= 2 and len(full) < len(scores):
        return full, tasks, [f"{a} (runs on {len(v)} of {len(tasks)} tasks)" for a, v in sorted(scores.items())
                             if a not in full]
    common = set.intersection(*(set(v) for v in scores.values()))
    return ({a: {t: v[t] for t in common} for a, v in scores.items()} if common else {}), common, []


def _png_width(path: Path) -> int:
    """A PNG's width in pixels (from its IHDR chunk)."""
    with open(path, "rb") as f:
        head = f.read(24)
    return int.from_bytes(head[16:20], "big")


_FIGURE_NAMES = {"learning_curves.png": "learning curves", "figure1.png": "Figure 1, CQL vs PBRS",
                 "figure2.png": "Figure 2, PBRS over c", "aggregates.png": "aggregates",
                 "performance_profile.png": "performance profile"}

#: Figures are drawn at 300 dpi; shown at 96 CSS pixels per inch, every figure's text is one size.
_CSS_PER_PX = 96 / 300


def _html(tab, agg, pi, figures, common_tasks, roots, protocol: str = "", evals_per_run: int = 10,
          min_seeds: int = 0, omitted: list[str] | None = None, runs: list[tuple[str, str]] | None = None,
          vs_base: list[dict] | None = None, pi_notes: dict | None = None) -> str:
    e = html.escape
    k = min(evals_per_run, 10)
    final_note = ("the mean of its last 10 evaluations" if k >= 10 else
                  f"the mean of its last {k} of 10 evaluations: these runs have {evals_per_run} evaluations")
    reported_note = ('Grey columns are published numbers ("reported"), not results of this suite.'
                     if tab.reported_cols else "No published column: no row is a D4RL task (published numbers "
                                               "are for D4RL's data, not for replicas).")
    ci_note = (" With one seed per task the bootstrap intervals have no width: they say nothing about spread."
               if min_seeds == 1 else "")
    omitted_html = "".join(f"<li>{e(o)}</li>" for o in (omitted or []))
    head = "".join(f"<th>{e(c)}</th>" for c in header(tab) + ["seeds, steps"])
    rows = []
    for t in tab.tasks:
        cells = [fmt_cell(tab.cells[(t, a)], bold=lambda s: f"<b>{s}</b>") for a in tab.algos]
        cells = [(c if "<b>" in c else e(c)).replace(" (own ", "<br>(own ") for c in cells]
        cls = ["" if tab.cells[(t, a)].status == "ok" else ' class="gap"' for a in tab.algos]
        rep = [e(reported_cell(tab, t, s, a)) for s, a in tab.reported_cols]
        rows.append(f"<tr><td>{e(row_label(tab, t))}</td>" + "".join(f"<td{k}>{c}</td>" for k, c in zip(cls, cells, strict=True))
                    + "".join(f'<td class="rep">{c}</td>' for c in rep) + f"<td>{e(seeds_steps(tab, t))}</td></tr>")
    total = "".join(f"<td>{tab.totals[a].mean:.1f}</td>" if tab.totals[a].status == "ok" else "<td class='gap'>incomplete</td>"
                    for a in tab.algos) + "".join(f'<td class="rep">{e(reported_total(tab, s, a))}</td>'
                                                 for s, a in tab.reported_cols)
    rows.append(f"<tr class='total'><td><b>Total</b></td>{total}<td></td></tr>")
    notes = "".join(f"<li>{e(n)}</li>" for n in tab.notes)
    agg_rows = "".join(
        f"<tr><td>{e(a)}</td>" + "".join(f"<td>{p:.1f} [{lo:.1f}, {hi:.1f}]</td>" for p, lo, hi in v.values()) + "</tr>"
        for a, v in agg.items())
    pi_rows = "".join(f"<tr><td>P({e(x)} &gt; {e(a)})</td><td>{p:.2f} [{lo:.2f}, {hi:.2f}]"
                      f"{e(f' ({n})') if (n := (pi_notes or {}).get((x, a))) else ''}</td></tr>"
                      for (x, a), (p, lo, hi) in pi.items())
    base = vs_base[0]["base"] if vs_base else ""
    base_rows = "".join(
        f"<tr><td>{e(r['algo'])}</td><td>{e(r['task'])}</td><td>{r['seeds']} vs {r['base_seeds']}"
        f"{e(f' ({c})') if (c := interval_caveat(r)) else ''}</td>"
        + "".join(f"<td>{v:.{d}f} [{lo:.{d}f}, {hi:.{d}f}]</td>" for (v, lo, hi), d in
                  ((r["iqm"], 1), (r["base_iqm"], 1), (r["p"], 2))) + "</tr>" for r in vs_base or [])
    base_table = (f'<h3 id="vs-baseline">Against {e(base)}, task by task</h3><table><tr><th>algorithm</th><th>task</th>'
                  f'<th>seeds</th><th>IQM [95% CI]</th><th>{e(base)} IQM [95% CI]</th><th>P(X &gt; {e(base)}) [95% CI]'
                  f'</th></tr>{base_rows}</table><p>Also as <a href="vs_{e(quote(base))}.md">vs_{e(base)}.md</a>. '
                  f'Complete runs only, each task on its own and, for an algorithm with runs on all of them, over all '
                  f'tasks.</p>' if base_rows else "")
    figs = "".join(f'<figure id="fig-{e(f.rsplit(".", 1)[0])}"><img src="{f}" alt="{e(c)}" '
                   f'style="width:{round(w * _CSS_PER_PX)}px"><figcaption>{e(c)}</figcaption></figure>'
                   for f, c, w in figures)
    toc = " · ".join(f'<a href="#fig-{e(f.rsplit(".", 1)[0])}">{e(_FIGURE_NAMES.get(f, f))}</a>' for f, _, _ in figures)
    run_rows = "".join(f'<li>{e(name)}: <a href="{e(quote(path))}/config.json">config.json</a>, '
                       f'<a href="{e(quote(path))}/metrics.jsonl">metrics.jsonl</a></li>' for name, path in runs or [])
    return f"""<!doctype html><html><head><meta charset="utf-8"><title>offline-rl-bench report</title>
<style>
body {{ font-family: sans-serif; margin: 2em; max-width: 1400px; }}
table {{ border-collapse: collapse; margin: 1em 0; font-size: 13px; }}
th, td {{ border: 1px solid #ccc; padding: 4px 8px; text-align: right; }} td {{ white-space: nowrap; }}
th {{ background: #f3f3f3; }} td:first-child {{ text-align: left; white-space: nowrap; }}
td:first-child, th:first-child {{ position: sticky; left: 0; background: #fff; z-index: 1; }}
th:first-child {{ background: #f3f3f3; }}
nav {{ margin: 0 0 1em 0; line-height: 1.6; }}
td.gap {{ color: #a33; font-style: italic; }} td.rep {{ color: #555; background: #fafafa; }}
tr.total td {{ border-top: 2px solid #888; }}
figure {{ margin: 1.5em 0; }} img {{ max-width: 100%; border: 1px solid #eee; }}
figcaption {{ color: #444; font-size: 13px; max-width: 900px; }}
</style></head><body>
<h1>offline-rl-bench report</h1>
<nav><b>Contents:</b> <a href="#table1">Table 1</a> · <a href="#aggregates">Aggregates</a> ·
<a href="#figures">Figures</a> ({toc}) · <a href="#runs">Runs</a> (each run's config and records)</nav>
<p>Runs from: {e(', '.join(map(str, roots)))} (relative to this page; {e(protocol)}). A cell is the mean ± sample std over seeds (n - 1; the mean alone for one seed) of each seed's final score
({e(final_note)}), D4RL-normalised (x100). Bold: the best cell of its row.
{e(reported_note)}</p>
<h2 id="table1">Table 1</h2>
<div style="overflow-x:auto"><table><tr>{head}</tr>{''.join(rows)}</table></div>
<ul>{notes}</ul>
<p>Files: <a href="table.md">table.md</a>, <a href="table.csv">table.csv</a>, <a href="table.tex">table.tex</a>,
<a href="table_best.md">table_best.md</a> (CORL's "best": each seed's highest evaluation, beside this "last"),
<a href="scores.csv">scores.csv</a> (one row per seed: last and best).</p>
<h2 id="aggregates">Aggregates</h2>
<p>Over the tasks every algorithm kept has ({e(', '.join(common_tasks)) or 'none'}), complete runs only.{e(ci_note)}</p>
<table><tr><th>algorithm</th>{"".join(f"<th>{e(n.lower())} [95% CI]</th>" for n, _ in plots.AGGREGATES)}</tr>{agg_rows}</table>
{"<table><tr><th>probability of improvement</th><th>estimate [95% CI]</th></tr>" + pi_rows + "</table>" if pi_rows else ""}
{base_table}
<h2 id="figures">Figures</h2>{figs}{"<p>Not drawn:</p><ul>" + omitted_html + "</ul>" if omitted_html else ""}
<h2 id="runs">Runs</h2>
<details><summary>{len(runs or [])} run folders: each one's config.json (every hyperparameter and where it came from, the
dataset's sha256, the stack and CPU) and metrics.jsonl (every record)</summary><ul>{run_rows}</ul></details>
</body></html>
"""
