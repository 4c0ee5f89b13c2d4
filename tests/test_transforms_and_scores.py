import numpy as np
import pytest

from offline_rl_bench.data.dataset import Dataset
from offline_rl_bench.data.transforms import RewardTransform, StateNormalizer
from offline_rl_bench.errors import ConfigError
from offline_rl_bench.eval.scores import final_score, normalized_score, ref_scores
from tests.conftest import synthetic_arrays


@pytest.mark.parametrize("env_id,family", [("Hopper-v4", "hopper"), ("HalfCheetah-v4", "halfcheetah"),
                                           ("Walker2d-v4", "walker2d"), ("Hopper-v5", "hopper")])
def test_normaliser_maps_reference_min_to_0_and_max_to_100(env_id, family):
    lo, hi = ref_scores()[family]
    np.testing.assert_allclose(normalized_score(env_id, [lo, hi, (lo + hi) / 2]), [0.0, 100.0, 50.0], atol=1e-9)


def test_reference_table_is_d4rls():
    # d4rl/infos.py REF_MIN_SCORE / REF_MAX_SCORE
    assert ref_scores()["hopper"] == (-20.272305, 3234.3)
    assert ref_scores()["halfcheetah"] == (-280.178953, 12135.0)
    assert ref_scores()["walker2d"] == (1.629008, 4592.3)


def test_unknown_env_has_no_normalised_score():
    assert normalized_score("Pendulum-v1", [1.0]) is None


def test_final_score_is_mean_of_last_10():
    assert final_score(range(20)) == pytest.approx(np.mean(range(10, 20)))
    assert final_score([3.0, 5.0]) == 4.0


def test_state_normalizer():
    obs = np.random.default_rng(0).normal(3.0, 2.0, size=(1000, 4)).astype(np.float32)
    n = StateNormalizer.fit(obs)
    z = n(obs)
    np.testing.assert_allclose(z.mean(0), 0, atol=1e-4)
    np.testing.assert_allclose(z.std(0), obs.std(0) / (obs.std(0) + 1e-3), rtol=1e-4)
    off = StateNormalizer.fit(obs, enabled=False)
    np.testing.assert_array_equal(off(obs), obs)
    assert StateNormalizer(**n.to_dict()) == n


def _ds():
    return Dataset(**synthetic_arrays())


def test_reward_transforms():
    ds = _ds()
    np.testing.assert_array_equal(RewardTransform.fit(ds, "none")(ds.rewards), ds.rewards)
    np.testing.assert_allclose(RewardTransform.fit(ds, "affine", 2.0, -1.0)(ds.rewards), 2 * ds.rewards - 1)
    rets = ds.episode_returns()
    t = RewardTransform.fit(ds, "return_range")
    assert t.scale == pytest.approx(1000.0 / (rets.max() - rets.min()))
    # The episode cut by the file's end is not counted (CORL's return_reward_range).
    arr = synthetic_arrays(n=300, episode_len=50)  # six episodes of 50
    arr["rewards"][:] = 0.0
    arr["rewards"][:50] = 1.0  # finished returns: 50, 0, 0, 0, 0
    arr["terminals"][-1] = arr["timeouts"][-1] = False  # the sixth is cut by the file's end ...
    arr["rewards"][-20:] = 10.0  # ... with return 200
    cut = Dataset(**arr)
    np.testing.assert_allclose(cut.episode_returns(), [50, 0, 0, 0, 0, 200])
    assert RewardTransform.fit(cut, "return_range").scale == pytest.approx(1000.0 / 50)  # not 1000 / 200
    with pytest.raises(ConfigError, match="reward_transform 'log' is unknown"):
        RewardTransform.fit(ds, "log")
