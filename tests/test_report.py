"""`bench report`: the table numbers against hand-computed values from synthetic run folders."""

import json
import math

import numpy as np
import pytest

from offline_rl_bench.cli import main
from offline_rl_bench.records import dumps
from offline_rl_bench.report.build import build_report
from offline_rl_bench.report.runs import load_runs
from offline_rl_bench.report.table import build_table, to_csv, to_latex, to_markdown


def write_run(root, task, algo, seed, scores, steps=None, every=1000, kind="d4rl", nan=False, label=None, own=None):
    d = root / task / (label or algo).replace(" ", "-").replace("=", "") / f"seed{seed}"
    d.mkdir(parents=True)
    total = steps if steps is not None else every * len(scores)
    cfg = {"algo": algo, "task": task, "seed": seed, "steps": total, "dataset_kind": kind}
    if label:
        cfg["label"] = label
    (d / "config.json").write_text(json.dumps(cfg))
    lines = []
    for i, s in enumerate(scores):
        step = every * (i + 1)
        lines.append({"type": "train", "step": step, "update": step, "phase": "main",
                      "critic/loss": float("nan") if nan and i == len(scores) - 1 else 1.0,
                      "shift/mean": 0.5, "shift/std": 0.1, "q/value_gap": 1.0})
        rec = {"type": "eval", "step": step, "update": step, "returns": [10.0 * s], "return_mean": 10.0 * s,
               "score_mean": s, "action_dist_sample": [0.1, 0.2, 0.3]}
        if own is not None:
            rec["score_own_mean"] = s + own
        lines.append(rec)
    (d / "metrics.jsonl").write_text("".join(dumps(r) + "\n" for r in lines))  # as the runner writes them
    (d / "transforms.json").write_text(json.dumps({"state_normalizer": {"mean": [0.0], "std": [1.0]},
                                                   "reward_transform": {"kind": "none", "scale": 1.0, "shift": 0.0}}))
    if total > every * len(scores):  # a run still going keeps the checkpoint it goes on from (the report only sees it)
        (d / "checkpoint.pt").write_bytes(b"")
    return d


@pytest.fixture
def runs(tmp_path):
    r = tmp_path / "runs"
    t = "hopper-medium-v2"
    # cql: 12 evaluations per seed; the final score is the mean of the last 10
    write_run(r, t, "cql", 0, [0, 0] + [50.0] * 10)
    write_run(r, t, "cql", 1, [100, 100] + [70.0] * 10)
    write_run(r, t, "pbrs", 0, [80.0] * 12)
    write_run(r, t, "pbrs", 1, [60.0] * 12)
    write_run(r, "walker2d-medium-v2", "cql", 0, [30.0] * 12)
    write_run(r, "walker2d-medium-v2", "pbrs", 0, [40.0] * 5, steps=12000)  # still running
    write_run(r, "halfcheetah-medium-v2", "cql", 0, [20.0] * 12, nan=True)  # diverged
    # no pbrs run at all on halfcheetah-medium-v2
    return r


def test_an_unfinished_cell_says_how_many_of_its_seeds_have_finished(tmp_path):
    """A cell of a finished seed and a seed begun after it shows no number (its mean would be one
    seed's), but it must not read as if nothing had run: it names the running seed and the count."""
    r = tmp_path / "runs"
    t = "hopper-medium-v2"
    write_run(r, t, "cql", 0, [50.0] * 12)
    write_run(r, t, "cql", 1, [40.0] * 3, steps=12000)  # running
    write_run(r, t, "cql", 2, [], steps=12000)  # begun, no evaluation yet
    write_run(r, t, "pbrs", 0, [60.0] * 12)
    write_run(r, t, "pbrs", 1, [], steps=12000)
    tab = build_table(load_runs([r]))
    c, p = tab.cells[(t, "cql")], tab.cells[(t, "pbrs")]
    assert c.status == "running" and c.mean is None
    assert c.detail == "running (s1 3,000/12,000 steps; 1 of 3 seeds finished)"
    assert p.status == "no evaluations" and p.detail == "no evaluation yet (1 of 2 seeds finished)"
    md = to_markdown(tab)
    assert "running (s1 3,000/12,000 steps; 1 of 3 seeds finished)" in md and "50.0" not in md


