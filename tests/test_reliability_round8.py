"""The tenth sitting: points found by its hostile pass and the ninth sitting's left-overs. Each
test failed before its fix."""

import json

import pytest

from offline_rl_bench.cli import main
from tests.conftest import edit_final_eval, finished_tiny_run


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    return finished_tiny_run(tmp_path_factory.mktemp("round8"))


def test_a_long_eval_shows_progress_in_episodes_and_no_progress_hides_it(finished_run, capsys):
    # before: `bench eval RUN --episodes 1000` (the tuning figure's 100-episode evaluations, or more)
    # printed nothing until it ended
    assert main(["eval", str(finished_run), "--episodes", "12", "--json"]) == 0
    out = capsys.readouterr()
    assert f"eval {finished_run}: 12/12 (100%)" in out.err and "episodes/s" in out.err, out.err
    [row] = json.loads(out.out)
    assert row["episodes"] == 12 and len(row["returns"]) == 12
    assert main(["eval", str(finished_run), "--episodes", "12", "--json", "--no-progress"]) == 0
    out = capsys.readouterr()
    assert "episodes/s" not in out.err, out.err
    assert json.loads(out.out)[0]["returns"] == row["returns"]  # a bar changes nothing of the episodes
    assert main(["eval", str(finished_run), "--json"]) == 0  # the run's own 2 episodes: one batch, no bar
    assert "episodes/s" not in capsys.readouterr().err


def test_run_loop_share_is_read_from_the_runs_own_two_rates(finished_run):
    # issue 43's "run loop's share": read from each finished run's last train record, where both
    # cumulative rates cover one stretch of one process
    from offline_rl_bench.records import read_records
    from tests.benchmarks.run_loop_share import shares

    runs_dir = finished_run.parents[2]
    found = shares([runs_dir])
    cfg = json.loads((finished_run / "config.json").read_text())
    [row] = [r for r in found[cfg["label"]] if r["run"] == cfg["run_id"]]
    last = [r for r in read_records(finished_run / "metrics.jsonl") if r["type"] == "train"][-1]
    assert row["share"] == pytest.approx(1 - last["steps_per_s"] / last["update_steps_per_s"])
    assert 0 <= row["share"] < 1 and row["eval_every"] == cfg["eval_every"]
    assert shares([runs_dir], {"no-such-algo"}) == {}


def _other_torch(versions: dict) -> dict:
    return {**versions, "torch": "2.0.0+cpu"}


def test_each_stretch_of_a_run_names_its_package_versions():
    # before: a run resumed under other package versions kept only the last start's in config.json
    # (its top-level ``versions``), so the versions that made its first updates were lost
    from offline_rl_bench.runner import made_by

    code, machine = {"commit": "ab" * 20, "dirty": False}, {"model": "CPU X"}
    now = {"code": code, "machine": machine, "versions": {"torch": "2.13.0+cpu"}}
    legacy = {"code": code, "machine": machine, "versions": {"torch": "2.0.0+cpu"},
              "made_by": [{"from_update": 0, "code": code, "machine": machine}]}  # written before stretches named them
    assert made_by(legacy, 500, now) == [
        {"from_update": 0, "code": code, "machine": machine, "versions": {"torch": "2.0.0+cpu"}},
        {"from_update": 500, **now}]
    same = {**legacy, "versions": now["versions"]}
    assert made_by(same, 500, now) == [{"from_update": 0, **now}]  # one stretch, now with its versions
    assert made_by(None, 0, now) == [{"from_update": 0, **now}]


def test_a_run_resumed_under_other_versions_records_both_and_eval_and_report_name_them(finished_run, tmp_path,
                                                                                         capsys):
    from offline_rl_bench import stack
    from offline_rl_bench.records import config_problem
    from offline_rl_bench.report.runs import load_runs
    from offline_rl_bench.report.table import made_on
    from tests.conftest import copy_run, synthetic_arrays, write_h5

    run = copy_run(finished_run, tmp_path)
    cfg = json.loads((run / "config.json").read_text())
    cfg["versions"] = _other_torch(cfg["versions"])
    cfg["made_by"] = [{k: v for k, v in s.items() if k != "versions"} for s in cfg["made_by"]]  # an older writer's
    (run / "config.json").write_text(json.dumps(cfg))
    data = write_h5(tmp_path / "hopper_tiny-v2.hdf5", synthetic_arrays(n=400))
    assert main(["run", "--algo", "td3bc", "--dataset", str(data), "--steps", "300", "--eval-every", "100",
                 "--eval-episodes", "2", "--runs-dir", str(tmp_path / "copy"), "--no-progress", "--set",
                 "hidden=[32,32]", "--set", "batch_size=32"]) == 0
    cfg = json.loads((run / "config.json").read_text())
    assert [s["from_update"] for s in cfg["made_by"]] == [0, 200], cfg["made_by"]
    assert cfg["made_by"][0]["versions"]["torch"] == "2.0.0+cpu"
    assert cfg["made_by"][1]["versions"] == cfg["versions"] and cfg["versions"]["torch"] != "2.0.0+cpu"
    assert config_problem(cfg) is None
    problem = stack.made_here_problem(cfg)  # its first 200 updates were made with another torch
    assert "torch 2.0.0+cpu against" in problem, problem
    capsys.readouterr()
    assert main(["eval", str(run), "--json"]) == 0
    [row] = json.loads(capsys.readouterr().out)
    assert row["made_here"] is False and "torch 2.0.0+cpu" in row["not_made_here"], row
    [r] = [r for r in load_runs([tmp_path / "copy"]) if r.seed == 0]
    label = made_on(r)
    assert "torch 2.0.0+cpu (from update 0) then " in label and "(from update 200)" in label, label
    cfg["made_by"][0]["versions"] = "2.0"
    assert "made_by[0].versions is '2.0'" in config_problem(cfg)


