"""End to end: `bench run` on a tiny dataset, resume after an interruption, CLI errors."""

import json

import pytest

from offline_rl_bench.cli import main
from offline_rl_bench.core.agent import COMPILE_WHOLE, Agent
from offline_rl_bench.data.d4rl import read_d4rl
from offline_rl_bench.records import read_records
from offline_rl_bench.runner import Protocol, Run, RunSpec, _resume_text
from tests.conftest import synthetic_arrays, write_h5

TINY = ["--set", "hidden=[32,32]", "--set", "batch_size=32"]


@pytest.fixture
def tiny_file(tmp_path):
    return write_h5(tmp_path / "hopper_tiny-v2.hdf5", synthetic_arrays(n=400))


def test_bench_run_prints_table_and_writes_run_folder(tmp_path, tiny_file, capsys):
    runs = tmp_path / "runs"
    rc = main(["run", "--algo", "bc,td3bc", "--dataset", str(tiny_file), "--steps", "300", "--eval-every", "100",
               "--eval-episodes", "2", "--log-every", "50", "--seeds", "0,1", "--runs-dir", str(runs),
               "--no-progress", *TINY])
    assert rc == 0
    out = capsys.readouterr().out
    assert "final D4RL-normalised scores" in out and "td3bc" in out and "hopper_tiny-v2" in out
    folder = runs / "hopper_tiny-v2" / "td3bc" / "seed1"
    cfg = json.loads((folder / "config.json").read_text())
    assert cfg["dataset"]["sha256"] and len(cfg["dataset"]["sha256"]) == 64
    assert cfg["dataset"]["path"] == str(tiny_file) and cfg["env_id"] == "Hopper-v4"
    assert cfg["hparams"]["alpha"] == 2.5 and cfg["hparams"]["hidden"] == [32, 32]
    assert cfg["eval_seed"] == 11_000  # evaluation start states depend on the training seed
    assert cfg["hparam_sources"]["hidden"] == "--set"
    recs = read_records(folder / "metrics.jsonl")
    evals = [r for r in recs if r["type"] == "eval"]
    assert [e["step"] for e in evals] == [100, 200, 300]
    assert all(len(e["returns"]) == 2 and e["score_mean"] is not None for e in evals)
    assert [r["step"] for r in recs if r["type"] == "train"] == [50, 100, 150, 200, 250, 300]
    assert (folder / "checkpoint.pt").exists() and (folder / "transforms.json").exists()


def _spec(ds, runs, steps=300):
    return RunSpec(algo="td3bc", task="tiny", seed=0, dataset=ds, env_id="Hopper-v4",
                   protocol=Protocol(steps=steps, eval_every=100, eval_episodes=2, log_every=50),
                   runs_dir=runs, overrides={"hidden": [32, 32], "batch_size": 32})


def test_resume_after_interruption_matches_an_uninterrupted_run(tmp_path, tiny_file, monkeypatch):
    ds = read_d4rl(tiny_file)
    full = Run(_spec(ds, tmp_path / "a")).execute()

    real_update = Agent.update
    calls = {"n": 0}

    def crashing_update(self, batch):
        calls["n"] += 1
        if calls["n"] == 251:  # after the checkpoint at 200 and the train record at 250
            raise KeyboardInterrupt
        return real_update(self, batch)

    monkeypatch.setattr(Agent, "update", crashing_update)
    with pytest.raises(KeyboardInterrupt):
        Run(_spec(ds, tmp_path / "b")).execute()
    monkeypatch.setattr(Agent, "update", real_update)
    partial = read_records(tmp_path / "b/tiny/td3bc/seed0/metrics.jsonl")
    assert [r["step"] for r in partial if r["type"] == "eval"] == [100, 200]
    assert partial[-1]["step"] == 250  # written after the last checkpoint: dropped and redone on resume

    resumed = Run(_spec(ds, tmp_path / "b")).execute()
    a = read_records(tmp_path / "a/tiny/td3bc/seed0/metrics.jsonl")
    b = read_records(tmp_path / "b/tiny/td3bc/seed0/metrics.jsonl")
    strip = lambda rs: [{k: v for k, v in r.items() if k not in ("steps_per_s", "update_steps_per_s")} for r in rs]  # noqa: E731
    assert strip(a) == strip(b)  # no record lost or duplicated, and the same numbers
    assert resumed["final_score"] == full["final_score"]

    # Running a finished folder again trains nothing and reports the same result.
    again = Run(_spec(ds, tmp_path / "b")).execute()
    assert again == resumed
    # Extending the steps continues from the checkpoint.
    longer = Run(_spec(ds, tmp_path / "b", steps=400)).execute()
    evals = [r["step"] for r in read_records(tmp_path / "b/tiny/td3bc/seed0/metrics.jsonl") if r["type"] == "eval"]
    assert evals == [100, 200, 300, 400] and longer["steps"] == 400


