"""Issue 41's fresh hostile pass: what it found over run, report, export, eval, reproduce and sweep,
each as a test that failed before its fix."""

import json
import zipfile

import numpy as np
import pytest

from offline_rl_bench.cli import main
from offline_rl_bench.errors import RunError
from offline_rl_bench.policyfile import load_policy
from tests.conftest import copy_run, finished_tiny_run, synthetic_arrays, tiny_run_argv, write_h5

TINY = ["--set", "hidden=[32,32]", "--set", "batch_size=32"]


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    return finished_tiny_run(tmp_path_factory.mktemp("round4"))


def _rewrite_policy(src, dst, meta=None, extra_member=None):
    m, arrays = load_policy(src)
    with open(dst, "wb") as f:
        np.savez(f, __meta__=np.array(json.dumps(meta if meta is not None else m)), **arrays)
    if extra_member:
        with zipfile.ZipFile(dst, "a") as z:
            z.writestr(*extra_member)
    return m


def test_a_policy_archive_with_a_member_that_is_not_an_array_is_refused(finished_run, tmp_path):
    bad = tmp_path / "policy.npz"
    _rewrite_policy(finished_run / "policy.npz", bad, extra_member=("actor.notes.txt", b"hello"))
    with pytest.raises(RunError, match="holds entries a policy does not"):
        load_policy(bad)


@pytest.mark.parametrize("key,value", [("main_step", "200"), ("main_step", -5), ("main_step", True),
                                       ("identity", "run"), ("obs_dim", 1.5)])
def test_a_policy_whose_meta_has_wrong_types_is_refused(finished_run, tmp_path, key, value):
    meta, _ = load_policy(finished_run / "policy.npz")
    bad = tmp_path / "policy.npz"
    _rewrite_policy(finished_run / "policy.npz", bad, meta={**meta, key: value})
    with pytest.raises(RunError, match="__meta__ is damaged"):
        load_policy(bad)


def _records(path, lines: list[bytes]):
    path.write_bytes(b"".join(lines))
    return path


EVAL = b'{"type": "eval", "step": 100, "update": 100, "returns": [1.0], "return_mean": 1.0, "score_mean": 2.0}\n'


@pytest.mark.parametrize("line, why", [
    (b'{"type": "eval", "step": 200, "update": 200, "returns": [1.0], "return_mean": 1.0, "score_mean": '
     + str(10**400).encode() + b'}\n', "score_mean"),
    (b'{"type": "eval", "step": 200, "update": 200, "returns": [NaN], "return_mean": NaN}\n', "bare NaN"),
    (b'{"type": "train", "step": 200, "update": 200, "critic/loss": Infinity}\n', "bare Infinity"),
    (b'{"type": "eval", "step": 200, "update": 200, "score_mean": 2.0}\n', "without return_mean"),
    (b'{"type": "eval", "step": 200, "update": 200, "return_mean": 1.0}\n', "without returns"),
    (b'{"type": "train", "step": 200, "update": 200, "note": "\xff\xfe"}\n', "not UTF-8"),
])
def test_damage_on_the_last_complete_line_is_named_not_dropped_or_a_traceback(tmp_path, line, why):
    """A complete last line (it ends with its newline) is damage like any other; only a line cut
    short before its newline is a torn write. A huge integer, a bare NaN or Infinity (which the
    runner never writes) and an evaluation without the fields readers use are damage too."""
    from offline_rl_bench.records import DamagedRecords, read_records

    f = _records(tmp_path / "metrics.jsonl", [EVAL, line])
    with pytest.raises(DamagedRecords, match=why):
        read_records(f, strict=True)
    assert len(read_records(f)) == 1  # the lenient reader stops before it


def test_a_line_cut_short_before_its_newline_is_a_torn_write(tmp_path):
    from offline_rl_bench.records import read_records

    f = _records(tmp_path / "metrics.jsonl", [EVAL, b'{"type": "train", "st\xe2'])
    assert read_records(f, strict=True) == read_records(f) and len(read_records(f)) == 1


