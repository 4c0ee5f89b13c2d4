"""Loading a file never runs code from it (issue "Reliability"): every loader uses
``torch.load(weights_only=True)`` and refuses a crafted pickle with a clear error."""

import pickle

import pytest
import torch

from offline_rl_bench.errors import DatasetError


class _Payload:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))  # would create the marker file when unpickled


def _craft(path, marker):
    torch.save({"agent": _Payload(marker)}, path, pickle_protocol=pickle.HIGHEST_PROTOCOL)
    return path


def test_run_checkpoint_with_code_is_refused(tmp_path):
    from offline_rl_bench.cli import main
    from tests.conftest import synthetic_arrays, write_h5

    data = write_h5(tmp_path / "hopper_tiny-v2.hdf5", synthetic_arrays(n=300))
    argv = ["run", "--algo", "bc", "--dataset", str(data), "--steps", "100", "--eval-every", "100",
            "--eval-episodes", "1", "--runs-dir", str(tmp_path / "runs"), "--no-progress", "--set", "hidden=[16]"]
    assert main(argv) == 0
    ckpt = tmp_path / "runs/hopper_tiny-v2/bc/seed0/checkpoint.pt"
    marker = tmp_path / "pwned"
    _craft(ckpt, marker)
    assert main([*argv[:6], "200", *argv[7:]]) == 2  # resume to 200 steps: reads the checkpoint
    assert not marker.exists()


@pytest.mark.parametrize("loader", ["load_actor", "safe_load", "train_behavior", "behaviour_state"])
def test_policy_and_train_state_with_code_are_refused(tmp_path, loader):
    marker = tmp_path / "pwned"
    if loader == "load_actor":
        from offline_rl_bench.replicas.behavior import load_actor

        with pytest.raises(DatasetError, match="refused to load"):
            load_actor(_craft(tmp_path / "medium.pt", marker))
    elif loader == "safe_load":
        from offline_rl_bench.fsutil import safe_load

        with pytest.raises(DatasetError, match="only weights are loaded, never code"):
            safe_load(_craft(tmp_path / "x.pt", marker))
    elif loader == "behaviour_state":
        from offline_rl_bench.replicas.behavior import STATE_DIR, train_behavior

        (tmp_path / STATE_DIR).mkdir()
        _craft(tmp_path / STATE_DIR / "state.pt", marker)
        with pytest.raises(DatasetError, match="state.pt: refused to load"):
            train_behavior("Hopper-v4", tmp_path, steps=10, progress=False, overrides={"hidden": [8]})
    else:
        from offline_rl_bench.replicas.behavior import train_behavior

        _craft(tmp_path / "train_state.pt", marker)  # an earlier version's state
        with pytest.raises(DatasetError, match="train_state.pt: refused to load"):
            train_behavior("Hopper-v4", tmp_path, steps=10, progress=False, overrides={"hidden": [8]})
    assert not marker.exists()


def test_the_crafted_file_does_run_code_when_loaded_unsafely(tmp_path):
    # The control: the same file loaded with weights_only=False executes the payload, so the
    # refusals above are what keeps the marker away.
    marker = tmp_path / "pwned"
    torch.load(_craft(tmp_path / "x.pt", marker), weights_only=False)
    assert marker.exists()


def test_a_cut_checkpoint_is_a_clear_error(tmp_path):
    from offline_rl_bench.fsutil import safe_load

    path = tmp_path / "c.pt"
    torch.save({"w": torch.zeros(1000)}, path)
    path.write_bytes(path.read_bytes()[:300])
    with pytest.raises(DatasetError, match="c.pt: cannot be read as a checkpoint"):
        safe_load(path)
