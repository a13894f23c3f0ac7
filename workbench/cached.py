"""The analysis API as the pages call it: st.cache_data over cfohlr.analysis and cfohlr.evaluate
(learning curves: workbench.curves).

Keys are the checkpoint folder and its stamp (meta.json's mtime, new at every save) plus the
request, so a retrained checkpoint never shows stale results. Long runs (latents, recordings,
evaluations) are not cached here but on disk beside the checkpoint (by cfohlr.analysis or
workbench.recordings), and take a progress callback.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import plotly.graph_objects as go
import streamlit as st

from cfohlr.analysis import figures, gates, latents
from cfohlr.analysis.replay import Recording
from cfohlr.progress import Progress
from workbench import checkpoints, evaluation, session

# ------------------------------------------------------------------------------ latents


@dataclass(frozen=True)
class LatentRequest:
    """What the latent page asks for; its defaults are the view a shipped checkpoint carries
    (cfohlr.analysis.latents.DEFAULT_VIEW)."""

    split: str = latents.DEFAULT_VIEW["split"]
    goals: int = latents.DEFAULT_VIEW["goals"]
    """Instances per class."""
    deterministic: bool = latents.DEFAULT_VIEW["deterministic"]
    seed: int = latents.DEFAULT_VIEW["seed"]


def latent_episodes(folder: Path, request: LatentRequest) -> int:
    """How many meta-episodes the request runs (one per task)."""
    from cfohlr.tasks import load_benchmark, select_tasks

    ck = session.describe(folder)
    return len(select_tasks(load_benchmark(ck.cfg.env), request.split, None, request.goals))


def latent_set(folder: Path, request: LatentRequest, progress: Progress | None = None
               ) -> latents.LatentSet:
    """collect_latents (cached on disk beside the checkpoint), with a progress callback. A view
    on disk is read without loading the weights (a shipped one shows on arrival); the core
    loads them only when it has to collect."""
    return latents.collect_latents(session.describe(folder), split=request.split,
                                   goals=request.goals,
                                   deterministic=request.deterministic, seed=request.seed,
                                   progress=progress)


def latents_cached(folder: Path, request: LatentRequest) -> bool:
    """Whether the request's latents are on disk already, shipped or cached (showing them runs
    nothing)."""
    return latents.latents_stored(session.describe(folder), split=request.split,
                                  goals=request.goals, deterministic=request.deterministic,
                                  seed=request.seed)


def stride_for(latent: latents.LatentSet, points_per_episode: int) -> int:
    """The step stride that gives about this many points per meta-episode."""
    return max(1, latent.n_steps // max(1, points_per_episode))


FIRST_VIEW_POINTS = latents.FIRST_VIEW_POINTS
"""The latent page's default points per meta-episode: the view whose embeddings ship."""


@st.cache_data(max_entries=16, show_spinner="Embedding the latents ...")
def holistic_figure(latent: latents.LatentSet, method: str, stride: int) -> go.Figure:
    """All categories, coloured by category, with centroids (t-SNE or PCA)."""
    return figures.latent_holistic_figure(latent, method, "all", stride)


@st.cache_data(max_entries=16, show_spinner=False)
def mixture_figure(latent: latents.LatentSet, rollout: int) -> go.Figure:
    """Mean q(y | h) per class at the end of a rollout (figures.mixture_figure)."""
    return figures.mixture_figure(latent, rollout)


@st.cache_data(max_entries=32, show_spinner="Embedding the latents ...")
def local_figure(latent: latents.LatentSet, category: str, method: str, stride: int
                 ) -> go.Figure:
    """One category, coloured by instance."""
    return figures.latent_local_figure(latent, category, method, "all", stride)


@st.cache_data(max_entries=16, show_spinner=False)
def separation(latent: latents.LatentSet, stride: int) -> dict[str, Any]:
    """Silhouette scores by category and, per category, by instance (None: fewer than 2 labels)."""
    return latents.latent_scores(latent, "all", stride).to_dict()


# ------------------------------------------------------------------------------ gates


def _gate_checkpoint(folder: Path) -> Any:
    ck = session.load(folder)
    gates.require_gate(ck)
    return ck