def test_the_tuning_figure_uses_the_final_policys_kept_evaluation_only(tmp_path):
    from offline_rl_bench.report.plots import recorded_final_scores
    from offline_rl_bench.report.runs import load_runs
    from tests.test_report import write_run

    f = write_run(tmp_path / "runs", "hopper-medium-v2", "cql", 0, [40.0] * 3)  # evaluations at 1k, 2k, 3k
    (f / "evals").mkdir()
    (f / "evals" / "200ep-seed9-checkpoint-step2000.json").write_text(json.dumps({"step": 2000, "scores": [1.0] * 200}))
    [r] = load_runs([tmp_path / "runs"])
    assert recorded_final_scores(r) is None  # only an earlier policy's evaluation
    (f / "evals" / "20ep-seed9-policy-step3000.json").write_text(json.dumps({"step": 3000, "scores": [5.0] * 20}))
    assert list(recorded_final_scores(r)) == [5.0] * 20




@pytest.mark.parametrize("key, value", [("seed", "zero"), ("eval_episodes", None), ("env_id", 5),
                                        ("hparams", [1]), ("own_reference_returns", [1.0])])
def test_a_config_json_with_a_wrong_type_is_damage_everywhere(finished_run, tmp_path, capsys, key, value):
    run = copy_run(finished_run, tmp_path)
    cfg = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**cfg, key: value}))
    assert main(["eval", str(run)]) == 2
    assert f"config.json: damaged: {key} is" in capsys.readouterr().err
    from offline_rl_bench.report.runs import load_runs

    [r] = load_runs([tmp_path / "copy"])
    assert r.damage.startswith(f"config.json: {key} is")


def test_a_checkpoint_whose_step_is_not_a_count_is_refused_by_eval_and_resume(finished_run, tmp_path, capsys):
    import torch

    from offline_rl_bench.runfolder import RunFolder

    run = copy_run(finished_run, tmp_path)
    cfg = json.loads((run / "config.json").read_text())
    ckpt = torch.load(run / "checkpoint.pt", weights_only=True)
    folder = RunFolder(run, cfg, 0)
    folder.write_checkpoint({**ckpt, "main_step": "200"})  # with its digest: damage inside, not of the bytes
    assert main(["eval", str(run)]) == 2
    assert "checkpoint.pt: damaged: its main_step is '200', not a count of steps" in capsys.readouterr().err


def test_a_changed_transforms_json_is_refused_on_the_checkpoint_path_too(finished_run, tmp_path, capsys):
    import numpy as np

    from offline_rl_bench.policyfile import load_policy

    run = copy_run(finished_run, tmp_path)
    meta, arrays = load_policy(run / "policy.npz")  # a policy that names no normaliser: only the checkpoint can
    meta.pop("state_normalizer", None)
    with open(run / "policy.npz", "wb") as f:
        np.savez(f, __meta__=np.array(json.dumps(meta)), **arrays)
    t = json.loads((run / "transforms.json").read_text())
    t["state_normalizer"]["mean"] = [x + 1.0 for x in t["state_normalizer"]["mean"]]
    (run / "transforms.json").write_text(json.dumps(t))
    assert main(["eval", str(run), "--from", "checkpoint"]) == 2
    assert "not the one the policy was trained with (recorded in checkpoint.pt)" in capsys.readouterr().err


@pytest.mark.parametrize("seed", ["-1", str(2**31)])
def test_eval_refuses_an_evaluation_seed_gymnasium_cannot_take(finished_run, capsys, seed):
    assert main(["eval", str(finished_run), "--seed", seed]) == 2
    assert f"--seed {seed}: an evaluation seed is a whole number" in capsys.readouterr().err


