"""The report's figures (matplotlib, Agg): learning curves, the PBRS paper's Figure 1 (CQL vs
PBRS properties) and Figure 2 (the ablation over c), and rliable-style aggregates."""

from __future__ import annotations

import textwrap
from collections import defaultdict
from pathlib import Path

import numpy as np

from offline_rl_bench.eval.evaluate import MAX_ENVS
from offline_rl_bench.eval.scores import normalized_score
from offline_rl_bench.report import stats
from offline_rl_bench.report.runs import RunData, protocol_label
from offline_rl_bench.report.table import _algo_key, _task_key
from offline_rl_bench.report.tuning import ucb_curve


def _fit(fig, text: str, fontsize: float) -> str:
    """``text`` wrapped to the figure's width (about 0.6 fontsize-wide characters per point),
    so that no title is cut at the figure's edge."""
    width = max(20, int(fig.get_figwidth() * 72 / (0.6 * fontsize)))
    return "\n".join(textwrap.fill(part, width) for part in text.split("\n"))

def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _grid(n: int, ncols: int = 3):
    ncols = max(1, min(ncols, n))
    return (n + ncols - 1) // ncols, ncols


def _matrix(runs: list[RunData], key: str, source: str = "evals"):
    """(steps, values: seeds x steps) of a per-step metric, on the steps all seeds have."""
    per = []
    for r in runs:
        recs = r.evals if source == "evals" else [x for x in r.train if x.get("phase") == "main"]
        per.append({x["step"]: x[key] for x in recs if isinstance(x.get(key), (int, float))})
    common = sorted(set.intersection(*(set(p) for p in per))) if per else []
    return np.array(common), np.array([[p[s] for s in common] for p in per], dtype=float).reshape(len(per), len(common))


def _series(runs: list[RunData], key: str, source: str = "evals"):
    """(steps, mean, std) over seeds of a per-step metric, on the steps all seeds have."""
    x, m = _matrix(runs, key, source)
    if not len(x):
        return np.array([]), np.array([]), np.array([])
    return x, m.mean(0), (m.std(0, ddof=1) if len(m) > 1 else np.zeros(m.shape[1]))


def _iqm_band(m: np.ndarray, reps: int = 500, seed: int = 0):
    """(IQM, low, high) over seeds at each step: rliable's interquartile mean and its 95%
    percentile-bootstrap interval, resampling seeds."""
    from scipy.stats import trim_mean

    rng = np.random.default_rng(seed)
    point = trim_mean(m, 0.25, axis=0)
    draws = np.stack([trim_mean(m[rng.integers(0, len(m), len(m))], 0.25, axis=0) for _ in range(reps)])
    lo, hi = np.percentile(draws, [2.5, 97.5], axis=0)
    return point, lo, hi


#: What the learning curves draw over seeds: the mean with a ± std band, or the IQM with its
#: 95% bootstrap interval (``bench report --curves iqm``).
CURVES = ("band", "iqm")


def learning_curves(runs: list[RunData], path: Path, curves: str = "band") -> bool:
    plt = _plt()
    by_task = defaultdict(lambda: defaultdict(list))
    for r in runs:
        by_task[r.task][r.algo].append(r)
    tasks = sorted(by_task, key=_task_key)
    if not tasks:
        return False
    nr, nc = _grid(len(tasks))
    fig, axes = plt.subplots(nr, nc, figsize=(5.2 * nc, 3.6 * nr), squeeze=False)
    for ax, task in zip(axes.flat, tasks, strict=False):
        for algo in sorted(by_task[task], key=_algo_key):
            x, vals = _matrix(by_task[task][algo], "score_mean")
            if len(x):
                n = len(by_task[task][algo])
                c, ls, lw = _style(algo)
                if curves == "iqm":
                    mid, lo, hi = _iqm_band(vals)
                else:
                    mid, sd = vals.mean(0), (vals.std(0, ddof=1) if len(vals) > 1 else np.zeros(vals.shape[1]))
                    lo, hi = mid - sd, mid + sd
                ax.plot(x, mid, label=f"{algo} ({n} seed{'s' if n > 1 else ''})", color=c, ls=ls, lw=lw)
                ax.fill_between(x, lo, hi, alpha=0.12, color=c, lw=0)
        ax.set_title(task, fontsize=10)
        ax.set_xlabel("gradient steps")
        ax.set_ylabel("D4RL-normalised score")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(tasks):]:
        ax.axis("off")
    seen = {}
    for ax in axes.flat:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            seen.setdefault(lab.split(" (")[0], h)
    fig.legend(list(seen.values()), list(seen), loc="center left", bbox_to_anchor=(1.0, 0.5), frameon=False,
               title="algorithm")
    what = "IQM over seeds, 95% bootstrap CI" if curves == "iqm" else "mean ± sample std over seeds"
    fig.suptitle(_fit(fig, f"Learning curves: {what} ({protocol_label(runs)})", 11), fontsize=11)
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    _save(fig, path, bbox_inches="tight")
    plt.close(fig)
    return True


