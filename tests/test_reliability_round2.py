"""Reliability, second round (issue 27): a foreign checkpoint is refused; records without their
config.json are never replaced; a cut cell (preempted, or locked by another driver) is resumed,
not recorded as failed; a terminated driver exits 143; bench report reads non-finite records;
duplicate or out-of-order evaluation records are damage."""

from __future__ import annotations

import json
import shutil

import pytest

from offline_rl_bench.cli import main
from offline_rl_bench.errors import EXIT_CUT, Terminated
from offline_rl_bench.records import DamagedRecords, read_records
from offline_rl_bench.runner import FolderLock
from tests.conftest import (
    TINY_RUN,
    as_made_before_policies,
    folder_files,
    synthetic_arrays,
    tiny_run_argv,
    tiny_run_folder,
    write_h5,
)


@pytest.fixture
def data(tmp_path):
    return write_h5(tmp_path / "hopper_tiny-v2.hdf5", synthetic_arrays(n=400))


def test_a_checkpoint_from_another_seed_is_refused(tmp_path, data, capsys):
    runs = tmp_path / "runs"
    assert main(tiny_run_argv(data, runs)) == 0
    assert main(tiny_run_argv(data, runs, 200, "--seeds", "1")) == 0
    for name in ("checkpoint.pt", "checkpoint.json"):  # another run's checkpoint with its own digest
        shutil.copyfile(tiny_run_folder(runs, 1) / name, tiny_run_folder(runs, 0) / name)
    before = folder_files(tiny_run_folder(runs, 0))
    assert main(tiny_run_argv(data, runs, 300)) == 2
    err = capsys.readouterr().err
    assert "belongs to another run" in err and "seed 1" in err and "run_id, seed, config_sha256" in err
    assert folder_files(tiny_run_folder(runs, 0)) == before


def test_a_checkpoint_from_other_settings_is_refused(tmp_path, data, capsys):
    runs, other = tmp_path / "runs", tmp_path / "other"
    assert main(tiny_run_argv(data, runs)) == 0
    assert main(tiny_run_argv(data, other, 200, "--set", "alpha=3.0")) == 0
    for name in ("checkpoint.pt", "checkpoint.json"):
        shutil.copyfile(tiny_run_folder(other) / name, tiny_run_folder(runs) / name)
    assert main(tiny_run_argv(data, runs, 300)) == 2
    assert "config_sha256" in capsys.readouterr().err


def test_records_without_their_config_are_never_replaced(tmp_path, data, capsys):
    runs = tmp_path / "runs"
    assert main(tiny_run_argv(data, runs)) == 0
    (tiny_run_folder(runs) / "config.json").unlink()
    (tiny_run_folder(runs) / "checkpoint.pt").unlink()
    before = folder_files(tiny_run_folder(runs))
    assert main(tiny_run_argv(data, runs, 200, "--set", "alpha=3.0")) == 2
    assert "run records without config.json" in capsys.readouterr().err
    assert folder_files(tiny_run_folder(runs)) == before


def _sweep(data, runs, *extra):
    return ["sweep", "--algo", "td3bc", "--dataset", str(data), "--steps", "200", "--eval-every", "100",
            "--eval-episodes", "1", "--log-every", "50", "--runs-dir", str(runs), "--no-progress", "--seeds", "0,1",
            *TINY_RUN, *extra]


def test_a_cell_locked_by_another_driver_is_cut_and_resumed_not_failed(tmp_path, data, capsys):
    runs = tmp_path / "runs"
    tiny_run_folder(runs).mkdir(parents=True)
    with FolderLock(tiny_run_folder(runs)):  # another driver is running this cell
        assert main(_sweep(data, runs, "--no-report")) == EXIT_CUT
    out = capsys.readouterr()
    assert "cut" in out.err + out.out and "FAILED" not in out.err + out.out
    assert not list((runs / "logs").glob("*.failed.json"))  # no failure record: the next run resumes it
    assert main(_sweep(data, runs, "--no-report")) == 0
    for seed in (0, 1):
        assert [r["step"] for r in read_records(tiny_run_folder(runs, seed) / "metrics.jsonl") if r["type"] == "eval"] == \
            [100, 200]


