"""Issue 41, the eighth sitting: the smaller points the seventh sitting's hostile passes left, and
the kept policy held to its run's records. Each test failed before its fix."""

import json

import numpy as np
import pytest

from offline_rl_bench.cli import main
from offline_rl_bench.records import dumps, read_records
from tests.conftest import as_made_before_policies, copy_run, edit_final_eval, finished_tiny_run


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    return finished_tiny_run(tmp_path_factory.mktemp("round6"))


def _loaded(root):
    from offline_rl_bench.report.runs import load_runs

    [r] = load_runs([root])
    return r



@pytest.mark.parametrize("length", [1001, 0, 2.5])
def test_an_episode_longer_than_the_envs_limit_or_of_no_steps_is_damage(finished_run, tmp_path, capsys, length):
    # before: an evaluation record's lengths were checked for being numbers only; Hopper-v4's
    # episodes end at 1,000 steps, so a length of 1,001 (or 0, or 2.5) cannot be a record's
    run = copy_run(finished_run, tmp_path)
    recs = [r for r in read_records(run / "metrics.jsonl") if r["type"] == "eval"]
    edit_final_eval(run, lengths=[length] + recs[-1]["lengths"][1:])
    r = _loaded(tmp_path / "copy")
    assert "an episode of length" in r.damage and "limit of 1000 steps" in r.damage, r.damage
    assert main(["eval", str(run)]) == 2
    assert "an episode of length" in capsys.readouterr().err


def test_lengths_within_the_limit_are_not_damage(finished_run, tmp_path):
    run = copy_run(finished_run, tmp_path)
    edit_final_eval(run)  # rewritten as it was
    assert not _loaded(tmp_path / "copy").damage


def _strip_policy_digests(run):
    """The run's records as the code before evaluations named their weights wrote them (the
    committed grids' runs): no policy_sha256."""
    recs = read_records(run / "metrics.jsonl")
    (run / "metrics.jsonl").write_text("".join(dumps({k: v for k, v in r.items() if k != "policy_sha256"}) + "\n"
                                               for r in recs))


def _rewrite_meta(run, **fields):
    from offline_rl_bench.policyfile import load_policy

    meta, arrays = load_policy(run / "policy.npz")
    meta.update(fields)
    with open(run / "policy.npz", "wb") as f:
        np.savez(f, __meta__=np.array(json.dumps(meta)), **arrays)
    return meta


