"""Aggregates over seeds, TensorBoard's smoothing and the convergence measure, on known answers."""

import numpy as np
import pytest
import scipy.stats

from algos.stats import (
    aggregate,
    mean_band,
    mean_difference,
    percentile_bootstrap,
    relative_reduction,
    smooth,
    steps_to_converge,
)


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


def test_convergence_is_read_from_the_low_point_not_a_lucky_first_value():
    # A batched run's first point can be a survivor's average near the maximum (-1.37), the next
    # the real start (-10), then the curve rises to -1 by t=50. Read from its first value, the
    # threshold sits at -1.40 and the first point already passes it; read from its low point
    # before the maximum, the threshold is -10 + 0.95 * 9 = -1.45, first reached at t=48.
    t = np.arange(101.0)
    y = np.minimum(-10 + 9 * t / 50, -1.0)
    y[0] = -1.37
    assert steps_to_converge(t, y, weight=0.0) == 48.0
    # A curve that peaks early and then falls is still measured from its start.
    falls = np.concatenate([np.linspace(-10, -2, 11), np.linspace(-2, -9, 90)])
    assert steps_to_converge(np.arange(101.0), falls, weight=0.0) == 10.0


def test_convergence_edge_cases():
    assert steps_to_converge([5.0, 6.0], [2.0, 2.0]) == 5.0  # flat: converged at once
    assert np.isnan(steps_to_converge([1.0, 2.0], [np.nan, np.nan]))
    with pytest.raises(ValueError, match="equal 1-D"):
        steps_to_converge([1.0, 2.0], [1.0])
    assert relative_reduction(53_236.0, 12_606.0) == pytest.approx(0.7632, abs=1e-4)


def test_aggregate_mean_t_interval_and_iqm():
    values = [0.80, 0.85, 0.90, 0.86, 0.95, 0.70, 0.88, 0.91]
    a = aggregate(values)
    assert a.n == 8 and a.mean == pytest.approx(np.mean(values))
    assert a.ci_low < a.mean < a.ci_high
    reference = scipy.stats.ttest_1samp(values, 0.0).confidence_interval(0.95)
    assert (a.ci_low, a.ci_high) == pytest.approx((reference.low, reference.high))
    # By hand: mean +- t_{0.975, 7} * s / sqrt(8), t_{0.975, 7} = 2.364624.
    half = 2.364624 * np.std(values, ddof=1) / np.sqrt(8)
    assert (a.ci_low, a.ci_high) == pytest.approx((a.mean - half, a.mean + half), abs=1e-6)
    assert aggregate(values) == a  # no randomness
    assert aggregate(list(range(1, 9))).iqm == pytest.approx(4.5)  # mean of 3, 4, 5, 6
    assert np.isnan(aggregate([1.0, 2.0, 3.0]).iqm)  # too few seeds for an IQM
    one = aggregate([0.5])
    assert (one.mean, one.ci_low, one.ci_high) == (0.5, 0.5, 0.5)
    assert aggregate([0.5, np.nan]).n == 1
    assert aggregate([]).n == 0 and aggregate([]).format() == "-"
    # Two values: t_{0.975, 1} = 12.706; 0.6 +- 12.706 * 0.1414 / 1.414 = 0.6 +- 1.2706.
    assert aggregate([0.5, 0.7]).format(100) == "60.00 [-67.06, 187.06]"
    assert aggregate([0.5, 0.7], bounds=(0.0, 1.0)).format(100) == "60.00 [0.00, 100.00]"
    assert aggregate([0.3, 0.3, 0.3]).format(100) == "30.00 [30.00, 30.00]"


def test_the_reports_paper_best_cell_is_the_t_interval_not_the_seeds_range():
    # SAC paper-best at 20K, seeds 0-2 (issue 21): the percentile bootstrap gave exactly the
    # seeds' range [86.42, 87.21]; the t interval is [85.57, 87.80].
    a = aggregate([0.86431, 0.87205, 0.8642])
    assert a.format(100) == "86.69 [85.57, 87.80]"


