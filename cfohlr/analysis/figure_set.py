"""The paper's figure set of one checkpoint (`cfohlr export-figures`): gathers the data
(progress.csv, eval.json, gates, latents, one recorded episode) and builds the figures with
cfohlr.analysis.figures; `write_figure_set` writes them with cfohlr.analysis.export."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import plotly.graph_objects as go

from cfohlr import checkpoint as ckpt_io
from cfohlr.analysis import figures, gates, replay
from cfohlr.analysis import latents as lat_mod
from cfohlr.analysis.export import FORMATS, ExportReport, export_figures
from cfohlr.analysis.progress import read_progress
from cfohlr.evaluate import EvaluationError, is_stale, read_eval
from cfohlr.tasks import load_benchmark

LATENT_SCORES_FILE = "latent_scores.json"
INDEX_FILE = "index.json"


@dataclass
class FigureSet:
    """The figures of one checkpoint, by file stem, and what was left out."""

    checkpoint: Path
    """The checkpoint folder the figures describe."""
    figures: dict[str, go.Figure] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    """Parts skipped (missing inputs) and stale inputs, one sentence each."""
    latent_scores: dict[str, Any] | None = None
    """SeparationScores.to_dict() of the latents drawn, when they were collected."""


def collect_figure_set(checkpoint: str | Path, *, latents: bool = True, latent_goals: int = 3,
                       latent_split: str = "train", method: str = "tsne",
                       horizon: int | None = None, episode_task: str | None = None) -> FigureSet:
    """Learning curves (progress.csv), success per task (eval.json), expert gates per
    instruction (gated variants), latents by category and by instance (collected and cached;
    unless latents=False) and one recorded episode (episode_task, default the first test task)
    of a checkpoint or run folder. Parts whose inputs are missing are skipped with a note.
    horizon: steps per rollout of the collected episodes (default the checkpoint's)."""
    ck = ckpt_io.load(checkpoint, device="cpu")
    out = FigureSet(ck.path)
    run_folder = Path(checkpoint)
    try:
        progress = read_progress(run_folder if (run_folder / "progress.csv").exists() else ck.path)
        out.figures["learning_curves"] = figures.learning_curves_figure({ck.cfg.variant: progress})
    except (FileNotFoundError, ValueError) as e:
        out.notes.append(f"learning curves skipped: {e}")
    try:
        report = read_eval(ck.path)
        if is_stale(report, ck.meta):
            out.notes.append(f"eval.json is from {report['checkpoint']['env_steps']} env steps, the "
                             f"checkpoint has {ck.meta.get('env_steps')}: re-run cfohlr evaluate")
        for split in report["splits"]:
            out.figures[f"success_{split}"] = figures.eval_figure(report, split)
    except EvaluationError as e:
        out.notes.append(f"success figure skipped: {e}")
    try:
        out.figures["gates"] = figures.gate_heatmap_figure(gates.benchmark_gates(ck))
    except gates.GateUnavailableError as e:
        out.notes.append(f"gate figure skipped: {e}")
    if latents:
        ls = lat_mod.collect_latents(ck, split=latent_split, goals=latent_goals, horizon=horizon)
        out.figures["latents_holistic"] = figures.latent_holistic_figure(ls, method)
        out.figures["latents_local"] = figures.latent_local_figure(ls, ls.categories[0], method)
        out.latent_scores = lat_mod.latent_scores(ls).to_dict()
    task = episode_task or f"test:{load_benchmark(ck.cfg.env).test_tasks[0].task_id}"
    rec = replay.record_episode(ck, task, horizon=horizon)
    out.figures["episode"] = figures.episode_figure(rec)
    out.figures["trajectory"] = figures.trajectory_figure(rec)
    return out


def write_figure_set(fset: FigureSet, out: str | Path, formats: Sequence[str] = FORMATS,
                     html: bool = False) -> ExportReport:
    """Write a figure set into folder `out`: every figure (export_figures: the formats, or
    HTML without a browser), latent_scores.json when latents were drawn, and index.json
    listing the figures, the files and the notes."""
    out = Path(out)
    if fset.latent_scores is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / LATENT_SCORES_FILE).write_text(json.dumps(fset.latent_scores, indent=1))
    result = export_figures(fset.figures, out, formats, html=html)
    result.notes = fset.notes + result.notes
    index = {"checkpoint": str(fset.checkpoint), "figures": sorted(fset.figures),
             "files": [str(p) for p in result.written + result.html],
             "browser": result.browser, "reason": result.reason, "notes": result.notes}
    (out / INDEX_FILE).write_text(json.dumps(index, indent=1))
    return result