# -- the tenth sitting's hostile pass: every command reads a run folder alike ---------------------------


def _copy(finished_run, tmp_path, name="copy"):
    from tests.conftest import copy_run

    return copy_run(finished_run, tmp_path, name)


def _report(root, out, capsys):
    code = main(["report", str(root), "--out", str(out)])
    return code, capsys.readouterr().err


def _without_normaliser_in_policy(run):
    """The policy as the code before policies named their normaliser wrote it (the committed grid's)."""
    import numpy as np

    from offline_rl_bench.policyfile import load_policy

    meta, arrays = load_policy(run / "policy.npz")
    meta.pop("state_normalizer", None)
    with open(run / "policy.npz", "wb") as f:
        np.savez(f, __meta__=np.array(json.dumps(meta)), **arrays)


def test_a_wrongly_named_run_folder_is_refused_by_every_command(finished_run, tmp_path, capsys):
    # before: seed 0's files in .../seed7 were reported, exported, evaluated and re-run as seed 0;
    # only `bench run` refused the folder
    import shutil

    run = _copy(finished_run, tmp_path)
    wrong = run.parent / "seed7"
    shutil.move(run, wrong)
    code, err = _report(tmp_path / "copy", tmp_path / "rep", capsys)
    assert code == 1 and "but the folder is .../" in err and "seed7" in err, err
    assert "damaged" in (tmp_path / "rep" / "table.md").read_text()
    assert main(["export", str(tmp_path / "copy"), "--out", str(tmp_path / "x.csv")]) in (1, 2)
    assert "a run's folder is <runs dir>/<run id>" in capsys.readouterr().err
    assert main(["eval", str(wrong)]) == 2
    assert "a run's folder is <runs dir>/<run id>" in capsys.readouterr().err
    assert main(["reproduce", str(tmp_path / "copy"), "--out", str(tmp_path / "rp")]) == 2
    assert "damaged" in capsys.readouterr().err


def test_a_linked_run_folder_is_named_not_dropped(finished_run, tmp_path, capsys):
    # before: report, export and reproduce did not see a run folder that is a link (rglob does not
    # follow links) and said nothing; eval evaluated it
    run = _copy(finished_run, tmp_path, "real")
    link_root = tmp_path / "runs"
    (link_root / run.parent.relative_to(tmp_path / "real")).mkdir(parents=True)
    link = link_root / run.relative_to(tmp_path / "real")
    link.symlink_to(run, target_is_directory=True)
    code, err = _report(link_root, tmp_path / "rep", capsys)
    assert code == 1 and "a link (to" in err, err
    assert main(["eval", str(link)]) == 2
    assert "a link (to" in capsys.readouterr().err
    # a linked folder above the run folders is followed: its runs are read as any others
    linked_task = tmp_path / "runs2"
    linked_task.mkdir()
    (linked_task / run.parts[-3]).symlink_to(run.parents[1], target_is_directory=True)
    code, err = _report(linked_task, tmp_path / "rep2", capsys)
    assert code == 0, err


