"""Reliability, third round (issue 41): one reader of run records for every command (wrong types,
bytes that are not UTF-8, non-finite scores), bench export that writes only outside the runs it
reads and says what it leaves out, checkpoints checked by their bytes, bench eval as careful as
resume. Each case failed on the main of that issue: it ended in a traceback, or took the damage."""

from __future__ import annotations

import json

import pytest

from offline_rl_bench.cli import main
from offline_rl_bench.records import DamagedRecords, read_records
from offline_rl_bench.report.runs import load_runs
from offline_rl_bench.report.table import build_table, to_markdown
from tests.conftest import TINY_RUN, folder_files, synthetic_arrays, tiny_run_argv, tiny_run_folder, write_h5


@pytest.fixture
def data(tmp_path):
    return write_h5(tmp_path / "hopper_tiny-v2.hdf5", synthetic_arrays(n=400))


def _rewrite_eval(folder, change):
    lines = (folder / "metrics.jsonl").read_text().splitlines()
    k = next(i for i, ln in enumerate(lines) if json.loads(ln)["type"] == "eval")
    rec = json.loads(lines[k])
    change(rec)
    lines[k] = json.dumps(rec)
    (folder / "metrics.jsonl").write_text("\n".join(lines) + "\n")
    return k + 1


@pytest.mark.parametrize("value", ["100", None, [100]])
def test_an_evaluation_step_of_the_wrong_type_is_damage_everywhere(tmp_path, data, capsys, value):
    runs = tmp_path / "runs"
    assert main(tiny_run_argv(data, runs, 200)) == 0
    f = tiny_run_folder(runs)
    line = _rewrite_eval(f, lambda r: r.update(step=value))
    with pytest.raises(DamagedRecords, match=f"line {line} has step"):
        read_records(f / "metrics.jsonl", strict=True)
    (run,) = load_runs([runs])
    assert run.status == "damaged" and f"line {line}" in run.damage
    capsys.readouterr()
    before = folder_files(f)
    assert main(tiny_run_argv(data, runs, 300)) == 2  # resume refuses, naming the file and line
    err = capsys.readouterr().err
    assert f"metrics.jsonl: line {line} has step" in err and "Traceback" not in err
    assert folder_files(f) == before
    assert main(["report", str(runs), "--out", str(tmp_path / "rep")]) in (0, 1)
    assert "Traceback" not in capsys.readouterr().err


def test_bytes_that_are_not_utf8_are_damage_not_a_traceback(tmp_path, data, capsys):
    runs = tmp_path / "runs"
    assert main(tiny_run_argv(data, runs, 200)) == 0
    f = tiny_run_folder(runs)
    raw = (f / "metrics.jsonl").read_bytes().split(b"\n")
    raw[1] = raw[1][:10] + b"\xff\xfe" + raw[1][10:]
    (f / "metrics.jsonl").write_bytes(b"\n".join(raw))
    capsys.readouterr()
    assert main(tiny_run_argv(data, runs, 300)) == 2
    err = capsys.readouterr().err
    assert "line 2 is not UTF-8 text" in err and "Traceback" not in err
    (run,) = load_runs([runs])
    assert run.status == "damaged" and "not UTF-8" in run.damage


def test_a_non_finite_score_beside_a_finite_return_is_never_a_result(tmp_path, data):
    runs = tmp_path / "runs"
    assert main(tiny_run_argv(data, runs, 200)) == 0
    f = tiny_run_folder(runs)
    _rewrite_eval(f, lambda r: r.update(score_mean="inf"))
    (run,) = load_runs([runs])
    assert run.status == "damaged" and "score_mean 'inf'" in run.damage
    row = to_markdown(build_table([run])).split("\n")[2]
    assert "damaged" in row and "**" not in row  # named as damage, never a (bold) score


