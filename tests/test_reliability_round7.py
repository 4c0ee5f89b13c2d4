"""The ninth sitting: points the eighth sitting's hostile passes left open. Each test failed
before its fix."""

import json

import pytest

from offline_rl_bench.cli import main
from offline_rl_bench.records import read_records
from tests.conftest import copy_run, edit_final_eval, finished_tiny_run


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    return finished_tiny_run(tmp_path_factory.mktemp("round7"))



def _as_made_on(run, model):
    cfg = json.loads((run / "config.json").read_text())
    cfg["machine"] = {**cfg["machine"], "model": model}
    for stretch in cfg["made_by"]:
        stretch["machine"] = {**stretch["machine"], "model": model}
    (run / "config.json").write_text(json.dumps(cfg))


def test_eval_that_differs_from_the_record_on_the_cpu_that_made_it_is_an_error(finished_run, tmp_path, capsys):
    # before: `bench eval` printed "(differs)" in its table and exited 0, so a script could not tell a
    # policy that no longer gives its run's record (on the very CPU kind and stack that made it)
    # from one that does
    run = copy_run(finished_run, tmp_path)
    recs = [r for r in read_records(run / "metrics.jsonl") if r["type"] == "eval"]
    edit_final_eval(run, lengths=[x + 1 for x in recs[-1]["lengths"]])  # (returns are held to the scores)
    assert main(["eval", str(run)]) == 1
    err = capsys.readouterr().err
    assert f"bench eval: {run}: step 200 evaluated" in err, err  # the folder, not the run id (copies share one)
    assert "differs from the run's record (its lengths differ, first in episode 1 of 2;" in err, err
    assert ", on the CPU kind and stack that made it" in err, err
    assert "the policy, the env or the folder changed" in err


def test_eval_that_differs_on_another_cpu_is_reported_not_an_error(finished_run, tmp_path, capsys):
    # float32 rounding differs between CPUs: a run made elsewhere may give other episodes here
    run = copy_run(finished_run, tmp_path)
    _as_made_on(run, "Some Other CPU")
    recs = [r for r in read_records(run / "metrics.jsonl") if r["type"] == "eval"]
    edit_final_eval(run, lengths=[x + 1 for x in recs[-1]["lengths"]])  # (returns are held to the scores)
    assert main(["eval", str(run), "--json"]) == 0
    out = capsys.readouterr()
    [row] = json.loads(out.out)
    assert row["matches_record"] is False and row["made_here"] is False, row
    assert row["made_on"] and row["made_on"][0].startswith("Some Other CPU"), row
    assert "differs from the run's record (its lengths differ, first in episode 1 of 2;" in out.err, out.err
    assert "the run was made on Some Other CPU" in out.err and "this is " in out.err
    assert "not an error" in out.err


def test_eval_of_an_unchanged_run_is_identical_and_made_here(finished_run, capsys):
    assert main(["eval", str(finished_run), "--json"]) == 0
    [row] = json.loads(capsys.readouterr().out)
    assert row["matches_record"] is True and row["made_here"] is True, row


def test_eval_of_damaged_records_says_what_eval_can_do_not_restart(finished_run, tmp_path, capsys):
    # before: bench eval's refusal of damaged records ended "Use --restart to move the folder aside",
    # an option bench eval does not have
    run = copy_run(finished_run, tmp_path)
    with open(run / "metrics.jsonl", "a") as f:
        f.write('{"type": "eval", "step": \n')
    assert main(["eval", str(run)]) == 2
    err = capsys.readouterr().err
    assert "Use --restart" not in err, err
    assert "bench eval evaluates only a folder whose records, config and policy agree" in err, err


def test_reproduce_says_when_steps_is_more_than_a_run_made(finished_run, tmp_path, capsys):
    # before: --steps above a committed run's steps was capped at them without a word
    root = finished_run.parents[2]
    out = tmp_path / "repro"
    code = main(["reproduce", str(root), "--steps", "400", "--out", str(out)])
    err = capsys.readouterr().err
    assert "--steps 400 is more than 1 of the chosen runs made" in err, err
    assert "200 steps); they are re-run whole" in err
    assert code == 0, err
    [fresh] = list((out / "runs").glob("*/td3bc/seed0"))
    assert [r["step"] for r in read_records(fresh / "metrics.jsonl") if r["type"] == "eval"] == [100, 200]


def test_a_cell_killed_by_a_signal_is_recorded_as_killed_by_it(tmp_path):
    # before: a SIGKILLed cell's failure reason was the last line of its log (a progress line, or
    # whatever it printed last), which says nothing about why it ended
    from offline_rl_bench.sweep.driver import failure_reason

    log = tmp_path / "cell.log"
    log.write_text("td3bc hopper s0: 1,200/30,000 (4%)\n")
    assert failure_reason(log, 0, -9).startswith("killed by SIGKILL (exit -9): the system ran out of memory")
    assert failure_reason(log, 0, -11).startswith("killed by SIGSEGV")
    log.write_text("noise\nerror: a real error\n")
    assert failure_reason(log, 0, 1) == "a real error"  # an exit status: the log's error, as before