@st.cache_data(max_entries=16, show_spinner="Embedding the instructions ...")
def _benchmark_gates(path: str, stamp: float) -> gates.GateTable:
    ck = _gate_checkpoint(Path(path))
    return gates.benchmark_gates(ck, gates.load_encoder(ck.cfg.model.sentence_encoder))


def benchmark_gates(folder: Path) -> gates.GateTable:
    """Gate weights of every class instruction of the checkpoint's benchmark.
    Raises gates.GateUnavailableError for variants without a gate."""
    return _benchmark_gates(str(folder), checkpoints.stamp(folder))


@st.cache_data(max_entries=256, show_spinner=False)
def _difference(path: str, stamp: float, text_a: str, text_b: str,
                names: tuple[str, str]) -> gates.GateDiff:
    ck = _gate_checkpoint(Path(path))
    return gates.gate_difference(ck, text_a, text_b,
                                 gates.load_encoder(ck.cfg.model.sentence_encoder), names)


def gate_difference(folder: Path, text_a: str, text_b: str,
                    names: tuple[str, str] = ("text A", "text B")) -> gates.GateDiff:
    """Gate weights of two texts (e.g. an instruction and its edit); `names` say which text a
    note is about. Raises gates.InstructionError for an empty text."""
    return _difference(str(folder), checkpoints.stamp(folder), text_a, text_b, names)


# Figures are built once and shared, not copied (st.cache_resource): building one costs 15-20 ms,
# a third of an edit's rerun. Nothing downstream changes them (with_cursor copies).
@st.cache_resource(max_entries=16, show_spinner=False)
def _heatmap(path: str, stamp: float) -> go.Figure:
    table = _benchmark_gates(path, stamp)
    return figures.gate_heatmap_figure(table, held_out_classes(Path(path), table.labels))


def held_out_classes(folder: Path, labels: list[str]) -> set[str]:
    """The classes among `labels` that training never saw: in the test split, not in train."""
    classes = task_classes(folder)
    return {c for c in labels if c in classes["test"] and c not in classes["train"]}


def gate_heatmap(folder: Path) -> go.Figure:
    """Heatmap of the benchmark's gate table (see benchmark_gates), held-out classes marked."""
    return _heatmap(str(folder), checkpoints.stamp(folder))


@st.cache_resource(max_entries=256, show_spinner=False)
def _difference_figure(path: str, stamp: float, text_a: str, text_b: str) -> go.Figure:
    return figures.gate_difference_figure(_difference(path, stamp, text_a, text_b,
                                                      ("text A", "text B")))


def gate_difference_figure(folder: Path, text_a: str, text_b: str) -> go.Figure:
    """Bars of the gate weights of two texts and their difference."""
    return _difference_figure(str(folder), checkpoints.stamp(folder), text_a, text_b)


def counterfactual(folder: Path, task: str, instruction: str, goals: int,
                   progress: Progress | None = None) -> gates.Counterfactual:
    """The task's goals run with their own and with `instruction` (not cached: a button runs it)."""
    ck = session.load(folder)
    gates.require_gate(ck)
    return gates.counterfactual(ck, task, instruction, goals=goals, progress=progress,
                                encoder=gates.load_encoder(ck.cfg.model.sentence_encoder))


# ------------------------------------------------------------------------------ replay


@st.cache_resource(max_entries=8, show_spinner=False)
def _recording(file: str, mtime: float) -> Recording | None:
    from cfohlr.analysis.replay import load_recording

    try:
        return load_recording(file)
    except (ValueError, OSError, KeyError):  # torn or from an older format: record again
        Path(file).unlink(missing_ok=True)
        return None


def recording(file: Path) -> Recording | None:
    """The recording cached in `file` (loaded once per file and write), None when there is none.
    Shared, not copied: do not change it."""
    try:
        mtime = file.stat().st_mtime
    except OSError:
        return None
    return _recording(str(file), mtime)


