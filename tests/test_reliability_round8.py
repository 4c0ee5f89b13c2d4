"""The tenth sitting: points found by its hostile pass and the ninth sitting's left-overs. Each
test failed before its fix."""

import json

import pytest

from offline_rl_bench.cli import main
from tests.conftest import finished_tiny_run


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