def test_compare_says_what_a_one_seed_side_leaves_out_of_its_interval(tmp_path, capsys):
    # before: `bench report --compare X,Y` printed P(X > Y) with its interval and no word that a side
    # with one seed on a task adds none of its spread to it (the baseline rows said so; this did not)
    from tests.test_report import write_run

    r = tmp_path / "runs"
    for seed, s in enumerate([50.0, 70.0]):
        write_run(r, "hopper-medium-v2", "cql", seed, [s] * 10)
        write_run(r, "walker2d-medium-v2", "cql", seed, [s - 30.0] * 10)
    for seed, s in enumerate([80.0, 40.0, 60.0]):
        write_run(r, "hopper-medium-v2", "pbrs", seed, [s] * 10)
    write_run(r, "walker2d-medium-v2", "pbrs", 0, [30.0] * 10)  # one seed on walker2d
    assert main(["report", str(r), "--out", str(tmp_path / "rep"), "--compare", "pbrs,cql"]) == 0
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if x.startswith("P(pbrs > cql) ="))
    assert "1 seed of pbrs on walker2d-medium-v2: the interval leaves out its spread" in line, line
    page = (tmp_path / "rep" / "index.html").read_text()
    assert "(1 seed of pbrs on walker2d-medium-v2: the interval leaves out its spread)" in page
    # with every seed count above one: no caveat
    write_run(r, "walker2d-medium-v2", "pbrs", 1, [35.0] * 10)
    assert main(["report", str(r), "--out", str(tmp_path / "rep2"), "--compare", "pbrs,cql"]) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("P(pbrs > cql) ="))
    assert "1 seed" not in line


def test_eval_with_the_runs_own_seed_given_still_compares(finished_run, tmp_path, capsys):
    # before: `--seed <the run's own evaluation seed>` turned the comparison with the record off
    from offline_rl_bench.eval import run_eval_seed

    run = copy_run(finished_run, tmp_path)
    recs = [r for r in read_records(run / "metrics.jsonl") if r["type"] == "eval"]
    edit_final_eval(run, lengths=[x + 1 for x in recs[-1]["lengths"]])
    own = run_eval_seed(json.loads((run / "config.json").read_text())["seed"])
    assert main(["eval", str(run), "--seed", str(own), "--json"]) == 1
    [row] = json.loads(capsys.readouterr().out)
    assert row["matches_record"] is False, row
    assert main(["eval", str(run), "--seed", str(own + 1), "--json"]) == 0  # other episodes: nothing to compare
    [row] = json.loads(capsys.readouterr().out)
    assert row["matches_record"] is None


def test_eval_made_with_another_stack_names_the_version(finished_run, tmp_path, capsys):
    # before: "made on AMD EPYC (...), this is AMD EPYC (...) (or another stack)": two identical CPUs
    run = copy_run(finished_run, tmp_path)
    cfg = json.loads((run / "config.json").read_text())
    cfg["versions"]["numpy"] = "2.0.0"
    (run / "config.json").write_text(json.dumps(cfg))
    recs = [r for r in read_records(run / "metrics.jsonl") if r["type"] == "eval"]
    edit_final_eval(run, lengths=[x + 1 for x in recs[-1]["lengths"]])
    assert main(["eval", str(run)]) == 0
    err = capsys.readouterr().err
    assert "the run was made with numpy 2.0.0 against " in err and " here: float32 rounding" in err, err


def test_eval_of_a_damaged_checkpoint_points_to_the_kept_policy(finished_run, tmp_path, capsys):
    # before: "Use --restart to move the folder aside", an option bench eval does not have; the
    # folder's kept policy.npz was there to evaluate all along
    run = copy_run(finished_run, tmp_path)
    data = bytearray((run / "checkpoint.pt").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (run / "checkpoint.pt").write_bytes(bytes(data))
    assert main(["eval", str(run)]) == 2
    err = capsys.readouterr().err
    assert "Use --restart" not in err and "`bench eval --from policy` evaluates the run's kept policy.npz" in err, err
    assert main(["eval", str(run), "--from", "policy"]) == 0


def test_reproduce_steps_at_or_above_a_run_need_not_be_a_multiple_of_its_evaluations(finished_run, tmp_path, capsys):
    # before: --steps 250 for a run of 200 steps evaluated every 100 was refused as "not a multiple
    # of 100", though it asks for the whole run
    root = finished_run.parents[2]
    assert main(["reproduce", str(root), "--steps", "250", "--out", str(tmp_path / "repro")]) == 0
    assert "--steps 250 is more than 1 of the chosen runs made" in capsys.readouterr().err
    assert main(["reproduce", str(root), "--steps", "150", "--out", str(tmp_path / "repro2")]) == 2
    assert "give a multiple of 100" in capsys.readouterr().err


def test_compare_a_pair_with_no_common_task_is_an_error_and_one_with_some_says_over_which(tmp_path, capsys):
    # before: no P(X > Y) and not a word when the pair shared no task; and P over the aggregates'
    # tasks only, so that a pair sharing tasks got nothing while another algorithm lacked them
    from tests.test_report import write_run

    r = tmp_path / "runs"
    for seed in (0, 1):
        write_run(r, "hopper-medium-v2", "cql", seed, [50.0 + seed] * 10)
        write_run(r, "walker2d-medium-v2", "pbrs", seed, [30.0 + seed] * 10)
    assert main(["report", str(r), "--out", str(tmp_path / "rep"), "--compare", "cql,pbrs"]) == 2
    assert "no task has complete runs of both" in capsys.readouterr().err
    for seed in (0, 1):
        write_run(r, "walker2d-medium-v2", "cql", seed, [20.0 + seed] * 10)
        write_run(r, "walker2d-medium-v2", "iql", seed, [25.0 + seed] * 10)
    assert main(["report", str(r), "--out", str(tmp_path / "rep2"), "--compare", "pbrs,cql"]) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("P(pbrs > cql) ="))
    assert line.startswith("P(pbrs > cql) = 1.00") and "over the 1 task(s) both have: walker2d-medium-v2" in line, line
