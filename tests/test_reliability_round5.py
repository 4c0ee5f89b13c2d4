"""Issue 41, the seventh sitting's hostile pass: what it found over run, report, export, eval,
reproduce and sweep, each as a test that failed before its fix."""

import json

import pytest

from offline_rl_bench.cli import main
from offline_rl_bench.records import read_records
from tests.conftest import as_made_before_policies, copy_run, finished_tiny_run


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    return finished_tiny_run(tmp_path_factory.mktemp("round5"))


@pytest.mark.parametrize("source", ["checkpoint", "policy"])
@pytest.mark.parametrize("damage, message", [
    (lambda lines: lines.insert(1, "{not json\n"), "line 2 is not valid JSON"),
    (lambda lines: lines.__setitem__(slice(None), [json.dumps({**json.loads(x), "algo": "bc"}) + "\n" for x in lines]),
     "tagged algo 'bc'"),
])
def test_eval_refuses_damaged_or_foreign_records_as_resume_does(finished_run, tmp_path, capsys, source, damage,
                                                                message):
    # before: bench eval read the records leniently (stopping at the damage, never checking whose
    # they were) and compared its evaluation with what was left
    run = copy_run(finished_run, tmp_path)
    lines = (run / "metrics.jsonl").read_text().splitlines(keepends=True)
    damage(lines)
    (run / "metrics.jsonl").write_text("".join(lines))
    before = (run / "metrics.jsonl").read_bytes()
    assert main(["eval", str(run), "--from", source]) == 2
    err = capsys.readouterr().err
    assert message in err and "metrics.jsonl" in err and "so the run is not evaluated" in err, err
    assert (run / "metrics.jsonl").read_bytes() == before


def test_eval_of_good_records_still_reproduces_the_final_record(finished_run, tmp_path, capsys):
    run = copy_run(finished_run, tmp_path)
    assert main(["eval", str(run), "--from", "policy", "--json"]) == 0
    final = [r for r in read_records(run / "metrics.jsonl") if r["type"] == "eval"][-1]
    [row] = json.loads(capsys.readouterr().out)  # (the table wraps at the terminal's width)
    assert row["matches_record"] is True and row["recorded_return_mean"] == final["return_mean"], row


@pytest.mark.parametrize("edit", [
    lambda cfg: cfg["hparams"].update(alpha=cfg["hparams"]["alpha"] * 2),
    lambda cfg: cfg.update(eval_seed=cfg.get("eval_seed", 0) + 1),
])
def test_a_config_json_edited_after_the_run_is_damage_in_report_and_export(finished_run, tmp_path, capsys, edit):
    # before: report and export read config.json as given, so a run trained with TD3+BC's alpha 2.5
    # was reported (and exported) under an edited alpha; eval and resume refused it (the policy's
    # identity digest), report and export did not look
    from offline_rl_bench.report.runs import load_runs

    run = copy_run(finished_run, tmp_path)
    cfg = json.loads((run / "config.json").read_text())
    edit(cfg)
    (run / "config.json").write_text(json.dumps(cfg))
    [r] = load_runs([tmp_path / "copy"])
    assert r.damage.startswith("policy.npz: the run's policy belongs to another run") and "edited" in r.damage, r.damage
    assert main(["export", str(tmp_path / "copy"), "--out", str(tmp_path / "out.csv")]) != 0
    assert "edited" in capsys.readouterr().err


def test_an_unedited_run_and_one_without_a_policy_are_reported(finished_run, tmp_path):
    from offline_rl_bench.report.runs import load_runs

    run = copy_run(finished_run, tmp_path)
    [r] = load_runs([tmp_path / "copy"])
    assert not r.damage and r.evals
    as_made_before_policies(run)  # records only (a run of this code without its policy: test_reliability_round6)
    [r] = load_runs([tmp_path / "copy"])
    assert not r.damage and r.evals


def _edit_evals(run, **fields):
    from offline_rl_bench.records import dumps

    recs = read_records(run / "metrics.jsonl")
    for r in recs:
        if r["type"] == "eval":
            for k, v in fields.items():
                if v is DELETE:
                    r.pop(k, None)
                else:
                    r[k] = v
    (run / "metrics.jsonl").write_text("".join(dumps(r) + "\n" for r in recs))


