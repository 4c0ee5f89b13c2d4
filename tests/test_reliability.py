"""Bad state and bad flags meet a clear error and change nothing (issue "Reliability")."""

import json

import pytest
import torch

from offline_rl_bench.cli import main
from offline_rl_bench.records import read_records
from offline_rl_bench.runner import FolderLock
from tests.conftest import as_made_before_policies, synthetic_arrays, write_h5

TINY = ["--set", "hidden=[16,16]", "--set", "batch_size=32"]


@pytest.fixture
def data(tmp_path):
    return write_h5(tmp_path / "hopper_tiny-v2.hdf5", synthetic_arrays(n=400))


def _argv(data, runs, steps=200, algo="bc", *extra):
    return ["run", "--algo", algo, "--dataset", str(data), "--steps", str(steps), "--eval-every", "100",
            "--eval-episodes", "1", "--log-every", "50", "--runs-dir", str(runs), "--no-progress", *TINY, *extra]


def _folder(runs, algo="bc"):
    return runs / "hopper_tiny-v2" / algo / "seed0"


def _snapshot(folder):
    return {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file() and p.name != ".lock"}


def test_a_second_writer_is_refused_and_changes_nothing(tmp_path, data, capsys):
    runs = tmp_path / "runs"
    assert main(_argv(data, runs)) == 0
    before = _snapshot(_folder(runs))
    with FolderLock(_folder(runs)):  # another process holds the folder: refused as cut (75), not failed
        assert main(_argv(data, runs, steps=300)) == 75
    assert "another process (pid" in capsys.readouterr().err
    assert _snapshot(_folder(runs)) == before
    assert main(_argv(data, runs, steps=300)) == 0  # once released, it resumes


def test_a_run_that_ends_leaves_no_lock_file(tmp_path, data):
    runs = tmp_path / "runs"
    assert main(_argv(data, runs)) == 0
    assert not (_folder(runs) / ".lock").exists()
    assert main(_argv(data, runs, steps=300)) == 0  # resumed, then ended
    assert not (_folder(runs) / ".lock").exists()


@pytest.mark.parametrize("damage, message", [
    ("metrics_middle", "line 2 is not valid JSON"),
    ("record_without_update", "is not a run record"),
    ("config_deleted", "checkpoint.pt without config.json"),
    ("config_not_json", "config.json: damaged"),
    # checkpoint.json records each checkpoint's sha256: a changed file is refused by its bytes first
    ("checkpoint_cut", "are not those the run wrote"),
    ("checkpoint_text", "are not those the run wrote"),
    ("checkpoint_tensor", "are not those the run wrote"),
    # a folder from before checkpoints had digests (no checkpoint.json, no checkpoint_digest in its
    # config): the file's contents are still checked as they were then
    ("legacy_checkpoint_cut", "cannot be read as a checkpoint"),
    ("legacy_checkpoint_text", "cannot be read as a checkpoint"),
    ("legacy_checkpoint_tensor", "does not hold this run's state (it holds a Tensor"),
    ("metrics_lost", "no evaluation at step 200"),
])
def test_damaged_state_is_refused_with_the_file_named(tmp_path, data, capsys, damage, message):
    runs = tmp_path / "runs"
    assert main(_argv(data, runs)) == 0
    f = _folder(runs)
    metrics = f / "metrics.jsonl"
    lines = metrics.read_text().splitlines()
    if damage == "metrics_middle":
        lines[1] = lines[1][:20]
        metrics.write_text("\n".join(lines) + "\n")
    elif damage == "record_without_update":
        rec = json.loads(lines[2])
        del rec["update"]
        lines[2] = json.dumps(rec)
        metrics.write_text("\n".join(lines) + "\n")
    elif damage == "config_deleted":
        (f / "config.json").unlink()
    elif damage == "config_not_json":
        (f / "config.json").write_text("{not json")
    if damage.startswith("legacy_"):
        damage = damage.removeprefix("legacy_")
        (f / "checkpoint.json").unlink()
        cfg = json.loads((f / "config.json").read_text())
        del cfg["checkpoint_digest"]
        (f / "config.json").write_text(json.dumps(cfg))
    if damage == "checkpoint_cut":
        ck = f / "checkpoint.pt"
        ck.write_bytes(ck.read_bytes()[: 2000])
    elif damage == "checkpoint_text":
        (f / "checkpoint.pt").write_text("not a checkpoint\n")
    elif damage == "checkpoint_tensor":
        import torch

        torch.save(torch.zeros(3), f / "checkpoint.pt")
    elif damage == "metrics_lost":
        metrics.write_text("\n".join(lines[:3]) + "\n")
    before = _snapshot(f)
    assert main(_argv(data, runs, 300, "bc")) == 2
    err = capsys.readouterr().err
    assert message in err, err
    assert _snapshot(f) == before  # nothing written
    assert main(_argv(data, runs, 300, "bc", "--restart")) == 0  # --restart moves it aside, never deletes
    aside = [p for p in f.parent.iterdir() if p.name.startswith("seed0.old-")]
    assert len(aside) == 1 and _snapshot(aside[0]) == before


