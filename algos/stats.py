"""Statistics over seeds: mean with a bootstrap confidence interval, the interquartile mean,
TensorBoard's curve smoothing and the paper's convergence measure.

The paper reports single runs. Here every figure over seeds is a mean with a 95% percentile
bootstrap interval (``scipy.stats.bootstrap``, as rliable's interval estimates, without its
stratification over tasks: there is one task) and, with four or more seeds, the interquartile
mean (``scipy.stats.trim_mean(x, 0.25)``, rliable's IQM).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import scipy.stats

SMOOTHING = 0.6
"""TensorBoard's default smoothing weight, the one its scalar plots (the paper's curves) use."""
CONVERGENCE_FRACTION = 0.95
IQM_MIN_SEEDS = 4
"""Fewer seeds than this leave no interquartile range worth the name: no IQM."""


@dataclass(frozen=True)
class Aggregate:
    """One quantity over seeds."""

    n: int
    mean: float
    ci_low: float
    ci_high: float
    """95% percentile bootstrap interval of the mean (equal to the mean for one value)."""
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


def aggregate(
    values: Sequence[float],
    confidence: float = 0.95,
    n_resamples: int = 10_000,
    seed: int = 0,
) -> Aggregate:
    """Mean, bootstrap CI, IQM and spread of ``values`` (nan values are dropped).

    The interval is reproducible: it draws its resamples from ``seed``.
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence={confidence!r}: must be in (0, 1)")
    x = np.asarray(values, dtype=float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        nan = float("nan")
        return Aggregate(0, nan, nan, nan, nan, nan, ())
    mean = float(x.mean())
    low = high = mean
    if x.size > 1 and np.ptp(x) > 0:
        with warnings.catch_warnings():  # scipy warns about few distinct values; we know
            warnings.simplefilter("ignore")
            result = scipy.stats.bootstrap(
                (x,),
                np.mean,
                confidence_level=confidence,
                n_resamples=n_resamples,
                method="percentile",
                rng=np.random.default_rng(seed),
            )
        low, high = float(result.confidence_interval.low), float(result.confidence_interval.high)
    iqm = float(scipy.stats.trim_mean(x, 0.25)) if x.size >= IQM_MIN_SEEDS else float("nan")
    std = float(x.std(ddof=1)) if x.size > 1 else 0.0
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
    first: Sequence[float],
    second: Sequence[float],
    confidence: float = 0.95,
    n_resamples: int = 10_000,
    seed: int = 0,
) -> tuple[float, float, float]:
    """``mean(first) - mean(second)`` and its percentile bootstrap interval, the two samples
    resampled independently (runs of two configs or libraries, not paired by seed)."""
    x = np.asarray(first, dtype=float)
    y = np.asarray(second, dtype=float)
    x, y = x[np.isfinite(x)], y[np.isfinite(y)]
    if x.size == 0 or y.size == 0:
        nan = float("nan")
        return nan, nan, nan
    delta = float(x.mean() - y.mean())
    if x.size < 2 or y.size < 2 or (np.ptp(x) == 0 and np.ptp(y) == 0):
        return delta, delta, delta
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = scipy.stats.bootstrap(
            (x, y),
            lambda a, b, axis: a.mean(axis=axis) - b.mean(axis=axis),
            confidence_level=confidence,
            n_resamples=n_resamples,
            method="percentile",
            rng=np.random.default_rng(seed),
        )
    return delta, float(result.confidence_interval.low), float(result.confidence_interval.high)


def steps_to_converge(
    steps: Sequence[float],
    values: Sequence[float],
    fraction: float = CONVERGENCE_FRACTION,
    weight: float = SMOOTHING,
) -> float:
    """The paper's convergence measure: the first step at which the smoothed curve reaches
    ``fraction`` of its maximum.

    Episode rewards here are negative (minus the distance), so "95% of the maximum" is read as
    95% of the way from where the smoothed curve starts to its maximum:
    ``threshold = s_0 + fraction * (max(s) - s_0)``. For a curve that starts at 0 this is the
    literal 95% of the maximum. A curve that never rises converges at its first step.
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
    threshold = s[0] + fraction * (s.max() - s[0])
    return float(t[np.argmax(s >= threshold)])


def relative_reduction(baseline: float, other: float) -> float:
    """How much sooner ``other`` gets there than ``baseline``, as a fraction of ``baseline``
    (the paper's "76.32% faster": (default - tuned) / default)."""
    return float((baseline - other) / baseline) if baseline else float("nan")


def mean_band(
    curves: np.ndarray, confidence: float = 0.95, n_resamples: int = 2_000, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean over seeds of (n_seeds, n_points) curves and its pointwise percentile bootstrap band.

    One seed gives a band of zero width.
    """
    y = np.asarray(curves, dtype=float)
    if y.ndim != 2 or y.shape[0] == 0:
        raise ValueError(f"curves must be (n_seeds, n_points), got shape {y.shape}")
    mean = y.mean(axis=0)
    if y.shape[0] == 1:
        return mean, mean.copy(), mean.copy()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = scipy.stats.bootstrap(
            (y,),
            np.mean,
            axis=0,
            vectorized=True,
            confidence_level=confidence,
            n_resamples=n_resamples,
            method="percentile",
            rng=np.random.default_rng(seed),
        )
    low, high = result.confidence_interval.low, result.confidence_interval.high
    return mean, np.where(np.isfinite(low), low, mean), np.where(np.isfinite(high), high, mean)