DELETE = object()


@pytest.mark.parametrize("fields, message", [
    ({"score_mean": None}, "has score_mean None beside a finite return"),
    ({"score_mean": DELETE}, "has score_mean None beside a finite return"),
    ({"return_std": -1e300}, "not the std of its returns"),
    ({"update": 1}, "below its step"),
])
def test_forged_scores_spreads_and_counts_in_records_are_damage(finished_run, tmp_path, capsys, fields, message):
    # before: a null or missing score_mean beside a finite return changed the final score
    # silently (10.6 for 11.9), a forged return_std or update reached bench export
    from offline_rl_bench.report.runs import load_runs

    run = copy_run(finished_run, tmp_path)
    _edit_evals(run, **fields)
    [r] = load_runs([tmp_path / "copy"])
    assert message in r.damage, r.damage
    assert main(["export", str(tmp_path / "copy"), "--out", str(tmp_path / "x.csv")]) != 0
    assert main(["eval", str(run), "--from", "policy"]) == 2
    assert message in capsys.readouterr().err


def test_a_forged_own_reference_score_is_damage(tmp_path):
    # before: score_own_mean was never checked against own_reference_returns, so a forged one
    # reached every table as "(own 99.5)"
    from offline_rl_bench.records import records_config_problem

    cfg = {"env_id": "Hopper-v4", "own_reference_returns": [0.0, 1000.0], "eval_every": 100, "eval_episodes": 1}
    rec = {"type": "eval", "step": 100, "update": 100, "returns": [500.0], "return_mean": 500.0,
           "score_own_mean": 50.0}
    from offline_rl_bench.eval.scores import normalized_score

    rec["score_mean"] = float(normalized_score("Hopper-v4", [500.0])[0])
    assert records_config_problem([rec], cfg) is None
    assert "score_own_mean 99.5, not its return's score by the run's own references (50.0)" in records_config_problem(
        [{**rec, "score_own_mean": 99.5}], cfg)
    assert "has score_own_mean None beside a finite return" in records_config_problem(
        [{k: v for k, v in rec.items() if k != "score_own_mean"}], cfg)


@pytest.mark.parametrize("edit, message", [
    (lambda c: c.update(label="cql"), "label is 'cql': neither its algo 'td3bc' nor a sweep member's"),
    (lambda c: c.update(task="hopper_other-v2"), "run_id is 'hopper_tiny-v2/td3bc/seed0', not 'hopper_other-v2/td3bc/seed0'"),
    (lambda c: c.update(made_by=[1, "x"]), "made_by[0] is 1, not an object"),
    (lambda c: c.update(made_by=[{"machine": "x"}]), "made_by[0].machine is 'x', not an object"),
    (lambda c: c.update(code={"commit": 5}), "code.commit is 5, not str or null"),
    (lambda c: c["machine"].update(flags="avx"), "machine.flags is 'avx', not list or null"),
    (lambda c: c.update(dataset_kind="d4rl"), "dataset_kind is 'd4rl', but dataset.kind is"),
    (lambda c: c.update(own_reference_returns=[0.0, 0.0]), "not a pair of two different finite returns"),
])
def test_a_config_json_whose_fields_contradict_each_other_is_damage(finished_run, tmp_path, capsys, edit, message):
    # before: an edited label moved a run into another algorithm's column; made_by or code of the
    # wrong shape ended bench report in a traceback; dataset_kind edited to d4rl dropped the
    # replica caveat
    from offline_rl_bench.report.runs import load_runs

    run = copy_run(finished_run, tmp_path)
    cfg = json.loads((run / "config.json").read_text())
    edit(cfg)
    (run / "config.json").write_text(json.dumps(cfg))
    [r] = load_runs([tmp_path / "copy"])
    assert message in r.damage, r.damage
    assert main(["report", str(tmp_path / "copy"), "--out", str(tmp_path / "rep")]) in (1, 2)  # labelled, or refused
    assert "Traceback" not in capsys.readouterr().err
    assert main(["eval", str(run)]) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("dtype", ["<f8", ">f4", "<f2"])