def test_cells_last_10_mean_std_bold_total_and_labelled_gaps(runs):
    tab = build_table(load_runs([runs]))
    c = tab.cells[("hopper-medium-v2", "cql")]
    assert c.status == "ok" and c.mean == pytest.approx(60.0) and c.std == pytest.approx(200 ** 0.5)  # (50+70)/2, sample std
    p = tab.cells[("hopper-medium-v2", "pbrs")]
    assert p.mean == pytest.approx(70.0) and p.std == pytest.approx(200 ** 0.5) and p.best and not c.best
    assert c.seeds == 2 and c.steps == 12000 and c.short  # fewer than 1M steps: marked
    assert tab.cells[("walker2d-medium-v2", "pbrs")].status == "running"
    assert tab.cells[("walker2d-medium-v2", "pbrs")].detail == "running (5,000/12,000 steps)"
    assert tab.cells[("walker2d-medium-v2", "cql")].best  # the only number in its row
    assert tab.cells[("halfcheetah-medium-v2", "cql")].status == "diverged"
    assert tab.cells[("halfcheetah-medium-v2", "pbrs")].status == "no run"
    assert tab.totals["cql"].status == "incomplete"  # a diverged cell: no total
    md = to_markdown(tab)
    assert "**70.0 ± 14.1** †" in md and "60.0 ± 14.1 †" in md
    assert "running (5,000/12,000 steps)" in md and "no run" in md and "1/1 seeds diverged (NaN)" in md
    assert "†" in md and "fewer steps than the paper's protocol" in md
    # reported columns from the PBRS paper, with the source
    assert "CQL (reported, PBRS paper Table 1)" in md and "67.5 ± 2.4" in md and "75.4 ± 1.8" in md
    tex = to_latex(tab)
    assert r"\textbf{70.0 $\pm$ 14.1}" in tex
    rows = [ln.split(",") for ln in to_csv(tab).splitlines()[1:]]
    hop = [r for r in rows if r[0] == "hopper-medium-v2" and r[3] == "this suite" and r[2] == "cql"][0]
    assert float(hop[5]) == 60.0 and float(hop[6]) == 14.1421


def test_total_row_by_hand(tmp_path):
    r = tmp_path / "runs"
    for task, (a, b) in {"hopper-medium-v2": (10, 20), "walker2d-medium-v2": (30, 5)}.items():
        write_run(r, task, "cql", 0, [a] * 10)
        write_run(r, task, "pbrs", 0, [b] * 10)
    tab = build_table(load_runs([r]))
    assert tab.totals["cql"].mean == 40.0 and tab.totals["pbrs"].mean == 25.0
    assert "| **Total** | 40.0 | 25.0 |" in to_markdown(tab)


def test_different_step_counts_are_noted_and_replicas_labelled(tmp_path):
    r = tmp_path / "runs"
    write_run(r, "hopper-medium-replica", "cql", 0, [10.0] * 10, kind="replica", own=5.0)
    write_run(r, "hopper-medium-replica", "pbrs", 0, [10.0] * 20, every=500, kind="replica", own=5.0)
    write_run(r, "hopper-medium-replica", "bc", 0, [12.0] * 3, every=1000, kind="replica", own=5.0)
    tab = build_table(load_runs([r]))
    md = to_markdown(tab)
    assert "different numbers of steps" in md
    assert "hopper-medium-replica (replica)" in md and "(own 15.0)" in md and "n/c" in md