def test_export_writes_only_outside_the_runs_and_names_what_it_leaves_out(tmp_path, data, capsys):
    runs = tmp_path / "runs"
    assert main(tiny_run_argv(data, runs, 200)) == 0
    assert main(tiny_run_argv(data, runs, 200, "--seeds", "1")) == 0
    f0, f1 = tiny_run_folder(runs, 0), tiny_run_folder(runs, 1)
    before = folder_files(f0)
    assert main(["export", str(runs), "--out", str(f0 / "metrics.jsonl"), "--format", "csv"]) == 2
    assert "a run folder or a runs dir it reads" in capsys.readouterr().err and folder_files(f0) == before
    assert main(["export", str(runs), "--out", str(f0 / "x.csv")]) == 2
    capsys.readouterr()
    _rewrite_eval(f1, lambda r: r.update(step="x"))
    out = tmp_path / "all.csv"
    assert main(["export", str(runs), "--out", str(out)]) == 1  # one run left out: not a success
    cap = capsys.readouterr()
    assert f"left out {f1}" in cap.err and "1 left out" in cap.out
    rows = out.read_text().splitlines()[1:]
    assert rows and all(",0," in r or "seed" not in r for r in rows)
    assert main(["export", str(runs), "--out", "-"]) == 1  # csv on standard output, still named
    cap = capsys.readouterr()
    assert cap.out.startswith("task,algo") and f"left out {f1}" in cap.err
    _rewrite_eval(f0, lambda r: r.update(step=None))
    assert main(["export", str(runs), "--out", str(tmp_path / "none.csv")]) == 2  # nothing readable
    assert not (tmp_path / "none.csv").exists()


def test_a_checkpoint_damaged_inside_its_container_is_refused(tmp_path, data, capsys):
    """4,096 bytes of NUL over the middle of checkpoint.pt: torch still reads it (the Adam state
    changed), so only its recorded sha256 tells; resume and eval refuse it, and say what to do."""
    runs = tmp_path / "runs"
    assert main(tiny_run_argv(data, runs, 200)) == 0
    f = tiny_run_folder(runs)
    ck = f / "checkpoint.pt"
    raw = bytearray(ck.read_bytes())
    mid = len(raw) // 2
    raw[mid:mid + 4096] = bytes(4096)
    ck.write_bytes(bytes(raw))
    capsys.readouterr()
    before = folder_files(f)
    assert main(tiny_run_argv(data, runs, 300)) == 2
    err = capsys.readouterr().err
    assert "checkpoint.pt: its bytes" in err and "--restart" in err and "checkpoint.json" in err
    assert folder_files(f) == before
    assert main(["eval", str(f), "--from", "checkpoint"]) == 2
    assert "its bytes" in capsys.readouterr().err
    assert main(["eval", str(f), "--from", "policy", "--json"]) == 0  # the kept policy is checked on its own


def test_eval_of_a_dataset_run_named_like_a_d4rl_task(tmp_path, capsys, monkeypatch):
    """A --dataset file named like a D4RL task: bench eval reads neither D4RL's folder nor the
    file (the policy and its normaliser are in the run folder)."""
    monkeypatch.setenv("D4RL_DATASET_DIR", str(tmp_path / "no-d4rl-here"))
    data = write_h5(tmp_path / "hopper_medium_replay-v2.hdf5", synthetic_arrays(n=400))
    runs = tmp_path / "runs"
    assert main(tiny_run_argv(data, runs, 100)) == 0
    (folder,) = [p.parent for p in runs.rglob("config.json")]
    capsys.readouterr()
    assert main(["eval", str(folder), "--json"]) == 0
    (r,) = json.loads(capsys.readouterr().out)
    assert r["matches_record"] is True


def _linked_file(tmp_path, name, make_link):
    import h5py

    arrays = synthetic_arrays(n=300)
    write_h5(tmp_path / "full.hdf5", arrays)
    path = tmp_path / name
    with h5py.File(path, "w") as f:
        for k, v in arrays.items():
            if k != "observations":
                f[k] = v
        make_link(f, arrays)
    return path