#: One colour, line style and width per algorithm and variant, the same in every figure and every
#: report, from colour-blind-safe palettes (Okabe and Ito 2008; Paul Tol's "muted"): PBRS
#: (vermillion) and CQL (blue), the suite's subject, solid and heavier; each reading of PBRS and BRS
#: its own colour and dash; the floor (BC) dotted black. Every pair of labels differs in colour
#: by at least a CIELAB distance of 15, or by 8 with another dash, also as a deuteranope or a
#: protanope sees them (tests/test_report.py checks every label the shipped grids can make).
STYLES = {
    "cql": ("#0072B2", "-", 2.4), "pbrs": ("#D55E00", "-", 2.4),
    "pbrs+cql": ("#CC79A7", "--", 2.0), "pbrs+tanh": ("#E69F00", "-.", 1.8),
    "brs": ("#009E73", "--", 1.8), "brs+cql": ("#56B4E9", (0, (5, 1, 1, 1)), 1.8),
    "bc": ("#000000", ":", 1.6), "td3bc": ("#117733", "-", 1.5), "iql": ("#6699CC", "-", 1.5),
    "td3cvae": ("#332288", "-.", 1.4), "uwac": ("#DDCC77", "-.", 1.4), "mopo": ("#88CCEE", "-.", 1.4),
    "rebrac": ("#228833", "--", 1.4), "sacn": ("#EE6677", ":", 1.4), "edac": ("#AA3377", ":", 1.4),
    "sac": ("#4477AA", (0, (3, 1, 1, 1, 1, 1)), 1.2),
}
_OTHER = ("#BBBBBB", "-", 1.2)
#: The dash of a sweep member (``pbrs c=0.3``): its algorithm's hue, darker or lighter by value.
SWEEP_DASH = (0, (1, 1))


def _shade(color: str, t: float) -> str:
    """``color`` mixed with black (t < 0) or white (t > 0) by |t|."""
    rgb = [int(color[i:i + 2], 16) for i in (1, 3, 5)]
    to = 0 if t < 0 else 255
    return "#" + "".join(f"{round(v + (to - v) * abs(t)):02x}" for v in rgb)


def _style(algo: str) -> tuple[str, str, float]:
    """(colour, line style, width) of an algorithm, a variant (``pbrs+cql``, each its own entry in
    :data:`STYLES`) or a sweep member (``pbrs c=0.3``: its algorithm's hue, darker for the lower
    values and lighter for the higher, dotted, so that it sits beside its algorithm and is told
    apart from it and from the other values). A variant without an entry of its own takes its
    algorithm's hue lightened, with a dash-dot-dot line."""
    name, _, swept = algo.partition(" ")
    if name in STYLES:
        c, ls, lw = STYLES[name]
    else:
        base = name.partition("+")[0]
        c, ls, lw = STYLES.get(base, _OTHER)
        if base in STYLES:
            c, ls, lw = _shade(c, 0.5), (0, (3, 1, 1, 1, 1, 1)), max(lw - 0.4, 1.2)
    if swept:
        try:
            v = float(swept.split("=", 1)[1])
        except (IndexError, ValueError):
            v = 0.5
        # c in (0, 1) for PBRS; other fields on any scale: the position in (0, 1) by a squashing
        pos = v if 0 < v < 1 else v / (1 + abs(v))
        return _shade(c, max(-0.55, min(0.6, 1.3 * (pos - 0.5)))), SWEEP_DASH, max(lw - 0.6, 1.1)
    return c, ls, lw


def _color(algo: str) -> str:
    return _style(algo)[0]


