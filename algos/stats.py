"""Statistics over seeds: mean with a confidence interval, the interquartile mean,
TensorBoard's curve smoothing and the paper's convergence measure.

The paper reports single runs. Here every figure over seeds is a mean with a 95% Student t
interval, and a difference of two means (ours against SB3's agent) a Welch t interval. We run 3
to 10 seeds, and at those counts a percentile bootstrap of the mean covers far less than it
claims: it cannot reach past the seeds' own minimum and maximum, and on normal data its 95%
interval holds the true mean about 76% of the time with 3 values, 84% with 5 and 90% with 10,
where the t interval holds it 95% of the time at every n (``tests/algos/test_stats.py`` measures
both). With four or more seeds there is also the interquartile mean
(``scipy.stats.trim_mean(x, 0.25)``, rliable's IQM).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

# scipy.stats is imported where it is used: it takes 1-3 s to import, which every process that
# imports this module for its constants (each trial's worker, each training run) paid.

SMOOTHING = 0.6
"""TensorBoard's default smoothing weight, the one its scalar plots (the paper's curves) use."""
CONVERGENCE_FRACTION = 0.95
IQM_MIN_SEEDS = 4
"""Fewer seeds than this leave no interquartile range worth the name: no IQM."""
INTERVAL = "Student t interval"
"""How every interval of a mean over seeds is made, as the reports name it."""
DIFFERENCE_INTERVAL = "Welch t interval"
"""How the interval of a difference of two means is made (unequal variances)."""
SUCCESS_BOUNDS = (0.0, 1.0)
"""A success rate's possible range, to which its interval is clipped."""
STEPS_BOUNDS = (1.0, 5.0)
"""The range of the steps a success needs on the paper's 5-step test."""
NONNEGATIVE = (0.0, float("inf"))
"""The range of counts and rates (steps to converge, env steps per second)."""


@dataclass(frozen=True)
class Aggregate:
    """One quantity over seeds."""

    n: int
    mean: float
    ci_low: float
    ci_high: float
    """95% Student t interval of the mean (:data:`INTERVAL`); the mean itself for one value."""
    iqm: float
    """Interquartile mean; nan with fewer than ``IQM_MIN_SEEDS`` values."""
    std: float
    values: tuple[float, ...]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def format(self, scale: float = 1.0, digits: int = 2) -> str:
        """``"mean [low, high]"`` scaled (100 for percentages)."""
        if self.n == 0:
            return "-"
        mean, low, high = (scale * v for v in (self.mean, self.ci_low, self.ci_high))
        if self.n == 1:
            return f"{mean:.{digits}f}"
        return f"{mean:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


def t_half_width(std: np.ndarray | float, n: int | float, confidence: float) -> Any:
    """Half the width of the t interval of a mean: ``t_{(1+c)/2, n-1} * std / sqrt(n)``."""
    import scipy.stats

    return scipy.stats.t.ppf((1.0 + confidence) / 2.0, n - 1) * std / np.sqrt(n)