def test_a_torn_last_line_is_repaired_silently(tmp_path, data):
    runs = tmp_path / "runs"
    assert main(_argv(data, runs)) == 0
    metrics = _folder(runs) / "metrics.jsonl"
    metrics.write_text(metrics.read_text() + '{"type": "train", "st')
    assert main(_argv(data, runs, steps=300)) == 0
    assert all(json.loads(x) for x in metrics.read_text().splitlines())


@pytest.mark.parametrize("extra, message", [
    (["--steps", "0"], "--steps 0: must be >= 1"),
    (["--eval-every", "0"], "--eval-every 0: must be >= 1"),
    (["--eval-episodes", "0"], "--eval-episodes 0: must be >= 1"),
    (["--set", "batch_size=0"], "batch_size = 0 is out of range: batch_size must be >= 1"),
    (["--set", "batch_size=-1"], "batch_size must be >= 1"),
    (["--set", "actor_lr=-1e-3"], "actor_lr must be > 0"),
    (["--set", "hidden=[]"], "a non-empty list of positive layer sizes"),
    (["--seeds", "-1"], "'-1' is not a non-negative integer"),
    (["--seeds", "1,,2"], "an empty entry between commas"),
    (["--seeds", "0,0"], "a seed is repeated"),
    (["--task", "../../etc/passwd"], "may hold only ASCII letters, digits"),
    (["--task", "/abs/path"], "may hold only ASCII letters, digits"),
])
def test_flag_values_are_checked_before_anything_is_written(tmp_path, data, capsys, extra, message):
    runs = tmp_path / "runs"
    argv = _argv(data, runs)
    for i in range(0, len(extra), 2):  # later flags win in argparse; --steps etc. are replaced
        argv += extra[i:i + 2]
    assert main(argv) == 2
    assert message in capsys.readouterr().err
    assert not runs.exists()
    assert not (tmp_path.parent / "etc").exists()


def test_divergence_stops_the_run_with_a_status_and_strict_json(tmp_path, data, capsys):
    runs = tmp_path / "runs"
    argv = _argv(data, runs, 400, "td3bc", "--set", "actor_lr=1e6", "--set", "critic_lr=1e6")
    assert main(argv) == 3
    out = capsys.readouterr()
    assert "diverged" in out.err
    f = _folder(runs, "td3bc")
    cfg = json.loads((f / "config.json").read_text())
    assert cfg["status"] == "diverged" and "at update" in cfg["status_reason"]

    def no_bare_nan(tok):
        raise AssertionError(f"bare {tok} token in metrics.jsonl")

    recs = [json.loads(x, parse_constant=no_bare_nan) for x in (f / "metrics.jsonl").read_text().splitlines()]
    assert recs[-1]["type"] == "status" and recs[-1]["status"] == "diverged"
    assert max(r["update"] for r in recs) < 400  # it stopped, it did not train to the end
    n = len((f / "metrics.jsonl").read_text().splitlines())
    assert main(argv) == 3  # a diverged run is reported again, never resumed
    assert "diverged" in capsys.readouterr().err
    assert len((f / "metrics.jsonl").read_text().splitlines()) == n