#: Whether the PDFs keep the figure's title (``bench report --no-titles``: a paper sets its own
#: caption). The PNGs, which the HTML report shows, always keep it; panel titles (task names) stay.
PDF_TITLES = {"on": True}


#: No creation date in the PDFs, so that a report rebuilt from the same records is the same bytes.
PDF_METADATA = {"CreationDate": None}


def _save(fig, path: Path, **kw) -> None:
    """PNG at 300 dpi and a PDF beside it, for papers."""
    fig.savefig(path, dpi=300, **kw)
    if not PDF_TITLES["on"]:
        if fig._suptitle is not None:
            fig._suptitle.set_visible(False)
        elif len(fig.axes) == 1:  # a one-panel figure without a suptitle: its axes title is the figure's
            fig.axes[0].title.set_visible(False)
    fig.savefig(path.with_suffix(".pdf"), metadata=PDF_METADATA, **kw)


def figure1(runs: list[RunData], path: Path, a: str = "cql", b: str = "pbrs", tasks: list[str] | None = None) -> bool:
    """PBRS paper Figure 1: shift b_k(s) mean and std (top), action-distance histograms (middle),
    value gap between in-distribution and OOD actions (bottom), CQL vs PBRS, one column per task.

    The shift is drawn as the equivalent shift of the Bellman target in reward units, the
    convention of ``bench verify theorem1`` too: PBRS's b_k(s) as it is added to the target, and
    CQL's constant alpha/2 (in the backbone's mean((Q - y)^2) loss CQL(alpha) is BRS with
    b = alpha/2; in the paper's 1/2-squared-error form it is b = alpha)."""
    plt = _plt()
    groups = defaultdict(lambda: defaultdict(list))
    for r in runs:
        if r.algo in (a, b):
            groups[r.task][r.algo].append(r)
    tasks = [t for t in sorted(groups, key=_task_key) if a in groups[t] and b in groups[t]
             and (tasks is None or t in tasks)]
    if not tasks:
        return False
    fig, axes = plt.subplots(4, len(tasks), figsize=(max(7.0, 5.2 * len(tasks)), 12.5), squeeze=False)
    colors = {a: _color(a), b: _color(b)}
    for j, task in enumerate(tasks):
        for algo in (a, b):
            rs = groups[task][algo]
            alpha = rs[0].config.get("hparams", {}).get("cql_alpha")
            name = f"{algo} ($\\alpha$ = {alpha:g}: $b = \\alpha/2$)" if algo == a and alpha is not None else algo
            n = f", n = {len(rs)}"
            for i, (key, ylabel) in enumerate((("shift/mean", r"mean of $b_k(s)$ (reward units)"),
                                               ("shift/std", r"std of $b_k(s)$ over states"))):
                x, m, sd = _series(rs, key, "train")
                if len(x):
                    axes[i, j].plot(x, m, color=colors[algo], label=name + n)
                    axes[i, j].fill_between(x, m - sd, m + sd, color=colors[algo], alpha=0.2)
                axes[i, j].set_ylabel(ylabel)
            # (runs still in training may have no evaluation yet: nothing of theirs to draw)
            d = np.concatenate([r.evals[-1].get("action_dist_sample", []) for r in rs if r.evals] or [np.empty(0)])
            if len(d):
                # the x-axis to the 99th percentile of both algorithms' distances: the long tail of a
                # few far actions would squash the mass near 0 into one bin
                both = np.concatenate([x.evals[-1].get("action_dist_sample", []) for al in (a, b)
                                       for x in groups[task][al] if x.evals] or [np.empty(0)])
                top = float(np.percentile(both, 99)) if len(both) else float(d.max())
                axes[2, j].hist(d, bins=40, range=(0.0, max(top, 1e-6)), histtype="step", lw=1.5,
                                color=colors[algo], density=True, label=f"{algo} (last evaluation{n})")
            x, m, sd = _series(rs, "q/value_gap", "train")
            if len(x):
                axes[3, j].plot(x, m, color=colors[algo], label=algo + n)
                axes[3, j].fill_between(x, m - sd, m + sd, color=colors[algo], alpha=0.2)
        axes[3, j].axhline(0.0, color="k", lw=0.8)
        axes[0, j].set_title(task, fontsize=10)
        axes[2, j].set_xlabel(r"$\|\hat a - a\|^2$, $\hat a \sim \pi(\cdot|s)$, $(s, a) \sim D$")
        axes[2, j].set_ylabel("density")
        axes[3, j].set_ylabel(r"$E[Q(s,a) - E_{a_{ood}} Q(s,a_{ood})]$")
        for i in (0, 1, 3):
            axes[i, j].set_xlabel("gradient steps")
        for ax in axes[:, j]:
            ax.grid(alpha=0.3)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=2, frameon=False, bbox_to_anchor=(0.5, 0.0))
    used = [r for r in runs if r.algo in (a, b) and r.task in tasks]
    title = _fit(fig, f"Figure 1: {a} vs {b} ({protocol_label(used)}). Rows: target shift mean and std, action "
                      f"distance (to its 99th percentile), value gap (a_ood half uniform, half from pi); lines: "
                      f"the mean over seeds, bands: ± the sample std over seeds", 11)
    fig.suptitle(title, fontsize=11)
    fig.tight_layout(rect=(0, 0.03, 1, 1 - 0.012 * (title.count("\n") + 2)))
    _save(fig, path)
    plt.close(fig)
    return True


