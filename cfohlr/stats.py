"""Statistics across runs (seeds): mean with a t-distribution confidence interval (as the paper
reports), and the interquartile mean (IQM) with a percentile-bootstrap interval (Agarwal et al.,
2021, "rliable").
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class Interval:
    """A point estimate and its confidence interval; low/high are NaN when n < 2."""

    estimate: float
    low: float
    high: float
    n: int
    confidence: float

    @property
    def half_width(self) -> float:
        """(high - low) / 2; NaN when undefined."""
        return (self.high - self.low) / 2.0

    def to_dict(self) -> dict[str, float | int | None]:
        """JSON-ready: NaN becomes None."""
        return {k: (None if isinstance(v, float) and math.isnan(v) else v)
                for k, v in asdict(self).items()}


def _as_array(values: Sequence[float] | np.ndarray) -> np.ndarray:
    x = np.asarray(values, dtype=np.float64).reshape(-1)
    if x.size == 0:
        raise ValueError("no values to summarise")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"values must be finite, got {x.tolist()}")
    return x


def t_interval(values: Sequence[float] | np.ndarray, confidence: float = 0.95) -> Interval:
    """Mean and the two-sided t-distribution interval mean +- t_{(1+c)/2, n-1} * s / sqrt(n),
    s the sample standard deviation (ddof=1). Not clipped to [0, 1]."""
    from scipy import stats

    x = _as_array(values)
    mean = float(x.mean())
    if x.size < 2:
        return Interval(mean, math.nan, math.nan, int(x.size), confidence)
    se = float(x.std(ddof=1)) / math.sqrt(x.size)
    half = float(stats.t.ppf((1.0 + confidence) / 2.0, df=x.size - 1)) * se
    return Interval(mean, mean - half, mean + half, int(x.size), confidence)


def iqm(values: Sequence[float] | np.ndarray) -> float:
    """Interquartile mean: the mean of the middle 50% (scipy.stats.trim_mean with 0.25, as
    rliable). Equals the mean for n < 4."""
    return float(_iqm_rows(_as_array(values)[None])[0])


def _iqm_rows(x: np.ndarray) -> np.ndarray:
    # trim_mean's cut: int(0.25 * n) values off each end of the sorted row; (R, n) -> (R,).
    n = x.shape[1]
    cut = int(0.25 * n)
    return np.sort(x, axis=1)[:, cut:n - cut].mean(axis=1)


def bootstrap_interval(values: Sequence[float] | np.ndarray,
                       statistic: Callable[[np.ndarray], float] = iqm,
                       confidence: float = 0.95, n_boot: int = 2000, seed: int = 0) -> Interval:
    """statistic(values) and its percentile-bootstrap interval over n_boot resamples of the runs
    (with replacement); deterministic for a seed."""
    x = _as_array(values)
    est = float(statistic(x))
    if x.size < 2:
        return Interval(est, math.nan, math.nan, int(x.size), confidence)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, x.size, size=(n_boot, x.size))
    if statistic is iqm:  # vectorised: thousands of resamples per call in aggregate()
        boots = _iqm_rows(x[idx])
    else:
        boots = np.array([statistic(x[i]) for i in idx])
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(boots, [alpha, 1.0 - alpha])
    return Interval(est, float(low), float(high), int(x.size), confidence)


def summarize(values: Sequence[float] | np.ndarray, confidence: float = 0.95,
              with_iqm: bool = False, n_boot: int = 2000, seed: int = 0) -> dict:
    """{"mean": Interval dict, "iqm": Interval dict (if with_iqm), "values": [...]} of runs."""
    x = _as_array(values)
    out: dict = {"mean": t_interval(x, confidence).to_dict(), "values": x.tolist()}
    if with_iqm:
        out["iqm"] = bootstrap_interval(x, iqm, confidence, n_boot, seed).to_dict()
    return out


def nested_bootstrap_interval(runs: Sequence[Sequence[Sequence[float] | np.ndarray]],
                              confidence: float = 0.95, n_boot: int = 2000,
                              seed: int = 0) -> Interval:
    """The mean over runs of the mean over strata of the mean of each stratum's values, and its
    percentile-bootstrap interval resampling both levels: runs (seeds) with replacement, then
    each stratum's values (goals of a task class) with replacement within the drawn run.
    runs[r][k]: the values (1-D, n_rk >= 1) of stratum k in run r; n is the number of runs.
    With one run only the values are resampled. Deterministic for a seed."""
    arrays = [[_as_array(v) for v in run] for run in runs]
    if not arrays or any(not run for run in arrays):
        raise ValueError("every run needs at least one stratum")

    def estimate(run: list[np.ndarray]) -> float:
        return float(np.mean([v.mean() for v in run]))

    est = float(np.mean([estimate(run) for run in arrays]))
    rng = np.random.default_rng(seed)
    n_runs = len(arrays)
    # Resampled run means, n_runs * n_boot per run: the j-th run drawn in resample b reads
    # column j * n_boot + b, so a run drawn twice in one resample gets two independent draws.
    width = n_runs * n_boot
    per_run = np.stack([np.mean([v[rng.integers(0, v.size, size=(width, v.size))].mean(axis=1)
                                 for v in run], axis=0) for run in arrays])  # (runs, width)
    picks = (rng.integers(0, n_runs, size=(n_boot, n_runs)) if n_runs > 1
             else np.zeros((n_boot, 1), dtype=int))
    cols = np.arange(n_runs)[None, :] * n_boot + np.arange(n_boot)[:, None]
    boots = per_run[picks, cols].mean(axis=1)
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(boots, [alpha, 1.0 - alpha])
    return Interval(est, float(low), float(high), n_runs, confidence)
