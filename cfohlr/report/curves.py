"""Learning-curve data of the report: progress.csv's success against env steps, smoothed per
seed and averaged over seeds."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from cfohlr.report.collect import Group

CURVE_METRIC = "success_r2"


def smoothed(x: np.ndarray, y: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Trailing moving average of y over the last `window` rows (fewer at the start, so every
    row keeps its point); NaN rows removed first. Returns (x (M,), y (M,))."""
    keep = np.isfinite(x) & np.isfinite(y)
    x, y = x[keep], y[keep].astype(np.float64)
    w = max(1, int(window))
    if len(y) == 0 or w == 1:
        return x, y
    c = np.concatenate([[0.0], np.cumsum(y)])
    idx = np.arange(1, len(y) + 1)
    start = np.maximum(0, idx - w)
    return x, (c[idx] - c[start]) / (idx - start)


def mean_curve(curves: Sequence[tuple[np.ndarray, np.ndarray]], n_grid: int = 100
               ) -> tuple[np.ndarray, np.ndarray]:
    """The mean over seeds of (x, y) curves: on their shared x values when the seeds logged the
    same env steps (common prefix), else linearly interpolated onto n_grid points of the range
    all seeds cover."""
    curves = [c for c in curves if len(c[0])]
    if not curves:
        return np.zeros(0), np.zeros(0)
    if len(curves) == 1:
        return curves[0]
    n = min(len(c[0]) for c in curves)
    if all(np.array_equal(c[0][:n], curves[0][0][:n]) for c in curves):
        return curves[0][0][:n], np.mean([c[1][:n] for c in curves], axis=0)
    lo, hi = max(c[0][0] for c in curves), min(c[0][-1] for c in curves)
    if hi <= lo:
        return np.zeros(0), np.zeros(0)
    grid = np.linspace(lo, hi, n_grid)
    return grid, np.mean([np.interp(grid, c[0], c[1]) for c in curves], axis=0)


def group_curve(g: Group, window: int) -> tuple[np.ndarray, np.ndarray, int]:
    """(x, y, n seeds with a curve): CURVE_METRIC vs env steps, smoothed per seed, averaged."""
    per = [smoothed(m.progress["env_steps"], m.progress[CURVE_METRIC], window)
           for m in g.members
           if m.progress is not None and CURVE_METRIC in m.progress and "env_steps" in m.progress]
    x, y = mean_curve(per)
    return x, y, len(per)