@pytest.mark.parametrize("edit, message", [
    (lambda t: None, "transforms.json: missing"),
    (lambda t: [1, 2], "transforms.json: not a run's transforms"),
    (lambda t: {**t, "state_normalizer": {"mean": [0.0], "std": [0.0]}}, "is not a normaliser"),
    (lambda t: {**t, "state_normalizer": {k: [x + 1.0 for x in v] for k, v in t["state_normalizer"].items()}},
     "is not the one the policy was trained with"),
])
def test_a_damaged_transforms_json_is_refused_by_every_command(finished_run, tmp_path, capsys, edit, message):
    # before: only `bench eval` read transforms.json; report, export, reproduce and sweep counted the
    # run, and eval gave a raw Python message for a list
    run = _copy(finished_run, tmp_path)
    t = json.loads((run / "transforms.json").read_text())
    new = edit(t)
    if new is None:
        (run / "transforms.json").unlink()
    else:
        (run / "transforms.json").write_text(json.dumps(new))
    code, err = _report(tmp_path / "copy", tmp_path / "rep", capsys)
    assert code == 1 and message in err, err
    assert main(["eval", str(run)]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err, err
    assert main(["export", str(tmp_path / "copy"), "--out", str(tmp_path / "x.csv")]) in (1, 2)
    assert message in capsys.readouterr().err


def test_records_cut_behind_the_kept_policy_name_metrics_jsonl(finished_run, tmp_path, capsys):
    # before: "policy.npz: it says it was written at step 200, where the run has no evaluation ...:
    # the file was changed", when it was the records that were cut
    from offline_rl_bench.records import dumps, read_records

    run = _copy(finished_run, tmp_path)
    (run / "checkpoint.pt").unlink()
    (run / "checkpoint.json").unlink(missing_ok=True)
    recs = read_records(run / "metrics.jsonl")
    last = max(i for i, r in enumerate(recs) if r["type"] == "eval")
    (run / "metrics.jsonl").write_text("".join(dumps(r) + "\n" for r in recs[:last]))
    assert main(["eval", str(run)]) == 2
    err = capsys.readouterr().err
    assert "metrics.jsonl: its records end at step 100 (their last evaluation), but policy.npz was kept at " \
           "step 200" in err, err
    (run / "metrics.jsonl").write_text("")
    code, err = _report(tmp_path / "copy", tmp_path / "rep", capsys)
    assert code == 1 and "metrics.jsonl: its records are missing or empty" in err, err


def test_a_folder_inside_a_run_folder_is_not_a_run_and_is_named(finished_run, tmp_path, capsys):
    # before: seed0/junkdir/config.json made a task column "bc" and an algorithm row "seed0", and
    # reproduce refused the whole (valid) run over it
    run = _copy(finished_run, tmp_path)
    (run / "junkdir").mkdir()
    (run / "junkdir" / "config.json").write_text(json.dumps({"algo": "bc", "task": "x"}))
    code, err = _report(tmp_path / "copy", tmp_path / "rep", capsys)
    assert code == 0 and f"not read: {run / 'junkdir'}: inside run folder {run}" in err, err
    table = (tmp_path / "rep" / "table.md").read_text()
    assert "junkdir" not in table and "| seed0 |" not in table and "damaged" not in table


def test_a_report_that_fails_leaves_the_earlier_report_whole(finished_run, tmp_path, capsys, monkeypatch):
    # before: an aggregates.png that could not be replaced left table.md new and index.html old
    import os

    out = tmp_path / "rep"
    assert main(["report", str(finished_run.parents[2]), "--out", str(out)]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file() and not p.name.startswith(".")}
    (out / "mine.txt").write_text("not the report's")
    real = os.replace

    def refuse(src, dst, *a, **k):
        if str(dst).endswith(".table.csv.replaced"):
            raise PermissionError(1, "Operation not permitted")
        return real(src, dst, *a, **k)

    monkeypatch.setattr(os, "replace", refuse)
    run = _copy(finished_run, tmp_path)
    edit_final_eval(run, return_mean=1.0)  # (damage: so that the new report would differ)
    assert main(["report", str(finished_run.parents[2]), str(tmp_path / "copy"), "--out", str(out)]) in (1, 2)
    err = capsys.readouterr().err
    assert "table.csv: cannot be replaced" in err and "left as it was" in err, err
    after = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file() and not p.name.startswith(".")}
    assert after == {**before, "mine.txt": b"not the report's"}
    assert not [p for p in out.iterdir() if p.name.endswith((".new", ".replaced"))]



