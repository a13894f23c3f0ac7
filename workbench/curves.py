"""Learning curves and run diagnostics as the pages draw them (progress.csv of a run or checkpoint
folder), cached by file and mtime.

The Overview draws only these, so this module imports no torch and no Meta-World: the
workbench's first plot waits only for Streamlit, plotly and the JSON and CSV files.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import plotly.graph_objects as go
import streamlit as st

from cfohlr.analysis import figures
from cfohlr.analysis.progress import read_progress
from cfohlr.evaluate import run_folder
from workbench import checkpoints, session


def progress_file(folder: Path) -> Path | None:
    """The progress.csv of a run or checkpoint folder (a run's live one first)."""
    run = run_folder(folder)
    return next((f for f in (run / "progress.csv", folder / "progress.csv") if f.exists()), None)


@st.cache_data(max_entries=64, show_spinner=False)
def _progress(path: str, mtime: float) -> dict[str, np.ndarray] | None:
    try:
        return read_progress(path)
    except ValueError:  # a header and no rows yet
        return None


@st.cache_resource(max_entries=32, show_spinner=False)
def _curves(files: tuple[tuple[str, str, float], ...], smooth: int, x: str) -> go.Figure | None:
    runs = {label: cols for label, path, mtime in files
            if (cols := _progress(path, mtime)) is not None and x in cols}
    if not runs:
        return None
    fig = _success_in_percent(figures.learning_curves_figure(runs, smooth=smooth, x=x))
    # One hover box for every line at the pointer's x, as TensorBoard and W&B show it; the
    # legend (one entry per run and column) in rows under the chart, not a column beside it
    # that took half its width.
    fig.update_layout(hovermode="x unified",
                      legend={"orientation": "h", "yanchor": "top", "y": -0.06, "x": 0,
                              "font": {"size": 11}})
    return fig


def _success_in_percent(fig: go.Figure) -> go.Figure:
    """Success curves (fractions in progress.csv) in percent, as every other number of success
    in the workbench reads; their panels' axes 0..100."""
    axes = set()
    for trace in fig.data:
        if ": success" in str(trace.name):
            trace.y = 100 * np.asarray(trace.y, dtype=float)
            axes.add(f"yaxis{str(trace.yaxis)[1:]}")
    for axis in axes:
        # The core's fraction range, with its margin, in percent.
        low, high = fig.layout[axis].range or (0.0, 1.0)
        fig.layout[axis].update(range=[100 * low, 100 * high], ticksuffix="%")
    return fig


def learning_curves(folder: Path, smooth: int = 1, others: list[Path] | tuple = (),
                    x: str = "env_steps") -> go.Figure | None:
    """Learning curves of a run or checkpoint folder, with `others` overlaid (one dash style
    per run); smooth: moving average over that many iterations; x: env_steps or wall_time_s.
    None when none has progress rows (with that x column) yet. Shared, not copied."""
    files = []
    for f in [folder, *[o for o in others if o != folder]]:
        file = progress_file(f)
        if file is not None:
            files.append((checkpoints.label(f), str(file), file.stat().st_mtime))
    return _curves(tuple(files), int(smooth), x) if files else None


@st.cache_resource(max_entries=32, show_spinner=False)
def _diagnostics(path: str, mtime: float, kind: str) -> go.Figure | None:
    cols = _progress(path, mtime)
    return None if cols is None else figures.diagnostics_figure(cols, kind)


def diagnostics(folder: Path, kind: str) -> go.Figure | None:
    """The run's belief ("belief"), gate ("gate") or virtual-reward ("virtual") diagnostics over training
    (figures.diagnostics_figure); None without progress rows or without those columns."""
    file = progress_file(folder)
    return None if file is None else _diagnostics(str(file), file.stat().st_mtime, kind)


MAX_SMOOTHING = 50
"""The widest moving-average window the Overview offers (iterations)."""
SMOOTHING_WINDOWS = 20
"""The default window spans 1/20 of a run: about twenty independent points along the curve,
enough to see the trend, few enough to see it through the noise of one iteration's batch."""


def default_smoothing(n_rows: int) -> int:
    """The Overview's default moving-average window for a run of n_rows iterations."""
    return min(MAX_SMOOTHING, max(1, round(n_rows / SMOOTHING_WINDOWS)))


def progress_rows(folder: Path) -> int:
    """How many iterations the folder's progress.csv has (0 without one)."""
    file = progress_file(folder)
    cols = None if file is None else _progress(str(file), file.stat().st_mtime)
    return 0 if not cols else len(next(iter(cols.values())))


def has_wall_time(folder: Path) -> bool:
    """Whether the folder's progress.csv has the wall_time_s column (older or hand-made ones
    may not)."""
    file = progress_file(folder)
    cols = None if file is None else _progress(str(file), file.stat().st_mtime)
    return cols is not None and "wall_time_s" in cols


def same_variant(folder: Path, found: list[Path]) -> list[Path]:
    """The other checkpoints of the folder's variant in its picker group (benchmark, or
    experiments): its other seeds."""
    from cfohlr import checkpoint as ckpt_io

    def key(p: Path) -> tuple[str, str]:
        return session.card(p).variant, checkpoints.entry(p).group

    mine = key(folder)
    out = []
    for p in found:
        try:
            if p != folder and key(p) == mine:
                out.append(p)
        except ckpt_io.CheckpointError:  # an unreadable folder is simply not a sibling
            continue
    return out