def test_bench_report_writes_the_folder(runs, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "200")  # the terminal table's width, whatever runs the tests
    write_run(runs, "hopper-medium-v2", "pbrs", 0, [50.0] * 10, label="pbrs c=0.3")
    write_run(runs, "hopper-medium-v2", "pbrs", 0, [55.0] * 10, label="pbrs c=0.9")
    out = tmp_path / "rep"
    assert main(["report", str(runs), "--out", str(out)]) == 0
    for f in ("index.html", "table.md", "table.tex", "table.csv", "learning_curves.png", "figure1.png",
              "figure2.png", "aggregates.png", "performance_profile.png"):
        assert (out / f).exists() and (out / f).stat().st_size > 0, f
    html = (out / "index.html").read_text()
    assert "<b>70.0 ± 14.1</b>" in html and "P(pbrs &gt; cql)" in html
    # a reader's page: contents, figures at one scale (300-dpi PNGs at 96 CSS px per inch), and a
    # link to every run's config and records that resolves from the page
    import re
    from urllib.parse import unquote

    for anchor in ("table1", "aggregates", "figures", "runs"):
        assert f'href="#{anchor}"' in html and f'id="{anchor}"' in html
    shown = re.findall(r'<figure id="fig-([a-z_0-9]+)"><img src="([^"]+)" [^>]*style="width:(\d+)px"', html)
    assert {f for f, _, _ in shown} >= {"learning_curves", "figure1", "figure2", "aggregates", "performance_profile"}
    for _, src, width in shown:
        png = (out / src).read_bytes()
        assert int(width) == round(int.from_bytes(png[16:20], "big") * 96 / 300)
    configs = re.findall(r'<a href="([^"]+/config.json)">', html)
    assert len(configs) == 9 and all((out / unquote(c)).is_file() for c in configs)
    assert len(re.findall(r'id="([^"]+)"', html)) == len(set(re.findall(r'id="([^"]+)"', html)))  # ids unique  # the fixture's 7 runs and the sweep's 2
    assert "position: sticky" in html  # Table 1's first column stays put when it scrolls sideways
    printed = capsys.readouterr().out
    # the terminal gets the compact table: one row per algorithm, the task as a column
    assert "Table 1" in printed and "hopper-medium-v2" in printed and "70.0 ± 14.1 (2)" in printed
    assert "| hopper-medium-v2 |" not in printed and "P(pbrs > cql)" in printed
    # the same records give the same bytes: a committed report's rebuild is a no-op diff (no dates in the PDFs)
    assert main(["report", str(runs), "--out", str(tmp_path / "again")]) == 0
    for f in sorted(out.iterdir()):
        if f.is_file():
            data = f.read_bytes()
            assert data == (tmp_path / "again" / f.name).read_bytes(), f.name
            assert b"/CreationDate" not in data, f.name  # two builds within a second would share one
    assert main(["report", str(runs), "--out", str(out), "--markdown", "--no-titles"]) == 0
    assert "| hopper-medium-v2 |" in capsys.readouterr().out  # the markdown, for piping


def test_report_on_nothing_is_a_clear_error(tmp_path, capsys, monkeypatch):
    runs = tmp_path / "empty"
    runs.mkdir()
    monkeypatch.chdir(tmp_path)  # the default --out is reports/<name>, under the working folder
    assert main(["report", str(runs)]) == 2
    assert "no run folders" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty"]  # no reports/empty left behind, nor reports/


def test_prob_improvement_from_report(runs, tmp_path):
    res = build_report([runs], tmp_path / "r")
    p, lo, hi = res["prob_improvement"][("pbrs", "cql")]
    # common tasks with complete runs for both: hopper only: pbrs {80, 60} vs cql {50, 70}: 3 of 4 pairs
    assert p == pytest.approx(0.75) and lo <= p <= hi
    assert not math.isnan(res["aggregates"]["pbrs"]["IQM"][0])
    assert np.isclose(res["aggregates"]["cql"]["Mean"][0], 60.0)


def test_compare_reports_any_pair(runs, tmp_path, capsys):
    res = build_report([runs], tmp_path / "r", compare=("cql", "pbrs"))
    (key,) = res["prob_improvement"]
    p, lo, hi = res["prob_improvement"][key]
    assert key == ("cql", "pbrs") and p == pytest.approx(0.25)  # the complement of P(pbrs > cql)
    assert main(["report", str(runs), "--out", str(tmp_path / "r2"), "--compare", "cql,pbrs"]) == 0
    assert "P(cql > pbrs) = 0.25" in capsys.readouterr().out
    assert main(["report", str(runs), "--out", str(tmp_path / "r3"), "--compare", "cql,nope"]) == 2
    assert "no complete runs of nope" in capsys.readouterr().err
    assert main(["report", str(runs), "--out", str(tmp_path / "r4"), "--compare", "cql"]) == 2