def test_a_policy_of_weights_that_are_not_little_endian_float32_is_refused(finished_run, tmp_path, capsys, dtype):
    # before: float128 or big-endian weights (with the digest recomputed) ended bench eval in a
    # torch traceback; float16 or int weights were evaluated
    import numpy as np

    from offline_rl_bench.policyfile import load_policy, weights_digest

    run = copy_run(finished_run, tmp_path)
    (run / "checkpoint.pt").unlink()
    meta, arrays = load_policy(run / "policy.npz")
    arrays = {k: a.astype(dtype) for k, a in arrays.items()}
    meta["weights_sha256"] = weights_digest(arrays)
    with open(run / "policy.npz", "wb") as f:
        np.savez(f, __meta__=np.array(json.dumps(meta)), **arrays)
    assert main(["eval", str(run)]) == 2
    err = capsys.readouterr().err
    assert "not little-endian float32" in err and "Traceback" not in err, err


def test_a_kept_evaluation_that_is_not_the_runs_own_is_not_used(finished_run, tmp_path):
    # before: a forged evals/*.json (another run's id, scores that are not its returns') reached
    # the tuning figure
    from offline_rl_bench.report.plots import recorded_final_scores
    from offline_rl_bench.report.runs import load_runs

    run = copy_run(finished_run, tmp_path)
    assert main(["eval", str(run), "--from", "policy", "--episodes", "3", "--record"]) == 0
    [kept] = (run / "evals").glob("*.json")
    [r] = load_runs([tmp_path / "copy"])
    assert len(recorded_final_scores(r)) == 3
    good = json.loads(kept.read_text())
    for forged in ({**good, "run": "someone/else/seed0"}, {**good, "scores": [99.0] * 3},
                   {**good, "scores": good["scores"] * 2, "returns": good["returns"] * 2}):
        kept.write_text(json.dumps(forged))
        assert recorded_final_scores(r) is None


def test_reproduce_names_damaged_runs_it_was_asked_for_and_runs_nothing(finished_run, tmp_path, capsys):
    # before: a damaged committed run was left out silently (its healthy neighbour re-run alone)
    run = copy_run(finished_run, tmp_path)
    with open(run / "metrics.jsonl", "a") as f:  # the last evaluation appended again
        f.write((run / "metrics.jsonl").read_text().splitlines()[-1] + "\n")
    assert main(["reproduce", str(tmp_path / "copy"), "--steps", "100", "--out", str(tmp_path / "rp")]) == 2
    err = capsys.readouterr().err
    assert "are damaged, so nothing was re-run" in err and str(run) in err, err
    assert not (tmp_path / "rp").exists()


def test_reproduce_refuses_a_label_that_is_not_a_sweep_members(finished_run, tmp_path):
    from offline_rl_bench.errors import ConfigError
    from offline_rl_bench.report import reproduce as rp
    from offline_rl_bench.report.runs import load_runs

    [r] = load_runs([finished_run.parents[2]])
    r.config = {**r.config, "label": "td3bcx"}
    with pytest.raises(ConfigError, match="neither its algo"):
        rp.run_argv(r, tmp_path, None)


def test_a_sweep_does_not_count_a_damaged_folder_as_done(finished_run, tmp_path, capsys):
    # before: a duplicated last evaluation made the cell "done 200/200" and the sweep printed its
    # score, where bench run refuses the folder and the report marks it damaged
    run = copy_run(finished_run, tmp_path)
    with open(run / "metrics.jsonl", "a") as f:
        f.write((run / "metrics.jsonl").read_text().splitlines()[-1] + "\n")
    data = json.loads((run / "config.json").read_text())["dataset"]["path"]
    argv = ["sweep", "--algo", "td3bc", "--dataset", data, "--seeds", "0", "--steps", "200", "--eval-every", "100",
            "--eval-episodes", "2", "--runs-dir", str(tmp_path / "copy"), "--no-progress", "--no-report",
            "--set", "hidden=[32,32]", "--set", "batch_size=32", "--dry-run"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "duplicate or out of order" in err and "not run or counted" in err, err


def test_eval_record_keeps_nothing_in_a_folder_restarted_during_the_evaluation(finished_run, tmp_path):
    # before: `bench eval --record` took no lock and did not look again, so a run restarted in the
    # folder during a long evaluation received the old policy's evaluation as its own
    from offline_rl_bench.errors import RunError
    from offline_rl_bench.runner import evaluate_run, record_evaluation

    run = copy_run(finished_run, tmp_path)
    result = evaluate_run(run, source="policy")
    cfg = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**cfg, "run_uid": "0123456789ab"}))  # the new run's
    with pytest.raises(RunError, match="restarted or replaced during the evaluation"):
        record_evaluation(run, result)
    assert not (run / "evals").exists()