@pytest.mark.parametrize("case, message", [
    ("external", "is an external link to"),
    ("external_dangling", "is an external link to"),
    ("soft_to_itself", "soft link that loops"),
    ("soft_dangling", "which does not exist in the file"),
    ("virtual", "is a virtual dataset"),
])
def test_a_dataset_is_one_file(tmp_path, capsys, case, message):
    """Arrays that live in another file would change under a run whose recorded sha256 is of the
    linking file alone; a broken link ended in a traceback. Each is refused, naming the key."""
    import h5py

    def make(f, arrays):
        if case == "external":
            f["observations"] = h5py.ExternalLink(str(tmp_path / "full.hdf5"), "/observations")
        elif case == "external_dangling":
            f["observations"] = h5py.ExternalLink(str(tmp_path / "gone.hdf5"), "/observations")
        elif case == "soft_to_itself":
            f["observations"] = h5py.SoftLink("/observations")
        elif case == "soft_dangling":
            f["observations"] = h5py.SoftLink("/data/none")
        else:
            lay = h5py.VirtualLayout(shape=arrays["observations"].shape, dtype=arrays["observations"].dtype)
            lay[:] = h5py.VirtualSource(str(tmp_path / "full.hdf5"), "observations", shape=arrays["observations"].shape)
            f.create_virtual_dataset("observations", lay)

    path = _linked_file(tmp_path, f"hopper_{case}-v2.hdf5", make)
    runs = tmp_path / "runs"
    assert main(tiny_run_argv(path, runs, 100)) == 2
    err = capsys.readouterr().err
    assert message in err and "'observations'" in err and "Traceback" not in err
    assert not runs.exists() or not any(runs.rglob("metrics.jsonl"))


def test_a_soft_link_inside_the_file_is_read(tmp_path):
    import h5py

    from offline_rl_bench.data.d4rl import read_d4rl

    def make(f, arrays):
        f["data/obs"] = arrays["observations"]
        f["observations"] = h5py.SoftLink("/data/obs")

    ds = read_d4rl(_linked_file(tmp_path, "hopper_soft-v2.hdf5", make))
    assert len(ds) == 300