def aggregate(
    values: Sequence[float],
    confidence: float = 0.95,
    bounds: tuple[float, float] | None = None,
) -> Aggregate:
    """Mean, Student t interval, IQM and spread of ``values`` (nan values are dropped).

    ``mean +- t_{(1+c)/2, n-1} * s / sqrt(n)``, with ``s`` the sample standard deviation
    (``scipy.stats.ttest_1samp(x, 0).confidence_interval(c)`` gives the same). ``bounds``
    clips the interval to the values' possible range (``(0, 1)`` for a success rate): the true
    mean lies inside it, so clipping never loses coverage.
    """
    import scipy.stats

    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence={confidence!r}: must be in (0, 1)")
    x = np.asarray(values, dtype=float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        nan = float("nan")
        return Aggregate(0, nan, nan, nan, nan, nan, ())
    mean = float(x.mean())
    std = float(x.std(ddof=1)) if x.size > 1 else 0.0
    low = high = mean
    if x.size > 1:
        half = float(t_half_width(std, x.size, confidence))
        low, high = mean - half, mean + half
        if bounds is not None:
            low, high = max(low, bounds[0]), min(high, bounds[1])
    iqm = float(scipy.stats.trim_mean(x, 0.25)) if x.size >= IQM_MIN_SEEDS else float("nan")
    return Aggregate(int(x.size), mean, low, high, iqm, std, tuple(float(v) for v in x))


def smooth(values: Sequence[float], weight: float = SMOOTHING) -> np.ndarray:
    """TensorBoard's scalar smoothing: an exponential moving average, debiased at the start.

    ``s_t = (w * m_{t-1} + (1 - w) * x_t) / (1 - w**(t+1))`` with ``m`` the running average;
    ``weight=0`` returns the values unchanged.
    """
    if not 0.0 <= weight < 1.0:
        raise ValueError(f"weight={weight!r}: must be in [0, 1)")
    x = np.asarray(values, dtype=float)
    out = np.empty_like(x)
    running = 0.0
    for i, value in enumerate(x):
        running = weight * running + (1.0 - weight) * value
        out[i] = running / (1.0 - weight ** (i + 1))
    return out


def mean_difference(
    first: Sequence[float], second: Sequence[float], confidence: float = 0.95
) -> tuple[float, float, float]:
    """``mean(first) - mean(second)`` and its Welch t interval (runs of two configs or
    libraries: independent samples, not paired by seed, variances not assumed equal).

    ``delta +- t_{(1+c)/2, df} * se`` with ``se = sqrt(s1^2/n1 + s2^2/n2)`` and Welch-
    Satterthwaite's ``df`` (``scipy.stats.ttest_ind(..., equal_var=False)`` gives the same).
    With fewer than two values on a side there is no interval: its ends are nan.
    """
    import scipy.stats

    x = np.asarray(first, dtype=float)
    y = np.asarray(second, dtype=float)
    x, y = x[np.isfinite(x)], y[np.isfinite(y)]
    nan = float("nan")
    if x.size == 0 or y.size == 0:
        return nan, nan, nan
    delta = float(x.mean() - y.mean())
    if x.size < 2 or y.size < 2:
        return delta, nan, nan
    vx, vy = x.var(ddof=1) / x.size, y.var(ddof=1) / y.size
    if vx + vy == 0:  # both samples constant: the difference is known exactly
        return delta, delta, delta
    df = (vx + vy) ** 2 / (vx**2 / (x.size - 1) + vy**2 / (y.size - 1))
    half = float(scipy.stats.t.ppf((1.0 + confidence) / 2.0, df) * np.sqrt(vx + vy))
    return delta, delta - half, delta + half


def steps_to_converge(
    steps: Sequence[float],
    values: Sequence[float],
    fraction: float = CONVERGENCE_FRACTION,
    weight: float = SMOOTHING,
) -> float:
    """The paper's convergence measure: the first step at which the smoothed curve reaches
    ``fraction`` of its maximum.

    Episode rewards here are negative (minus the distance), so "95% of the maximum" is read as
    95% of the way from the curve's low point to its maximum:
    ``threshold = s_low + fraction * (max(s) - s_low)``, with ``s_low`` the lowest smoothed
    value before the maximum, and the first crossing is sought from there on. For a curve that
    starts at 0 and rises, this is the literal 95% of the maximum. Measuring from the low point
    and not from the first value keeps a first point that stands high by chance (a few quick,
    successful episodes) from putting the threshold near the maximum and the crossing at the
    start. A curve that never rises converges at its first step.
    """
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"fraction={fraction!r}: must be in (0, 1]")
    t = np.asarray(steps, dtype=float)
    y = np.asarray(values, dtype=float)
    if t.shape != y.shape or t.ndim != 1 or t.size == 0:
        raise ValueError(f"steps and values must be equal 1-D arrays: {t.shape}, {y.shape}")
    keep = np.isfinite(y)
    if not keep.any():
        return float("nan")
    t, s = t[keep], smooth(y[keep], weight)
    peak = int(np.argmax(s))
    low = int(np.argmin(s[: peak + 1]))
    threshold = s[low] + fraction * (s[peak] - s[low])
    return float(t[low + int(np.argmax(s[low:] >= threshold))])


def relative_reduction(baseline: float, other: float) -> float:
    """How much sooner ``other`` gets there than ``baseline``, as a fraction of ``baseline``
    (the paper's "76.32% faster": (default - tuned) / default)."""
    return float((baseline - other) / baseline) if baseline else float("nan")


def mean_band(
    curves: np.ndarray, confidence: float = 0.95
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean over seeds of (n_seeds, n_points) curves and its pointwise Student t band.

    One seed gives a band of zero width.
    """
    y = np.asarray(curves, dtype=float)
    if y.ndim != 2 or y.shape[0] == 0:
        raise ValueError(f"curves must be (n_seeds, n_points), got shape {y.shape}")
    mean = y.mean(axis=0)
    if y.shape[0] == 1:
        return mean, mean.copy(), mean.copy()
    half = t_half_width(y.std(axis=0, ddof=1), y.shape[0], confidence)
    return mean, mean - half, mean + half


def percentile_bootstrap(
    first: Sequence[float],
    second: Sequence[float] | None = None,
    confidence: float = 0.95,
    n_resamples: int = 10_000,
    seed: int = 0,
) -> tuple[float, float]:
    """The 95% percentile bootstrap interval of a mean (or, given ``second``, of a difference of
    two means, resampled independently) that every figure here used before the t intervals
    (``scipy.stats.bootstrap``, resamples drawn from ``seed``). It never reaches past the
    values' own range, so at 3-5 seeds it covers the mean far less often than it claims
    (``tests/algos/test_stats.py``). Kept only so the report can say which of its verdicts the
    change to t intervals moved. Fewer than two values on a side: nan."""
    import scipy.stats

    samples = [np.asarray(first, dtype=float)]
    if second is not None:
        samples.append(np.asarray(second, dtype=float))
    samples = [x[np.isfinite(x)] for x in samples]
    if any(x.size < 2 for x in samples):
        return float("nan"), float("nan")
    if all(np.ptp(x) == 0 for x in samples):
        value = float(samples[0].mean() - (samples[1].mean() if second is not None else 0.0))
        return value, value

    def statistic(*xs: np.ndarray, axis: int = -1) -> np.ndarray:
        mean = xs[0].mean(axis=axis)
        return mean - xs[1].mean(axis=axis) if len(xs) > 1 else mean

    with warnings.catch_warnings():  # scipy warns about few distinct values; we know
        warnings.simplefilter("ignore")
        result = scipy.stats.bootstrap(
            tuple(samples),
            statistic,
            confidence_level=confidence,
            n_resamples=n_resamples,
            method="percentile",
            rng=np.random.default_rng(seed),
        )
    return float(result.confidence_interval.low), float(result.confidence_interval.high)