def test_eval_of_several_folders_evaluates_the_good_ones_and_names_the_bad(finished_run, tmp_path, capsys):
    bad = copy_run(finished_run, tmp_path)
    (bad / "checkpoint.pt").write_bytes(b"damaged")
    assert main(["eval", str(bad), str(finished_run), "--episodes", "1", "--json"]) == 1
    out = capsys.readouterr()
    assert [r["run"] for r in json.loads(out.out)] == [json.loads((finished_run / "config.json").read_text())["run_id"]]
    assert f"{bad}: not evaluated" in out.err and "1 of 2 run folder(s) evaluated; 1 not" in out.err


def test_another_seeds_records_are_not_resumed(tmp_path, capsys):
    data = write_h5(tmp_path / "hopper_tiny-v2.hdf5", synthetic_arrays(n=400))
    argv = ["run", "--algo", "bc", "--dataset", str(data), "--steps", "100", "--eval-every", "50",
            "--eval-episodes", "1", "--runs-dir", str(tmp_path / "runs"), "--no-progress", *TINY]
    assert main([*argv, "--seeds", "0,1"]) == 0
    s0, s1 = (next((tmp_path / "runs").glob(f"*/bc/seed{k}")) for k in (0, 1))
    (s0 / "metrics.jsonl").write_bytes((s1 / "metrics.jsonl").read_bytes())
    before = (s0 / "metrics.jsonl").read_bytes()
    capsys.readouterr()
    assert main([*argv, "--steps", "150"]) == 2
    err = capsys.readouterr().err
    assert "metrics.jsonl: record 1 (step 50) is tagged run" in err and "the records of another run, so the run is " \
        "not resumed" in err, err
    assert (s0 / "metrics.jsonl").read_bytes() == before


def test_export_never_writes_into_a_run_folder_it_was_not_given(finished_run, tmp_path, capsys):
    other = copy_run(finished_run, tmp_path, "other")
    mine = copy_run(finished_run, tmp_path, "mine")
    target = other / "evals" / "all.csv"
    target.parent.mkdir()
    assert main(["export", str(mine.parents[2]), "--out", str(target)]) == 2
    assert "bench export writes only outside the runs it reads" in capsys.readouterr().err
    assert not target.exists()
    assert main(["export", str(mine.parents[2]), "--out", str(tmp_path / "checkpoint.json")]) == 2


def test_a_report_keeps_files_it_did_not_write(tmp_path):
    from offline_rl_bench.report.build import build_report
    from tests.test_report import write_run

    for s in range(2):
        write_run(tmp_path / "runs", "hopper-medium-v2", "cql", s, [40.0 + s] * 10)
        write_run(tmp_path / "runs", "hopper-medium-v2", "bc", s, [30.0 + s] * 10)
    out = tmp_path / "report"
    out.mkdir()
    (out / "vs_my_notes.md").write_text("my notes on the comparison\n")
    (out / "variants.md").write_text("my variants\n")
    build_report([tmp_path / "runs"], out, draw=None, compare=None)
    assert (out / "vs_cql.md").exists()
    build_report([tmp_path / "runs"], out, draw=None, compare=None, baseline="bc")
    assert not (out / "vs_cql.md").exists() and (out / "vs_bc.md").exists()  # its own earlier page replaced
    assert (out / "vs_my_notes.md").read_text() == "my notes on the comparison\n"
    assert (out / "variants.md").read_text() == "my variants\n"


def test_a_committed_report_reads_the_last_commit_not_the_working_tree(tmp_path, monkeypatch):
    import subprocess

    from offline_rl_bench.errors import BenchError
    from offline_rl_bench.report import build
    from tests.test_report import write_run

    repo = tmp_path / "repo"
    for s in range(2):
        write_run(repo / "runs", "hopper-medium-v2", "cql", s, [40.0] * 10)
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t", "-C", str(repo)]
    subprocess.run(["git", "init", "-q", str(repo)], check=True)
    subprocess.run([*git, "add", "runs"], check=True)
    subprocess.run([*git, "commit", "-q", "-m", "runs"], check=True)
    m = repo / "runs" / "hopper-medium-v2" / "cql" / "seed0" / "metrics.jsonl"
    m.write_text(m.read_text().replace('"score_mean": 40.0', '"score_mean": 99.0'))  # changed, not committed
    monkeypatch.setattr(build, "ROOT", repo)
    res = build.build_committed_report([str(repo / "runs")], repo / "report", draw=None, compare=None)
    assert "40.0" in (repo / "report" / "table.md").read_text() and "99.0" not in (repo / "report" / "table.md").read_text()
    assert res["out"] == (repo / "report").resolve()
    with pytest.raises(BenchError, match="the last commit holds no run records under -x"):
        build.build_committed_report([str(repo / "-x")], repo / "report2")


