"""Finding checkpoints for the picker and describing them on a card (no Streamlit here).

Where the picker looks: $CFOHLR_CHECKPOINT_ROOTS (folders separated by os.pathsep), else the
shipped `checkpoints/` and the trained `runs/` of the repository. New runs go to $CFOHLR_RUNS_DIR,
else `runs/` of the repository. The picker opens on the shipped checkpoint (under a root named
`checkpoints`) with the best test rollout-2 success in its eval.json, else on the newest. A
checkpoint given the goal (the oracle's observation, Million's instruction) is never the default:
its success does not measure task inference, so it is not comparable with the others; nor is a
research-lever run under `checkpoints/experiments/` (listed as its own group).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

from cfohlr import checkpoint as ckpt_io
from cfohlr.evaluate import describe_evaluation as _describe


def describe_evaluation(report: dict[str, Any]) -> str:
    """cfohlr.evaluate.describe_evaluation with the evaluation seeds named: two runs that
    differ only in their seeds ("x 1 seed" each) read apart ("seed 0", "seed 1")."""
    seeds = report.get("settings", {}).get("seeds") or []
    named = (f"; seed{'' if len(seeds) == 1 else 's'} {', '.join(map(str, seeds))}"
             if seeds else "")
    return _describe(report) + named


ROOTS_ENV = "CFOHLR_CHECKPOINT_ROOTS"
RUNS_ENV = "CFOHLR_RUNS_DIR"
EXPERIMENTS = "experiments"
"""A shipped root's subfolder of research-lever runs: listed as their own group."""
_PACKAGE_PARENT = Path(__file__).resolve().parent.parent
# A source checkout (editable install) keeps checkpoints/ and runs/ beside the package; an
# installed copy has neither, so the current directory stands in for the repository.
REPO = _PACKAGE_PARENT if (_PACKAGE_PARENT / "pyproject.toml").exists() else Path.cwd()


def checkpoint_roots() -> tuple[Path, ...]:
    """The folders searched for checkpoints, in the order the picker lists them."""
    env = os.environ.get(ROOTS_ENV, "").strip()
    if env:
        return tuple(Path(p).expanduser() for p in env.split(os.pathsep) if p.strip())
    return (REPO / "checkpoints", runs_dir())


def runs_dir() -> Path:
    """Where the training page writes new runs."""
    env = os.environ.get(RUNS_ENV, "").strip()
    return Path(env).expanduser() if env else REPO / "runs"


def find_checkpoints(roots: tuple[Path, ...] | None = None) -> list[Path]:
    """Checkpoint folders (those holding meta.json) under the roots, newest first.

    Hidden folders (a save in progress, `.checkpoint.tmp`) and a checkpoint's own cache are skipped.
    """
    found: dict[Path, float] = {}
    for root in roots if roots is not None else checkpoint_roots():
        if not root.is_dir():
            continue
        for meta in root.glob("**/meta.json"):
            rel = meta.parent.relative_to(root).parts
            if any(part.startswith(".") for part in rel):
                continue
            try:
                found[meta.parent.resolve()] = meta.stat().st_mtime
            except OSError:  # replaced by a save between glob and stat
                continue
    return sorted(found, key=found.__getitem__, reverse=True)


def best_by_score(scores: dict[Path, float | None]) -> Path | None:
    """The path with the highest score, the first by name among a tie (file times say nothing
    in a fresh clone); None when no path has a score (the caller keeps its usual default)."""
    scored = {p: v for p, v in scores.items() if v is not None and v == v}  # drop None and NaN
    if not scored:
        return None
    top = max(scored.values())
    return min((p for p, v in scored.items() if v == top), key=lambda p: p.name)


def r2_test_success(path: Path) -> float | None:
    """Mean test success of rollout 2 (fraction) in a checkpoint's eval.json; None without an
    eval.json, a test split or a second rollout, or when eval.json is older than the weights."""
    from cfohlr.evaluate import EvaluationError, is_stale, read_eval

    folder = ckpt_io.resolve(path)
    if not (folder / "eval.json").exists():
        return None
    try:
        report = read_eval(folder)
        meta = ckpt_io.read_meta(folder)
    except (EvaluationError, ckpt_io.CheckpointError):
        return None
    success = report["splits"].get("test", {}).get("mean", {}).get("success", [])
    if len(success) < 2 or is_stale(report, meta):
        return None
    return float(success[1])