def test_two_writers_of_one_report_or_reproduction_folder_are_refused(finished_run, tmp_path, capsys):
    # before: two `bench report --out X` at once left X holding one's index.html and the other's
    # tables; two reproductions into one --out kept one's runs under the other's name
    from offline_rl_bench.runfolder import FolderLock

    out = tmp_path / "rep"
    with FolderLock(out, "report folder"):
        assert main(["report", str(finished_run.parents[2]), "--out", str(out)]) == 75  # EX_TEMPFAIL: try later
        assert "is writing this report folder" in capsys.readouterr().err
        assert main(["reproduce", str(finished_run.parents[2]), "--steps", "100", "--out", str(out)]) == 75
        assert "is writing this report folder" in capsys.readouterr().err  # what the holder writes
    with FolderLock(out, "reproduction folder"):
        assert main(["report", str(finished_run.parents[2]), "--out", str(out)]) == 75
        assert "is writing this reproduction folder" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == []
    assert main(["report", str(finished_run.parents[2]), "--out", str(out)]) == 0
    assert (out / "table.md").exists() and not (out / ".lock").exists()


def test_eval_refuses_records_cut_back_behind_the_checkpoint(finished_run, tmp_path, capsys):
    # before: an emptied metrics.jsonl (checkpoint.json says step 200) was evaluated, "recorded —"
    run = copy_run(finished_run, tmp_path)
    (run / "metrics.jsonl").write_text("")
    assert main(["eval", str(run)]) == 2
    assert "no evaluation at step 200, where checkpoint.json says" in capsys.readouterr().err


def test_a_metrics_file_that_is_a_directory_is_one_damaged_run_not_an_abort(finished_run, tmp_path):
    from offline_rl_bench.report.runs import load_runs

    run = copy_run(finished_run, tmp_path)
    copy_run(finished_run, tmp_path, "copy2")
    (run / "metrics.jsonl").unlink()
    (run / "metrics.jsonl").mkdir()
    [r] = load_runs([tmp_path / "copy"])
    assert "metrics.jsonl: cannot be read" in r.damage, r.damage


def test_export_and_video_refuse_the_runs_dir_they_read(finished_run, tmp_path, capsys):
    # before: bench export --out <runs dir>/x.csv and eval --video <runs dir> wrote among the runs
    run = copy_run(finished_run, tmp_path)
    runs = tmp_path / "copy"
    assert main(["export", str(runs), "--out", str(runs / "x.csv")]) == 2
    assert "a run folder or a runs dir it reads" in capsys.readouterr().err
    assert main(["eval", str(run), "--video", str(runs)]) == 2
    assert "holds runs it reads" in capsys.readouterr().err
    assert sorted(p.name for p in runs.iterdir()) == ["hopper_tiny-v2"]


def test_a_grid_file_that_is_a_fifo_or_a_folder_is_refused_not_waited_on(tmp_path, capsys):
    import os

    fifo = tmp_path / "grid.toml"
    os.mkfifo(fifo)
    assert main(["sweep", str(fifo), "--dry-run"]) == 2
    assert "not a regular file" in capsys.readouterr().err
    assert main(["sweep", str(tmp_path), "--dry-run"]) == 2
    assert "not a regular file" in capsys.readouterr().err


def test_an_empty_item_in_a_list_option_is_refused(capsys):
    from offline_rl_bench.errors import ConfigError
    from offline_rl_bench.sweep.spec import csv_list

    assert csv_list("bc, td3bc,") == ["bc", "td3bc"]
    with pytest.raises(ConfigError, match="an empty item between commas"):
        csv_list("bc,,td3bc")
    assert main(["run", "--algo", "bc,,td3bc", "--task", "hopper-medium-replica", "--preset", "smoke"]) == 2
    assert "an empty item between commas" in capsys.readouterr().err