def test_each_algorithm_against_the_baseline_task_by_task(tmp_path, capsys):
    r = tmp_path / "runs"
    for seed, (c_h, c_w) in enumerate([(50.0, 20.0), (70.0, 40.0)]):
        write_run(r, "hopper-medium-v2", "cql", seed, [c_h] * 10)
        write_run(r, "walker2d-medium-v2", "cql", seed, [c_w] * 10)
    for seed, s in enumerate([80.0, 60.0, 10.0]):  # on both tasks: compared per task and over both
        write_run(r, "hopper-medium-v2", "pbrs", seed, [s] * 10)
        write_run(r, "walker2d-medium-v2", "pbrs", seed, [s] * 10)
    for seed, s in enumerate([90.0, 95.0]):  # a grid still filling: hopper only
        write_run(r, "hopper-medium-v2", "pbrs+cql", seed, [s] * 10, label="pbrs+cql")
    write_run(r, "walker2d-medium-v2", "pbrs+cql", 0, [5.0] * 4, steps=10000, label="pbrs+cql")  # running
    res = build_report([r], tmp_path / "rep")
    rows = {(x["algo"], x["task"]): x for x in res["vs_baseline"]}
    assert set(rows) == {("pbrs", "hopper-medium-v2"), ("pbrs", "walker2d-medium-v2"), ("pbrs", "all tasks"),
                         ("pbrs+cql", "hopper-medium-v2")}  # no row over both tasks for a one-task algorithm
    # hopper: pbrs {80, 60, 10} vs cql {50, 70}: 80 beats both, 60 beats 50, 10 none: 3 of 6 pairs
    assert rows["pbrs", "hopper-medium-v2"]["p"][0] == pytest.approx(0.5)
    # walker2d: {80, 60, 10} vs {20, 40}: 2 + 2 + 0 of 6
    assert rows["pbrs", "walker2d-medium-v2"]["p"][0] == pytest.approx(4 / 6)
    assert rows["pbrs", "all tasks"]["p"][0] == pytest.approx((0.5 + 4 / 6) / 2)  # the mean over the tasks
    assert rows["pbrs+cql", "hopper-medium-v2"]["p"][0] == pytest.approx(1.0)
    assert rows["pbrs+cql", "hopper-medium-v2"]["seeds"] == 2 and rows["pbrs", "all tasks"]["base_seeds"] == 2
    # IQM with 3 seeds trims none (int(0.75) = 0): the mean; CQL's on hopper: 60
    assert rows["pbrs", "hopper-medium-v2"]["iqm"][0] == pytest.approx(50.0)
    assert rows["pbrs", "hopper-medium-v2"]["base_iqm"][0] == pytest.approx(60.0)
    for _, (p, lo, hi) in ((k, v["p"]) for k, v in rows.items()):
        assert 0.0 <= lo <= p <= hi <= 1.0
    # over both tasks the runs pool: pbrs {80, 60, 10} twice, trimmed by 1 of 6 at each end; cql {50, 70, 20, 40}
    assert rows["pbrs", "all tasks"]["iqm"][0] == pytest.approx(52.5)
    assert rows["pbrs", "all tasks"]["base_iqm"][0] == pytest.approx(45.0)
    md = (tmp_path / "rep" / "vs_cql.md").read_text()
    assert "| pbrs+cql | hopper-medium-v2 | 2 vs 2 | 92.5 [90.0, 95.0] | 60.0 [50.0, 70.0] | 1.00 [1.00, 1.00] |" in md
    page = (tmp_path / "rep" / "index.html").read_text()
    assert 'id="vs-baseline"' in page and 'href="vs_cql.md"' in page
    assert main(["report", str(r), "--out", str(tmp_path / "rep3"), "--baseline", "nope"]) == 2
    assert "--baseline nope: no complete runs of it" in capsys.readouterr().err
    assert not (tmp_path / "rep3").exists()  # refused before anything is written
    # another baseline, into the same folder: the file is named for it, and the earlier vs_cql.md is gone
    assert main(["report", str(r), "--out", str(tmp_path / "rep"), "--baseline", "pbrs"]) == 0
    out = capsys.readouterr().out
    assert "P(X > pbrs)" in out and "pbrs+cql: hopper-medium-v2 1.00 [1.00, 1.00] (2 vs 3)" in out
    assert (tmp_path / "rep" / "vs_pbrs.md").exists() and not (tmp_path / "rep" / "vs_cql.md").exists()