@pytest.mark.parametrize("fields, message", [
    ({"main_step": 0}, "the run has no pretraining phase"),  # TD3+BC pretrains nothing
    ({"update": 150}, "but the evaluation at step 200 was after 200"),
    ({"main_step": 100, "update": 100}, "but the run finished at step 200: it is not the run's final policy"),
])
def test_a_policy_whose_step_or_update_count_contradicts_the_records_is_refused(finished_run, tmp_path, capsys,
                                                                                fields, message):
    # before: a policy's meta main_step 0 was accepted for any algorithm ("written during a
    # behaviour pretraining"), its update count was never read, and a finished run's policy of an
    # earlier step (an older file put back) was reported as the run's
    run = copy_run(finished_run, tmp_path)
    (run / "checkpoint.pt").unlink()
    _strip_policy_digests(run)
    _rewrite_meta(run, **fields)
    r = _loaded(tmp_path / "copy")
    assert r.damage.startswith("policy.npz: ") and message in r.damage, r.damage
    assert main(["eval", str(run)]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err, err


def test_a_policy_of_another_size_than_the_runs_is_damage_in_the_report(finished_run, tmp_path):
    # before: only bench eval compared a policy's state and action sizes with config.json's
    run = copy_run(finished_run, tmp_path)
    _rewrite_meta(run, obs_dim=12)
    assert "its obs_dim is 12, not this run's 11" in _loaded(tmp_path / "copy").damage


def test_a_policy_with_finite_but_huge_weights_is_refused_not_recorded(finished_run, tmp_path, capsys):
    # before: weights of 1e30 (finite, with their digest recomputed) gave NaN actions, NaN returns,
    # and `bench eval --record` kept an evaluation of null returns as the run's
    from offline_rl_bench.policyfile import load_policy, weights_digest

    run = copy_run(finished_run, tmp_path)
    (run / "checkpoint.pt").unlink()
    _strip_policy_digests(run)  # (else the records' policy_sha256 refuses these weights first)
    meta, arrays = load_policy(run / "policy.npz")
    arrays = {k: (a * np.float32(1e30)).astype("<f4") if a.ndim == 2 else a for k, a in arrays.items()}
    assert all(np.isfinite(a).all() for a in arrays.values())
    meta["weights_sha256"] = weights_digest(arrays)
    with open(run / "policy.npz", "wb") as f:
        np.savez(f, __meta__=np.array(json.dumps(meta)), **arrays)
    assert main(["eval", str(run), "--record"]) == 2
    err = capsys.readouterr().err
    assert "evaluated to a non-finite return in episode 1" in err and "nothing is recorded" in err, err
    assert not (run / "evals").exists()


def test_a_deleted_policy_of_a_run_whose_code_keeps_policies_is_damage(finished_run, tmp_path):
    # before: any run without policy.npz was taken as one made before policies were kept; a run
    # whose config.json names its code (which keeps one at every evaluation) had lost its file
    run = copy_run(finished_run, tmp_path)
    (run / "policy.npz").unlink()
    assert "policy.npz: missing" in _loaded(tmp_path / "copy").damage


def test_the_table_says_how_many_runs_keep_their_policy(finished_run, tmp_path):
    from offline_rl_bench.report.build import build_report

    copy_run(finished_run, tmp_path, "kept")
    old = copy_run(finished_run, tmp_path, "old")
    as_made_before_policies(old)
    assert not _loaded(tmp_path / "old").damage
    res = build_report([tmp_path / "old"], tmp_path / "rep-old")
    text = (res["out"] / "table.md").read_text()
    assert "kept policies: none; the run was made before runs kept their policy, so its scores" in text, text
    res = build_report([tmp_path / "kept"], tmp_path / "rep-kept")
    assert "kept policies: every run keeps its policy" in (res["out"] / "table.md").read_text()
    copy_run(old, tmp_path / "kept", "x")  # (same seed: give it seed 1's folder)
    moved = tmp_path / "kept" / "x" / old.relative_to(tmp_path / "old")
    cfg = json.loads((moved / "config.json").read_text())
    cfg.update(seed=1, run_id=cfg["run_id"].replace("seed0", "seed1"))
    target = tmp_path / "kept" / old.relative_to(tmp_path / "old").parent / "seed1"
    target.mkdir()
    for f in moved.iterdir():
        (target / f.name).write_bytes(f.read_bytes())
    (target / "config.json").write_text(json.dumps(cfg))
    recs = read_records(target / "metrics.jsonl")
    (target / "metrics.jsonl").write_text("".join(dumps({**r, "run": cfg["run_id"], "seed": 1}) + "\n" for r in recs))
    for f in ("checkpoint.pt", "checkpoint.json"):
        (target / f).unlink(missing_ok=True)
    import shutil

    shutil.rmtree(tmp_path / "kept" / "x")
    res = build_report([tmp_path / "kept"], tmp_path / "rep-mixed")
    text = (res["out"] / "table.md").read_text()
    assert ("kept policies: 1 of 2 runs keep their policy (policy.npz, that of their last evaluation; `bench eval "
            "RUN` evaluates it again); the other 1 was made before runs kept their policy, so its scores") in text, text


@pytest.mark.parametrize("edit, message", [
    (lambda cfg: cfg["hparam_sources"].update(batch_size="preset cpu"), "hparam_sources name preset 'cpu'"),
    (lambda cfg: cfg.update(preset="cpu-long") or cfg["hparam_sources"].update(
        hidden="algorithms/td3bc.toml [defaults]"), "which sets td3bc's"),
])
def test_a_preset_that_contradicts_the_hparam_sources_is_damage(finished_run, tmp_path, monkeypatch, edit, message):
    # before: `preset` is outside the identity digest, so an edited preset moved a run under
    # another protocol's label with nothing to contradict it
    from offline_rl_bench import records

    presets = records.load_presets()
    if "hidden" not in presets["cpu-long"].get("overrides", {}).get("td3bc", {}):
        patched = {**presets, "cpu-long": {**presets["cpu-long"], "overrides": {"td3bc": {"hidden": [256, 256]}}}}
        monkeypatch.setattr(records, "load_presets", lambda: patched)
    run = copy_run(finished_run, tmp_path)
    cfg = json.loads((run / "config.json").read_text())
    edit(cfg)
    (run / "config.json").write_text(json.dumps(cfg))
    assert message in _loaded(tmp_path / "copy").damage


@pytest.mark.parametrize("values", ["[64,64]", "[64,64],[32,32]"])
def test_a_swept_list_value_is_one_value_and_refused_by_name(tmp_path, capsys, values):
    # before: --sweep hidden=[64,64] was split at its comma into '[64' and '64]'
    assert main(["run", "--algo", "bc", "--dataset", str(tmp_path / "none.hdf5"), "--sweep", f"hidden={values}",
                 "--runs-dir", str(tmp_path / "runs")]) == 2
    err = capsys.readouterr().err
    assert "'[64,64]' is a list" in err and "only numbers and words can be swept" in err, err
    assert not (tmp_path / "runs").exists()


def test_the_top_level_split_keeps_brackets_and_quotes_whole():
    from offline_rl_bench.sweep.spec import csv_list

    assert csv_list("[1,2],[3, 4],5", top_level=True) == ["[1,2]", "[3, 4]", "5"]
    assert csv_list('"a,b",c', top_level=True) == ['"a,b"', "c"]
    assert csv_list("0.3,0.5,", top_level=True) == ["0.3", "0.5"]


def test_a_terminated_sweep_counts_only_the_cells_that_ended(tmp_path, monkeypatch, capsys):
    # before: a cell cut by the signal itself was counted ("terminated after 1/1 cells")
    from offline_rl_bench.errors import EXIT_TERMINATED, Terminated
    from offline_rl_bench.sweep import executors
    from tests.conftest import synthetic_arrays, write_h5

    data = write_h5(tmp_path / "hopper_tiny-v2.hdf5", synthetic_arrays(n=400))

    def preempted(self, cells, on_done):
        on_done(cells[0], EXIT_TERMINATED, 1.0, "localhost")  # the cell got the signal too
        raise Terminated()

    monkeypatch.setattr(executors.LocalExecutor, "run", preempted)
    assert main(["sweep", "--algo", "td3bc", "--dataset", str(data), "--steps", "200", "--runs-dir",
                 str(tmp_path / "runs"), "--no-report", "--no-progress"]) == 143
    out = capsys.readouterr()
    assert "terminated (SIGTERM): 0 of 1 cells ended in this sitting" in out.out + out.err, out


def test_ctrl_c_before_any_run_folder_says_there_is_nothing_to_resume(tmp_path, monkeypatch, capsys):
    # before: "run the same command again to resume; each run goes on from its last checkpoint"
    # after a Ctrl-C while the dataset was still being read, with no folder made
    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr("offline_rl_bench.data.registry.load_path", interrupted)
    monkeypatch.setattr("offline_rl_bench.runfolder.OPENED", [])
    from tests.conftest import synthetic_arrays, write_h5

    data = write_h5(tmp_path / "hopper_tiny-v2.hdf5", synthetic_arrays(n=400))
    assert main(["run", "--algo", "td3bc", "--dataset", str(data), "--steps", "200", "--runs-dir",
                 str(tmp_path / "runs"), "--no-progress"]) == 130
    err = capsys.readouterr().err
    assert "before any run folder was made or opened: nothing was written" in err, err


def test_a_ctrl_c_inside_an_eager_update_does_not_import_torch_dynamo(tmp_path):
    # before: the runner's `except (torch._dynamo.exc.TorchDynamoException, ...)` was evaluated for
    # every exception leaving an update, a KeyboardInterrupt too, so that a Ctrl-C or SIGTERM
    # imported torch._dynamo (and sympy) while it was handled; one that landed inside torch's own
    # import of sympy ended the run in an AttributeError traceback (exit 1; a sweep cell FAILED)
    import subprocess
    import sys

    code = """
import sys
import torch
from offline_rl_bench import runner

class Agent:
    def update(self, batch):
        raise KeyboardInterrupt

class Run:
    compiled, device, agent = False, torch.device("cpu"), Agent()

try:
    runner._drive(Run(), iter(()), None)
except KeyboardInterrupt:
    print("interrupt", "torch._dynamo" in sys.modules)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}, cwd=str(tmp_path.parent))
    assert out.stdout.strip() == "interrupt False", out.stdout + out.stderr


def test_a_metadata_array_where_a_group_goes_is_a_clear_error(tmp_path, capsys):
    # before: 'metadata' written as an array ended in "AttributeError: 'Dataset' object has no
    # attribute 'get'" while its env_id was looked up
    import h5py

    from tests.conftest import synthetic_arrays

    path = tmp_path / "m_tiny-v2.hdf5"
    with h5py.File(path, "w") as f:
        for k, v in synthetic_arrays(n=400).items():
            f.create_dataset(k, data=v)
        f["metadata"] = np.zeros(3)
    assert main(["run", "--algo", "td3bc", "--dataset", str(path), "--env", "Hopper-v4", "--steps", "100",
                 "--runs-dir", str(tmp_path / "runs"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "'metadata' is a dataset, not a group" in err and str(path) in err, err


def test_each_evaluation_records_the_weights_it_saw_and_a_put_back_policy_is_refused(tmp_path, capsys):
    # before: a finished run's policy.npz replaced by an earlier step's (its __meta__ relabelled as
    # the final step's; __meta__ is outside the weights' digest) was evaluated and reported as the
    # run's final policy
    import shutil

    from offline_rl_bench.policyfile import load_policy
    from tests.conftest import synthetic_arrays, write_h5

    data = write_h5(tmp_path / "hopper_tiny-v2.hdf5", synthetic_arrays(n=400))
    argv = ["run", "--algo", "td3bc", "--dataset", str(data), "--eval-every", "100", "--eval-episodes", "1",
            "--no-progress", "--set", "hidden=[16,16]", "--set", "batch_size=32"]
    assert main([*argv, "--steps", "100", "--runs-dir", str(tmp_path / "short")]) == 0
    assert main([*argv, "--steps", "200", "--runs-dir", str(tmp_path / "long")]) == 0
    short, run = (tmp_path / d / "hopper_tiny-v2" / "td3bc" / "seed0" for d in ("short", "long"))
    evals = {r["step"]: r for r in read_records(run / "metrics.jsonl") if r["type"] == "eval"}
    meta, _ = load_policy(run / "policy.npz")
    assert evals[200]["policy_sha256"] == meta["weights_sha256"]  # the final evaluation saw the kept weights
    assert evals[100]["policy_sha256"] != meta["weights_sha256"]
    shutil.copy(short / "policy.npz", run / "policy.npz")  # step 100's weights ...
    (run / "checkpoint.pt").unlink()
    _rewrite_meta(run, main_step=200, update=200)  # ... relabelled as step 200's
    r = _loaded(tmp_path / "long")
    assert "are not the ones evaluated at step 200" in r.damage, r.damage
    assert main(["eval", str(run), "--record"]) == 2
    assert "are not the ones evaluated at step 200" in capsys.readouterr().err
    assert not (run / "evals").exists()


@pytest.mark.parametrize("edit, message", [
    (lambda cfg: cfg.update(preset="bogus"), "not a preset of algorithms/presets.toml"),
    (lambda cfg: cfg.update(hparam_sources=["--set"]), "hparam_sources is ['--set'], not dict or null"),
    (lambda cfg: cfg["hparam_sources"].update(alpha=3), "hparam_sources.alpha is 3, not the name of a source"),
])
def test_an_unknown_preset_or_malformed_sources_are_damage_for_every_command(finished_run, tmp_path, capsys, edit,
                                                                             message):
    # before: preset 'bogus' was reported as a "bogus preset" row, and reproduce failed only after
    # it had started the re-run; a list of sources was accepted
    run = copy_run(finished_run, tmp_path)
    cfg = json.loads((run / "config.json").read_text())
    edit(cfg)
    (run / "config.json").write_text(json.dumps(cfg))
    assert message in _loaded(tmp_path / "copy").damage
    assert main(["eval", str(run)]) == 2
    assert message in capsys.readouterr().err


def test_a_key_given_twice_is_damage_in_records_and_config(finished_run, tmp_path, capsys):
    # before: json keeps the last of two equal keys, silently
    run = copy_run(finished_run, tmp_path)
    lines = (run / "metrics.jsonl").read_text().splitlines(keepends=True)
    lines[0] = lines[0].replace('{"type": ', '{"step": 999999, "type": ', 1)
    (run / "metrics.jsonl").write_text("".join(lines))
    assert "line 1 holds the key 'step' twice" in _loaded(tmp_path / "copy").damage
    run2 = copy_run(finished_run, tmp_path, "copy2")
    text = (run2 / "config.json").read_text()
    (run2 / "config.json").write_text(text.replace('{', '{"seed": 7, ', 1))
    assert "the key 'seed' twice" in _loaded(tmp_path / "copy2").damage
    assert main(["eval", str(run2)]) == 2
    assert "the key 'seed' twice" in capsys.readouterr().err


def test_a_damaged_run_is_not_counted_in_the_tables_provenance_notes(finished_run, tmp_path):
    # before: the notes counted damaged runs too: a run whose policy had been deleted was "made
    # before runs kept their policy", and one with an empty config "CPU not recorded"
    from offline_rl_bench.report.build import build_report

    good = copy_run(finished_run, tmp_path, "mixed")
    bad = tmp_path / "mixed" / good.relative_to(tmp_path / "mixed").parent / "seed1"
    import shutil

    shutil.copytree(good, bad)
    (bad / "policy.npz").unlink()
    res = build_report([tmp_path / "mixed"], tmp_path / "rep")
    text = (res["out"] / "table.md").read_text()
    assert "kept policies: every run keeps its policy" in text and "CPU not recorded" not in text, text


def test_a_deleted_policy_is_refused_by_run_sweep_and_eval_as_by_report(finished_run, tmp_path, capsys):
    # before: report and export called such a run damaged while `bench run` read it as finished
    # (exit 0) and `bench sweep --dry-run` counted it done
    from tests.conftest import synthetic_arrays, write_h5

    run = copy_run(finished_run, tmp_path)
    (run / "policy.npz").unlink()
    (run / "checkpoint.pt").unlink()
    cfg = json.loads((run / "config.json").read_text())
    data = write_h5(tmp_path / "hopper_tiny-v2.hdf5", synthetic_arrays(n=400))
    argv = ["--algo", "td3bc", "--dataset", str(data), "--steps", "200", "--eval-every", "100", "--eval-episodes",
            "2", "--runs-dir", str(tmp_path / "copy"), "--no-progress", "--set", "hidden=[32,32]", "--set",
            "batch_size=32"]
    assert cfg["dataset"]["sha256"]  # (the same file's bytes: synthetic_arrays is seeded)
    before = (run / "metrics.jsonl").read_bytes()
    assert main(["run", *argv]) != 0
    assert "policy.npz: missing" in capsys.readouterr().err
    assert main(["sweep", *argv, "--dry-run"]) == 2
    assert "policy.npz: missing" in capsys.readouterr().err
    assert main(["eval", str(run)]) == 2
    assert "policy.npz: missing" in capsys.readouterr().err
    assert (run / "metrics.jsonl").read_bytes() == before


def test_eval_compares_the_episode_lengths_too(finished_run, tmp_path, capsys):
    # before: lengths edited to other values (within the limit) still "matched the record"
    run = copy_run(finished_run, tmp_path)
    recs = [r for r in read_records(run / "metrics.jsonl") if r["type"] == "eval"]
    edit_final_eval(run, lengths=[x + 1 for x in recs[-1]["lengths"]])
    assert main(["eval", str(run), "--json"]) == 1  # made on this CPU kind: a difference is an error (round 7)
    out = capsys.readouterr()
    [row] = json.loads(out.out)
    assert row["matches_record"] is False, row
    assert "the policy, the env or the folder changed" in out.err


def test_boolean_rewards_are_refused_by_name(tmp_path, capsys):
    # before: a `rewards` array of dtype bool trained without a word
    from tests.conftest import synthetic_arrays, write_h5

    arrays = synthetic_arrays(n=400)
    arrays["rewards"] = arrays["rewards"] > 0
    data = write_h5(tmp_path / "hopper_tiny-v2.hdf5", arrays)
    assert main(["run", "--algo", "td3bc", "--dataset", str(data), "--steps", "100", "--runs-dir",
                 str(tmp_path / "runs"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "key 'rewards' has dtype bool, expected numbers" in err and str(data) in err, err


def test_one_seed_on_one_side_gives_no_verdict_either(tmp_path):
    # before: "pbrs is worse than cql (P = 0.00 [0.00, 0.00], 1 seed against 2)": an interval that
    # leaves out pbrs's spread, degenerate because both CQL seeds beat the one, taken for evidence
    from offline_rl_bench.report.build import build_report
    from tests.test_report import write_run

    r = tmp_path / "runs"
    for seed, score in ((0, 50.0), (1, 55.0)):
        write_run(r, "hopper-medium-v2", "cql", seed, [score] * 10)
    write_run(r, "hopper-medium-v2", "pbrs", 0, [40.0] * 10)
    (row,) = build_report([r], tmp_path / "rep")["vs_baseline"]
    assert row["verdict"] == ("hopper-medium-v2: no verdict between pbrs and cql yet: pbrs has one seed, whose "
                              "spread the interval leaves out (P(pbrs > cql) = 0.00 [0.00, 0.00], 1 seed against 2)."), row
    write_run(r, "hopper-medium-v2", "pbrs", 1, [42.0] * 10)
    (row,) = build_report([r], tmp_path / "rep2")["vs_baseline"]
    assert row["verdict"].startswith("hopper-medium-v2: pbrs is worse than cql"), row


@pytest.mark.parametrize("damage, message", [
    (lambda run: (run / "policy.npz").write_bytes(b"junk"), "not a policy file"),
    (lambda run: _rewrite_meta(run, main_step=100, update=100), "are not the ones evaluated at step 100"),
])
def test_bench_run_sweep_and_eval_check_the_policy_as_report_does(finished_run, tmp_path, capsys, damage, message):
    # before: bench run read a finished run with a junk or put-back policy.npz as finished (exit
    # 0), sweep counted it done and eval (from its checkpoint) evaluated it; report called it damaged
    from tests.conftest import synthetic_arrays, write_h5

    run = copy_run(finished_run, tmp_path)
    damage(run)
    data = write_h5(tmp_path / "hopper_tiny-v2.hdf5", synthetic_arrays(n=400))
    argv = ["--algo", "td3bc", "--dataset", str(data), "--steps", "200", "--eval-every", "100", "--eval-episodes",
            "2", "--runs-dir", str(tmp_path / "copy"), "--no-progress", "--set", "hidden=[32,32]", "--set",
            "batch_size=32"]
    before = (run / "metrics.jsonl").read_bytes()
    assert main(["run", *argv]) == 2
    assert message in capsys.readouterr().err
    assert main(["sweep", *argv, "--dry-run"]) == 2
    assert message in capsys.readouterr().err
    assert main(["eval", str(run)]) == 2
    assert message in capsys.readouterr().err
    assert (run / "metrics.jsonl").read_bytes() == before


def test_a_policy_sha256_removed_from_some_records_only_is_damage(finished_run, tmp_path):
    # before: removing it from the final record let a put-back policy through there
    run = copy_run(finished_run, tmp_path)
    recs = read_records(run / "metrics.jsonl")
    last = max(i for i, r in enumerate(recs) if r["type"] == "eval")
    recs[last].pop("policy_sha256")
    (run / "metrics.jsonl").write_text("".join(dumps(r) + "\n" for r in recs))
    assert "at step 200 has no policy_sha256, though the run's evaluation at step 100 has one" in \
        _loaded(tmp_path / "copy").damage


def test_eval_record_refuses_an_evaluation_that_differs_from_the_record(finished_run, tmp_path, capsys):
    # before: `bench eval --record` kept an evaluation it had just shown to differ from the run's
    # record of the same step, seeds and episodes
    run = copy_run(finished_run, tmp_path)
    recs = [r for r in read_records(run / "metrics.jsonl") if r["type"] == "eval"]
    edit_final_eval(run, lengths=[x + 1 for x in recs[-1]["lengths"]])
    assert main(["eval", str(run), "--record"]) == 2
    assert "is not the one the run recorded there" in capsys.readouterr().err
    assert not (run / "evals").exists()


def test_bench_run_refuses_a_config_key_given_twice_and_keeps_the_file(finished_run, tmp_path, capsys):
    # before: the one command that accepted it, and a resume then rewrote config.json without it
    from tests.conftest import synthetic_arrays, write_h5

    run = copy_run(finished_run, tmp_path)
    text = (run / "config.json").read_text()
    (run / "config.json").write_text(text.replace("{", '{"seed": 0, ', 1))
    before = (run / "config.json").read_bytes()
    data = write_h5(tmp_path / "hopper_tiny-v2.hdf5", synthetic_arrays(n=400))
    assert main(["run", "--algo", "td3bc", "--dataset", str(data), "--steps", "200", "--eval-every", "100",
                 "--eval-episodes", "2", "--runs-dir", str(tmp_path / "copy"), "--no-progress", "--set",
                 "hidden=[32,32]", "--set", "batch_size=32"]) == 2
    assert "the key 'seed' twice" in capsys.readouterr().err
    assert (run / "config.json").read_bytes() == before


def test_bench_run_reads_a_run_made_before_policies_were_kept(finished_run, tmp_path, capsys):
    # before: refused with "the code that made the run (config.json's code) keeps its policy",
    # read from the new run's config, not the folder's
    from tests.conftest import synthetic_arrays, write_h5

    run = copy_run(finished_run, tmp_path)
    as_made_before_policies(run)
    for f in ("checkpoint.pt", "checkpoint.json"):
        (run / f).unlink(missing_ok=True)
    data = write_h5(tmp_path / "hopper_tiny-v2.hdf5", synthetic_arrays(n=400))
    assert main(["run", "--algo", "td3bc", "--dataset", str(data), "--steps", "200", "--eval-every", "100",
                 "--eval-episodes", "2", "--runs-dir", str(tmp_path / "copy"), "--no-progress", "--set",
                 "hidden=[32,32]", "--set", "batch_size=32"]) == 0, capsys.readouterr().err


def test_parquet_export_into_a_missing_folder_is_one_line(finished_run, tmp_path, capsys):
    pytest.importorskip("pyarrow")
    assert main(["export", str(finished_run.parents[2]), "--format", "parquet", "--out",
                 str(tmp_path / "nodir" / "x.parquet")]) == 2
    err = capsys.readouterr().err
    assert "does not exist" in err and "Traceback" not in err, err


def test_a_run_begun_before_records_named_their_weights_resumes_and_reports(finished_run, tmp_path):
    # the committed grid's unfinished runs (made at a commit that wrote no policy_sha256) resumed by
    # this code: their records name the weights from the resume on, which is not damage
    from tests.conftest import synthetic_arrays, write_h5

    run = copy_run(finished_run, tmp_path)
    _strip_policy_digests(run)
    data = write_h5(tmp_path / "hopper_tiny-v2.hdf5", synthetic_arrays(n=400))
    assert main(["run", "--algo", "td3bc", "--dataset", str(data), "--steps", "300", "--eval-every", "100",
                 "--eval-episodes", "2", "--runs-dir", str(tmp_path / "copy"), "--no-progress", "--set",
                 "hidden=[32,32]", "--set", "batch_size=32"]) == 0
    evals = [r for r in read_records(run / "metrics.jsonl") if r["type"] == "eval"]
    assert [("policy_sha256" in r) for r in evals] == [False, False, True]
    assert not _loaded(tmp_path / "copy").damage