def test_resume_refuses_a_different_config(tmp_path, tiny_file):
    ds = read_d4rl(tiny_file)
    Run(_spec(ds, tmp_path, steps=100)).execute()
    spec = _spec(ds, tmp_path, steps=100)
    spec.overrides = {**spec.overrides, "alpha": 1.0}
    before = (tmp_path / "tiny/td3bc/seed0/metrics.jsonl").read_text()
    from offline_rl_bench.errors import RunError

    with pytest.raises(RunError, match=r"different alpha \(2\.5 there, 1\.0 here\).*--restart"):
        Run(spec).execute()
    assert (tmp_path / "tiny/td3bc/seed0/metrics.jsonl").read_text() == before  # nothing lost


def test_a_finished_run_without_its_checkpoint_is_read_not_retrained(tmp_path, tiny_file):
    """Committed runs keep config.json and metrics.jsonl, not checkpoint.pt: running them again
    re-reads them; one that stops short is refused rather than retrained over its records."""
    from offline_rl_bench.errors import RunError

    ds = read_d4rl(tiny_file)
    first = Run(_spec(ds, tmp_path, steps=100)).execute()
    folder = tmp_path / "tiny/td3bc/seed0"
    (folder / "checkpoint.pt").unlink()
    before = (folder / "metrics.jsonl").read_bytes()
    again = Run(_spec(ds, tmp_path, steps=100)).execute()
    assert again["final_score"] == first["final_score"] and (folder / "metrics.jsonl").read_bytes() == before
    assert not (folder / "checkpoint.pt").exists()  # nothing was trained
    with pytest.raises(RunError, match="no checkpoint.pt to continue from"):
        Run(_spec(ds, tmp_path, steps=200)).execute()
    assert (folder / "metrics.jsonl").read_bytes() == before


@pytest.mark.parametrize("argv,message", [
    (["run", "--algo", "nope"], "unknown algorithm 'nope'"),
    (["run", "--task", "hopper-mediun-v2"], "unknown task 'hopper-mediun-v2'"),
    (["run", "--task", "walker2d-medium-v2"], "dataset file not found at"),
    (["run", "--dataset", "/no/such/file.hdf5"], "no such file"),
    (["run", "--preset", "fast"], "unknown preset 'fast'"),
    (["run", "--algo", "pbrs", "--sweep", "c=0.3,0.5", "--set", "pbrs.c=0.9"], "--set also sets pbrs's 'c' (to 0.9)"),
    (["sweep", "--algo", "pbrs", "--task", "hopper-medium-replica", "--seeds", "0", "--sweep", "c=0.3,0.5", "--set",
      "c=0.9", "--dry-run"], "--set also sets pbrs's 'c'"),
    (["run", "--algo", "pbrs", "--sweep", "c=abc,0.5"], "--sweep c=abc,0.5: field 'c' must be float, got 'abc'"),
    (["run", "--algo", "pbrs", "--sweep", "pbrs.c=0.3,0.5"], "give the field without an algorithm ('c=...')"),
    (["run", "--algo", "bc", "--threads", "99999999999999999999"], "--threads 99999999999999999999: at most"),
])
def test_cli_errors_are_one_clear_line(argv, message, capsys, isolated_paths):
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("error: ") and message in err


def test_cuda_request_without_cuda(tmp_path, tiny_file, capsys):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA: the error path cannot be reached")
    rc = main(["run", "--dataset", str(tiny_file), "--device", "cuda", "--steps", "10", "--no-progress"])
    assert rc == 2 and "CUDA is not available" in capsys.readouterr().err