@pytest.mark.parametrize("case, message", [
    ("external_storage", "keeps its values in external raw storage"),
    ("soft_to_group", "(a soft link to '/infos') is a group, not an array"),
    ("group", "key 'observations' is a group, not an array"),
])
def test_a_dataset_kept_elsewhere_or_a_group_is_named(tmp_path, capsys, case, message):
    """External raw storage (h5py's ``external=``) keeps the array's bytes in another file, which a
    run's sha256 of the HDF5 file does not cover; an array key that is a group, directly or
    through a soft link, was 'truncated or corrupt'."""
    import h5py

    from tests.test_reliability_round3 import _linked_file

    def make(f, arrays):
        obs = arrays["observations"]
        if case == "external_storage":
            raw = tmp_path / "obs.raw"
            raw.write_bytes(obs.astype("<f4").tobytes())
            f.create_dataset("observations", shape=obs.shape, dtype="<f4", external=[(str(raw), 0, h5py.h5f.UNLIMITED)])
        elif case == "soft_to_group":
            f["infos/x"] = obs
            f["observations"] = h5py.SoftLink("/infos")
        else:
            f["observations/x"] = obs

    path = _linked_file(tmp_path, f"hopper_{case}-v2.hdf5", make)
    assert main(tiny_run_argv(path, tmp_path / "runs", 100)) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err, err


def test_a_sweep_never_writes_over_a_committed_report_named_by_report_out(tmp_path, capsys):
    """--report-out naming a folder whose report git tracks is refused as the grid's own
    report_out is (a typo must not replace committed evidence); --overwrite-report still can."""
    import subprocess

    repo = tmp_path / "repo"
    (repo / "report").mkdir(parents=True)
    (repo / "report" / "table.md").write_text("the committed table\n")
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t", "-C", str(repo)]
    subprocess.run(["git", "init", "-q", str(repo)], check=True)
    subprocess.run([*git, "add", "report"], check=True)
    subprocess.run([*git, "commit", "-q", "-m", "report"], check=True)
    data = write_h5(tmp_path / "hopper_tiny-v2.hdf5", synthetic_arrays(n=400))
    argv = ["sweep", "--algo", "bc", "--dataset", str(data), "--seeds", "0", "--steps", "40", "--eval-every", "20",
            "--eval-episodes", "1", "--runs-dir", str(tmp_path / "runs"), "--no-progress", *TINY,
            "--report-out", str(repo / "report")]
    assert main(argv) == 2
    assert "holds a report already (a committed one)" in " ".join(capsys.readouterr().err.split())
    assert (repo / "report" / "table.md").read_text() == "the committed table\n" and not (tmp_path / "runs").exists()
    assert main([*argv, "--overwrite-report"]) == 0
    assert (repo / "report" / "table.md").read_text() != "the committed table\n"


# --- the second hostile pass (a fresh tester, the first pass's fixes in place) ---


def test_report_reproduce_and_video_never_write_into_run_folders_or_through_links(finished_run, tmp_path, capsys):
    run = copy_run(finished_run, tmp_path)
    runs = run.parents[2]
    before = (run / "metrics.jsonl").read_bytes()
    lnk = tmp_path / "lnk"
    lnk.mkdir()
    (lnk / "table.csv").symlink_to(run / "metrics.jsonl")
    assert main(["report", str(runs), "--out", str(lnk)]) == 2
    assert "holds symbolic links (table.csv)" in capsys.readouterr().err
    assert main(["report", str(runs), "--out", str(run)]) == 2
    assert "which holds runs it reads or is a run folder" in capsys.readouterr().err
    assert main(["report", str(runs), "--out", str(runs / "report")]) == 2  # inside the runs it reads
    assert main(["reproduce", str(runs), "--out", str(run / "again")]) == 2
    assert main(["eval", str(run), "--video", str(run)]) == 2
    assert (run / "metrics.jsonl").read_bytes() == before and not (run / "table.md").exists()


