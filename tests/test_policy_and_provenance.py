"""Issue 39, item 1 (every run keeps its final policy) and issue 40, item 4 (config.json names the
code that made the run)."""

import json

import numpy as np
import pytest

from offline_rl_bench import stack
from offline_rl_bench.cli import main
from offline_rl_bench.errors import RunError
from offline_rl_bench.policyfile import load_policy, weights_digest
from tests.conftest import synthetic_arrays, write_h5

TINY = ["--set", "hidden=[32,32]", "--set", "batch_size=32"]


@pytest.fixture
def finished_run(tmp_path):
    data = write_h5(tmp_path / "hopper_tiny-v2.hdf5", synthetic_arrays(n=400))
    assert main(["run", "--algo", "td3bc", "--dataset", str(data), "--steps", "200", "--eval-every", "100",
                 "--eval-episodes", "2", "--runs-dir", str(tmp_path / "runs"), "--no-progress", *TINY]) == 0
    return next((tmp_path / "runs").glob("*/td3bc/seed0"))


def test_a_run_keeps_its_final_policy_as_plain_arrays(finished_run):
    import torch

    meta, arrays = load_policy(finished_run / "policy.npz")
    config = json.loads((finished_run / "config.json").read_text())
    assert meta["main_step"] == 200 and meta["identity"]["run_id"] == config["run_id"]
    assert set(arrays) and all(k.startswith("actor.") for k in arrays)
    saved = torch.load(finished_run / "checkpoint.pt", weights_only=True)["agent"]["model"]
    assert all(np.array_equal(saved[k].numpy(), a) for k, a in arrays.items())  # the checkpoint's actor
    with np.load(finished_run / "policy.npz", allow_pickle=False) as z:  # no pickle, no code, no torch
        assert json.loads(str(z["__meta__"]))["weights_sha256"] == weights_digest(
            {k: z[k] for k in z.files if k != "__meta__"})


def test_a_changed_policy_file_is_refused(finished_run, tmp_path):
    meta, arrays = load_policy(finished_run / "policy.npz")
    k = sorted(arrays)[0]
    arrays[k] = arrays[k] + 1e-3
    bad = tmp_path / "bad.npz"
    with open(bad, "wb") as f:
        np.savez(f, __meta__=np.array(json.dumps(meta)), **arrays)
    with pytest.raises(RunError, match="not the ones it was written with"):
        load_policy(bad)
    bad.write_bytes(b"not a zip")
    with pytest.raises(RunError, match="not a policy file"):
        load_policy(bad)


def test_config_records_the_code_and_each_stretch_of_machines(finished_run):
    config = json.loads((finished_run / "config.json").read_text())
    code = config["code"]
    assert code["package_version"] and len(code["tree_sha256"]) == 64
    assert code["commit"] is None or len(code["commit"]) == 40
    assert config["made_by"] == [{"from_update": 0, "code": code, "machine": config["machine"],
                                  "versions": config["versions"]}]


def test_tree_digest_names_the_files_not_where_they_are(tmp_path):
    for root in (tmp_path / "a", tmp_path / "b"):
        (root / "offline_rl_bench").mkdir(parents=True)
        (root / "offline_rl_bench" / "x.py").write_text("x = 1\n")
    assert stack.tree_digest(tmp_path / "a") == stack.tree_digest(tmp_path / "b")
    (tmp_path / "b" / "offline_rl_bench" / "x.py").write_text("x = 2\n")
    assert stack.tree_digest(tmp_path / "a") != stack.tree_digest(tmp_path / "b")
    out = stack.code_version(tmp_path / "a")  # no git repository there
    assert out["commit"] is None and out["tree_sha256"] == stack.tree_digest(tmp_path / "a")
    assert stack.code_label(None) == "code not recorded"
    assert stack.code_label({"commit": "ab" * 20, "dirty": True}) == "commit abababab" + "ab" + " + local changes"


def _two_seeds(tmp_path):
    data = write_h5(tmp_path / "hopper_tiny-v2.hdf5", synthetic_arrays(n=400))
    assert main(["run", "--algo", "td3bc", "--dataset", str(data), "--steps", "100", "--eval-every", "50",
                 "--eval-episodes", "2", "--seeds", "0,1", "--runs-dir", str(tmp_path / "runs"), "--no-progress",
                 *TINY]) == 0
    return next((tmp_path / "runs").glob("*/td3bc/seed0")), next((tmp_path / "runs").glob("*/td3bc/seed1"))


def test_bench_eval_refuses_another_runs_policy_or_checkpoint(tmp_path, capsys):
    import shutil

    s0, s1 = _two_seeds(tmp_path)
    own = (s0 / "policy.npz").read_bytes()
    shutil.copy(s1 / "policy.npz", s0 / "policy.npz")
    assert main(["eval", str(s0), "--from", "policy"]) == 2
    err = capsys.readouterr().err
    assert "policy.npz: the run's policy belongs to another run" in err and "seed 1" in err
    (s0 / "policy.npz").write_bytes(own)  # (so that the checkpoint below is what is refused)
    shutil.copy(s1 / "checkpoint.pt", s0 / "checkpoint.pt")
    assert main(["eval", str(s0)]) == 2  # its bytes are not the ones this run wrote
    assert "are not those the run wrote" in capsys.readouterr().err
    shutil.copy(s1 / "checkpoint.json", s0 / "checkpoint.json")  # with its digest: another run's, by identity
    assert main(["eval", str(s0)]) == 2
    assert "checkpoint.pt: belongs to another run" in capsys.readouterr().err
    t = json.loads((s1 / "transforms.json").read_text())
    t["state_normalizer"]["mean"] = [x + 1.0 for x in t["state_normalizer"]["mean"]]
    (s1 / "transforms.json").write_text(json.dumps(t))
    assert main(["eval", str(s1), "--from", "policy"]) == 2
    assert "not the one the policy was trained with (recorded in policy.npz)" in capsys.readouterr().err


def test_bench_eval_records_a_final_evaluation_episode_by_episode(tmp_path, capsys):
    s0, _ = _two_seeds(tmp_path)
    (s0 / "checkpoint.pt").unlink()
    capsys.readouterr()
    assert main(["eval", str(s0), "--episodes", "3", "--seed", "500", "--record", "--json"]) == 0
    (r,) = json.loads(capsys.readouterr().out)
    rec = json.loads((s0 / "evals" / "3ep-seed500-policy-step100.json").read_text())
    assert r["recorded_to"].endswith("3ep-seed500-policy-step100.json")
    assert rec["returns"] == r["returns"] and len(rec["scores"]) == 3 and rec["step"] == 100
    assert rec["code"]["tree_sha256"] and rec["machine"]["model"]