def test_report_labels_damaged_folders_and_goes_on(tmp_path, data, capsys):
    runs = tmp_path / "runs"
    for s in ("0", "1", "2"):
        assert main([*_argv(data, runs), "--seeds", s]) == 0
    base = runs / "hopper_tiny-v2" / "bc"
    lines = (base / "seed0/metrics.jsonl").read_text().splitlines()
    (base / "seed0/metrics.jsonl").write_text("\n".join([lines[0], "[1, 2, 3]", *lines[1:]]) + "\n")
    (base / "seed1/config.json").write_text('{"algo": "bc", "ta')
    assert main(["report", str(runs), "--out", str(tmp_path / "rep")]) == 1  # written, damage named, exit 1
    md = (tmp_path / "rep/table.md").read_text()
    assert "damaged: hopper_tiny-v2/bc/seed" in md, md
    assert "is not a run record" in md or "config.json" in md
    (base / "seed0/metrics.jsonl").write_text("\n".join(lines) + "\n")
    (base / "seed1/config.json").unlink()
    (base / "seed1/metrics.jsonl").unlink()
    assert main(["report", str(runs), "--out", str(tmp_path / "rep2")]) == 0
    assert "damaged" not in (tmp_path / "rep2/table.md").read_text()  # seeds 0 and 2 are whole again


def test_report_does_not_import_torch():
    import subprocess
    import sys

    code = "import sys, offline_rl_bench.report.build, offline_rl_bench.records; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