@pytest.mark.parametrize("argv, message", [
    (["--steps", str(10**20)], "--steps 100000000000000000000: a whole number from 1 to 1,000,000,000"),
    (["--eval-every", str(2**63)], "--eval-every 9223372036854775808: a whole number from 1"),
    (["--dataset", ""], "--dataset '': an empty value"),
    (["--runs-dir", ""], "--runs-dir '': an empty value"),
])
def test_run_refuses_counts_past_its_range_and_empty_values(tmp_path, capsys, argv, message):
    data = write_h5(tmp_path / "hopper_tiny-v2.hdf5", synthetic_arrays(n=400))
    base = ["run", "--algo", "bc", "--dataset", str(data), "--runs-dir", str(tmp_path / "runs"), "--no-progress", *TINY]
    assert main([*base, *argv]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "runs").exists() and not list(tmp_path.glob("hopper_tiny-v2"))


def test_eval_refuses_a_huge_episode_count(finished_run, capsys):
    assert main(["eval", str(finished_run), "--episodes", str(10**11)]) == 2
    assert "--episodes 100000000000: at most 1,000,000" in capsys.readouterr().err


def test_a_policy_with_nan_weights_or_a_forged_step_or_size_is_not_evaluated(finished_run, tmp_path, capsys):
    import torch

    from offline_rl_bench.policyfile import weights_digest
    from offline_rl_bench.runfolder import RunFolder

    run = copy_run(finished_run, tmp_path)
    meta, arrays = load_policy(run / "policy.npz")
    nan = {k: np.full_like(a, np.nan) if a.dtype.kind == "f" else a for k, a in arrays.items()}
    for changed, message in ((nan, "its weights are not finite"),):
        with open(run / "policy.npz", "wb") as f:
            np.savez(f, __meta__=np.array(json.dumps({**meta, "weights_sha256": weights_digest(changed)})), **changed)
        assert main(["eval", str(run), "--from", "policy"]) == 2
        assert message in capsys.readouterr().err
    for forged, message in (({"main_step": 150}, "where the run has no evaluation"),
                            ({"obs_dim": 17}, "its obs_dim is 17, not this run's 11")):
        with open(run / "policy.npz", "wb") as f:
            np.savez(f, __meta__=np.array(json.dumps({**meta, **forged})), **arrays)
        assert main(["eval", str(run), "--from", "policy"]) == 2
        assert message in capsys.readouterr().err
    with open(run / "policy.npz", "wb") as f:  # the policy as written, so that the checkpoint is what is refused
        np.savez(f, __meta__=np.array(json.dumps(meta)), **arrays)
    cfg = json.loads((run / "config.json").read_text())
    ckpt = torch.load(run / "checkpoint.pt", weights_only=True)
    ckpt["agent"]["model"] = {k: (torch.full_like(v, float("nan")) if k.startswith("actor.") and v.is_floating_point()
                                  else v) for k, v in ckpt["agent"]["model"].items()}
    RunFolder(run, cfg, 0).write_checkpoint(ckpt)
    assert main(["eval", str(run), "--from", "checkpoint", "--record"]) == 2
    assert "its actor's weights are not finite" in capsys.readouterr().err and not (run / "evals").exists()


def _eval_line(step, returns, mean=None):
    mean = sum(returns) / len(returns) if mean is None and returns else (mean if mean is not None else 0.0)
    return {"type": "eval", "step": step, "update": step, "returns": returns, "lengths": [10] * len(returns),
            "return_mean": mean, "score_mean": 1.0}


