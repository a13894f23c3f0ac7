"""The eval.json side: eval.json / evals/*.json files, their schema (cfohlr.evaluate's
docstring), read, write, merge, name, describe. Imports no torch and no Meta-World: readers such
as the workbench's first page use it; running an evaluation (cfohlr.evaluate.run) imports them."""

from __future__ import annotations

import copy
import json
import os
import time
from pathlib import Path
from typing import Any

from cfohlr import checkpoint as ckpt_io

SCHEMA = "cfohlr-eval"
SCHEMA_VERSION = 1
EVAL_FILE = "eval.json"
EVALS_DIR = "evals"
"""Beside a checkpoint (or its run folder): every evaluation run, one file each."""


class EvaluationError(ValueError):
    """Bad evaluation request or unreadable eval.json; one line saying what and how to fix."""


def validate_eval(report: dict[str, Any]) -> dict[str, Any]:
    """Check an eval dict's schema and structure; returns it, raises EvaluationError."""
    if not isinstance(report, dict) or report.get("schema") != SCHEMA:
        raise EvaluationError(f"not a CFOHLR eval file (schema {report.get('schema')!r}, "
                              f"expected {SCHEMA!r})" if isinstance(report, dict)
                              else "an eval file must hold a JSON object")
    version = report.get("schema_version")
    if not isinstance(version, int) or version > SCHEMA_VERSION:
        raise EvaluationError(f"eval schema version {version!r} is newer than this cfohlr reads "
                              f"({SCHEMA_VERSION}): upgrade cfohlr or re-run cfohlr evaluate")
    for key in ("checkpoint", "settings", "splits", "episodes", "timing", "notes"):
        if key not in report:
            raise EvaluationError(f"eval file lacks {key!r}; re-run cfohlr evaluate")
    n_roll = report["settings"]["n_roll"]
    blocks = [report["splits"], *(a["splits"] for a in report.get("instructions", {}).values())]
    for s, block in ((s, b) for splits in blocks for s, b in splits.items()):
        for c, score in {**block["classes"], "(mean)": block["mean"]}.items():
            for key in ("success", "return"):
                if len(score[key]) != n_roll:
                    raise EvaluationError(f"eval file: {s}/{c}/{key} has {len(score[key])} "
                                          f"rollouts, settings say {n_roll}")
    return report


def write_eval(path: str | Path, report: dict[str, Any]) -> Path:
    """Write an eval dict as JSON atomically (temp file, then rename)."""
    path = Path(path)
    validate_eval(report)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(report, indent=1))
    os.replace(tmp, path)
    return path


MERGE_KEYS = ("goals", "seeds", "deterministic", "horizon", "n_roll", "classes")
"""Settings two evaluations must share for their splits to sit in one eval.json."""