@pytest.mark.slow  # over 20 s: run by .ci/run's second pytest, not the README's
def test_fault_injection_sigkill_at_random_points_then_resume_equals_uninterrupted(tmp_path, data):
    """SIGKILL a real `bench run` process at random moments (mid-update, mid-evaluation,
    mid-checkpoint write), resume each time, and compare with an uninterrupted run record for
    record (all values but the wall-clock rate)."""
    import os
    import random
    import signal
    import subprocess
    import sys
    import time

    from offline_rl_bench.records import read_records

    def argv(runs):
        return ["run", "--algo", "td3bc", "--dataset", str(data), "--steps", "1500", "--eval-every", "100",
                "--eval-episodes", "1", "--log-every", "50", "--runs-dir", str(runs), "--no-progress", "--threads", "1",
                "--set", "hidden=[64,64]", "--set", "batch_size=64"]

    cmd = [sys.executable, "-m", "offline_rl_bench.cli"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    t0 = time.perf_counter()
    subprocess.run([*cmd, *argv(tmp_path / "a")], env=env, check=True, capture_output=True)
    full = time.perf_counter() - t0
    rng = random.Random(0)
    killed = 0
    metrics = tmp_path / "b/hopper_tiny-v2/td3bc/seed0/metrics.jsonl"

    def lines() -> int:
        return len(metrics.read_text().splitlines()) if metrics.exists() else 0

    for _ in range(6):
        p = subprocess.Popen([*cmd, *argv(tmp_path / "b")], env=env, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
        # Kill once training has written a random number of new records, a random moment later:
        # mid-update, mid-evaluation or mid-checkpoint.
        target = lines() + rng.randint(1, 5)
        deadline = time.perf_counter() + 3 * full
        while p.poll() is None and lines() < target and time.perf_counter() < deadline:
            time.sleep(0.01)
        time.sleep(rng.uniform(0.0, 0.08))
        if p.poll() is None:
            p.send_signal(signal.SIGKILL)
            killed += 1
        p.wait()
    assert killed >= 3  # most attempts really cut the run somewhere
    subprocess.run([*cmd, *argv(tmp_path / "b")], env=env, check=True, capture_output=True)
    strip = lambda rs: [{k: v for k, v in r.items() if k not in ("steps_per_s", "update_steps_per_s")} for r in rs]  # noqa: E731
    a = read_records(tmp_path / "a/hopper_tiny-v2/td3bc/seed0/metrics.jsonl", strict=True)
    b = read_records(tmp_path / "b/hopper_tiny-v2/td3bc/seed0/metrics.jsonl", strict=True)
    assert strip(a) == strip(b)
    assert [r["step"] for r in b if r["type"] == "eval"] == list(range(100, 1501, 100))


@pytest.mark.parametrize("change, message", [
    ("terminals_half", "key 'terminals' must be boolean or 0/1; row 3 holds 0.5"),
    ("terminals_str", "key 'terminals' has dtype"),
    ("actions_5", "action value(s) lie outside Hopper-v4's action space"),
    ("actions_1e30", "largest |a| = 1e+30"),
    ("one_row", "fewer than one batch"),
    ("empty_no_next", "the dataset is empty"),
])
def test_datasets_are_validated_to_their_meaning(tmp_path, capsys, change, message):
    import numpy as np

    arr = synthetic_arrays(n=300)
    if change == "terminals_half":
        arr["terminals"] = arr["terminals"].astype(np.float32)
        arr["terminals"][3] = 0.5
    elif change == "terminals_str":
        arr["terminals"] = np.array([b"no"] * 300)
    elif change == "actions_5":
        arr["actions"][7, 1] = 5.0
    elif change == "actions_1e30":
        arr["actions"][7, 1] = 1e30
    elif change == "one_row":
        arr = {k: v[:1] for k, v in arr.items()}
    elif change == "empty_no_next":
        arr = {k: v[:0] for k, v in arr.items() if k != "next_observations"}
    path = write_h5(tmp_path / "hopper_tiny-v2.hdf5", arr)
    assert main(_argv(path, tmp_path / "runs")) == 2
    err = capsys.readouterr().err
    assert message in err and "hopper_tiny-v2.hdf5" in err, err
    assert not (tmp_path / "runs").exists()


def test_clip_actions_clips_and_says_how_many(tmp_path, capsys):
    arr = synthetic_arrays(n=300)
    arr["actions"][7, 1] = 5.0
    arr["actions"][9, 0] = -3.0
    path = write_h5(tmp_path / "hopper_tiny-v2.hdf5", arr)
    assert main([*_argv(path, tmp_path / "runs", 100), "--clip-actions"]) == 0
    assert "2 action values outside the env's action space were clipped" in capsys.readouterr().err
    cfg = json.loads((_folder(tmp_path / "runs") / "config.json").read_text())
    assert cfg["dataset"]["clipped_actions"] == 2


def test_a_huge_declared_shape_is_refused_before_reading(tmp_path, capsys):
    import h5py

    path = tmp_path / "hopper_tiny-v2.hdf5"
    with h5py.File(path, "w") as f:
        for k, shape in (("observations", (10**9, 11)), ("actions", (10**9, 3)), ("rewards", (10**9,)),
                         ("terminals", (10**9,)), ("timeouts", (10**9,))):
            f.create_dataset(k, shape=shape, dtype="f4", chunks=True)  # declared, not stored
    assert main(_argv(path, tmp_path / "runs")) == 2
    err = capsys.readouterr().err
    assert "GiB, more than half of this machine's" in err and "observations (1000000000, 11)" in err


def test_divergence_found_at_an_evaluation_ends_as_diverged_not_a_traceback(tmp_path, data, capsys):
    runs = tmp_path / "runs"
    argv = ["run", "--algo", "bc", "--dataset", str(data), "--steps", "200", "--eval-every", "100",
            "--eval-episodes", "1", "--log-every", "150", "--runs-dir", str(runs), "--no-progress", *TINY,
            "--set", "actor_lr=1e30"]
    assert main(argv) == 3
    err = capsys.readouterr().err
    assert "diverged" in err and "Traceback" not in err
    assert json.loads((_folder(runs) / "config.json").read_text())["status"] == "diverged"


def test_an_inf_loss_between_train_records_ends_the_run_as_diverged(tmp_path, capsys):
    """One reward of 1e30 makes the critic loss inf at the updates that sample its row; with
    train records only every 150 updates, none need fall on one (a hostile user's find: the run
    ended "ok" with inf in the critic's Adam state). Every update's losses are watched."""
    arrays = synthetic_arrays(n=400)
    arrays["rewards"][10] = 1e30
    path = write_h5(tmp_path / "hopper_tiny-v2.hdf5", arrays)
    runs = tmp_path / "runs"
    argv = ["run", "--algo", "td3bc", "--dataset", str(path), "--steps", "200", "--eval-every", "100",
            "--eval-episodes", "1", "--log-every", "150", "--runs-dir", str(runs), "--no-progress", *TINY]
    assert main(argv) == 3
    assert "diverged" in capsys.readouterr().err
    cfg = json.loads((_folder(runs, "td3bc") / "config.json").read_text())
    assert cfg["status"] == "diverged" and "critic/" in cfg["status_reason"], cfg.get("status_reason")


def test_a_diverged_folder_is_reported_and_the_rest_of_the_grid_runs(tmp_path, data, capsys):
    runs = tmp_path / "runs"
    bad = _argv(data, runs, 400, "td3bc", "--set", "actor_lr=1e6", "--set", "critic_lr=1e6")
    assert main(bad) == 3
    capsys.readouterr()
    grid = _argv(data, runs, 200, "td3bc,bc", "--set", "td3bc.actor_lr=1e6", "--set", "td3bc.critic_lr=1e6")
    assert main(grid) == 3  # td3bc is reported as diverged, not retrained; bc runs
    out = capsys.readouterr()
    assert "diverged" in out.out + out.err
    assert [r["step"] for r in read_records(_folder(runs, "bc") / "metrics.jsonl") if r["type"] == "eval"] == [100, 200]


def test_a_scheduled_run_is_not_extended_onto_another_schedule(tmp_path, data, capsys):
    runs = tmp_path / "runs"
    assert main(_argv(data, runs, 100, "iql")) == 0
    assert main(_argv(data, runs, 200, "iql")) == 2
    assert "learning-rate schedule runs over its 100 steps" in capsys.readouterr().err
    assert main(_argv(data, runs, 100, "bc")) == 0 and main(_argv(data, runs, 200, "bc")) == 0  # no schedule: extends


@pytest.mark.parametrize("extra, message", [
    (["--algo", "bc,pbrs", "--set", "pbrs.g=bogus"], "g = 'bogus' is out of range: g must be one of softplus, identity"),
    (["--algo", "bc,bc"], "an algorithm is repeated"),
    (["--algo", "pbrs", "--sweep", "actor_style=../../x"], "--sweep value '../../x'"),  # a str field: no type check stops it
    (["--algo", "edac", "--set", "n_critics=1"], "the diversity term needs at least 2 critics"),
    (["--algo", "brs", "--set", "b_minus=2.0"], "b_minus must be <= 0"),
])
def test_every_variant_is_checked_before_anything_runs(tmp_path, data, capsys, extra, message):
    runs = tmp_path / "runs"
    argv = ["run", "--dataset", str(data), "--steps", "100", "--eval-every", "100", "--eval-episodes", "1",
            "--runs-dir", str(runs), "--no-progress", *TINY, *extra]
    assert main(argv) == 2
    assert message in capsys.readouterr().err
    assert not runs.exists() and not (tmp_path / "x").exists()


@pytest.mark.parametrize("precision, resumes", [("fp32", True), ("bf16", False)])
def test_a_folder_from_before_precision_detail_resumes_only_under_the_same_scheme(tmp_path, data, capsys,
                                                                                  precision, resumes):
    """bf16 folders made before the TD term moved to fp32 (config.json without precision_detail)
    are not resumed, nor counted done by a sweep, under the present bf16; fp32 meant what it means."""
    runs = tmp_path / "runs"
    assert main(_argv(data, runs, 200, "td3bc", "--precision", precision, "--force-precision")) == 0
    cfg_path = _folder(runs, "td3bc") / "config.json"
    as_made_before_policies(cfg_path.parent)  # (precision_detail is older than kept policies)
    cfg = json.loads(cfg_path.read_text())
    del cfg["precision_detail"]
    cfg_path.write_text(json.dumps(cfg))
    before = _snapshot(_folder(runs, "td3bc"))
    sweep = ["sweep", "--algo", "td3bc", "--dataset", str(data), "--steps", "200", "--eval-every", "100",
             "--eval-episodes", "1", "--log-every", "50", "--runs-dir", str(runs), "--no-progress",
             "--precision", precision, "--force-precision", "--dry-run", *TINY]
    code = main(sweep)
    out, err = capsys.readouterr()
    if resumes:
        assert code == 0 and "1 done" in out
    else:
        assert code == 2 and "different precision_detail" in err and "nothing was run" in err
    code = main(_argv(data, runs, 300, "td3bc", "--precision", precision, "--force-precision"))
    if resumes:
        assert code == 0
    else:
        assert code == 2
        err = capsys.readouterr().err
        assert "precision_detail" in err and "before precision_detail was recorded" in err
        assert _snapshot(_folder(runs, "td3bc")) == before


def test_a_registry_task_name_is_refused_for_another_envs_data(tmp_path, capsys):
    """--task hopper-medium-v2 on walker2d data would file, normalise and compare walker2d
    results as hopper-medium-v2's (hostile tryout); --env that contradicts --task is refused too."""
    path = write_h5(tmp_path / "w.hdf5", synthetic_arrays(n=400, obs_dim=17, act_dim=6))
    runs = tmp_path / "runs"
    argv = ["run", "--algo", "bc", "--dataset", str(path), "--env", "walker2d", "--steps", "100",
            "--eval-every", "100", "--eval-episodes", "1", "--runs-dir", str(runs), "--no-progress", *TINY]
    assert main([*argv, "--task", "hopper-medium-v2"]) == 2
    err = capsys.readouterr().err
    assert "registry task on Hopper-v4" in err and "Walker2d-v4 data" in err
    assert not runs.exists()
    for env in ("walker2d", "Hopper-v5"):  # another family, or another version of the task's env
        assert main(["run", "--algo", "bc", "--task", "hopper-medium-replica", "--env", env,
                     "--runs-dir", str(runs), "--no-progress"]) == 2
        assert "does not fit --task hopper-medium-replica, whose env is Hopper-v4" in capsys.readouterr().err
    assert not runs.exists()
    # a sweep refuses the same before any cell runs
    assert main(["sweep", "--algo", "bc", "--dataset", str(path), "--env", "walker2d", "--task", "hopper-medium-v2",
                 "--runs-dir", str(runs), "--steps", "100", "--no-progress"]) == 2
    assert "registry task on Hopper-v4" in capsys.readouterr().err
    assert main(["sweep", "--algo", "bc", "--task", "hopper-medium-replica,walker2d-medium-replica", "--env", "hopper",
                 "--runs-dir", str(runs), "--steps", "100", "--no-progress"]) == 2
    assert "does not fit --task walker2d-medium-replica" in capsys.readouterr().err
    assert not runs.exists()


def test_set_values_are_checked_before_a_dataset_is_read_or_made(tmp_path, monkeypatch, capsys):
    """A typo'd --set value on a task whose replica is not made yet used to start the
    minutes-long generation first (hostile tryout)."""
    import offline_rl_bench.replicas as replicas

    def no_data(*a, **k):
        raise AssertionError("the dataset was read before --set was checked")

    monkeypatch.setattr(replicas, "load_task", no_data)
    assert main(["run", "--algo", "cql", "--task", "hopper-medium-replica", "--set", "cql_alpha=abc",
                 "--runs-dir", str(tmp_path / "runs"), "--no-progress"]) == 2
    assert "cql_alpha" in capsys.readouterr().err


def test_an_output_path_that_is_a_file_is_an_error_not_a_traceback(tmp_path, data, capsys):
    runs = tmp_path / "runs"
    runs.write_text("a file where the runs folder goes\n")
    assert main(_argv(data, runs)) == 2
    err = capsys.readouterr().err
    assert str(runs) in err and "Traceback" not in err
    assert runs.read_text() == "a file where the runs folder goes\n"
    good = tmp_path / "good"
    assert main(_argv(data, good)) == 0
    (tmp_path / "rep").write_text("x")
    assert main(["report", str(good), "--out", str(tmp_path / "rep")]) == 2
    assert str(tmp_path / "rep") in capsys.readouterr().err
    assert main(["report", str(tmp_path / "nowhere")]) == 2
    assert "nowhere: no such folder" in capsys.readouterr().err


def test_a_finished_run_asked_for_fewer_steps_says_it_reports_its_own(tmp_path, data, capsys):
    runs = tmp_path / "runs"
    assert main(_argv(data, runs)) == 0
    capsys.readouterr()
    assert main(_argv(data, runs, steps=100)) == 0
    assert "already trained for 200 steps, more than --steps 100" in capsys.readouterr().err


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "eager"])
def test_a_bf16_folder_from_while_autocast_wrapped_backward_counts_as_the_scheme_it_ran(tmp_path, data, capsys,
                                                                                        compiled):
    """bf16 folders named before autocast left the backward pass: a compiled one ran the present
    scheme (its backward graphs kept the forward's types) and is resumed and counted done; an
    eager one ran the TD term's backward in bf16 and is neither."""
    from offline_rl_bench.records import BF16_NAME_BEFORE

    runs = tmp_path / "runs"
    assert main(_argv(data, runs, 200, "td3bc", "--precision", "bf16", "--force-precision")) == 0
    cfg_path = _folder(runs, "td3bc") / "config.json"
    as_made_before_policies(cfg_path.parent)  # (that scheme is older than kept policies)
    cfg = json.loads(cfg_path.read_text())
    cfg["precision_detail"], cfg["compile"] = BF16_NAME_BEFORE, compiled
    cfg_path.write_text(json.dumps(cfg))
    code = main(["sweep", "--algo", "td3bc", "--dataset", str(data), "--steps", "200", "--eval-every", "100",
                 "--eval-episodes", "1", "--log-every", "50", "--runs-dir", str(runs), "--no-progress",
                 "--precision", "bf16", "--force-precision", "--dry-run", *TINY])
    out, err = capsys.readouterr()
    if compiled:
        assert code == 0 and "1 done" in out
    else:
        assert code == 2 and "different precision_detail" in err and "every backward matmul in bf16" in err