@pytest.mark.slow
def test_ray_sweep_from_the_command_line_starts_its_own_cluster(tmp_path):
    """`bench sweep --executor ray` with no --address, in a fresh process with no Ray running,
    as a user types it: the command line starts a local cluster (on the main thread) and runs the
    cells. The other Ray tests start Ray themselves, which never took this path."""
    import os
    import subprocess
    import sys

    pytest.importorskip("ray")
    data = write_h5(tmp_path / "hopper_tiny-v2.hdf5", synthetic_arrays(n=400))
    env = {**os.environ, "RAY_ADDRESS": "", "OMP_NUM_THREADS": "1"}
    env.pop("RAY_ADDRESS")
    argv = [sys.executable, "-m", "offline_rl_bench.cli", "sweep", "--algo", "bc", "--dataset", str(data), "--seeds",
            "0", "--steps", "40", "--eval-every", "20", "--eval-episodes", "1", "--runs-dir", str(tmp_path / "runs"),
            "--no-progress", "--no-report", "--executor", "ray", *TINY_RUN]
    p = subprocess.run(argv, capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "ray executor" in " ".join(p.stderr.split())
    recs = read_records(tmp_path / "runs" / "hopper_tiny-v2" / "bc" / "seed0" / "metrics.jsonl")
    assert [r["step"] for r in recs if r["type"] == "eval"] == [20, 40]


@pytest.mark.parametrize("limit", [3_000, 9_000, 40_000])
def test_a_write_the_os_refuses_names_its_file_and_releases_the_lock(tmp_path, limit):
    """A file-size limit (RLIMIT_FSIZE: EFBIG, as a full disk gives ENOSPC) hit by the config.json
    write, the record log or the checkpoint, in a real `bench run`: one line naming the file, no
    traceback, no .lock left behind."""
    import os
    import resource
    import signal
    import subprocess
    import sys

    data = write_h5(tmp_path / "hopper_tiny-v2.hdf5", synthetic_arrays(n=400))
    runs = tmp_path / "runs"

    def cap():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # the write fails with EFBIG instead of killing
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    p = subprocess.run([sys.executable, "-m", "offline_rl_bench.cli", *tiny_run_argv(data, runs, 300)], capture_output=True,
                       text=True, timeout=300, preexec_fn=cap, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert p.returncode == 2, p.stderr[-2000:]
    assert "Traceback" not in p.stderr
    line = next(ln for ln in p.stderr.splitlines() if ln.startswith("error:"))
    assert str(runs) in line and ("File too large" in line or "could not be written" in line), line
    assert not list(runs.rglob(".lock")) and not list(runs.rglob("*.tmp"))


def test_restart_twice_in_one_second_keeps_both_backups(tmp_path, data, monkeypatch):
    import time

    runs = tmp_path / "runs"
    assert main(tiny_run_argv(data, runs, 100)) == 0
    monkeypatch.setattr(time, "strftime", lambda fmt, *a: "20261224-120000")  # the same second, twice
    assert main(tiny_run_argv(data, runs, 100, "--restart")) == 0
    assert main(tiny_run_argv(data, runs, 100, "--restart")) == 0
    names = sorted(p.name for p in tiny_run_folder(runs).parent.iterdir())
    assert names == ["seed0", "seed0.old-20261224-120000", "seed0.old-20261224-120000-2"]


def test_a_huge_grid_is_refused_at_once(tmp_path, data, capsys):
    """Refused from its size alone, before any cell is built or its folder read (a 600,000-cell
    grid gave no --dry-run answer within 150 s)."""
    seeds = ",".join(map(str, range(12_000)))
    assert main(["sweep", "--algo", "bc,td3bc", "--dataset", str(data), "--seeds", seeds, "--runs-dir",
                 str(tmp_path / "runs"), "--dry-run"]) == 2
    assert not (tmp_path / "runs").exists()
    err = capsys.readouterr().err
    assert "a grid of 24,000 runs, more than the 20,000" in err and "split it" in err


def test_a_pretraining_phase_for_an_algorithm_without_one_is_refused(tmp_path, data, capsys):
    argv = [a if a != "td3bc" else "cql" for a in tiny_run_argv(data, tmp_path / "runs", 100)] + ["--set", "pretrain_steps=30"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "cql: pretrain_steps = 30, but cql has no pretraining phase" in err and "Traceback" not in err


def test_a_custom_file_named_like_a_d4rl_task_is_not_taken_for_it(tmp_path, capsys):
    """Issue 42: a 6,000-transition file named hopper_medium_replay-v2.hdf5 was filed as D4RL's
    task, and the report put the published columns beside a 600-step run on it."""
    data = write_h5(tmp_path / "hopper_medium_replay-v2.hdf5", synthetic_arrays(n=6000))
    runs = tmp_path / "runs"
    assert main(tiny_run_argv(data, runs, 100)) == 0
    (cfg_path,) = runs.rglob("config.json")
    cfg = json.loads(cfg_path.read_text())
    assert cfg["task"] == "hopper_medium_replay-v2" and "custom dataset" in cfg["dataset"]["task_from"]
    assert main(["report", str(runs), "--out", str(tmp_path / "rep")]) == 0
    md = (tmp_path / "rep" / "table.md").read_text()
    assert "reported" not in md.split("\n")[0]  # no published column beside it
    capsys.readouterr()
    assert main([*tiny_run_argv(data, tmp_path / "r2", 100), "--task", "hopper-medium-replay-v2"]) == 2
    assert "is not D4RL's file" in capsys.readouterr().err