def test_the_old_percentile_bootstrap_is_scipys_and_stays_inside_the_seeds_range():
    values = [0.86431, 0.87205, 0.8642]  # the report's cell that read "86.69 [86.42, 87.21]"
    low, high = percentile_bootstrap(values)
    reference = scipy.stats.bootstrap(
        (np.array(values),), np.mean, method="percentile", n_resamples=10_000,
        rng=np.random.default_rng(0),
    ).confidence_interval  # fmt: skip
    assert (low, high) == pytest.approx((reference.low, reference.high))
    assert min(values) - 1e-12 <= low and high <= max(values) + 1e-12  # the seeds' range
    assert np.isnan(percentile_bootstrap([0.5])[0])


def _coverage(interval, n: int, reps: int, rng) -> float:
    """How often ``interval(sample)`` holds the true mean 0 of normal samples of size n."""
    hits = 0
    for _ in range(reps):
        low, high = interval(rng.normal(size=n))
        hits += low <= 0.0 <= high
    return hits / reps


@pytest.mark.parametrize("n", [3, 5, 10])
def test_the_interval_covers_the_mean_95_percent_of_the_time_at_our_seed_counts(n):
    # 4,000 samples: a 95% interval's coverage estimate has a standard error of 0.34 points.
    rng = np.random.default_rng(n)

    def ours(x):
        a = aggregate(x)
        return a.ci_low, a.ci_high

    assert 0.935 <= _coverage(ours, n, 4_000, rng) <= 0.965

    # The percentile bootstrap this replaced cannot leave the seeds' range: at n=3 it covers
    # about 76% (issue 21). 300 samples are enough to see it fall far short.
    def bootstrap(x):
        ci = scipy.stats.bootstrap(
            (x,), np.mean, method="percentile", n_resamples=1_000, rng=rng
        ).confidence_interval
        return ci.low, ci.high

    if n == 3:
        assert _coverage(bootstrap, n, 300, rng) < 0.85


@pytest.mark.parametrize(("n1", "n2", "scale"), [(3, 3, 1.0), (3, 5, 3.0), (5, 10, 0.3)])
def test_the_difference_interval_covers_95_percent_with_unequal_variances(n1, n2, scale):
    rng = np.random.default_rng(n1 * 100 + n2)
    hits, reps = 0, 4_000
    for _ in range(reps):
        _, low, high = mean_difference(rng.normal(size=n1), scale * rng.normal(size=n2))
        hits += low <= 0.0 <= high
    assert 0.935 <= hits / reps <= 0.97  # Welch is slightly conservative at small n


def test_mean_band_brackets_the_mean():
    rng = np.random.default_rng(0)
    curves = rng.normal(size=(5, 30)).cumsum(axis=1)
    mean, low, high = mean_band(curves)
    np.testing.assert_allclose(mean, curves.mean(axis=0))
    assert (low <= mean + 1e-12).all() and (high >= mean - 1e-12).all()
    assert (high - low)[1:].min() > 0
    for j in (0, 7, 29):  # each point's band is that point's t interval
        a = aggregate(curves[:, j])
        assert (low[j], high[j]) == pytest.approx((a.ci_low, a.ci_high))
    one = mean_band(curves[:1])
    np.testing.assert_array_equal(one[1], one[2])


def test_mean_difference_against_scipy_and_trivial_cases():
    a, b = [0.90, 0.91, 0.92, 0.93], [0.85, 0.86, 0.88]
    delta, low, high = mean_difference(a, b)
    assert delta == pytest.approx(np.mean(a) - np.mean(b))
    reference = scipy.stats.ttest_ind(a, b, equal_var=False).confidence_interval(0.95)
    assert (low, high) == pytest.approx((reference.low, reference.high))
    assert low > 0  # these two samples do not overlap
    one = mean_difference([0.5], [0.4, 0.45])  # no spread on one side: no interval
    assert one[0] == pytest.approx(0.075) and np.isnan(one[1]) and np.isnan(one[2])
    assert mean_difference([0.5, 0.5], [0.4, 0.4]) == pytest.approx((0.1, 0.1, 0.1))
    assert all(np.isnan(mean_difference([], [0.4])))