@pytest.mark.parametrize("extra", [[], ["--seeds", "0,1", "--vectorize-seeds"]], ids=["alone", "seed-stack"])
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_bench_run_computes_the_losses_under_its_precision_and_the_backward_outside_autocast(
        tmp_path, data, monkeypatch, precision, extra):
    """What ``--precision`` does in a real ``bench run``: the losses under bf16 autocast (or none),
    the backward pass never under autocast (a hook on the loss reads the autocast state while
    the backward runs)."""
    from offline_rl_bench.algos.sac import SACAgent

    seen = {"forward": set(), "backward": set()}
    losses = SACAgent.losses

    def spy(self, batch):
        seen["forward"].add(torch.is_autocast_enabled("cpu"))
        out, metrics = losses(self, batch)
        if not torch._C._functorch.is_functorch_wrapped_tensor(out["critic"]):  # a stack's vmap: no hooks
            out["critic"].register_hook(lambda g: seen["backward"].add(torch.is_autocast_enabled("cpu")) or g)
        return out, metrics

    monkeypatch.setattr(SACAgent, "losses", spy)
    assert main(_argv(data, tmp_path / "runs", 100, "sac", "--precision", precision, "--force-precision", *extra)) == 0
    assert seen["forward"] == {precision == "bf16"}
    assert seen["backward"] == ({False} if not extra else set())