def is_goal_given(path: Path) -> bool:
    """True when the checkpoint's agent was given the hidden goal: the oracle (the goal in the
    observation) or Million's setting (the goal in its instruction)."""
    return _goal_given(ckpt_io.resolve(path), stamp(path))


@lru_cache(maxsize=1024)
def _goal_given(folder: Path, stamp: float) -> bool:
    # Cached by the save (as _benchmark): the picker asks for every checkpoint on every run,
    # and a config read (parsed into a Config) costs a few ms.
    from cfohlr.config_migration import ConfigFileError, read_config

    try:
        return read_config(folder).goal_given
    except (OSError, ConfigFileError):
        return False


def shipped_roots(roots: tuple[Path, ...] | None = None) -> tuple[Path, ...]:
    """The roots holding shipped checkpoints: those named `checkpoints` (the repository's
    checkpoints/ by default)."""
    return tuple(r for r in (roots if roots is not None else checkpoint_roots()) if r.name == "checkpoints")


def default_checkpoint(found: list[Path], roots: tuple[Path, ...] | None = None) -> Path | None:
    """The checkpoint the picker opens on: among `found` those under a shipped root, the one with
    the highest test rollout-2 success in its eval.json (the first by name among a tie); None
    (keep the newest-first default) when none has one. Goal-given checkpoints (is_goal_given) and those under
    checkpoints/experiments/ are left out."""
    shipped = [r.resolve() for r in shipped_roots(roots) if r.is_dir()]
    candidates = [p for p in found if any(p.resolve().is_relative_to(r) for r in shipped)
                  and not any(p.resolve().is_relative_to(r / EXPERIMENTS) for r in shipped)
                  and not is_goal_given(p)]
    return best_by_score({p: r2_test_success(p) for p in candidates})


def stamp(path: str | Path) -> float:
    """meta.json's mtime: changes at every save, so it keys caches of a checkpoint."""
    try:
        return (ckpt_io.resolve(path) / "meta.json").stat().st_mtime
    except OSError:
        return 0.0


def _under_root(path: Path, roots: tuple[Path, ...] | None) -> tuple[Path, tuple[str, ...]] | None:
    """(the root holding path, the folder names below it, a run's trailing "checkpoint"
    dropped), or None when no root holds it."""
    for root in roots if roots is not None else checkpoint_roots():
        try:
            rel = path.relative_to(root.resolve())
        except ValueError:
            continue
        return root, rel.parts[:-1] if rel.parts and rel.parts[-1] == "checkpoint" else rel.parts
    return None


def label(path: Path, roots: tuple[Path, ...] | None = None) -> str:
    """A short name for the picker: the path relative to its root (runs/NAME for a run)."""
    found = _under_root(path, roots)
    if found is None:
        return str(path)
    root, parts = found
    return f"{root.name}/{'/'.join(parts)}" if parts else root.name


@dataclass(frozen=True)
class Entry:
    """A checkpoint as the picker lists it: its group and its name within the group."""

    path: Path
    group: str
    """The benchmark ("ML10", "ML1 reach-v3", "smoke"; "... (goal given)" for an agent given
    the hidden goal), or "experiments" for checkpoints/experiments/*."""
    name: str
    """The full name: the folder under its root (runs keep their runs/ prefix)."""

    @property
    def title(self) -> str:
        return f"{self.group} · {self.name}"


@lru_cache(maxsize=512)
def _benchmark(path: Path, stamp: float) -> str:
    import json

    try:
        meta = ckpt_io.read_meta(path)
    except ckpt_io.CheckpointError:
        return "?"
    bench = str(meta.get("benchmark", "?"))
    given = " (goal given)" if is_goal_given(path) else ""
    if bench.lower() == "ml1":
        try:
            env = json.loads((path / "config.json").read_text()).get("env", {})
            return f"ML1 {env.get('ml1_class', '')}".strip() + given
        except (OSError, ValueError, AttributeError):
            return "ML1" + given
    return (bench.upper() if bench.lower().startswith("ml") else bench) + given


def entry(path: Path, roots: tuple[Path, ...] | None = None) -> Entry:
    """The picker's group and name of a checkpoint folder."""
    group = _benchmark(path, stamp(path))
    name = label(path, roots)
    found = _under_root(path, roots)
    if found is not None:
        root, parts = found
        if root in shipped_roots(roots) and parts:
            if parts[0] == EXPERIMENTS and len(parts) > 1:
                group, parts = EXPERIMENTS, parts[1:]
            name = "/".join(parts)
    return Entry(path, group, name)