def test_baseline_rows_say_what_a_one_seed_side_leaves_out_of_the_interval(tmp_path, capsys):
    r = tmp_path / "runs"
    for seed, s in enumerate([50.0, 70.0]):
        write_run(r, "hopper-medium-v2", "cql", seed, [s] * 10)
        write_run(r, "walker2d-medium-v2", "cql", seed, [s - 30.0] * 10)
    for seed, s in enumerate([80.0, 40.0, 60.0]):  # three seeds on hopper, one on walker2d
        write_run(r, "hopper-medium-v2", "pbrs", seed, [s] * 10)
    write_run(r, "walker2d-medium-v2", "pbrs", 0, [30.0] * 10)
    write_run(r, "hopper-medium-v2", "brs", 0, [55.0] * 10)  # one seed on each task
    write_run(r, "walker2d-medium-v2", "brs", 0, [25.0] * 10)
    res = build_report([r], tmp_path / "rep")
    rows = {(x["algo"], x["task"]): x for x in res["vs_baseline"]}
    both, hop, walk = (rows["pbrs", t] for t in ("all tasks", "hopper-medium-v2", "walker2d-medium-v2"))
    assert both["one_seed"] == [("pbrs", "walker2d-medium-v2")] and not both["no_interval"]
    assert hop["one_seed"] == [] and walk["one_seed"] == [("pbrs", "walker2d-medium-v2")]
    assert rows["brs", "all tasks"]["one_seed"] == [("brs", "hopper-medium-v2"), ("brs", "walker2d-medium-v2")]
    for row in (both, walk, rows["brs", "all tasks"]):
        lo, hi = row["p"][1:]
        assert lo < hi and not row["no_interval"]  # the other side's seeds still give the interval a width
    md = (tmp_path / "rep" / "vs_cql.md").read_text()
    assert ("| pbrs | all tasks | 1 vs 2 (1 seed of pbrs on walker2d-medium-v2: the interval leaves out its "
            "spread) |") in md
    assert "| pbrs | walker2d-medium-v2 | 1 vs 2 (1 seed of pbrs: the interval leaves out its spread) |" in md
    assert ("| brs | all tasks | 1 vs 2 (1 seed of brs on hopper-medium-v2, brs on walker2d-medium-v2: the "
            "interval leaves out their spread) |") in md
    assert "| pbrs | hopper-medium-v2 | 3 vs 2 |" in md
    assert main(["report", str(r), "--out", str(tmp_path / "rep2")]) == 0
    out = capsys.readouterr().out
    assert "(1 vs 2, 1 seed of pbrs on walker2d-medium-v2: the interval leaves out its spread)" in out
    # one seed a side: the bootstrap has nothing to draw, and the row says so
    r1 = tmp_path / "one"
    write_run(r1, "hopper-medium-v2", "cql", 0, [50.0] * 10)
    write_run(r1, "hopper-medium-v2", "pbrs", 0, [60.0] * 10)
    (row,) = build_report([r1], tmp_path / "rep3")["vs_baseline"]
    assert row["no_interval"] and row["p"] == (1.0, 1.0, 1.0)
    assert "| pbrs | hopper-medium-v2 | 1 vs 1 (1 seed a side: no interval) |" in (tmp_path / "rep3" / "vs_cql.md").read_text()


def test_per_seed_scores_and_long_export(tmp_path, capsys):
    import csv

    pd = pytest.importorskip("pandas")  # the export extra (CI installs it: .[dev,all])

    from offline_rl_bench.cli import main

    root = tmp_path / "runs"
    for seed, base in ((0, 10.0), (1, 20.0)):
        write_run(root, "hopper-medium-v2", "cql", seed, [base, base + 2, base + 4])
    assert main(["report", str(root), "--out", str(tmp_path / "rep")]) == 0
    rows = list(csv.DictReader(open(tmp_path / "rep/scores.csv")))
    assert [(r["algo"], r["seed"], float(r["final_score"])) for r in rows] == [("cql", "0", 12.0), ("cql", "1", 22.0)]
    assert main(["export", str(root), "--format", "parquet", "--out", str(tmp_path / "x.parquet")]) == 0
    df = pd.read_parquet(tmp_path / "x.parquet")
    assert len(df) == 6 and set(df.columns) >= {"task", "algo", "seed", "step", "score"}
    assert df[df.seed == 1].score.tolist() == [20.0, 22.0, 24.0]
    assert main(["export", str(root), "--out", str(tmp_path / "x.csv")]) == 0
    assert len(list(csv.DictReader(open(tmp_path / "x.csv")))) == 6
    assert main(["export", str(root), "--out", str(tmp_path / "y.parquet")]) == 0  # the format from the extension
    assert len(pd.read_parquet(tmp_path / "y.parquet")) == 6
    assert main(["export", str(root), "--out", str(tmp_path / "y.xlsx")]) == 2  # no writer for it: not CSV under that name
    assert main(["export", str(root), "--format", "csv", "--out", str(tmp_path / "z.parquet")]) == 2
    assert not (tmp_path / "y.xlsx").exists() and not (tmp_path / "z.parquet").exists()
    assert main(["export", str(root), "--out", str(tmp_path / "no" / "x.csv")]) == 2  # a folder that is not there