@pytest.mark.parametrize("change, message", [
    (lambda recs: recs[-1].update(return_mean=5000.0), "not the mean of its returns"),
    (lambda recs: recs[-1].update(returns=[], lengths=[]), "an evaluation of no episodes"),
    (lambda recs: recs[-1].update(step=10**9, update=10**9), "past the run's 200 steps"),
    (lambda recs: recs.remove(next(r for r in recs if r["type"] == "eval" and r["step"] == 100)),
     "no evaluation at step 100"),
    (lambda recs: [r.update(returns=r["returns"] * 2, lengths=r["lengths"] * 2) for r in recs if r["type"] == "eval"],
     "has 4 episodes, not the run's 2"),
    (lambda recs: [r.update(algo="bc") for r in recs], "tagged algo"),
])
def test_records_that_contradict_themselves_or_their_config_are_damage_in_reports(finished_run, tmp_path, change,
                                                                                   message):
    from offline_rl_bench.records import dumps, read_records
    from offline_rl_bench.report.runs import load_runs

    run = copy_run(finished_run, tmp_path)
    recs = read_records(run / "metrics.jsonl")
    change(recs)
    (run / "metrics.jsonl").write_text("".join(dumps(r) + "\n" for r in recs))
    [r] = load_runs([run.parents[2]])
    assert message in r.damage, r.damage


def test_records_cut_back_behind_the_checkpoint_are_damage_in_reports(finished_run, tmp_path):
    from offline_rl_bench.report.runs import load_runs

    run = copy_run(finished_run, tmp_path)
    (run / "metrics.jsonl").write_text("")
    [r] = load_runs([run.parents[2]])
    assert "no evaluation at step 200, where checkpoint.json says" in r.damage


def test_a_config_whose_algo_or_task_was_edited_is_damage(finished_run, tmp_path):
    from offline_rl_bench.report.runs import load_runs

    run = copy_run(finished_run, tmp_path)
    cfg = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**cfg, "task": "hopper-medium-v2"}))
    [r] = load_runs([run.parents[2]])  # its run id no longer follows from its task
    assert "run_id is 'hopper_tiny-v2/td3bc/seed0', not 'hopper-medium-v2/td3bc/seed0'" in r.damage, r.damage
    (run / "config.json").write_text(json.dumps({**cfg, "task": "hopper_other-v2",
                                                 "run_id": "hopper_other-v2/td3bc/seed0"}))
    [r] = load_runs([run.parents[2]])  # the run id edited too: the records' own tags say whose they are
    assert "is tagged run 'hopper_tiny-v2/td3bc/seed0', not this run's 'hopper_other-v2/td3bc/seed0'" in r.damage, r.damage


def test_eval_record_never_replaces_another_evaluation(finished_run, tmp_path, capsys):
    run = copy_run(finished_run, tmp_path)
    assert main(["eval", str(run), "--episodes", "1", "--seed", "7", "--record"]) == 0
    [kept] = (run / "evals").iterdir()
    assert main(["eval", str(run), "--episodes", "1", "--seed", "7", "--record"]) == 0  # the same again: fine
    rec = json.loads(kept.read_text())
    kept.write_text(json.dumps({**rec, "returns": [70.0]}))
    capsys.readouterr()
    assert main(["eval", str(run), "--episodes", "1", "--seed", "7", "--record"]) == 2
    assert "holds another evaluation" in capsys.readouterr().err
    assert json.loads(kept.read_text())["returns"] == [70.0]


def test_a_dataset_whose_env_attribute_is_not_a_string_is_named(tmp_path, capsys):
    import h5py

    data = write_h5(tmp_path / "hopper_tiny-v2.hdf5", synthetic_arrays(n=400))
    with h5py.File(data, "a") as f:
        f.attrs["env_id"] = 5
    assert main(["run", "--algo", "bc", "--dataset", str(data), "--runs-dir", str(tmp_path / "runs"), "--steps", "10",
                 "--no-progress", *TINY]) == 2
    assert f"{data}: its env_id attribute is 5, not the name of a gymnasium env" in capsys.readouterr().err


