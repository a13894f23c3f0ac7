"""Meta-World benchmarks (ML1, ML10, ML45, smoke) as labelled train and test task sets.

Each task is one of the 50 parametric variants ("instances") of a Meta-World class ("category"),
built by metaworld's own benchmark classes (goal hidden), so a seed fixes the goals exactly.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import importlib.metadata
import os
import threading
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import metaworld
import numpy as np
from metaworld.types import Task

from cfohlr.tasks.instructions import ALL_CLASSES, load_instructions

if TYPE_CHECKING:
    from cfohlr.config import EnvConfig

BENCHMARKS: tuple[str, ...] = ("smoke", "ml1", "ml10", "ml45")
SPLITS: tuple[str, ...] = ("train", "test")


@dataclass(frozen=True)
class TaskSpec:
    """One task: a Meta-World class, one of its 50 goals, its split and its instruction."""

    category: str
    """Meta-World class, e.g. "push-v3"."""
    category_index: int
    """Index of category in Benchmark.categories."""
    instance: int
    """0..49: position of the task among its class's tasks in metaworld's train/test list."""
    split: str
    """"train" or "test"."""
    instruction: str
    """Plain-English instruction of the category."""
    task: Task = field(repr=False)
    """metaworld.types.Task for env.set_task (holds the goal, pickled)."""

    @property
    def task_id(self) -> str:
        """"push-v3/17". Unique within a split (ML1 train and test share class names)."""
        return f"{self.category}/{self.instance}"


@dataclass(frozen=True)
class Benchmark:
    """Train and test task sets of one benchmark."""

    name: str
    train_classes: tuple[str, ...]
    test_classes: tuple[str, ...]
    train_tasks: tuple[TaskSpec, ...] = field(repr=False)
    test_tasks: tuple[TaskSpec, ...] = field(repr=False)

    @property
    def categories(self) -> tuple[str, ...]:
        """Train classes, then the test classes not among them (category_index indexes this)."""
        return _categories(self.train_classes, self.test_classes)

    def tasks(self, split: str) -> tuple[TaskSpec, ...]:
        """All tasks of a split ("train" or "test"), grouped by class, instance ascending."""
        return self.train_tasks if _check_split(split) == "train" else self.test_tasks

    def classes(self, split: str) -> tuple[str, ...]:
        """The classes of a split, in benchmark order."""
        return self.train_classes if _check_split(split) == "train" else self.test_classes

    @property
    def instructions(self) -> dict[str, str]:
        """{category: instruction} of every class, train then test."""
        return {t.category: t.instruction for t in self.train_tasks + self.test_tasks}


def _check_split(split: str) -> str:
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")
    return split


def _categories(train: Sequence[str], test: Sequence[str]) -> tuple[str, ...]:
    return tuple(train) + tuple(c for c in test if c not in train)


def _check_class(name: str) -> str:
    if name not in ALL_CLASSES:
        raise ValueError(
            f"unknown Meta-World class {name!r}; valid names are: {', '.join(ALL_CLASSES)}"
        )
    return name


@dataclass(frozen=True)
class MetaWorldSet:
    """What cfohlr reads of a metaworld benchmark: its classes and tasks, train and test."""

    train_classes: tuple[str, ...]
    test_classes: tuple[str, ...]
    train_tasks: tuple[Task, ...]
    test_tasks: tuple[Task, ...]


def _build(kind: str, env_name: str, seed: int) -> MetaWorldSet:
    if kind == "ml1":
        mw = metaworld.ML1(env_name, seed=seed)
    elif kind == "ml10":
        mw = metaworld.ML10(seed=seed)
    elif kind == "ml45":
        mw = metaworld.ML45(seed=seed)
    else:
        raise AssertionError(kind)
    return MetaWorldSet(tuple(mw.train_classes), tuple(mw.test_classes), tuple(mw.train_tasks),
                        tuple(mw.test_tasks))


def cache_dir() -> Path:
    """Where built benchmarks are kept between processes: $CFOHLR_CACHE_DIR, else
    ~/.cache/cfohlr."""
    return Path(os.environ.get("CFOHLR_CACHE_DIR") or Path.home() / ".cache" / "cfohlr")


def _cache_file(kind: str, env_name: str, seed: int) -> Path:
    version = importlib.metadata.version("metaworld")
    return cache_dir() / f"metaworld-{version}-{kind}-{env_name or 'all'}-seed{seed}.npz"


def _write(file: Path, built: MetaWorldSet) -> None:
    """The set as arrays (no pickle of ours: the tasks' data are metaworld's own bytes), written
    atomically, with a digest that a torn or edited file fails."""
    arrays: dict[str, np.ndarray] = {}
    digest = hashlib.sha256()
    for split in ("train", "test"):
        tasks = getattr(built, f"{split}_tasks")
        data = b"".join(t.data for t in tasks)
        digest.update(data)
        arrays[f"{split}_names"] = np.array([t.env_name for t in tasks])
        arrays[f"{split}_lengths"] = np.array([len(t.data) for t in tasks], np.int64)
        arrays[f"{split}_data"] = np.frombuffer(data, np.uint8)
        arrays[f"{split}_classes"] = np.array(getattr(built, f"{split}_classes"))
    arrays["sha256"] = np.array(digest.hexdigest())
    file.parent.mkdir(parents=True, exist_ok=True)
    tmp = file.with_name(f".{file.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
    os.replace(tmp, file)


def _read(file: Path) -> MetaWorldSet:
    """The set _write stored; ValueError when the file does not hold one intact."""
    with np.load(file, allow_pickle=False) as z:
        digest, parts = hashlib.sha256(), {}
        for split in ("train", "test"):
            data = z[f"{split}_data"].tobytes()
            digest.update(data)
            ends = np.cumsum(z[f"{split}_lengths"])
            starts = ends - z[f"{split}_lengths"]
            parts[f"{split}_tasks"] = tuple(
                Task(env_name=str(n), data=data[a:b])
                for n, a, b in zip(z[f"{split}_names"], starts, ends, strict=True))
            parts[f"{split}_classes"] = tuple(str(c) for c in z[f"{split}_classes"])
        if digest.hexdigest() != str(z["sha256"]):
            raise ValueError(f"{file} does not match its digest")
    return MetaWorldSet(**parts)


@functools.lru_cache(maxsize=8)
def _metaworld_benchmark(kind: str, env_name: str, seed: int) -> MetaWorldSet:
    # Building is slow (ML10 ~9 s, ML45 ~31 s idle, 55 s for ML10 beside two trainings:
    # metaworld resets every env 50 times), so a process builds each (kind, class, seed) once
    # and keeps it on disk for the next (metaworld's version in the name). A file that cannot
    # be read is built anew; one that cannot be written is only a slower next start.
    # One build at a time: metaworld draws the goals from numpy's global RNG, so two threads
    # building at once corrupt each other ("Only generated 48 unique goals, not 50").
    with _BUILD_LOCK:
        file = _cache_file(kind, env_name, seed)
        try:
            return _read(file)
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
            pass
        built = _build(kind, env_name, seed)
        with contextlib.suppress(OSError):
            _write(file, built)
        return built


_BUILD_LOCK = threading.Lock()


def _specs(
    mw_tasks: Sequence[Task],
    classes: Sequence[str],
    split: str,
    categories: tuple[str, ...],
    instructions: dict[str, str],
    per_class: int | None,
) -> tuple[TaskSpec, ...]:
    by_class: dict[str, list[Task]] = {c: [] for c in classes}
    for t in mw_tasks:
        by_class[t.env_name].append(t)
    out = []
    for c in classes:
        for i, t in enumerate(by_class[c][:per_class]):
            out.append(TaskSpec(c, categories.index(c), i, split, instructions[c], t))
    return tuple(out)


def load_benchmark_by_name(
    name: str,
    *,
    ml1_class: str = "reach-v3",
    seed: int = 0,
    smoke_instances: int = 4,
    instructions_file: str | None = None,
) -> Benchmark:
    """Build a benchmark: "ml10", "ml45", "ml1" (of ml1_class) or "smoke" (ml1_class with only
    smoke_instances goals per split). Deterministic for a seed; metaworld objects are cached."""
    if name not in BENCHMARKS:
        raise ValueError(f"unknown benchmark {name!r}; choose one of {', '.join(BENCHMARKS)}")
    instructions = load_instructions(instructions_file)
    per_class: int | None = None
    if name in ("ml1", "smoke"):
        mw = _metaworld_benchmark("ml1", _check_class(ml1_class), int(seed))
        if name == "smoke":
            if not 1 <= smoke_instances <= 50:
                raise ValueError(f"smoke_instances must be in 1..50, got {smoke_instances}")
            per_class = smoke_instances
    else:
        mw = _metaworld_benchmark(name, "", int(seed))
    train_classes = tuple(mw.train_classes)
    test_classes = tuple(mw.test_classes)
    cats = _categories(train_classes, test_classes)
    return Benchmark(
        name=name,
        train_classes=train_classes,
        test_classes=test_classes,
        train_tasks=_specs(mw.train_tasks, train_classes, "train", cats, instructions, per_class),
        test_tasks=_specs(mw.test_tasks, test_classes, "test", cats, instructions, per_class),
    )


def load_benchmark(cfg: EnvConfig) -> Benchmark:
    """The benchmark an EnvConfig names (benchmark, ml1_class, benchmark_seed, smoke_instances,
    instructions_file)."""
    return load_benchmark_by_name(
        cfg.benchmark,
        ml1_class=cfg.ml1_class,
        seed=cfg.benchmark_seed,
        smoke_instances=cfg.smoke_instances,
        instructions_file=cfg.instructions_file,
    )