def test_a_cell_that_averages_runs_with_different_settings_says_so():
    from offline_rl_bench.report.runs import RunData
    from offline_rl_bench.report.table import build_table, mixed_settings

    def run(seed, **cfg):
        base = {"steps": 100, "preset": "smoke", "precision": "fp32", "hparams": {"alpha": 2.5, "hidden": [32]}}
        base.update(cfg)
        ev = [{"step": 100, "score_mean": 10.0 + seed, "return_mean": 1.0}]
        return RunData(path=None, algo="td3bc", task="tiny", seed=seed, config=base, evals=ev)

    same = [run(0), run(1)]
    assert mixed_settings(same) == []
    mixed = [run(0), run(1, precision="bf16", hparams={"alpha": 1.0, "hidden": [32]}), run(2)]
    notes = mixed_settings(mixed)
    assert "precision: 'fp32' (seeds 0, 2), 'bf16' (seed 1)" in notes
    assert "alpha: 2.5 (seeds 0, 2), 1.0 (seed 1)" in notes and not any(n.startswith("hidden") for n in notes)
    assert any("tiny / td3bc averages runs made with different settings" in n for n in build_table(mixed).notes)


def test_aggregates_keep_all_tasks_and_name_an_algorithm_with_fewer():
    from offline_rl_bench.report.build import aggregate_selection

    scores = {"cql": {"a": [1.0], "b": [2.0]}, "pbrs": {"a": [1.5], "b": [2.5]}, "mopo": {"a": [0.5]}}
    kept, tasks, left = aggregate_selection(scores)
    assert set(kept) == {"cql", "pbrs"} and tasks == {"a", "b"} and left == ["mopo (runs on 1 of 2 tasks)"]
    # nobody but one covers everything: the tasks all have
    kept, tasks, left = aggregate_selection({"cql": {"a": [1.0], "b": [2.0]}, "pbrs": {"a": [1.5]}})
    assert tasks == {"a"} and set(kept) == {"cql", "pbrs"} and left == [] and set(kept["cql"]) == {"a"}


def test_a_seed_in_two_folders_is_an_error_not_two_seeds(runs, tmp_path, capsys):
    other = tmp_path / "other"
    write_run(other, "hopper-medium-v2", "cql", 0, [10.0] * 10)  # cql seed 0 is in `runs` too
    assert main(["report", str(runs), str(other), "--out", str(tmp_path / "rep")]) == 2
    err = capsys.readouterr().err
    assert "hopper-medium-v2 cql seed 0 is in two run folders" in err and "counts each seed once" in err
    assert not (tmp_path / "rep" / "table.md").exists()
    # the same folders reached twice (an overlapping root) are read once, not an error
    assert main(["report", str(runs), str(runs / "hopper-medium-v2"), "--out", str(tmp_path / "rep2")]) == 0


def test_bench_runs_table_shows_the_range_of_steps_when_seeds_differ():
    from rich.console import Console

    from offline_rl_bench.report.summary import print_summary

    def res(seed, steps):
        return {"task": "t", "algo": "td3bc", "seed": seed, "steps": steps, "final_score": 10.0 + seed,
                "final_return": 100.0, "normalized": True, "kind": ""}

    console = Console(width=200, record=True)
    rows = print_summary([res(0, 200), res(1, 300), res(2, 300)], None, console=console)
    assert (rows[0]["steps"], rows[0]["steps_max"]) == (200, 300)
    assert "200-300 *" in console.export_text()


