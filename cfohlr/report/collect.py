"""Finding and reading shipped checkpoints under a root, and grouping them into the seeds of a
variant: what the report is made from."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cfohlr import checkpoint as ckpt_io
from cfohlr import stats
from cfohlr.analysis.progress import read_progress
from cfohlr.config_migration import ConfigFileError, upgrade_config
from cfohlr.evaluate import EVAL_FILE, EvaluationError, aggregate, is_stale, read_eval
from cfohlr.ship import CARD_FILE, LATENT_FILE, benchmark_label

VARIANT_ORDER = ("cfohlr", "no_c2f", "no_hlc", "gmvae", "sdvt", "ldm", "million", "varibad")
BENCHMARK_ORDER = ("ml10", "ml45", "ml1", "smoke")
EXPERIMENTS_DIR = "experiments"
"""Subfolder of the root whose checkpoints are experiments (research levers), reported apart."""


class ReportError(RuntimeError):
    """A report that cannot be made; the message is one line saying what and how to fix."""


@dataclass
class Shipped:
    """One shipped checkpoint folder, as read from disk."""

    name: str
    """Folder path relative to the scanned root (posix)."""
    path: Path
    meta: dict[str, Any]
    env: dict[str, Any]
    """config.json's env block."""
    report: dict[str, Any]
    """eval.json."""
    latents: dict[str, Any] | None
    """latent_scores.json, if present."""
    progress: dict[str, np.ndarray] | None
    """progress.csv columns (rows,), if present."""
    has_card: bool
    config: dict[str, Any] = field(default_factory=dict)
    """config.json, whole (its sections as dicts)."""

    @property
    def variant(self) -> str:
        return str(self.meta.get("variant", "?"))

    @property
    def benchmark(self) -> str:
        """"ml10", or "ml1 (push-v3)" for the one-class benchmarks (ship.benchmark_label)."""
        return benchmark_label(self.config, self.meta)

    @property
    def stale(self) -> bool:
        return is_stale(self.report, self.meta)

    @property
    def experiment(self) -> bool:
        """Whether the folder is under ROOT/experiments/."""
        parts = Path(self.name).parts
        return len(parts) > 1 and parts[0] == EXPERIMENTS_DIR


@dataclass
class Group:
    """The checkpoints of one (benchmark, variant): the seeds of a variant."""

    benchmark: str
    variant: str
    members: list[Shipped]
    summary: dict[str, Any] = field(repr=False)
    """cfohlr.evaluate.aggregate of the members' eval.json."""
    experiment: bool = False
    """Members under ROOT/experiments/ (never pooled with the others)."""

    @property
    def seeds(self) -> list[Any]:
        return [m.meta.get("seed") for m in self.members]

    @property
    def env_steps(self) -> list[int]:
        return [int(m.meta.get("env_steps", 0)) for m in self.members]

    def interval(self, split: str, rollout: int | str) -> stats.Interval | None:
        """Mean success over seeds with its 95% t-interval (fractions); rollout 1-based or "max".
        None when the split was not evaluated."""
        block = self.summary["splits"].get(split)
        if block is None:
            return None
        entry = block["mean"]["success_max" if rollout == "max" else "success"]
        if rollout != "max":
            entry = entry[int(rollout) - 1]
        return stats.t_interval(entry["values"])

    def latent_interval(self, key: str) -> stats.Interval | None:
        """Mean over seeds of latent_scores.json's score `key` ("category", "instance_mean")
        with its t-interval; None when a member lacks it."""
        vals = []
        for m in self.members:
            v = None if m.latents is None else m.latents.get("scores", {}).get(key)
            if v is None:
                return None
            vals.append(float(v))
        return stats.t_interval(vals) if vals else None


