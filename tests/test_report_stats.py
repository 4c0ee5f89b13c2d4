"""The rliable-style estimators against hand-computed values."""

import numpy as np
import pytest

from offline_rl_bench.report import stats


def test_iqm_by_hand():
    s = {"a": np.array([0.0, 10.0, 20.0, 30.0]), "b": np.array([40.0, 50.0, 60.0, 1000.0])}
    # 8 runs sorted: 0 10 20 30 40 50 60 1000; middle 50% = 20 30 40 50
    assert stats.iqm(s) == pytest.approx(35.0)
    assert stats.mean(s) == pytest.approx(1210 / 8)
    # n = 6: rliable's IQM (scipy trim_mean, 0.25) cuts int(1.5) = 1 run from each end
    assert stats.iqm({"t": np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])}) == pytest.approx((2 + 3 + 4 + 5) / 4)
    # 5 seeds x 3 tasks (15 runs, not divisible by 4): 3 cut from each end, by hand
    rng = np.random.default_rng(0)
    m = {f"t{i}": rng.uniform(0, 100, 5) for i in range(3)}
    x = np.sort(np.concatenate(list(m.values())))
    assert stats.iqm(m) == pytest.approx(x[3:12].mean())


def test_optimality_gap_by_hand():
    s = {"a": np.array([90.0, 110.0]), "b": np.array([50.0, 100.0])}
    assert stats.optimality_gap(s) == pytest.approx((10 + 0 + 50 + 0) / 4)


def test_probability_of_improvement_by_hand():
    x = {"t1": np.array([3.0, 1.0]), "t2": np.array([5.0])}
    y = {"t1": np.array([2.0, 1.0]), "t2": np.array([6.0])}
    # t1 pairs: 3>2, 3>1, 1<2, 1=1 (half) -> 2.5/4; t2: 0 -> mean 0.3125
    assert stats.probability_of_improvement(x, y) == pytest.approx((2.5 / 4 + 0.0) / 2)


def test_bootstrap_ci_brackets_the_point_and_is_stratified():
    rng = np.random.default_rng(0)
    s = {"a": rng.normal(50, 5, 10), "b": rng.normal(80, 5, 10)}
    point, lo, hi = stats.stratified_bootstrap_ci(stats.mean, s, reps=500)
    assert lo < point < hi and hi - lo < 10
    # a task with a single seed contributes no bootstrap variance
    p, lo1, hi1 = stats.stratified_bootstrap_ci(stats.mean, {"a": np.array([7.0])}, reps=50)
    assert p == lo1 == hi1 == 7.0


def test_performance_profile():
    prof = stats.performance_profile({"a": np.array([10.0, 20.0, 30.0, 40.0])}, np.array([0, 15, 35, 50]))
    np.testing.assert_allclose(prof, [1.0, 0.75, 0.25, 0.0])


def test_median_and_the_profile_band():
    from offline_rl_bench.report.stats import median, performance_profile, performance_profile_ci

    scores = {"a": np.array([10.0, 20.0, 30.0]), "b": np.array([40.0, 50.0, 60.0, 70.0])}
    assert median(scores) == 40.0
    taus = np.linspace(0, 80, 17)
    point = performance_profile(scores, taus)
    lo, hi = performance_profile_ci(scores, taus, reps=300)
    assert lo.shape == hi.shape == taus.shape and np.all(lo <= point + 1e-12) and np.all(point <= hi + 1e-12)
    assert np.any(hi - lo > 0)  # runs that differ within a task give the band a width
    one = {"a": np.array([10.0]), "b": np.array([50.0])}  # one run per task: nothing to resample
    lo, hi = performance_profile_ci(one, taus, reps=50)
    assert np.array_equal(lo, performance_profile(one, taus)) and np.array_equal(hi, lo)


def test_the_iqm_curve_and_its_band():
    from offline_rl_bench.report.plots import _iqm_band

    m = np.array([[0.0, 1.0], [10.0, 1.0], [20.0, 1.0], [100.0, 1.0]])  # 4 seeds x 2 steps
    point, lo, hi = _iqm_band(m, reps=400)
    assert point[0] == pytest.approx(15.0) and point[1] == pytest.approx(1.0)  # trims one seed at each end
    assert lo[0] <= point[0] <= hi[0] and hi[0] > lo[0]
    assert lo[1] == hi[1] == 1.0  # seeds that agree: no width