def test_every_algorithm_has_its_own_colour_and_pbrs_and_cql_stand_out():
    from offline_rl_bench.report.plots import STYLES, _style
    from offline_rl_bench.report.table import ALGO_ORDER

    assert set(ALGO_ORDER) <= set(STYLES)  # every algorithm, and the variants the shipped configs define
    assert len({c for c, _, _ in STYLES.values()}) == len(STYLES)  # no two share a colour
    assert _style("pbrs c=0.3")[0] != STYLES["pbrs"][0] and _style("pbrs c=0.3")[1] != STYLES["pbrs"][1]
    assert STYLES["pbrs"][2] == STYLES["cql"][2] == max(w for _, _, w in STYLES.values())


def test_algos_chooses_what_the_figures_draw(runs, tmp_path, capsys):
    res = build_report([runs], tmp_path / "r", draw=["pbrs"])
    assert set(res["aggregates"]) == {"pbrs"}  # the table keeps every algorithm
    assert "cql" in res["markdown"]
    assert main(["report", str(runs), "--out", str(tmp_path / "r2"), "--algos", "pbrs,nope"]) == 2
    assert "no runs of nope" in capsys.readouterr().err


def test_best_beside_last(runs, tmp_path):
    """CORL's "best" (each seed's highest evaluation) in scores.csv and table_best.md, beside the
    paper's "last" (mean of the last 10), never replacing it."""
    import csv

    build_report([runs], tmp_path / "r")
    rows = list(csv.DictReader(open(tmp_path / "r" / "scores.csv")))
    for row in rows:
        if row["final_score"] and row["best_score"]:
            assert float(row["best_score"]) >= float(row["final_score"]) - 1e-9
    best = (tmp_path / "r" / "table_best.md").read_text()
    assert 'each seed\'s highest single evaluation (CORL\'s "best")' in best
    tab = build_table(load_runs([runs]), which="best")
    assert not tab.reported_cols  # published numbers are "last": not beside a "best" table


def test_a_run_off_the_pinned_stack_is_noted(runs, tmp_path):
    import json

    cfg = next(runs.rglob("config.json"))
    c = json.loads(cfg.read_text())
    c["versions"] = {**c.get("versions", {}), "mujoco": "4.2.0", "torch": "2.13.0", "numpy": "2.4.6",
                     "gymnasium": "1.4.0", "h5py": "3.16.0"}
    cfg.write_text(json.dumps(c))
    md = to_markdown(build_table(load_runs([runs])))
    assert "made on a stack other than the pinned one" in md and "mujoco 4.2.0 (pinned 4.0.1)" in md


def test_no_titles_leaves_the_title_out_of_the_pdf_only(tmp_path, monkeypatch):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from offline_rl_bench.report import plots

    seen = []
    fig, ax = plt.subplots()
    ax.set_title("panel")
    fig.suptitle("Figure title")
    real = type(fig).savefig
    monkeypatch.setattr(type(fig), "savefig", lambda self, path, **kw: (
        seen.append((str(path)[-3:], self._suptitle is not None and self._suptitle.get_visible(),
                     self.axes[0].title.get_visible())),
        real(self, path, **kw)))
    monkeypatch.setitem(plots.PDF_TITLES, "on", False)
    plots._save(fig, tmp_path / "f.png")
    assert seen == [("png", True, True), ("pdf", False, True)]  # the panel's own title (a task) stays
    plt.close(fig)
    seen.clear()
    fig, ax = plt.subplots()
    ax.set_title("Performance profile")  # a one-panel figure whose axes title is its title
    plots._save(fig, tmp_path / "g.png")
    assert [v[2] for v in seen] == [True, False]
    plt.close(fig)


def _lab(hex_colors, cvd=None):
    """CIELAB of sRGB colours, optionally as a protanope or deuteranope sees them (Machado, Oliveira
    and Fernandes 2009, severity 1, applied in linear RGB)."""
    rgb = np.array([[int(h[i:i + 2], 16) / 255 for i in (1, 3, 5)] for h in hex_colors])
    lin = np.where(rgb <= 0.04045, rgb / 12.92, ((rgb + 0.055) / 1.055) ** 2.4)
    machado = {"protan": [[0.152286, 1.052583, -0.204868], [0.114503, 0.786281, 0.099216],
                          [-0.003882, -0.048116, 1.051998]],
               "deutan": [[0.367322, 0.860646, -0.227968], [0.280085, 0.672501, 0.047413],
                          [-0.011820, 0.042940, 0.968881]]}
    if cvd:
        lin = np.clip(lin @ np.array(machado[cvd]).T, 0, 1)
    xyz = lin @ np.array([[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722], [0.0193, 0.1192, 0.9505]]).T
    xyz = xyz / np.array([0.95047, 1.0, 1.08883])
    f = np.where(xyz > (6 / 29) ** 3, np.cbrt(xyz), xyz / (3 * (6 / 29) ** 2) + 4 / 29)
    return np.stack([116 * f[:, 1] - 16, 500 * (f[:, 0] - f[:, 1]), 200 * (f[:, 1] - f[:, 2])], axis=1)