def _read_json(file: Path) -> dict[str, Any]:
    try:
        data = json.loads(file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ReportError(f"{file} is unreadable ({type(e).__name__}: {e})") from None
    if not isinstance(data, dict):
        raise ReportError(f"{file} does not hold a JSON object")
    return data


def _read_shipped(folder: Path, name: str) -> Shipped | str:
    """The shipped checkpoint in folder, or why it is left out (one line)."""
    try:
        meta = ckpt_io.read_meta(folder)
    except ckpt_io.CheckpointError as e:
        return str(e).replace(str(folder), name)
    if not (folder / EVAL_FILE).exists():
        return "no eval.json (ship it with `cfohlr ship`)"
    try:
        report = read_eval(folder / EVAL_FILE)
    except EvaluationError as e:
        return str(e).replace(str(folder), name)
    try:
        config = upgrade_config(_read_json(folder / "config.json"))
    except ConfigFileError as e:
        return str(e).replace(str(folder), name)
    env = config.get("env", {})
    latents = _read_json(folder / LATENT_FILE) if (folder / LATENT_FILE).exists() else None
    try:
        progress = read_progress(folder / "progress.csv")
    except (FileNotFoundError, ValueError):
        progress = None
    return Shipped(name, folder, meta, env, report, latents, progress,
                   (folder / CARD_FILE).exists(), config)


def scan(root: str | Path) -> tuple[list[Shipped], list[tuple[str, str]]]:
    """The shipped checkpoints under root (folders holding meta.json, at any depth, so
    ROOT/experiments/NAME too; hidden folders and caches skipped), sorted by name, and the
    folders left out with the reason (no eval.json, ...)."""
    root = Path(root)
    if not root.is_dir():
        raise ReportError(f"no folder {root}: ship checkpoints into it with "
                          f"`cfohlr ship RUN --out {root}/NAME`")
    found: list[Shipped] = []
    skipped: list[tuple[str, str]] = []
    metas = sorted(root.rglob("meta.json"), key=lambda p: p.relative_to(root).as_posix())
    for meta_file in metas:
        folder = meta_file.parent
        rel = folder.relative_to(root)
        if any(part.startswith(".") or part == "cache" for part in rel.parts):
            continue
        name = rel.as_posix() if rel.parts else root.name
        shipped = _read_shipped(folder, name)
        if isinstance(shipped, str):
            skipped.append((name, shipped))
        else:
            found.append(shipped)
    return found, skipped


def variant_rank(v: str) -> tuple[int, str]:
    """Sort key of a variant: VARIANT_ORDER, unknown ones after, by name."""
    return (VARIANT_ORDER.index(v) if v in VARIANT_ORDER else len(VARIANT_ORDER), v)


def _bench_rank(b: str) -> tuple[int, str]:
    base = b.split(" ")[0]
    return (BENCHMARK_ORDER.index(base) if base in BENCHMARK_ORDER else len(BENCHMARK_ORDER), b)


def _seed_key(s: Shipped) -> tuple[int, str, str]:
    seed = s.meta.get("seed")
    return (int(seed) if isinstance(seed, int) else 1 << 30, str(seed), s.name)


def group(shipped: Sequence[Shipped]) -> list[Group]:
    """Group by (benchmark, variant) in report order (the paper's checkpoints, then the
    experiments; each by benchmark, then VARIANT_ORDER), members by seed; each group's eval.json
    files pooled with cfohlr.evaluate.aggregate."""
    by: dict[tuple[bool, str, str], list[Shipped]] = {}
    for s in shipped:
        by.setdefault((s.experiment, s.benchmark, s.variant), []).append(s)
    out = []
    for key in sorted(by, key=lambda k: (k[0], _bench_rank(k[1]), variant_rank(k[2]))):
        experiment, bench, variant = key
        members = sorted(by[key], key=_seed_key)
        try:
            summary = aggregate([m.report for m in members])
        except EvaluationError as e:
            names = ", ".join(m.name for m in members)
            raise ReportError(f"cannot pool {variant} on {bench} ({names}): {e}") from None
        if summary["settings"]["n_roll"] < 2:
            raise ReportError(f"{variant} on {bench} was evaluated with 1 rollout per meta-episode; "
                              "the report compares rollout 1 and 2 (n_roll >= 2)")
        out.append(Group(bench, variant, members, summary, experiment))
    return out


def headline_split(groups: Sequence[Group]) -> str:
    """"test" when every group evaluated it, else "train"."""
    return "test" if all("test" in g.summary["splits"] for g in groups) else "train"