def test_minari_dataset_trains_and_evaluates(tmp_path, isolated_paths, capsys):
    from tests.conftest import write_minari

    write_minari(isolated_paths / "minari", "hopper-tiny-v0", synthetic_arrays(n=400))
    rc = main(["run", "--algo", "bc", "--dataset", "hopper-tiny-v0", "--steps", "100", "--eval-every", "50",
               "--eval-episodes", "2", "--runs-dir", str(tmp_path / "runs"), "--no-progress", *TINY])
    assert rc == 0
    recs = read_records(tmp_path / "runs/hopper-tiny-v0/bc/seed0/metrics.jsonl")
    assert [r["step"] for r in recs if r["type"] == "eval"] == [50, 100]
    cfg = json.loads((tmp_path / "runs/hopper-tiny-v0/bc/seed0/config.json").read_text())
    assert cfg["dataset_kind"] == "minari"


def test_every_algorithm_runs_end_to_end_and_logs_the_property_metrics(tmp_path, tiny_file, capsys):
    algos = ["cql", "iql", "td3cvae", "brs", "pbrs", "td3bc", "bc", "rebrac", "sacn", "edac", "mopo"]
    rc = main(["run", "--algo", ",".join(algos), "--dataset", str(tiny_file), "--preset", "smoke",
               "--steps", "100", "--eval-every", "50", "--log-every", "50", "--runs-dir", str(tmp_path / "runs"),
               "--no-progress", *TINY, "--set", "td3cvae.vae_hidden=[32]", "--set", "cql.n_actions=3"])
    assert rc == 0
    out = capsys.readouterr().out
    for a in algos:
        assert f" {a} " in out
        recs = read_records(tmp_path / f"runs/hopper_tiny-v2/{a}/seed0/metrics.jsonl")
        main_train = [r for r in recs if r["type"] == "train" and r["phase"] == "main"]
        evals = [r for r in recs if r["type"] == "eval"]
        assert [e["step"] for e in evals] == [50, 100]
        assert len(evals[-1]["action_dist_sample"]) == 256
        assert "policy/action_dist" in main_train[-1]
        if a in ("cql", "brs", "pbrs"):  # the Figure 1 metrics, same keys for every SAC-based algorithm
            assert {"shift/mean", "shift/std", "q/value_gap"} <= main_train[-1].keys()
    pre = [r for r in read_records(tmp_path / "runs/hopper_tiny-v2/pbrs/seed0/metrics.jsonl")
           if r.get("phase") == "pretrain"]
    assert pre and "behavior/nll" in pre[-1]  # smoke preset: 50 behaviour-pretraining updates
    cfg = json.loads((tmp_path / "runs/hopper_tiny-v2/pbrs/seed0/config.json").read_text())
    assert cfg["hparams"]["pretrain_steps"] == 50 and cfg["hparam_sources"]["pretrain_steps"] == "preset smoke"
    pre = [r for r in read_records(tmp_path / "runs/hopper_tiny-v2/mopo/seed0/metrics.jsonl")
           if r.get("phase") == "pretrain"]
    assert pre and "model/holdout_mse" in pre[-1]  # the dynamics ensemble's pretraining phase