def test_a_terminated_driver_exits_143(tmp_path, data, monkeypatch, capsys):
    from offline_rl_bench.sweep import executors

    def preempted(self, cells, on_done):
        raise Terminated()

    monkeypatch.setattr(executors.LocalExecutor, "run", preempted)
    assert main(_sweep(data, tmp_path / "runs", "--no-report")) == 143
    assert "terminated (SIGTERM)" in capsys.readouterr().err


def _set_step_200_eval(runs, **fields):
    """Overwrite fields of the step-200 evaluation record of a finished 200-step run."""
    m = tiny_run_folder(runs) / "metrics.jsonl"
    recs = [json.loads(x) for x in m.read_text().splitlines()]
    for r in recs:
        if r["type"] == "eval" and r["step"] == 200:
            r.update(fields)
    m.write_text("".join(json.dumps(r) + "\n" for r in recs))


def test_report_reads_non_finite_records_as_a_labelled_cell(tmp_path, data, capsys):
    runs = tmp_path / "runs"
    assert main(tiny_run_argv(data, runs)) == 0
    _set_step_200_eval(runs, return_mean="inf", score_mean="inf", returns=["inf"])
    assert main(["report", str(runs), "--out", str(tmp_path / "rep")]) == 0
    out = capsys.readouterr().out
    assert "diverged" in out


def test_duplicate_or_out_of_order_evaluations_are_damage(tmp_path, data, capsys):
    runs = tmp_path / "runs"
    assert main(tiny_run_argv(data, runs)) == 0
    m = tiny_run_folder(runs) / "metrics.jsonl"
    lines = m.read_text().splitlines()
    first_eval = next(x for x in lines if '"eval"' in x)
    m.write_text("\n".join(lines + [first_eval] * 5) + "\n")
    with pytest.raises(DamagedRecords, match="evaluation at step 100 after one at step 200"):
        read_records(m, strict=True)
    assert main(["report", str(runs), "--out", str(tmp_path / "rep")]) == 1  # written, the damage named
    assert "damaged" in capsys.readouterr().out
    assert main(tiny_run_argv(data, runs, 300)) == 2  # and a resume refuses it
    assert "a duplicate or out of order" in capsys.readouterr().err


@pytest.mark.parametrize("extra, message", [
    (["--seeds", "4294967296"], "seed 4294967296 is out of range"),
    (["--device", "meta"], "choose cpu, cuda or cuda:N"),
    (["--device", "mps"], "choose cpu, cuda or cuda:N"),
    (["--device", "xpu"], "choose cpu, cuda or cuda:N"),
    (["--task", "a" * 300], "300 characters"),
    (["--sweep", "alpha=nan"], "--sweep: alpha = nan is out of range"),
])
def test_bad_flags_are_one_line_errors_before_any_folder(tmp_path, data, capsys, extra, message):
    runs = tmp_path / "runs"
    assert main(tiny_run_argv(data, runs, 100, *extra)) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not runs.exists()


def test_a_sweep_on_a_device_this_machine_lacks_spawns_nothing(tmp_path, data, capsys):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    runs = tmp_path / "runs"
    assert main(_sweep(data, runs, "--device", "cuda")) == 2
    assert "CUDA is not available" in capsys.readouterr().err and not runs.exists()


def test_a_fifo_as_dataset_is_refused_not_read(tmp_path, capsys):
    import os

    fifo = tmp_path / "hopper.hdf5"
    os.mkfifo(fifo)
    assert main(["run", "--algo", "bc", "--dataset", str(fifo), "--env", "Hopper-v4", "--runs-dir",
                 str(tmp_path / "runs"), "--no-progress"]) == 2  # returns at once: nothing opens the pipe
    assert "not a regular file or a folder" in capsys.readouterr().err


