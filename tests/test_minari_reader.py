import json

import h5py
import numpy as np
import pytest

from offline_rl_bench.data.minari import read_minari
from offline_rl_bench.data.registry import load_path
from offline_rl_bench.errors import DatasetError
from tests.conftest import synthetic_arrays, write_minari


def test_reads_by_id_from_minari_datasets_path(isolated_paths):
    arrays = synthetic_arrays()
    write_minari(isolated_paths / "minari", "mujoco/hopper/medium-v0", arrays, ref=(-20.0, 3000.0))
    ds = read_minari("mujoco/hopper/medium-v0")
    assert len(ds) == 300 and ds.env_id == "Hopper-v4" and ds.kind == "minari"
    np.testing.assert_allclose(ds.observations, arrays["observations"])
    np.testing.assert_allclose(ds.next_observations, arrays["next_observations"])
    np.testing.assert_array_equal(ds.terminals, arrays["terminals"])
    np.testing.assert_array_equal(ds.timeouts, arrays["timeouts"])
    assert ds.meta["ref_min_score"] == -20.0


def test_reads_by_directory_and_checks_env(isolated_paths):
    data = write_minari(isolated_paths / "elsewhere", "hop", synthetic_arrays())
    ds, env = load_path(data.parent)
    assert env == "Hopper-v4" and len(ds) == 300
    ds2, _ = load_path(data)
    assert len(ds2) == 300


def test_episode_order_is_numeric(isolated_paths):
    arrays = synthetic_arrays(n=600, episode_len=50)  # 12 episodes: episode_10 sorts after episode_9
    write_minari(isolated_paths / "minari", "many", arrays)
    ds = read_minari("many")
    np.testing.assert_allclose(ds.observations, arrays["observations"])


def test_missing_episode_key(isolated_paths):
    data = write_minari(isolated_paths / "minari", "bad", synthetic_arrays())
    with h5py.File(data / "main_data.hdf5", "a") as f:
        del f["episode_2/rewards"]
    with pytest.raises(DatasetError, match=r"main_data\.hdf5: missing key 'episode_2/rewards'"):
        read_minari("bad")


def test_observation_length_must_be_actions_plus_one(isolated_paths):
    data = write_minari(isolated_paths / "minari", "bad", synthetic_arrays())
    with h5py.File(data / "main_data.hdf5", "a") as f:
        obs = f["episode_1/observations"][()]
        del f["episode_1/observations"]
        f["episode_1/observations"] = obs[:-1]
    with pytest.raises(DatasetError, match=r"lengths don't match in 'episode_1': 'observations' has 50 rows, expected 51"):
        read_minari("bad")


def test_nan_in_minari(isolated_paths):
    arrays = synthetic_arrays()
    arrays["rewards"][3] = np.nan
    write_minari(isolated_paths / "minari", "nan", arrays)
    with pytest.raises(DatasetError, match=r"key 'rewards' contains NaN"):
        read_minari("nan")


def test_no_dataset_there(isolated_paths):
    with pytest.raises(DatasetError, match="no Minari dataset here"):
        read_minari("does/not/exist-v0")


def test_bad_metadata_json(isolated_paths):
    data = write_minari(isolated_paths / "minari", "bad", synthetic_arrays())
    (data / "metadata.json").write_text("{not json")
    with pytest.raises(DatasetError, match=r"metadata\.json: not valid JSON"):
        read_minari("bad")


def test_wrong_env_for_dataset(isolated_paths):
    data = write_minari(isolated_paths / "minari", "cheetah", synthetic_arrays(), env_id="HalfCheetah-v4")
    meta = json.loads((data / "metadata.json").read_text())
    assert json.loads(meta["env_spec"])["id"] == "HalfCheetah-v4"
    with pytest.raises(DatasetError, match="does not fit env HalfCheetah-v4"):
        load_path(data)
