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