def _shipped_labels() -> list[str]:
    from offline_rl_bench.algos import ALGORITHMS
    from offline_rl_bench.core.config import algo_variants
    from offline_rl_bench.paths import ALGORITHMS_DIR
    from offline_rl_bench.sweep.spec import parse_algos, read_grid_file, split_overrides, sweep_variants

    labels = set(ALGORITHMS) | {f"{a}+{v}" for a in ALGORITHMS for v in algo_variants(a)}
    for grid in sorted((ALGORITHMS_DIR / "grids").glob("*.toml")):
        spec, _ = read_grid_file(grid)
        for g in spec.groups:
            algos = parse_algos(g["algo"])
            labels |= {label or algo for algo, label, _ in sweep_variants(g["sweep"], algos,
                                                                          split_overrides(g["set"], algos))}
    return sorted(labels)


def test_every_label_the_shipped_grids_can_make_has_its_own_colour_and_style():
    """Issue 42: pbrs+cql and pbrs+tanh once had pixel-identical swatches, and brs and brs+cql were
    both orange. Every pair of labels must differ in colour by a CIELAB distance of at least 15,
    or by 8 with another line style, in normal vision and as a protanope and a deuteranope see
    them; no two share colour and style."""
    from offline_rl_bench.report.plots import _style

    labels = _shipped_labels()
    assert {"pbrs+cql", "pbrs+tanh", "brs+cql", "pbrs c=0.3"} <= set(labels)
    # sweep members ("pbrs c=0.3") are drawn in Figure 2 only, one step of a sequential colour map
    # per value; every other label can share a line figure with any other
    labels = [a for a in labels if " " not in a]
    styles = {a: _style(a) for a in labels}
    colors = [styles[a][0] for a in labels]
    bad = []
    for cvd in (None, "protan", "deutan"):
        lab = _lab(colors, cvd)
        for i in range(len(labels)):
            for j in range(i + 1, len(labels)):
                d = float(np.linalg.norm(lab[i] - lab[j]))
                same_dash = styles[labels[i]][1] == styles[labels[j]][1]
                if d < 8 or (d < 15 and same_dash):
                    bad.append(f"{labels[i]} / {labels[j]} ({cvd or 'normal'}: dE {d:.1f}"
                               f"{', same dash' if same_dash else ''})")
    assert not bad, f"{len(bad)} pairs too alike: " + "; ".join(bad[:12])


def test_the_tuning_budget_figure_is_drawn_from_kept_final_evaluations(tmp_path):
    """Issue 40, item 6: a sweep whose runs kept 100-episode evaluations gets the UCB curve over
    all its policies and over its default's alone; without them there is no such figure."""
    r = tmp_path / "runs"
    t = "hopper-medium-v2"
    rng = np.random.default_rng(0)
    folders = [write_run(r, t, "pbrs", s, [40.0] * 12) for s in range(2)]
    folders += [write_run(r, t, "pbrs", s, [50.0] * 12, label="pbrs c=0.9") for s in range(2)]
    res = build_report([r], tmp_path / "a")
    assert "tuning_budget.png" not in res["figures"]
    for k, f in enumerate(folders):
        (f / "evals").mkdir()
        (f / "evals" / "100ep-seed900-policy-step12000.json").write_text(json.dumps(
            {"step": 12_000, "scores": list(rng.normal(40 + 10 * (k >= 2), 5, 100))}))
        (f / "evals" / "200ep-seed900-policy-step6000.json").write_text(json.dumps(  # an earlier policy's: unused
            {"step": 6_000, "scores": list(rng.normal(0, 5, 200))}))
    res = build_report([r], tmp_path / "b")
    assert "tuning_budget.png" in res["figures"] and (tmp_path / "b" / "tuning_budget.png").stat().st_size > 0