def test_a_verdict_over_one_seed_says_one_seed(tmp_path):
    from offline_rl_bench.report.build import build_report
    from tests.test_report import write_run

    r = tmp_path / "runs"
    write_run(r, "hopper-medium-v2", "cql", 0, [50.0] * 10)
    write_run(r, "hopper-medium-v2", "cql", 1, [60.0] * 10)
    write_run(r, "hopper-medium-v2", "pbrs", 0, [40.0] * 10)
    (row,) = build_report([r], tmp_path / "rep")["vs_baseline"]
    assert "1 seed against 2)" in row["verdict"], row["verdict"]


def test_figure1_of_a_grid_still_training_draws_what_there_is(tmp_path):
    # before: a run with no evaluation yet ended bench report in a numpy traceback in figure1
    from offline_rl_bench.report.build import build_report
    from tests.test_report import write_run

    r = tmp_path / "runs"
    write_run(r, "walker2d-medium-v2", "cql", 0, [50.0] * 3)
    d = write_run(r, "walker2d-medium-v2", "pbrs", 0, [])
    assert not d.joinpath("metrics.jsonl").read_text()
    res = build_report([r], tmp_path / "rep")
    assert (tmp_path / "rep" / "index.html").exists() and res["table"] is not None


@pytest.mark.parametrize("edit, message", [
    ({"label": "pbrs c=0.9"}, "label is 'pbrs c=0.9', but its hparams have c = 0.3"),
    ({"label": "pbrs tau=0.3"}, "its hparams have tau = 'no such field'"),
    ({"label": "pbrsx"}, "neither its algo 'pbrs' nor a sweep member's"),
    ({"dataset_kind": "d4rl", "dataset": {"kind": "d4rl"}}, "registry task hopper-medium-replica is a replica task"),
    ({"env_id": "Walker2d-v4"}, "but registry task hopper-medium-replica is Hopper-v4"),
    ({"task": "hopper-medium-v2", "run_id": "hopper-medium-v2/pbrs-c0.3/seed0", "dataset_kind": "d4rl",
      "dataset": {"kind": "d4rl", "transitions": 6000}}, "holds 6,000 transitions, where D4RL's hopper-medium-v2 has"),
])
def test_fields_edited_to_agree_with_each_other_still_contradict_the_registry_or_hparams(edit, message):
    # before: a label, a dataset kind or a task edited together with the fields that name them
    # passed (a sweep member reported as another c; a replica, or a custom file, as D4RL's)
    from offline_rl_bench.records import config_problem

    cfg = {"algo": "pbrs", "task": "hopper-medium-replica", "seed": 0, "label": "pbrs c=0.3",
           "run_id": "hopper-medium-replica/pbrs-c0.3/seed0", "env_id": "Hopper-v4", "hparams": {"c": 0.3},
           "dataset_kind": "replica", "dataset": {"kind": "replica", "transitions": 1_000_000}}
    assert config_problem(cfg) is None
    if "label" in edit:
        edit = {**edit, "run_id": "hopper-medium-replica/" + edit["label"].replace(" ", "-").replace("=", "") + "/seed0"}
    assert message in (config_problem({**cfg, **edit}) or ""), config_problem({**cfg, **edit})


def test_own_references_edited_with_their_scores_disagree_with_the_other_runs_on_the_data(finished_run, tmp_path):
    # before: own_reference_returns and every score_own_mean edited together passed
    import shutil

    from offline_rl_bench.records import dumps
    from offline_rl_bench.report.runs import load_runs

    runs_dir = tmp_path / "copy" / "hopper_tiny-v2" / "td3bc"
    for seed, own in ((0, [0.0, 1000.0]), (1, [0.0, 300.0])):  # seed 1's references (and scores) edited
        dst = runs_dir / f"seed{seed}"
        shutil.copytree(finished_run, dst)
        cfg = json.loads((dst / "config.json").read_text())
        cfg.update(own_reference_returns=own, seed=seed, run_id=f"hopper_tiny-v2/td3bc/seed{seed}")
        (dst / "config.json").write_text(json.dumps(cfg))
        as_made_before_policies(dst)  # (its policy's identity names seed 0)
        recs = read_records(dst / "metrics.jsonl")
        for r in recs:
            r.update(run=cfg["run_id"], seed=seed)
            if r["type"] == "eval":
                r["score_own_mean"] = 100 * (r["return_mean"] - own[0]) / (own[1] - own[0])
        (dst / "metrics.jsonl").write_text("".join(dumps(r) + "\n" for r in recs))
        for f in ("checkpoint.pt", "checkpoint.json"):  # (their identity names seed 0)
            (dst / f).unlink()
    runs = load_runs([tmp_path / "copy"])
    assert len(runs) == 2 and all("differ from those of the other runs on the same data" in r.damage for r in runs), \
        [r.damage for r in runs]