def entries(found: list[Path], roots: tuple[Path, ...] | None = None) -> list[Entry]:
    """The checkpoints grouped (benchmarks by name, then experiments) and sorted by name."""
    out = [entry(p, roots) for p in found]
    return sorted(out, key=lambda e: (e.group == EXPERIMENTS, e.group.lower(), e.name.lower()))


@dataclass
class Card:
    """What the sidebar shows about a checkpoint."""

    path: Path
    variant: str
    benchmark: str
    env_steps: int
    wall_time_s: float
    seed: Any
    evaluation: dict[str, Any] | None = None
    """Per split: mean success of rollout 1, 2, ... and max (fractions), from eval.json."""
    notes: list[str] = field(default_factory=list)
    evaluated_on: str | None = None
    """What eval.json's numbers come from (describe_evaluation)."""

    def rows(self) -> list[tuple[str, str]]:
        """(field, value) pairs for display."""
        hours = self.wall_time_s / 3600
        wall = f"{hours:.2f} h" if hours >= 1 else f"{self.wall_time_s / 60:.1f} min"
        out = [("variant", self.variant), ("benchmark", self.benchmark),
               ("env steps", f"{self.env_steps:,}"), ("wall time", wall), ("seed", str(self.seed))]
        if self.evaluation is None:
            out.append(("evaluation", "none yet (Evaluation page)"))
        for split, score in (self.evaluation or {}).items():
            rolls = " / ".join(f"{100 * v:.0f}" for v in score["success"])
            out.append((f"{split} success %", f"{rolls} (max {100 * score['success_max']:.0f})"))
        if self.evaluated_on:
            out.append(("evaluated", f"eval.json: {self.evaluated_on}"))
        return out


SPLIT_NAMES = {"test": "held-out (test) tasks", "train": "training tasks"}


def outcome(evaluation: dict[str, Any] | None) -> str | None:
    """What the evaluation's numbers say, in words: per split (held-out first) the success of
    rollout 1 and of the last rollout, and whether the later rollout does better (the agent
    adapts to the task from what it saw) or not. None without an evaluation."""
    if not evaluation:
        return None
    parts = []
    for split in sorted(evaluation, key=lambda s: (s != "test", s)):
        rolls = [100 * float(v) for v in evaluation[split]["success"]]
        where = SPLIT_NAMES.get(split, f"{split} tasks")
        if len(rolls) < 2:
            parts.append(f"On {where} it succeeds in {rolls[0]:.1f}% of episodes.")
            continue
        first, last, n = rolls[0], rolls[-1], len(rolls)
        # Compared at the precision shown, so the words never contradict the numbers.
        gain = round(last, 1) - round(first, 1)
        verdict = (f"rollout {n} beats rollout 1 by {gain:.1f} points: the agent adapts"
                   if gain > 0 else
                   f"rollout {n} does {-gain:.1f} points worse than rollout 1: no adaptation"
                   if gain < 0 else f"rollout {n} does no better than rollout 1: no adaptation")
        parts.append(f"On {where}, rollout 1 succeeds in {first:.1f}% of episodes and rollout "
                     f"{n} in {last:.1f}%; {verdict}.")
    return " ".join(parts)


def card(path: str | Path) -> Card:
    """The card of a checkpoint; raises CheckpointError for a folder that is not one."""
    from cfohlr.evaluate import EvaluationError, is_stale, read_eval

    folder = ckpt_io.resolve(path)
    meta = ckpt_io.read_meta(folder)
    out = Card(folder, str(meta.get("variant", "?")), str(meta.get("benchmark", "?")),
               int(meta.get("env_steps", 0)), float(meta.get("wall_time_s", 0.0)),
               meta.get("seed", "?"))
    if is_goal_given(folder):
        out.notes.append("This agent was given the hidden goal (the oracle's observation or "
                         "Million's instruction): its success does not measure task inference "
                         "and is not ranked with goal-hidden checkpoints.")
    if (folder / "eval.json").exists():
        try:
            report = read_eval(folder)
        except EvaluationError as e:
            out.notes.append(str(e))
        else:
            out.evaluation = {s: b["mean"] for s, b in report["splits"].items()}
            out.evaluated_on = describe_evaluation(report)
            if is_stale(report, meta):
                out.notes.append(f"eval.json is from {report['checkpoint']['env_steps']:,} env "
                                 "steps, older than these weights: re-run the evaluation")
    return out