def test_a_custom_file_under_a_replica_tasks_name_is_refused(tmp_path, capsys):
    # before: `bench run --dataset good.hdf5 --task hopper-medium-replica` wrote a run that every
    # other command called damaged ("dataset_kind is 'd4rl-layout', but ... is a replica task")
    from tests.conftest import synthetic_arrays, write_h5

    data = write_h5(tmp_path / "good.hdf5", synthetic_arrays(n=400))
    assert main(["run", "--dataset", str(data), "--env", "Hopper-v4", "--task", "hopper-medium-replica", "--algo",
                 "bc", "--steps", "20", "--runs-dir", str(tmp_path / "runs"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "--task hopper-medium-replica is a replica task" in err and "--task hopper-medium-replica alone" in err
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").rglob("config.json"))


def test_eval_small_points_from_the_hostile_pass(finished_run, tmp_path, capsys):
    run = _copy(finished_run, tmp_path)
    (run / "checkpoint.pt").unlink()
    assert main(["eval", str(run), "--from", "checkpoint"]) == 2
    assert "no checkpoint.pt (a finished run keeps its policy only: `bench eval --from policy`" in \
        capsys.readouterr().err
    assert main(["eval", str(run), str(run) + "/", "--json"]) == 0
    out = capsys.readouterr()
    assert len(json.loads(out.out)) == 1 and "given twice, evaluated once" in out.err
    empty = tmp_path / "adir"
    empty.mkdir()
    assert main(["run", "--dataset", str(empty), "--algo", "bc", "--steps", "20", "--runs-dir",
                 str(tmp_path / "r"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "neither a D4RL .hdf5 file nor a Minari dataset" in err, err


def test_a_policy_that_names_no_normaliser_is_recorded_only_from_the_runs_own_episodes(finished_run, tmp_path,
                                                                                         capsys):
    # before: a committed grid run (its policy names no normaliser) with an edited transforms.json
    # evaluated to -58 against a record of 4,993, and `--record --episodes 2` kept it
    run = _copy(finished_run, tmp_path)
    (run / "checkpoint.pt").unlink()
    _without_normaliser_in_policy(run)
    assert main(["eval", str(run), "--episodes", "3", "--record"]) == 2
    assert "does not name the state normaliser it was trained with" in capsys.readouterr().err
    assert main(["eval", str(run), "--record", "--json"]) == 0  # the run's own 2 episodes: checked, kept
    assert json.loads(capsys.readouterr().out)[0]["recorded_to"]
    t = json.loads((run / "transforms.json").read_text())
    t["state_normalizer"]["mean"] = [x + 5.0 for x in t["state_normalizer"]["mean"]]
    (run / "transforms.json").write_text(json.dumps(t))
    assert main(["eval", str(run), "--record"]) == 2  # its own episodes bear the edit out
    err = capsys.readouterr().err
    assert "first episodes are not the run's recorded ones" in err and "it is not kept" in err, err


def test_a_longer_final_evaluation_is_held_to_the_runs_record_by_its_first_episodes(tmp_path, capsys):
    # a run that evaluates 10 episodes: a 20-episode evaluation from its seed begins with them
    from tests.conftest import synthetic_arrays, write_h5

    data = write_h5(tmp_path / "hopper_tiny-v2.hdf5", synthetic_arrays(n=400))
    assert main(["run", "--algo", "bc", "--dataset", str(data), "--steps", "100", "--eval-every", "100",
                 "--eval-episodes", "10", "--runs-dir", str(tmp_path / "runs"), "--no-progress", "--set",
                 "hidden=[32,32]", "--set", "batch_size=32"]) == 0
    run = next((tmp_path / "runs").glob("*/bc/seed0"))
    capsys.readouterr()
    assert main(["eval", str(run), "--episodes", "20", "--json", "--no-progress"]) == 0
    [row] = json.loads(capsys.readouterr().out)
    assert row["matches_record"] is True and row["normaliser_checked"] is True, row
    edit_final_eval(run, lengths=[x + 1 for x in row["lengths"][:10]])
    assert main(["eval", str(run), "--episodes", "20", "--json", "--no-progress"]) == 1
    out = capsys.readouterr()
    assert json.loads(out.out)[0]["matches_record"] is False
    assert "its first 10 episodes' lengths differ, first in episode 1 of 10" in out.err, out.err


def test_an_unfinished_run_without_a_checkpoint_is_called_stopped_not_running(finished_run, tmp_path, capsys):
    # before: a finished run whose config.json's steps was raised (30,000 to 60,000), its checkpoint
    # gone, showed "running (30,000/60,000 steps)", though nothing could go on with it
    run = _copy(finished_run, tmp_path)
    cfg = json.loads((run / "config.json").read_text())
    cfg["steps"] = 400
    (run / "config.json").write_text(json.dumps(cfg))
    code, err = _report(tmp_path / "copy", tmp_path / "rep", capsys)
    assert code == 0, err
    assert "running (200/400 steps)" in (tmp_path / "rep" / "table.md").read_text()  # its checkpoint is there
    (run / "checkpoint.pt").unlink()
    (run / "checkpoint.json").unlink(missing_ok=True)
    code, err = _report(tmp_path / "copy", tmp_path / "rep2", capsys)
    md = (tmp_path / "rep2" / "table.md").read_text()
    assert "stopped (200/400 steps; no checkpoint.pt to go on from" in md, md


def test_export_of_only_damaged_runs_writes_nothing_to_stdout_as_to_a_file(finished_run, tmp_path, capsys):
    # before: `--out -` printed a header-only CSV and exited 1, `--out FILE` wrote nothing and exited 2
    run = _copy(finished_run, tmp_path)
    (run / "transforms.json").unlink()
    assert main(["export", str(tmp_path / "copy"), "--out", "-"]) == 2
    out = capsys.readouterr()
    assert out.out == "" and "nothing written" in out.err, out