def test_a_finite_float64_beyond_float32_is_named_as_such(tmp_path, capsys):
    import numpy as np

    arrays = {k: (v.astype(np.float64) if v.dtype == np.float32 else v) for k, v in synthetic_arrays(n=400).items()}
    arrays["rewards"][3] = 1e300
    path = write_h5(tmp_path / "big.hdf5", arrays)
    assert main(["run", "--algo", "bc", "--dataset", str(path), "--env", "Hopper-v4", "--runs-dir",
                 str(tmp_path / "runs"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "holds 1e+300 at row 3" in err and "beyond float32's range" in err and "contains inf" not in err


def test_a_folder_recorded_before_a_field_existed_resumes_with_that_fields_old_value(tmp_path, data, capsys):
    """PBRS's behavior_model came after runs were recorded without it; they ran the unsquashed
    Gaussian, so such a folder resumes as gaussian and refuses tanh_gaussian."""
    runs = tmp_path / "runs"
    base = ["run", "--algo", "pbrs", "--dataset", str(data), "--eval-every", "100", "--eval-episodes", "1",
            "--log-every", "50", "--runs-dir", str(runs), "--no-progress", "--preset", "smoke", *TINY_RUN]
    assert main([*base, "--steps", "100"]) == 0
    cfg_path = runs / "hopper_tiny-v2" / "pbrs" / "seed0" / "config.json"
    cfg = json.loads(cfg_path.read_text())
    del cfg["hparams"]["behavior_model"]
    cfg_path.write_text(json.dumps(cfg))
    assert main([*base, "--steps", "200", "--set", "behavior_model=tanh_gaussian"]) == 2
    assert "behavior_model ('gaussian' there, 'tanh_gaussian' here)" in capsys.readouterr().err
    assert main([*base, "--steps", "200"]) == 0


def test_a_full_disk_is_one_line_and_leaves_no_partial_file(tmp_path, data, monkeypatch, capsys):
    import errno
    from pathlib import Path

    from offline_rl_bench import fsutil

    target = tmp_path / "x.json"
    target.write_text("old")
    real = Path.write_text

    def full(self, *a, **k):
        if self.name.endswith(".tmp"):
            real(self, "partial")
            raise OSError(errno.ENOSPC, "No space left on device", str(self))
        return real(self, *a, **k)

    monkeypatch.setattr(Path, "write_text", full)
    with pytest.raises(OSError):
        fsutil.atomic_write_text(target, "new")
    assert target.read_text() == "old" and not (tmp_path / "x.json.tmp").exists()
    assert main(tiny_run_argv(data, tmp_path / "runs")) == 2
    err = capsys.readouterr().err
    assert "No space left on device; nothing was left half-written" in err and "Traceback" not in err
    assert not list((tmp_path / "runs").rglob("*.tmp"))


def test_a_checkpoint_the_disk_cannot_take_is_an_error_that_keeps_the_old_one(tmp_path, monkeypatch):
    import torch

    from offline_rl_bench import fsutil
    from offline_rl_bench.errors import RunError

    path = tmp_path / "checkpoint.pt"
    torch.save({"a": 1}, path)

    def failing(obj, f):
        open(f, "wb").write(b"partial")
        raise RuntimeError("[enforce fail at inline_container.cc:626] . unexpected pos 64 vs 0")

    monkeypatch.setattr(torch, "save", failing)
    with pytest.raises(RunError, match="could not be written"):
        fsutil.atomic_torch_save({"a": 2}, path)
    assert torch.load(path) == {"a": 1} and not (tmp_path / "checkpoint.pt.tmp").exists()


def test_a_grid_file_that_is_not_utf8_is_one_line(tmp_path, capsys):
    bad = tmp_path / "grid.toml"
    bad.write_bytes(b'preset = "smoke"\n[[grid]]\nalgo = ["bc"] # \xff\xfe\n')
    assert main(["sweep", str(bad), "--dry-run"]) == 2
    assert "not a UTF-8 text file" in capsys.readouterr().err


@pytest.mark.parametrize("damage", ["objects", "cut", "missing"])
def test_a_damaged_packed_replay_names_the_file(tmp_path, damage):
    import numpy as np

    from offline_rl_bench.errors import DatasetError
    from offline_rl_bench.replicas.generate import load_pack
    from offline_rl_bench.replicas.policies import shipped_dir

    path = tmp_path / "medium_replay.npz"
    good = shipped_dir("hopper") / "medium_replay.npz"
    if damage == "objects":
        np.savez(path, actions=np.array([object()], dtype=object))
    elif damage == "cut":
        path.write_bytes(good.read_bytes()[:100_000])
    else:
        np.savez(path, actions=np.zeros((2, 3), np.float32))
    with pytest.raises(DatasetError, match=str(path)):
        load_pack(path)
    assert set(load_pack(good)) >= {"actions", "episode_seeds"}


def test_a_layer_too_wide_to_allocate_is_refused_before_any_folder(tmp_path, data, capsys):
    assert main(tiny_run_argv(data, tmp_path / "runs", 100, "--set", "hidden=[200000,200000]")) == 2
    assert "at most 16,384" in capsys.readouterr().err and not (tmp_path / "runs").exists()


def test_a_d4rl_named_file_run_on_another_env_version_is_refused(tmp_path, capsys):
    path = write_h5(tmp_path / "hopper_medium_replay-v2.hdf5", synthetic_arrays(n=400))
    argv = ["run", "--algo", "bc", "--dataset", str(path), "--runs-dir", str(tmp_path / "runs"), "--no-progress",
            "--steps", "100", "--eval-every", "100", "--eval-episodes", "1", *TINY_RUN]
    assert main([*argv, "--env", "Hopper-v5"]) == 2
    err = capsys.readouterr().err
    assert "named as registry task hopper-medium-replay-v2, whose env is Hopper-v4" in err
    assert not (tmp_path / "runs").exists()


def test_a_minari_dataset_recorded_on_v5_is_not_evaluated_on_v4(tmp_path, monkeypatch, capsys):
    from tests.conftest import write_minari

    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    write_minari(root, "mujoco/hopper/medium-v0", synthetic_arrays(n=400), env_id="Hopper-v5")
    argv = ["run", "--algo", "bc", "--dataset", "mujoco/hopper/medium-v0", "--runs-dir", str(tmp_path / "runs"),
            "--no-progress", "--steps", "100", "--eval-every", "100", "--eval-episodes", "1", *TINY_RUN]
    assert main([*argv, "--env", "Hopper-v4"]) == 2
    assert "recorded on Hopper-v5" in capsys.readouterr().err and not (tmp_path / "runs").exists()


STACK = ["--seeds", "0,1", "--vectorize-seeds"]  # the seed-stack path (runner.execute_seed_stack)


def _read_only(monkeypatch, under: str = ""):
    """What a read-only file system answers to runfolder's writes (under ``under`` only, if given)."""
    import errno

    from offline_rl_bench import runfolder

    real_open = open

    def refuse(path, mode="r", *a, **k):
        if str(path).startswith(under) and any(c in mode for c in "wax+"):
            raise OSError(errno.EROFS, "Read-only file system", str(path))
        return real_open(path, mode, *a, **k)

    monkeypatch.setattr(runfolder, "open", refuse, raising=False)


@pytest.mark.parametrize("extra", [[], STACK], ids=["alone", "seed-stack"])
def test_a_finished_run_on_a_read_only_folder_is_read_not_refused(tmp_path, data, monkeypatch, capsys, extra):
    runs = tmp_path / "runs"
    assert main(tiny_run_argv(data, runs, 200, *extra)) == 0
    before = [folder_files(tiny_run_folder(runs, k)) for k in (0, 1) if tiny_run_folder(runs, k).exists()]
    _read_only(monkeypatch)
    capsys.readouterr()
    assert main(tiny_run_argv(data, runs, 200, *extra)) == 0  # finished: reported from its records
    assert "td3bc" in capsys.readouterr().out
    assert main(tiny_run_argv(data, runs, 300, *extra)) == 2  # unfinished: it would have to write, and says so in one line
    err = capsys.readouterr().err
    assert "Read-only file system" in err and ".lock" in err and "Traceback" not in err
    assert [folder_files(tiny_run_folder(runs, k)) for k in (0, 1) if tiny_run_folder(runs, k).exists()] == before


def test_a_seed_stack_reads_its_finished_read_only_seed_and_trains_the_others(tmp_path, data, monkeypatch):
    runs = tmp_path / "runs"
    assert main(tiny_run_argv(data, runs)) == 0  # seed 0 finished
    before = folder_files(tiny_run_folder(runs, 0))
    _read_only(monkeypatch, under=str(tiny_run_folder(runs, 0)))  # only seed 0's folder is on a read-only file system
    assert main(tiny_run_argv(data, runs, 200, *STACK)) == 0
    assert folder_files(tiny_run_folder(runs, 0)) == before  # read, not written
    cfg = json.loads((tiny_run_folder(runs, 1) / "config.json").read_text())
    evals = [json.loads(x) for x in (tiny_run_folder(runs, 1) / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in evals if r["type"] == "eval"] == [100, 200]  # seed 1 trained to the end
    assert cfg["seed_stack"] == [1]  # the stack trained seed 1 alone


def test_a_sweep_over_a_dataset_whose_name_cannot_be_a_folder_spawns_nothing(tmp_path, capsys):
    bad = write_h5(tmp_path / "hopper_café-v2.hdf5", synthetic_arrays(n=400))
    runs = tmp_path / "runs"
    assert main(["sweep", "--algo", "td3bc", "--dataset", str(bad), "--env", "Hopper-v4", "--steps", "100",
                 "--runs-dir", str(runs), "--no-progress", "--no-report", *TINY_RUN]) == 2
    err = capsys.readouterr().err
    assert "the dataset's name 'hopper_café-v2'" in err and "--task NAME" in err
    assert not runs.exists()


@pytest.mark.parametrize("address, message", [("nonsense", "not a Ray address"),
                                              ("127.0.0.1:1", "no Ray cluster answers there"),
                                              ("ray://127.0.0.1:1", "no Ray cluster answers there"),
                                              ("head:99999", "not a Ray address")])
def test_a_ray_address_is_checked_before_ray_retries_it(address, message):
    from offline_rl_bench.errors import ConfigError
    from offline_rl_bench.sweep.executors import check_ray_address

    with pytest.raises(ConfigError, match=message):
        check_ray_address(address, timeout=2.0)
    check_ray_address("auto")  # left to Ray, which names what it finds


@pytest.mark.parametrize("value", ["inf", None])
def test_a_run_whose_last_evaluation_is_not_finite_resumes_without_a_traceback(tmp_path, data, value, capsys):
    runs = tmp_path / "runs"
    assert main(tiny_run_argv(data, runs)) == 0
    _set_step_200_eval(runs, return_mean=value, score_mean=value)
    for argv in (tiny_run_argv(data, runs), tiny_run_argv(data, runs, 300)):
        capsys.readouterr()
        assert main([a for a in argv if a != "--no-progress"]) in (0, 3)
        assert "Traceback" not in capsys.readouterr().err


@pytest.mark.parametrize("extra", [[], STACK], ids=["alone", "seed-stack"])
def test_networks_too_large_for_memory_are_one_line_and_leave_no_folder(tmp_path, data, monkeypatch, capsys, extra):
    from offline_rl_bench import runner

    def refuse(*a, **k):  # what torch's CPU allocator raises when the machine's memory runs out
        raise RuntimeError("DefaultCPUAllocator: not enough memory: you tried to allocate 1073741824 bytes.")

    monkeypatch.setattr(runner, "training_data", refuse)
    runs = tmp_path / "runs"
    assert main(tiny_run_argv(data, runs, 200, *extra)) == 2
    err = capsys.readouterr().err
    assert "not enough memory" in err and "Traceback" not in err
    assert not tiny_run_folder(runs).exists() and not tiny_run_folder(runs, 1).exists()


def test_layers_whose_weights_exceed_one_widest_pair_are_refused_before_any_folder(tmp_path, data, capsys):
    runs = tmp_path / "runs"
    assert main(tiny_run_argv(data, runs, 100, "--set", "hidden=[16384,16384,16384]")) == 2
    assert "536,870,912" in capsys.readouterr().err and not runs.exists()


def test_a_listener_that_is_not_ray_is_refused_after_a_bounded_wait(monkeypatch):
    import socket
    import time

    ray = pytest.importorskip("ray")
    from offline_rl_bench.errors import ConfigError
    from offline_rl_bench.sweep import executors

    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen()
    monkeypatch.setattr(executors, "RAY_ANSWER_S", 0.5)
    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", lambda **kw: time.sleep(30))  # what Ray does at a port that is not its GCS
    t0 = time.monotonic()
    with pytest.raises(ConfigError, match="no Ray cluster answered within 0.5 s"):
        executors.RayExecutor(address=f"127.0.0.1:{server.getsockname()[1]}")
    assert time.monotonic() - t0 < 10
    server.close()


def test_a_finished_grid_is_read_without_write_access(tmp_path, data, monkeypatch, capsys):
    from offline_rl_bench.sweep import executors

    runs = tmp_path / "runs"
    assert main([*_sweep(data, runs), "--no-report"]) == 0
    monkeypatch.setattr(executors, "probe_write", lambda d: ("here", "Read-only file system"))
    assert main([*_sweep(data, runs), "--no-report"]) == 0  # every cell done: nothing to write
    assert main([*_sweep(data, runs, "--seeds", "0,1,2"), "--no-report"]) == 2  # a new cell would need it
    assert "not writable" in capsys.readouterr().err


def test_a_run_recorded_before_a_field_existed_resumes_and_evaluates(tmp_path, data, capsys):
    """A PBRS folder written before bc_warmup_until existed: its config.json lacks the field and its
    checkpoint's identity was hashed without it. It resumes, and bench eval reads it."""
    import hashlib

    import torch

    from offline_rl_bench.runfolder import MUST_MATCH

    runs = tmp_path / "runs"
    argv = [a if a != "td3bc" else "pbrs" for a in tiny_run_argv(data, runs)] + ["--set", "pretrain_steps=20"]
    assert main(argv) == 0
    folder = runs / "hopper_tiny-v2" / "pbrs" / "seed0"
    as_made_before_policies(folder)  # (bc_warmup_until is older than kept policies)
    cfg = json.loads((folder / "config.json").read_text())
    del cfg["hparams"]["bc_warmup_until"]
    del cfg["checkpoint_digest"]  # written before checkpoints had digests too
    (folder / "config.json").write_text(json.dumps(cfg))
    (folder / "checkpoint.json").unlink()
    ckpt = torch.load(folder / "checkpoint.pt", weights_only=True)
    fields = {k: cfg.get(k) for k in MUST_MATCH}
    ckpt["identity"]["config_sha256"] = hashlib.sha256(json.dumps(fields, sort_keys=True, default=str).encode()).hexdigest()
    torch.save(ckpt, folder / "checkpoint.pt")
    assert main(["eval", str(folder), "--episodes", "1"]) == 0
    capsys.readouterr()
    assert main([*argv[:argv.index("--steps") + 1], "300", *argv[argv.index("--steps") + 2:]]) == 0
    # the step is the progress bar's (main phase); the update count adds the 20 pretraining updates
    assert ("resuming from step 200 of 300 (update 220 of 320, counting 20 pretraining updates)"
            in capsys.readouterr().err)
