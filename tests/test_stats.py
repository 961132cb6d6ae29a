"""Aggregates over seeds, TensorBoard's smoothing and the convergence measure, on known answers."""

import numpy as np
import pytest
import scipy.stats

from algos.stats import aggregate, mean_band, relative_reduction, smooth, steps_to_converge


def test_smoothing_is_tensorboards_debiased_ema():
    w = 0.6
    values = [1.0, 3.0, -2.0, 5.0]
    running, expected = 0.0, []
    for i, v in enumerate(values):  # TensorBoard's scalar smoothing, written out
        running = running * w + (1 - w) * v
        expected.append(running / (1 - w ** (i + 1)))
    np.testing.assert_allclose(smooth(values, w), expected)
    assert smooth([4.0, 7.0], 0.6)[0] == pytest.approx(4.0)  # debiased: no pull towards 0
    np.testing.assert_array_equal(smooth(values, 0.0), values)
    with pytest.raises(ValueError, match=r"weight=1\.0"):
        smooth(values, 1.0)


def test_convergence_of_an_exponential_approach_unsmoothed():
    # y = 1 - exp(-t / tau) on a fine grid: 95% of the maximum is reached at t = -tau ln(0.05 +
    # 0.95 exp(-T / tau)); the measure returns the first grid step at or past it.
    tau, t = 10_000.0, np.arange(0, 100_001, 100.0)
    y = 1 - np.exp(-t / tau)
    exact = -tau * np.log(1 - 0.95 * y.max())
    found = steps_to_converge(t, y, weight=0.0)
    assert exact <= found < exact + 100


def test_convergence_of_a_negative_reward_curve_is_read_from_its_start():
    # Rewards rise from -10 to -1: 95% of the way is -1.45, first reached where -10 + 9 t / 50 >=
    # -1.45, i.e. t = 47.5 -> the grid step 48.
    t = np.arange(101.0)
    y = np.minimum(-10 + 9 * t / 50, -1.0)
    assert steps_to_converge(t, y, weight=0.0) == 48.0


def test_convergence_of_a_smoothed_step():
    # A step from 0 to 1 at index 10, smoothed with weight w: s_i = (1 - w^(i-9)) / (1 - w^(i+1)).
    w, n = 0.6, 40
    y = (np.arange(n) >= 10).astype(float)
    i = np.arange(n)
    s = np.where(i >= 10, (1 - w ** (i - 9)) / (1 - w ** (i + 1)), 0.0)
    first = int(np.argmax(s >= 0.95 * s.max()))
    assert steps_to_converge(i * 1000.0, y, weight=w) == first * 1000.0
    assert first > 10  # smoothing delays it past the step itself


def test_convergence_edge_cases():
    assert steps_to_converge([5.0, 6.0], [2.0, 2.0]) == 5.0  # flat: converged at once
    assert np.isnan(steps_to_converge([1.0, 2.0], [np.nan, np.nan]))
    with pytest.raises(ValueError, match="equal 1-D"):
        steps_to_converge([1.0, 2.0], [1.0])
    assert relative_reduction(53_236.0, 12_606.0) == pytest.approx(0.7632, abs=1e-4)


def test_aggregate_mean_interval_and_iqm():
    values = [0.80, 0.85, 0.90, 0.86, 0.95, 0.70, 0.88, 0.91]
    a = aggregate(values, seed=3)
    assert a.n == 8 and a.mean == pytest.approx(np.mean(values))
    assert a.ci_low < a.mean < a.ci_high
    reference = scipy.stats.bootstrap(
        (np.array(values),), np.mean, method="percentile", n_resamples=10_000,
        rng=np.random.default_rng(3),
    ).confidence_interval  # fmt: skip
    assert (a.ci_low, a.ci_high) == pytest.approx((reference.low, reference.high))
    assert aggregate(values, seed=3) == a  # reproducible
    assert aggregate(list(range(1, 9))).iqm == pytest.approx(4.5)  # mean of 3, 4, 5, 6
    assert np.isnan(aggregate([1.0, 2.0, 3.0]).iqm)  # too few seeds for an IQM
    one = aggregate([0.5])
    assert (one.mean, one.ci_low, one.ci_high) == (0.5, 0.5, 0.5)
    assert aggregate([0.5, np.nan]).n == 1
    assert aggregate([]).n == 0 and aggregate([]).format() == "-"
    assert aggregate([0.5, 0.7]).format(100) == "60.00 [50.00, 70.00]"


def test_mean_band_brackets_the_mean():
    rng = np.random.default_rng(0)
    curves = rng.normal(size=(5, 30)).cumsum(axis=1)
    mean, low, high = mean_band(curves)
    np.testing.assert_allclose(mean, curves.mean(axis=0))
    assert (low <= mean + 1e-12).all() and (high >= mean - 1e-12).all()
    assert (high - low)[1:].min() > 0
    one = mean_band(curves[:1])
    np.testing.assert_array_equal(one[1], one[2])


def test_mean_difference_against_scipy_and_trivial_cases():
    from algos.stats import mean_difference

    a, b = [0.90, 0.91, 0.92, 0.93], [0.85, 0.86, 0.88]
    delta, low, high = mean_difference(a, b)
    assert delta == pytest.approx(np.mean(a) - np.mean(b))
    reference = scipy.stats.bootstrap(
        (np.array(a), np.array(b)),
        lambda x, y, axis: x.mean(axis=axis) - y.mean(axis=axis),
        n_resamples=10_000,
        method="percentile",
        rng=np.random.default_rng(0),
    ).confidence_interval
    assert (low, high) == pytest.approx((reference.low, reference.high))
    assert low > 0  # these two samples do not overlap
    assert mean_difference([0.5], [0.4]) == pytest.approx((0.1, 0.1, 0.1))
    assert all(np.isnan(mean_difference([], [0.4])))