# Shared, not copied (with_cursor copies): st.cache_data would unpickle a copy at every rerun.
@st.cache_resource(max_entries=8, show_spinner=False)
def _replay_figures(files: tuple[str, ...], mtimes: tuple[float, ...]
                    ) -> tuple[go.Figure, go.Figure | None]:
    from cfohlr.analysis import replay_figures
    from cfohlr.analysis.replay import load_recording

    recs = [load_recording(f) for f in files]
    other = recs[1] if len(recs) > 1 else None
    return (replay_figures.replay_figure(recs[0], other),
            replay_figures.gate_figure(recs[0], other))


def replay_figure(files: list[Path]) -> go.Figure:
    """Reward, success and z_t along a recording, and its counterfactual's (files[1]) dotted."""
    return _replay_figures(tuple(str(f) for f in files), tuple(_mtime(f) for f in files))[0]


def gate_figure(files: list[Path]) -> go.Figure | None:
    """Gate weights of a recording, beside its counterfactual's; None without a gate."""
    return _replay_figures(tuple(str(f) for f in files), tuple(_mtime(f) for f in files))[1]


def with_cursor(fig: go.Figure, frame: int) -> go.Figure:
    """The episode figure with a vertical line at the frame being shown."""
    out = go.Figure(fig)
    out.add_vline(x=frame, line={"color": "crimson", "width": 2})
    return out


def recording_summary(rec: Recording) -> dict[str, Any]:
    """Per rollout: success and return."""
    return {f"rollout {k + 1}": {"success": float(s), "return": float(r)}
            for k, (s, r) in enumerate(zip(rec.rollout_success(), rec.rollout_return()))}


# ------------------------------------------------------------------------------ evaluation


@st.cache_data(max_entries=64, show_spinner=False)
def _reports(paths: tuple[str, ...], files: tuple[str, ...], stamps: tuple[float, ...]
             ) -> list[evaluation.Evaluated]:
    return evaluation.read_reports([Path(p) for p in paths],
                                   [Path(f) if f else None for f in files])


def _mtime(file: Path) -> float:
    try:
        return file.stat().st_mtime
    except OSError:
        return 0.0


def reports(folders: list[Path], files: list[Path | None] | None = None
            ) -> list[evaluation.Evaluated]:
    """Each checkpoint's evaluation: files[i], else its eval.json (re-read when rewritten)."""
    files = files if files is not None else [None] * len(folders)
    actual = [f if f is not None else Path(d) / "eval.json" for d, f in zip(folders, files)]
    return _reports(tuple(str(f) for f in folders), tuple(str(f) if f else "" for f in files),
                    tuple(_mtime(f) for f in actual))


@st.cache_data(max_entries=256, show_spinner=False)
def _describe(file: str, mtime: float) -> str:
    from cfohlr.evaluate import EvaluationError, read_eval

    try:
        return checkpoints.describe_evaluation(read_eval(file))
    except EvaluationError as e:
        return f"unreadable ({e})"


def describe_evaluation(file: Path) -> str:
    """checkpoints.describe_evaluation of an evaluation file (cached by its mtime)."""
    return _describe(str(file), _mtime(file))


def fmt_score(v: float | None) -> str:
    """A silhouette score for display."""
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:+.3f}"


def success_pct(values: list[float] | np.ndarray) -> str:
    return " / ".join(f"{100 * float(v):.0f}%" for v in values)


# ------------------------------------------------------------------------------ tasks


def task_classes(folder: Path) -> dict[str, dict[str, tuple[int, str]]]:
    """Per split, each class's number of instances and its instruction."""
    from cfohlr.tasks import load_benchmark
    from workbench.replay_player import classes_by_split

    return classes_by_split(load_benchmark(session.describe(folder).cfg.env))


def counterfactual_rows(cf: gates.Counterfactual) -> dict[str, dict[str, str]]:
    """Success and return per rollout, own vs edited instruction, for a table."""
    rows = {}
    for i, name in enumerate(("own instruction", "edited instruction")):
        succ, ret = cf.success[i].mean(0), cf.returns[i].mean(0)
        row = {f"success r{k + 1}": f"{100 * v:.0f}%" for k, v in enumerate(succ)}
        row["success max"] = f"{100 * cf.success[i].max(-1).mean():.0f}%"
        row |= {f"return r{k + 1}": f"{v:.1f}" for k, v in enumerate(ret)}
        rows[name] = row
    return rows