def _sweep_cells(runs: list[RunData], algo: str, param: str):
    """{task: {value: [final scores]}}, each task's default value (its main runs'), and the runs
    used, for ``algo``'s sweep over ``param``. The main runs of a task count as the sweep member
    of their own (default) value, so a sweep need not rerun the default."""
    sweep = [r for r in runs if r.algo.startswith(f"{algo} {param}=")]
    swept_tasks = {r.task for r in sweep}
    by, default, used = defaultdict(lambda: defaultdict(list)), {}, []
    for r in runs:
        if r.algo == algo and r.task in swept_tasks and param in r.config.get("hparams", {}):
            key = default[r.task] = float(r.config["hparams"][param])
        elif r.algo.startswith(f"{algo} {param}="):
            key = float(r.algo.split("=", 1)[1])
        else:
            continue
        if r.status == "complete" and r.final() is not None:
            by[r.task][key].append(r.final())
            used.append(r)
    return by, default, used


def figure2(runs: list[RunData], path: Path, param: str = "c") -> bool:
    """PBRS paper Figure 2: final score for each value of ``param`` (PBRS's scale c), grouped bars
    per task, one panel per algorithm swept over it (``pbrs`` for sec. 4.4's reading, ``pbrs+cql``
    for sec. 4.3's), each task's default value hatched."""
    plt = _plt()
    algos = sorted({r.algo.split()[0] for r in runs if f" {param}=" in r.algo}, key=_algo_key)
    panels = []
    for algo in algos:
        by, default, used = _sweep_cells(runs, algo, param)
        tasks = sorted((t for t in by if by[t]), key=_task_key)
        if tasks:
            panels.append((algo, by, default, used, tasks))
    if not panels:
        return False
    widths = [max(3.0, 1.3 * len(t) * len({v for x in t for v in b[x]}) / 2 + 1.5) for _, b, _, _, t in panels]
    fig, axes = plt.subplots(1, len(panels), figsize=(sum(widths) + 2.5, 4.4), squeeze=False,
                             gridspec_kw={"width_ratios": widths})
    cmap = plt.get_cmap("viridis")  # sequential: c is ordinal
    for ax, (algo, by, default, used, tasks) in zip(axes[0], panels, strict=True):
        vals = sorted({v for t in tasks for v in by[t]})
        width = 0.8 / len(vals)
        for k, v in enumerate(vals):
            means = [np.mean(by[t][v]) if by[t][v] else np.nan for t in tasks]
            stds = [np.std(by[t][v], ddof=1) if len(by[t][v]) > 1 else 0 for t in tasks]  # sample std
            xs = np.arange(len(tasks)) + (k - (len(vals) - 1) / 2) * width
            ns = sorted({len(by[t][v]) for t in tasks if by[t][v]})
            bars = ax.bar(xs, means, width, yerr=stds, capsize=2,
                          color=cmap(0.15 + 0.7 * k / max(1, len(vals) - 1)),
                          label=f"{param} = {v:g} (n = {'/'.join(map(str, ns))})")
            for t_i, t in enumerate(tasks):
                if default.get(t) == v:  # the task's default (algorithms/<algo>.toml)
                    bars[t_i].set_hatch("//")
                    bars[t_i].set_edgecolor("k")
        ax.set_xticks(np.arange(len(tasks)), tasks, rotation=15, ha="right", fontsize=9)
        ax.set_xlabel("task")
        ax.set_ylabel("D4RL-normalised score (final)")
        ax.set_title(f"{algo} over {param}\n{protocol_label(used)}", fontsize=9)
        ax.legend(title=param, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(f"Figure 2: PBRS over its scale {param} (mean ± sample std over seeds, n seeds per bar in the "
                 f"legend; hatched: the task's default {param})", fontsize=10)
    fig.tight_layout()
    _save(fig, path, bbox_inches="tight")
    plt.close(fig)
    return True


#: The aggregate statistics, in the order rliable draws them (Agarwal et al. 2021).
AGGREGATES = (("Median", stats.median), ("IQM", stats.iqm), ("Mean", stats.mean),
              ("Optimality gap", stats.optimality_gap))


def aggregates(per_algo: dict[str, dict[str, np.ndarray]], path_bars: Path, path_profile: Path,
               label: str = "") -> dict:
    """Median, IQM, mean and optimality gap with 95% stratified-bootstrap CIs (rliable's four); the
    performance profile with its pointwise 95% bootstrap band."""
    plt = _plt()
    algos = sorted(per_algo, key=_algo_key)
    res = {a: {name: stats.stratified_bootstrap_ci(fn, per_algo[a]) for name, fn in AGGREGATES} for a in algos}
    height = 0.5 * len(algos) + 1.8
    fig, axes = plt.subplots(1, len(AGGREGATES), figsize=(16, height), squeeze=False)
    for ax, (name, _) in zip(axes[0], AGGREGATES, strict=True):
        for i, a in enumerate(algos):
            p, lo, hi = res[a][name]
            ax.plot([lo, hi], [i, i], color=_color(a), lw=6, alpha=0.6, solid_capstyle="butt")
            ax.plot([p], [i], "|", color="k", ms=14)
        ax.set_yticks(range(len(algos)), algos)
        ax.set_title(name + (" (lower is better)" if name == "Optimality gap" else ""), fontsize=10)
        ax.set_xlabel("D4RL-normalised score")
        ax.grid(axis="x", alpha=0.3)
    fig.suptitle("Aggregates over all tasks and seeds, 95% stratified-bootstrap CIs" + (f" ({label})" if label else ""),
                 fontsize=11)
    # A fixed layout, not tight_layout: its axes came out a pixel apart between two checkouts of the
    # same records (a committed figure must rebuild pixel for pixel wherever the repository lies).
    fig.subplots_adjust(left=0.07, right=0.99, wspace=0.45, top=1 - 0.75 / height, bottom=0.6 / height)
    _save(fig, path_bars)
    plt.close(fig)
    allv = np.concatenate([np.concatenate(list(v.values())) for v in per_algo.values()])
    pad = max(1.0, 0.05 * float(allv.max() - allv.min()))
    taus = np.linspace(float(allv.min()) - pad, float(allv.max()) + pad, 201)
    fig, ax = plt.subplots(figsize=(6, 4))
    for a in algos:
        c, ls, lw = _style(a)
        lo, hi = stats.performance_profile_ci(per_algo[a], taus)
        ax.fill_between(taus, lo, hi, color=c, alpha=0.15, lw=0, step=None)
        ax.plot(taus, stats.performance_profile(per_algo[a], taus), label=a, color=c, ls=ls, lw=lw)
    ax.set_xlabel(r"D4RL-normalised score $\tau$")
    ax.set_ylabel(r"fraction of runs with score $> \tau$")
    ax.set_title("Performance profile (all tasks and seeds; 95% bootstrap band)" + (f"\n{label}" if label else ""),
                 fontsize=11)
    ax.legend(fontsize=8, loc="upper right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    _save(fig, path_profile)
    plt.close(fig)
    return res


def recorded_final_scores(r: RunData) -> np.ndarray | None:
    """A run's longest kept evaluation of its final policy (``bench eval --record``:
    ``evals/<n>ep-...json``, at the step of its last recorded evaluation), its per-episode D4RL
    scores; None without one. A file that is not this run's (its ``run`` and ``run_uid``), holds
    another number of episodes than its name says, scores that are not its returns' D4RL scores, or,
    from the run's own evaluation seed, first episodes other than the run's final evaluation (the
    same seeds in the same batches of ``MAX_ENVS``: they are identical) is not used. Files from
    other seeds have no record to hold them against: ``bench eval --episodes N --seed S`` makes
    any of them again, episode for episode."""
    import json

    best = None
    for f in sorted((r.path / "evals").glob("*ep-seed*-*.json")) if (r.path / "evals").is_dir() else []:
        try:
            rec = json.loads(f.read_text())
            s = np.asarray(rec["scores"], dtype=float)
            if rec["step"] != r.steps_done:  # an earlier policy's evaluation, not the final one's
                continue
            if rec.get("run") != r.config.get("run_id") or f.name.split("ep-")[0] != str(len(s)):
                continue  # another run's, or not the episodes its name says
            if rec.get("run_uid") != r.config.get("run_uid") and "run_uid" in rec:
                continue  # another run in this folder (one restarted since)
            n, final = r.config.get("eval_episodes"), r.evals[-1] if r.evals else None
            if final is not None and rec.get("eval_seed") == r.config.get("eval_seed") and isinstance(n, int) and \
                    n % MAX_ENVS == 0 and len(rec["returns"]) >= n and list(rec["returns"][:n]) != list(final["returns"]):
                continue  # from the run's own evaluation seed its first episodes are the final evaluation's
            env = r.config.get("env_id")
            if env is not None:  # the scores are its returns' D4RL scores
                want = normalized_score(env, np.asarray(rec["returns"], dtype=float))
                if want is None or want.shape != s.shape or not np.allclose(s, want, rtol=1e-9, atol=1e-9):
                    continue
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            continue
        if s.ndim == 1 and len(s) and np.isfinite(s).all() and (best is None or len(s) > len(best)):
            best = s
    return best


def tuning_budget(runs: list[RunData], path: Path, min_episodes: int = 20) -> bool:
    """What tuning costs (Unifloral's protocol, report/tuning.py): per task, for each algorithm
    whose runs sweep one hyperparameter, the expected score of the policy a UCB bandit deploys after
    k online episodes, over all its swept policies (every value and seed) and over its default
    setting's policies alone. Drawn from the runs' kept final evaluations of at least
    ``min_episodes`` episodes (``bench eval --episodes 100 --record``)."""
    plt = _plt()
    panels = defaultdict(list)  # task -> [(label, curve)]
    for task in sorted({r.task for r in runs}, key=_task_key):
        here = [r for r in runs if r.task == task and r.status == "complete"]
        for algo in sorted({r.algo.split()[0] for r in here if " " in r.algo and "=" in r.algo}, key=_algo_key):
            field = next(r.algo.split()[1].split("=")[0] for r in here if r.algo.startswith(algo + " "))
            default = [s for r in here if r.algo == algo and (s := recorded_final_scores(r)) is not None
                       and len(s) >= min_episodes]
            swept = default + [s for r in here if r.algo.startswith(f"{algo} {field}=")
                               and (s := recorded_final_scores(r)) is not None and len(s) >= min_episodes]
            if len(swept) <= len(default) or not default:
                continue
            panels[task].append((f"{algo} over {field} ({len(swept)} policies)", ucb_curve(swept), _style(algo)))
            panels[task].append((f"{algo} at its default {field} ({len(default)})", ucb_curve(default),
                                 (_style(algo)[0], ":", _style(algo)[2])))
    if not panels:
        return False
    tasks = list(panels)
    fig, axes = plt.subplots(1, len(tasks), figsize=(5.6 * len(tasks), 4.0), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        for label, c, (color, ls, lw) in panels[task]:
            ax.plot(c["pulls"], c["mean"], color=color, ls=ls, lw=lw, label=label)
            ax.fill_between(c["pulls"], c["low"], c["high"], color=color, alpha=0.15, lw=0)
        ax.set_xscale("log")
        ax.set_title(task, fontsize=10)
        ax.set_xlabel("online evaluation episodes (UCB pulls)")
        ax.set_ylabel("D4RL score of the deployed policy")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("What tuning costs (Unifloral's protocol): the expected score of the policy UCB deploys after k "
                 "episodes, 95% band over 2,000 trials", fontsize=10)
    fig.tight_layout()
    _save(fig, path, bbox_inches="tight")
    plt.close(fig)
    return True