def merge_evaluations(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    """`base` with `extra`'s splits added (a split in both takes `extra`'s numbers), for one
    eval.json that covers train and test from separate runs. Both must be of the same weights
    (env_steps) and share MERGE_KEYS; raises EvaluationError naming what differs."""
    if base["checkpoint"].get("env_steps") != extra["checkpoint"].get("env_steps"):
        raise EvaluationError(
            f"cannot merge evaluations of different weights (env steps "
            f"{base['checkpoint'].get('env_steps')} vs {extra['checkpoint'].get('env_steps')}): "
            "evaluate every split again with --out eval.json")
    differ = [k for k in MERGE_KEYS if base["settings"].get(k) != extra["settings"].get(k)]
    if differ:
        raise EvaluationError(
            "cannot merge evaluations with different " + ", ".join(differ) + " ("
            + "; ".join(f"{k} {base['settings'].get(k)!r} vs {extra['settings'].get(k)!r}"
                        for k in differ) + "): evaluate with the eval.json's settings")
    merged = copy.deepcopy(base)
    new = extra["settings"]["splits"]
    order = [s for s in ("train", "test") if s in base["settings"]["splits"] or s in new]
    merged["settings"]["splits"] = order
    for key in ("splits", "episodes"):
        both = merged[key] | copy.deepcopy(extra[key])  # extra's numbers for a split in both
        merged[key] = {s: both[s] for s in order}
    modes = set(base.get("instructions", {})) | set(extra.get("instructions", {}))
    if modes:
        merged["instructions"] = {}
        for mode in sorted(modes):
            old = base.get("instructions", {}).get(mode, {})
            add = extra.get("instructions", {}).get(mode, {})
            merged["instructions"][mode] = {
                "description": add.get("description", old.get("description", ""))}
            for key in ("splits", "episodes"):
                kept = {s: b for s, b in old.get(key, {}).items() if s not in new}
                if kept or key in add or key == "splits":
                    merged["instructions"][mode][key] = kept | copy.deepcopy(add.get(key, {}))
    for key in ("wall_time_s", "env_steps"):
        merged["timing"][key] = base["timing"][key] + extra["timing"][key]
    merged["timing"]["steps_per_s"] = merged["timing"]["env_steps"] / max(
        merged["timing"]["wall_time_s"], 1e-9)
    merged["notes"] = [*base["notes"], *extra["notes"],
                       f"{'+'.join(new)} added on {extra['created_at'][:10]} by "
                       f"{extra['settings'].get('command', '?')}"]
    merged["created_at"] = extra["created_at"]
    return validate_eval(merged)


def read_eval(path: str | Path) -> dict[str, Any]:
    """Read and validate eval.json (a file, or a checkpoint / run folder holding one)."""
    path = Path(path)
    if path.is_dir():
        path = ckpt_io.resolve(path) / EVAL_FILE
    try:
        report = json.loads(path.read_text())
    except FileNotFoundError:
        raise EvaluationError(f"no {path}: run `cfohlr evaluate {path.parent}` first") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise EvaluationError(f"{path} is unreadable ({type(e).__name__}: {e})") from None
    return validate_eval(report)


def run_folder(path: str | Path) -> Path:
    """The run folder of runs/NAME/checkpoint (its live progress.csv beside it), else the path."""
    path = Path(path)
    if path.name == "checkpoint" and (path.parent / "progress.csv").exists():
        return path.parent
    return path


def evals_dir(folder: str | Path) -> Path:
    """Where a checkpoint's evaluation runs are kept: RUN/evals/ for runs/NAME/checkpoint (a
    trainer's next save replaces the checkpoint folder), else CHECKPOINT/evals/."""
    return run_folder(folder) / EVALS_DIR


def evaluation_name(report: dict[str, Any], stamp: str | None = None) -> str:
    """The file name (no .json) of a run: "test+train-50g-1s-mean-20261216-103000"."""
    s = report["settings"]
    policy = "mean" if s.get("deterministic", True) else "sampled"
    stamp = stamp or time.strftime("%Y%m%d-%H%M%S")
    return f"{'+'.join(s['splits'])}-{s['goals']}g-{len(s['seeds'])}s-{policy}-{stamp}"


def store_evaluation(folder: str | Path, report: dict[str, Any]) -> Path:
    """Write an evaluation run as its own file evals/<evaluation_name>.json and return it. The
    checkpoint's eval.json (a shipped evaluation, or an earlier run's) is never replaced; a
    checkpoint without one gets this run as its eval.json too, so its card has scores."""
    out = evals_dir(folder)
    out.mkdir(parents=True, exist_ok=True)
    name = evaluation_name(report)
    file = out / f"{name}.json"
    n = 1
    while file.exists():  # two runs within a second
        n += 1
        file = out / f"{name}-{n}.json"
    write_eval(file, report)
    own = ckpt_io.resolve(folder) / EVAL_FILE
    if not own.exists():
        write_eval(own, report)
    return file


def evaluation_files(folder: str | Path) -> list[Path]:
    """A checkpoint's evaluations: its eval.json first (the default), then its runs in evals/,
    newest first."""
    own = ckpt_io.resolve(folder) / EVAL_FILE
    where = evals_dir(folder)
    runs = sorted(where.glob("*.json"), key=lambda f: f.stat().st_mtime,
                  reverse=True) if where.is_dir() else []
    return ([own] if own.exists() else []) + runs


def episode_count(report: dict[str, Any]) -> int:
    """Meta-episodes behind the report's own-instruction numbers (all splits and seeds)."""
    return sum(len(block.get("task_id", [])) for block in report.get("episodes", {}).values())


def describe_evaluation(report: dict[str, Any]) -> str:
    """Which evaluation numbers come from: "test+train, 50 goals per class x 1 seed, mean
    action, 250 episodes"."""
    s = report.get("settings", {})
    seeds = len(s.get("seeds", []))
    episodes = episode_count(report)
    goals = s.get("goals")
    return (f"{'+'.join(s.get('splits', []))}, {goals} goal{'' if goals == 1 else 's'} per "
            f"class x {seeds} seed{'' if seeds == 1 else 's'}, {s.get('policy', '?')}"
            + (f", {episodes:,} episode{'' if episodes == 1 else 's'}" if episodes else ""))


def is_stale(report: dict[str, Any], meta: dict[str, Any]) -> bool:
    """True when eval.json belongs to an earlier save of the checkpoint (checkpoint.save carries
    eval.json over to later saves)."""
    return report["checkpoint"].get("env_steps") != meta.get("env_steps")