def test_sigterm_ends_a_run_as_an_interrupt_and_it_resumes(tmp_path, data):
    """SIGTERM (timeout, a scheduler, a sweep stopping its cells) ends `bench run` as Ctrl-C
    does: a message, exit 143, records closed, no .lock left; the same command resumes it."""
    import os
    import signal
    import subprocess
    import sys
    import time

    argv = _argv(data, tmp_path / "runs", 20_000, "td3bc", "--threads", "1")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    metrics = _folder(tmp_path / "runs", "td3bc") / "metrics.jsonl"
    p = subprocess.Popen([sys.executable, "-m", "offline_rl_bench.cli", *argv], env=env, stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True)
    deadline = time.perf_counter() + 120
    while p.poll() is None and not (metrics.exists() and '"eval"' in metrics.read_text()) \
            and time.perf_counter() < deadline:
        time.sleep(0.05)
    assert p.poll() is None, "the run ended before it could be terminated"
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 143, err
    assert "terminated (SIGTERM): run the same command again to resume" in err
    assert not (_folder(tmp_path / "runs", "td3bc") / ".lock").exists()
    read_records(metrics, strict=True)  # every record whole
    assert main(_argv(data, tmp_path / "runs", 300, "td3bc", "--threads", "1")) in (0,)


def test_a_signal_during_an_evaluations_record_and_checkpoint_waits_for_both():
    """``runner._signals_held`` (around an evaluation's record and its checkpoint): a SIGTERM sent
    inside is handled when it ends, not between the two, also with other threads running (a
    process-directed signal may be delivered to any of them)."""
    import os
    import signal
    import threading
    import time

    from offline_rl_bench.runner import _signals_held

    seen = []
    before = signal.signal(signal.SIGTERM, lambda *a: seen.append("SIGTERM"))
    other = threading.Thread(target=time.sleep, args=(0.5,))  # a thread the kernel may deliver it to
    other.start()
    try:
        with _signals_held():
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.05)
            assert seen == []  # held
        deadline = time.perf_counter() + 5
        while not seen and time.perf_counter() < deadline:
            time.sleep(0.01)
        assert seen == ["SIGTERM"]  # delivered once it ended
    finally:
        signal.signal(signal.SIGTERM, before)
        other.join()