def test_sweep_makes_one_labelled_run_per_value_and_report(tmp_path, tiny_file, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rc = main(["run", "--algo", "pbrs", "--dataset", str(tiny_file), "--preset", "smoke", "--steps", "20",
               "--eval-every", "10", "--log-every", "10", "--sweep", "c=0.3,0.9", "--runs-dir", "runs",
               "--no-progress", "--report", *TINY, "--set", "pretrain_steps=5", "--set", "n_ood_actions=2"])
    assert rc == 0
    for v in ("0.3", "0.9"):
        cfg = json.loads((tmp_path / f"runs/hopper_tiny-v2/pbrs-c{v}/seed0/config.json").read_text())
        assert cfg["hparams"]["c"] == float(v) and cfg["label"] == f"pbrs c={v}"
        assert cfg["hparam_sources"]["c"] == "--sweep" and cfg["hparam_sources"]["n_ood_actions"] == "--set"
    assert (tmp_path / "reports/runs/figure2.png").exists()
    assert main(["run", "--algo", "bc", "--sweep", "c=1", "--dataset", str(tiny_file)]) == 2


def test_jobs_runs_the_grid_in_processes_and_a_dying_cell_stops_nothing(tmp_path, tiny_file, capsys):
    from offline_rl_bench.sweep.executors import LocalExecutor
    from offline_rl_bench.sweep.spec import Cell

    runs = tmp_path / "runs"
    argv = ["run", "--algo", "bc,td3bc", "--dataset", str(tiny_file), "--steps", "100", "--eval-every", "50",
            "--eval-episodes", "1", "--seeds", "0", "--runs-dir", str(runs), "--jobs", "2", "--no-progress",
            "--set", "td3bc.alpha=3.0", *TINY]
    assert main(argv) == 0
    out = capsys.readouterr()
    assert "bc hopper_tiny-v2 s0: score" in out.err and "td3bc hopper_tiny-v2 s0: score" in out.err
    assert "td3bc" in out.out  # the final table
    cfg = json.loads((runs / "hopper_tiny-v2/td3bc/seed0/config.json").read_text())
    assert cfg["hparams"]["alpha"] == 3.0 and cfg["hparams"]["hidden"] == [32, 32] and cfg["steps"] == 100
    assert (runs / "logs/hopper_tiny-v2.td3bc.seed0.log").exists()
    # A cell whose process fails does not stop the others; its status says so.
    good = Cell("good", ["run", "--algo", "bc", "--dataset", str(tiny_file), "--steps", "50", "--eval-every", "50",
                         "--eval-episodes", "1", "--runs-dir", str(tmp_path / "r2"), "--no-progress", *TINY],
                tmp_path / "r2/hopper_tiny-v2/bc/seed0", tmp_path / "r2/logs/good.log")
    bad = Cell("bad", ["run", "--algo", "bc", "--dataset", str(tmp_path / "missing.hdf5")], tmp_path / "nowhere",
               tmp_path / "r2/logs/bad.log")
    done = []
    status = LocalExecutor(jobs=2, poll_s=0.1).run([bad, good], lambda c, rc, wall, host: done.append((c.name, rc)))
    assert status == {"bad": 2, "good": 0} and sorted(done) == [("bad", 2), ("good", 0)]
    assert (tmp_path / "r2/hopper_tiny-v2/bc/seed0/checkpoint.pt").exists()
    assert "missing.hdf5" in (tmp_path / "r2/logs/bad.log").read_text()


def test_version_and_python_dash_m():
    import subprocess
    import sys

    from offline_rl_bench import __version__

    out = subprocess.run([sys.executable, "-m", "offline_rl_bench", "--version"], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == f"offline-rl-bench {__version__}"


def test_tensorboard_and_offline_wandb_loggers(tmp_path, tiny_file, monkeypatch):
    pytest.importorskip("wandb")  # the wandb and tensorboard extras (CI installs them: .[dev,all])
    EventAccumulator = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator").EventAccumulator

    monkeypatch.setenv("WANDB_MODE", "offline")
    for var in ("WANDB_PROJECT", "WANDB_RUN_GROUP"):  # the flags set them: monkeypatch restores their absence
        monkeypatch.delenv(var, raising=False)
    runs = tmp_path / "runs"
    assert main(["run", "--algo", "td3bc", "--dataset", str(tiny_file), "--steps", "200", "--eval-every", "100",
                 "--eval-episodes", "1", "--log-every", "50", "--runs-dir", str(runs), "--no-progress",
                 "--logger", "tensorboard,wandb", "--wandb-project", "probe", "--wandb-group", "g1", *TINY]) == 0
    import os

    assert (os.environ["WANDB_PROJECT"], os.environ["WANDB_RUN_GROUP"]) == ("probe", "g1")  # unset again at teardown
    folder = runs / "hopper_tiny-v2/td3bc/seed0"
    ea = EventAccumulator(str(folder / "tensorboard"))
    ea.Reload()
    tags = set(ea.Tags()["scalars"])
    assert {"critic/loss", "actor/bc_mse", "eval/score", "eval/return"} <= tags
    assert [e.step for e in ea.Scalars("eval/score")] == [100, 200]
    text = ea.Tensors("run/text_summary")[0].tensor_proto.string_val[0].decode()
    assert "**algo**: td3bc" in text and "**seed**: 0" in text and "hopper_tiny-v2/td3bc/seed0" in text
    # the config in TensorBoard's HParams plugin, in the run's own event file
    plugins = ea.PluginTagToContent("hparams") if hasattr(ea, "PluginTagToContent") else {}
    assert "_hparams_/session_start_info" in plugins
    assert b"hp/alpha" in plugins["_hparams_/experiment"] or b"hp/alpha" in plugins["_hparams_/session_start_info"]
    # W&B: the group and project flags, and an id unique to this run folder's run
    uid = json.loads((folder / "config.json").read_text())["run_uid"]
    wb = list((folder / "wandb").glob("offline-run-*/*.wandb"))
    assert wb and wb[0].parent.name.endswith(f"hopper_tiny-v2.td3bc.seed0-{uid}")
    rec = read_records(folder / "metrics.jsonl")[0]  # every record names its run
    assert (rec["algo"], rec["task"], rec["seed"], rec["run"]) == ("td3bc", "hopper_tiny-v2", 0,
                                                                   "hopper_tiny-v2/td3bc/seed0")
    assert main(["run", "--algo", "bc", "--dataset", str(tiny_file), "--logger", "neptune"]) == 2


def test_dataset_names_registry_task_and_minari_namespace(tmp_path, isolated_paths, capsys, d4rl_sizes):
    from offline_rl_bench.data.registry import dataset_label, load_path

    f = write_h5(tmp_path / "hopper_medium-v2.hdf5", synthetic_arrays(n=400), extra=True)
    ds, _ = load_path(f)
    # named like D4RL's file but not its size: a custom dataset, labelled by its file name (issue 42)
    label, why = dataset_label(ds, f)
    assert label == "hopper_medium-v2" and "400 transitions, where D4RL's hopper-medium-v2 has 1,000,000" in why
    d4rl_sizes({"hopper-medium": 400})  # with D4RL's layout and size it is the task
    assert dataset_label(ds, f) == ("hopper-medium-v2", "the file name hopper_medium-v2.hdf5 is registry task "
                                                        "hopper-medium-v2's")
    runs = tmp_path / "runs"
    assert main(["run", "--algo", "bc", "--dataset", str(f), "--steps", "100", "--eval-every", "100",
                 "--eval-episodes", "1", "--runs-dir", str(runs), "--no-progress", *TINY]) == 0
    cfg = json.loads((runs / "hopper-medium-v2/bc/seed0/config.json").read_text())
    assert cfg["task"] == "hopper-medium-v2" and "registry task" in cfg["dataset"]["task_from"]
    g = write_h5(tmp_path / "my_data.hdf5", synthetic_arrays(n=400), env_id="Hopper-v4")
    assert dataset_label(load_path(g)[0], g)[0] == "my_data"
    from tests.conftest import write_minari

    for env in ("hopper", "walker2d"):
        write_minari(isolated_paths / "minari", f"mujoco/{env}/medium-v0", synthetic_arrays(
            n=200, obs_dim=11 if env == "hopper" else 17, act_dim=3 if env == "hopper" else 6),
            env_id="Hopper-v4" if env == "hopper" else "Walker2d-v4")
    labels = {dataset_label(load_path(f"mujoco/{e}/medium-v0")[0], f"mujoco/{e}/medium-v0")[0]
              for e in ("hopper", "walker2d")}
    assert labels == {"mujoco-hopper-medium-v0", "mujoco-walker2d-medium-v0"}


def test_bench_list_gives_whole_summaries_and_fits_columns(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "400")
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    assert "one changed hook, the critic regulariser." in out  # the first paragraph, not its first line
    assert "hopper-medium-replica" in out and "made on use" in out
    monkeypatch.setenv("COLUMNS", "90")
    assert main(["list"]) == 0
    assert max(len(x) for x in capsys.readouterr().out.splitlines()) <= 90


def test_compile_flag_trains_compiled_and_falls_back_to_eager(tmp_path, tiny_file, capsys, monkeypatch):
    """--compile: the update runs through torch.compile, records as eager's to float tolerance;
    without a C++ compiler, or when compiling fails, the run goes on eager and says so."""
    base = ["run", "--algo", "td3bc", "--dataset", str(tiny_file), "--steps", "40", "--eval-every", "20",
            "--eval-episodes", "1", "--log-every", "20", "--no-progress", *TINY]
    from torch._dynamo.utils import counters

    assert main([*base, "--runs-dir", str(tmp_path / "eager")]) == 0
    before = counters["stats"]["unique_graphs"]
    assert main([*base, "--runs-dir", str(tmp_path / "compiled"), "--compile"]) == 0
    assert counters["stats"]["unique_graphs"] > before, "--compile compiled nothing"
    folder = "hopper_tiny-v2/td3bc/seed0"
    cfg = json.loads((tmp_path / "compiled" / folder / "config.json").read_text())
    assert cfg["compile"] is True
    assert cfg["compile_detail"] == COMPILE_WHOLE  # TD3+BC: its draws come up front
    assert cfg["flush_denormals"] is True  # a CPU run's updates (runner.updates_flushing_denormals)
    eager_cfg = json.loads((tmp_path / "eager" / folder / "config.json").read_text())
    assert eager_cfg["compile"] is False and eager_cfg["compile_detail"] is None
    a = [r for r in read_records(tmp_path / "eager" / folder / "metrics.jsonl") if r["type"] == "train"]
    b = [r for r in read_records(tmp_path / "compiled" / folder / "metrics.jsonl") if r["type"] == "train"]
    assert len(a) == len(b) == 2
    for x, y in zip(a, b, strict=True):
        assert y["critic/loss"] == pytest.approx(x["critic/loss"], rel=1e-3)
    capsys.readouterr()

    import torch

    monkeypatch.setattr("shutil.which", lambda name: None)
    assert main([*base, "--runs-dir", str(tmp_path / "nocc"), "--compile"]) == 0
    assert "no C++ compiler" in capsys.readouterr().err
    monkeypatch.undo()

    from offline_rl_bench.core.agent import CompileUnsupported

    calls = []

    def broken(*a, **k):  # what the agent compiles fails to compile at its first call, after drawing noise
        calls.append(torch.randn(3))
        raise CompileUnsupported("backend exploded")

    monkeypatch.setattr(torch, "compile", lambda fn, **k: broken)
    assert main([*base, "--runs-dir", str(tmp_path / "broken"), "--compile"]) == 0
    assert "compiling failed (CompileUnsupported: backend exploded); continuing eager" in capsys.readouterr().err
    assert len(calls) == 1
    # the failed update is repeated from the random state it started from: the eager run's records, exactly
    c = [r for r in read_records(tmp_path / "broken" / folder / "metrics.jsonl") if r["type"] == "train"]
    assert [{k: v for k, v in r.items() if "steps_per_s" not in k} for r in c] == \
        [{k: v for k, v in r.items() if "steps_per_s" not in k} for r in a]

    def failing(*a, **k):  # an error while a compiled update runs is not a compile failure: the run fails
        raise RuntimeError("out of memory")

    monkeypatch.setattr(torch, "compile", lambda fn, **k: failing)
    # as the same error in an eager update would: the run fails, in one line
    assert main([*base, "--runs-dir", str(tmp_path / "failing"), "--compile"]) == 2
    err = capsys.readouterr().err
    assert "not enough memory (out of memory)" in err and "continuing eager" not in err


def test_rerunning_a_finished_run_leaves_its_records_and_resuming_says_so(tmp_path, tiny_file, capsys):
    base = ["run", "--algo", "td3bc", "--dataset", str(tiny_file), "--eval-every", "50", "--eval-episodes", "1",
            "--log-every", "50", "--no-progress", "--runs-dir", str(tmp_path), *TINY]
    pytest.importorskip("tensorboard")  # a first run with another logger: config.json records it, and keeps it
    assert main([*base, "--steps", "100", "--logger", "jsonl,tensorboard"]) == 0
    cfg_path = tmp_path / "hopper_tiny-v2/td3bc/seed0/config.json"
    before = cfg_path.read_text()
    capsys.readouterr()
    assert main([*base, "--steps", "100"]) == 0  # only to print the table: the folder's record of how it was made stays
    assert cfg_path.read_text() == before
    assert "resuming" not in capsys.readouterr().err
    assert main([*base, "--steps", "150"]) == 0  # extended: resumed from its checkpoint, and it says so
    assert "resuming from update 100 of 150" in capsys.readouterr().err
    assert json.loads(cfg_path.read_text())["steps"] == 150


def test_more_threads_than_cores_warns(capsys):
    import os

    import torch

    from offline_rl_bench.threads import choose_threads

    before = torch.get_num_threads()
    try:
        assert choose_threads((os.cpu_count() or 1) + 1)[0] == (os.cpu_count() or 1) + 1
        assert "more threads than this machine's" in capsys.readouterr().err
        choose_threads(1)
        assert capsys.readouterr().err == ""
    finally:
        torch.set_num_threads(before)


def test_each_compiled_agent_starts_from_a_clean_compiler_cache(monkeypatch):
    """--compile in a multi-algorithm run: every agent's compile drops the code compiled for the
    runs before it (which would otherwise count against dynamo's recompile limit; a 5-algorithm
    run reached it), and only then compiles: the whole update for TD3+BC, whose draws come up
    front, each network for CQL, which draws inside its losses."""
    import torch

    from offline_rl_bench.algos import get_algo
    from offline_rl_bench.core.config import resolve

    calls = []
    monkeypatch.setattr(torch._dynamo, "reset", lambda: calls.append("reset"))

    def compile_(fn, **k):  # torch.compile (nn.Module.compile calls it too): record what, leave it eager
        calls.append(f"{type(fn.__self__).__name__}.{fn.__name__}" if hasattr(fn, "__self__") else fn.__qualname__)
        return fn

    monkeypatch.setattr(torch, "compile", compile_)
    agents = {}
    for name in ("td3bc", "cql"):
        cls = get_algo(name)
        cfg, _ = resolve(cls.Config, name, "hopper-medium-v2", {"hidden": [16, 16]})
        agents[name] = cls(cfg, 11, 3)
        assert agents[name].compile_update(torch.device("cpu"))
    assert calls[:3] == ["reset", "Agent._step_graph", "reset"] and agents["td3bc"].compiled_whole
    assert not agents["cql"].compiled_whole
    assert sorted(calls[3:]) == sorted(f"{type(m).__name__}._call_impl" for m in agents["cql"].networks())
    assert len(calls) > 4


@pytest.mark.parametrize("cmd", ["run", "sweep"])
def test_a_second_sweep_option_is_refused(cmd, capsys):
    with pytest.raises(SystemExit) as e:
        main([cmd, "--algo", "pbrs", "--sweep", "c=0.3", "--sweep", "c=0.5"])
    assert e.value.code == 2
    assert "--sweep given twice ('c=0.3' and 'c=0.5')" in capsys.readouterr().err


def test_updates_flush_denormals_on_the_cpu_and_nothing_else():
    """Inside ``updates_flushing_denormals`` (each gradient update of a CPU run) a float32
    denormal reads and computes as zero; outside it, before and after, it is kept."""
    import torch

    from offline_rl_bench.runner import updates_flushing_denormals

    tiny = torch.tensor([1e-39, -3e-40, 1e-30])  # two denormals and a normal number
    def kept():
        return (tiny * 1.0 != 0).tolist()

    assert kept() == [True, True, True]
    with updates_flushing_denormals(torch.device("cpu")):
        assert kept() == [False, False, True]
        assert (torch.tensor([1e-30]) * 1e-9).item() == 0.0  # a denormal result is written as zero
    assert kept() == [True, True, True]
    with pytest.raises(RuntimeError), updates_flushing_denormals(torch.device("cpu")):
        raise RuntimeError("an update that fails")
    assert kept() == [True, True, True]  # restored after a failed update too
    with updates_flushing_denormals(torch.device("meta")):  # not the CPU: nothing changes
        assert kept() == [True, True, True]


def test_load_trained_rebuilds_a_run_folders_agent(tmp_path, tiny_file):
    """``runner.load_trained`` (the benchmark scripts that study trained agents): the agent as the
    run's checkpoint left it, on the run's own dataset; a folder without a checkpoint is refused."""
    import torch

    from offline_rl_bench.errors import ConfigError
    from offline_rl_bench.fsutil import safe_load
    from offline_rl_bench.runner import load_trained

    assert main(["run", "--algo", "td3bc", "--dataset", str(tiny_file), "--steps", "40", "--eval-every", "20",
                 "--eval-episodes", "1", "--log-every", "20", "--no-progress", "--runs-dir", str(tmp_path), *TINY]) == 0
    run = tmp_path / "hopper_tiny-v2/td3bc/seed0"
    config, cls, cfg, buf, agent = load_trained(run)
    assert config["algo"] == "td3bc" and agent.num_updates == 40 and buf.size == 400
    saved = safe_load(run / "checkpoint.pt")["agent"]["model"]
    assert all(torch.equal(v, saved[k]) for k, v in agent.state_dict().items() if torch.is_tensor(v))
    (run / "checkpoint.pt").unlink()
    with pytest.raises(ConfigError, match="no checkpoint.pt"):
        load_trained(run)


def test_bench_eval_reproduces_the_recorded_evaluation_and_writes_a_video(tmp_path, tiny_file, capsys, monkeypatch):
    """``bench eval RUN``: the checkpoint's agent, evaluated with the run's normaliser and seeds,
    gives the recorded evaluation's returns exactly; ``--video`` writes the first episode as a GIF;
    a folder without a checkpoint is refused."""
    import json

    from PIL import Image

    from offline_rl_bench.cli import main

    runs = tmp_path / "runs"
    assert main(["run", "--algo", "td3bc", "--dataset", str(tiny_file), "--steps", "200", "--eval-every", "100",
                 "--eval-episodes", "2", "--runs-dir", str(runs), "--no-progress", *TINY]) == 0
    folder = next(runs.glob("*/td3bc/seed0"))
    capsys.readouterr()
    monkeypatch.setenv("MUJOCO_GL", "egl")
    assert main(["eval", str(folder), "--json", "--video", str(tmp_path / "vid")]) == 0
    (r,) = json.loads(capsys.readouterr().out)
    assert r["step"] == 200 and r["matches_record"] is True and r["episodes"] == 2
    gif = Image.open(r["video"])
    assert gif.n_frames >= 2 and gif.size == (240, 240)
    assert main(["eval", str(folder), "--episodes", "3", "--seed", "5", "--json"]) == 0
    (r,) = json.loads(capsys.readouterr().out)
    assert r["episodes"] == 3 and r["matches_record"] is None  # another protocol: nothing to match
    (folder / "checkpoint.pt").unlink()  # a committed run: its records and its kept policy
    assert main(["eval", str(folder), "--json"]) == 0
    (r,) = json.loads(capsys.readouterr().out)
    assert r["source"] == "policy" and r["step"] == 200 and r["matches_record"] is True
    (folder / "policy.npz").unlink()  # lost: this code keeps a policy at every evaluation
    assert main(["eval", str(folder)]) == 2
    assert "policy.npz: missing" in capsys.readouterr().err
    from tests.conftest import as_made_before_policies

    as_made_before_policies(folder)  # a run made before policies were kept: its records only
    assert main(["eval", str(folder)]) == 2
    assert "no checkpoint.pt and no policy.npz" in capsys.readouterr().err


def test_resume_message_counts_the_main_phase_as_the_progress_bar_does():
    assert _resume_text(100, 0, 150) == "resuming from update 100 of 150"
    assert _resume_text(64_000, 10_000, 100_000) == ("resuming from step 54,000 of 100,000 (update 64,000 of "
                                                     "110,000, counting 10,000 pretraining updates)")
    assert _resume_text(4_000, 10_000, 100_000) == ("resuming in pretraining, from update 4,000 of its 10,000 "
                                                    "(then 100,000 steps)")