def test_a_kept_evaluation_forged_with_consistent_scores_is_held_against_the_runs_own(tmp_path):
    # before: returns and scores forged together (all 3000, their D4RL scores) at the run's own
    # evaluation seed reached the tuning figure
    from offline_rl_bench.eval.scores import normalized_score
    from offline_rl_bench.report.plots import recorded_final_scores
    from offline_rl_bench.report.runs import load_runs
    from tests.conftest import synthetic_arrays, write_h5

    data = write_h5(tmp_path / "hopper_tiny-v2.hdf5", synthetic_arrays(n=400))
    assert main(["run", "--algo", "td3bc", "--dataset", str(data), "--steps", "100", "--eval-every", "100",
                 "--eval-episodes", "10", "--runs-dir", str(tmp_path / "runs"), "--no-progress",
                 "--set", "hidden=[16,16]", "--set", "batch_size=32"]) == 0
    run = next((tmp_path / "runs").glob("*/td3bc/seed0"))
    assert main(["eval", str(run), "--from", "policy", "--episodes", "20", "--record"]) == 0
    [kept] = (run / "evals").glob("20ep-*.json")
    [r] = load_runs([tmp_path / "runs"])
    assert len(recorded_final_scores(r)) == 20  # its first 10 episodes are the final evaluation's
    good = json.loads(kept.read_text())
    forged = {**good, "returns": [3000.0] * 20,
              "scores": [float(x) for x in normalized_score("Hopper-v4", [3000.0] * 20)]}
    for bad in (forged, {**good, "run_uid": "0123456789ab"}):
        kept.write_text(json.dumps(bad))
        assert recorded_final_scores(r) is None


def test_a_lock_names_what_its_holder_writes_and_a_refused_reproduction_leaves_no_folder(finished_run, tmp_path,
                                                                                        capsys):
    from offline_rl_bench.runfolder import FolderLock

    out = tmp_path / "rep"
    with FolderLock(out, "report folder"):  # a report holds it: a reproduction is told so
        assert main(["reproduce", str(finished_run.parents[2]), "--steps", "100", "--out", str(out)]) == 75
        assert "is writing this report folder" in capsys.readouterr().err
    run = copy_run(finished_run, tmp_path)
    cfg = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**cfg, "label": "td3bc c=1", "run_id": "hopper_tiny-v2/td3bc-c1/seed0"}))
    (run.parents[1] / "td3bc-c1").mkdir()  # (not a sweep member: td3bc has no c; its label refuses it)
    run.rename(run.parents[1] / "td3bc-c1" / "seed0")
    assert main(["reproduce", str(tmp_path / "copy"), "--steps", "100", "--out", str(tmp_path / "rp")]) == 2
    assert "are damaged, so nothing was re-run" in capsys.readouterr().err
    assert not (tmp_path / "rp").exists()


def test_one_seed_a_side_gives_no_verdict(tmp_path):
    # before: "pbrs+cql is better than cql (P = 1.00 [1.00, 1.00], 1 seed against 1)" on one seed
    # each: a degenerate interval taken for evidence
    from offline_rl_bench.report.build import build_report
    from tests.test_report import write_run

    r = tmp_path / "runs"
    write_run(r, "hopper-medium-v2", "cql", 0, [50.0] * 10)
    write_run(r, "hopper-medium-v2", "pbrs", 0, [60.0] * 10)
    (row,) = build_report([r], tmp_path / "rep")["vs_baseline"]
    assert row["verdict"].startswith("hopper-medium-v2: no verdict between pbrs and cql: one seed a side"), row
    assert "better" not in row["verdict"]
