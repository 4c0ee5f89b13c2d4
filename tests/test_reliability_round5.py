"""Issue 41, the seventh sitting's hostile pass: what it found over run, report, export, eval,
reproduce and sweep, each as a test that failed before its fix."""

import json

import pytest

from offline_rl_bench.cli import main
from offline_rl_bench.records import read_records
from tests.conftest import copy_run, finished_tiny_run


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
    assert main(["eval", str(run), "--from", "policy"]) == 0
    final = [r for r in read_records(run / "metrics.jsonl") if r["type"] == "eval"][-1]
    assert f"{final['return_mean']:.1f} (identical)" in capsys.readouterr().out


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
    (run / "policy.npz").unlink()  # a run made before policies were kept: records only
    [r] = load_runs([tmp_path / "copy"])
    assert not r.damage and r.evals