def test_a_checkpoint_that_is_a_directory_is_named_so(finished_run, tmp_path, capsys):
    run = copy_run(finished_run, tmp_path)
    (run / "checkpoint.pt").unlink()
    (run / "checkpoint.pt").mkdir()
    assert main(["eval", str(run), "--from", "checkpoint"]) == 2
    assert "checkpoint.pt: not a file (a directory or a device)" in capsys.readouterr().err


def test_reproduce_capped_off_a_logging_step_is_still_identical(tmp_path, capsys):
    """A re-run capped at --steps N writes a train record at its last step, where the committed run
    (going on) wrote none: that record is not a difference."""
    data = write_h5(tmp_path / "hopper_tiny-v2.hdf5", synthetic_arrays(n=400))
    runs = tmp_path / "runs"
    assert main(["run", "--algo", "bc", "--dataset", str(data), "--steps", "200", "--eval-every", "100",
                 "--eval-episodes", "1", "--log-every", "150", "--runs-dir", str(runs), "--no-progress", *TINY]) == 0
    assert main(["reproduce", str(runs), "--steps", "100", "--out", str(tmp_path / "repro")]) == 0
    [row] = json.loads((tmp_path / "repro" / "reproduce.json").read_text())["runs"]
    assert row["identical"] is True, row


# --- the third hostile pass ---


def test_report_and_video_refuse_a_folder_with_hard_links_into_a_run(finished_run, tmp_path, capsys):
    import os

    run = copy_run(finished_run, tmp_path)
    before = (run / "config.json").read_bytes()
    out = tmp_path / "out"
    out.mkdir()
    os.link(run / "config.json", out / "table.md")
    assert main(["report", str(run.parents[2]), "--out", str(out)]) == 2
    assert "hard links: table.md" in capsys.readouterr().err
    assert main(["eval", str(run), "--video", str(out)]) == 2
    assert (run / "config.json").read_bytes() == before


def test_eval_record_refuses_an_evals_folder_that_links_elsewhere(finished_run, tmp_path, capsys):
    run, other = copy_run(finished_run, tmp_path, "a"), copy_run(finished_run, tmp_path, "b")
    (other / "evals").mkdir()
    (run / "evals").symlink_to(other / "evals")
    assert main(["eval", str(run), "--episodes", "1", "--record"]) == 2
    assert "evals: a link to another folder" in capsys.readouterr().err
    assert not any((other / "evals").iterdir())


def test_reproduce_refuses_a_cap_off_the_evaluations_and_an_out_with_runs_already(finished_run, tmp_path, capsys):
    import shutil

    run = copy_run(finished_run, tmp_path)
    runs = run.parents[2]
    for steps in ("50", "150"):
        assert main(["reproduce", str(runs), "--steps", steps, "--out", str(tmp_path / f"r{steps}")]) == 2
        assert "evaluates every 100 steps; give a multiple of 100" in capsys.readouterr().err
        assert not (tmp_path / f"r{steps}" / "runs").exists()
    shutil.copytree(runs, tmp_path / "old" / "runs")
    assert main(["reproduce", str(runs), "--out", str(tmp_path / "old")]) == 2
    assert "its runs/ holds runs already" in capsys.readouterr().err


def test_a_score_that_is_not_its_returns_d4rl_score_is_damage(finished_run, tmp_path):
    from offline_rl_bench.records import dumps, read_records
    from offline_rl_bench.report.runs import load_runs

    run = copy_run(finished_run, tmp_path)
    recs = read_records(run / "metrics.jsonl")
    next(r for r in recs if r["type"] == "eval")["score_mean"] = 99.0
    (run / "metrics.jsonl").write_text("".join(dumps(r) + "\n" for r in recs))
    [r] = load_runs([run.parents[2]])
    assert "has score_mean 99.0, not its return's D4RL score" in r.damage
