"""Choosing tasks of a benchmark by split, class and instance, and finding one by its id
("test:push-v3/3"); a bad choice is a TaskSelectionError whose message lists the valid ones.
TaskSampler draws the tasks of each training iteration."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from cfohlr.tasks.benchmarks import Benchmark, TaskSpec


class TaskSelectionError(ValueError):
    """A task, class or split that the benchmark does not have; the message lists valid ones."""


def select_tasks(benchmark: Benchmark, split: str, classes: Sequence[str] | None = None,
                 goals: int | None = None) -> tuple[TaskSpec, ...]:
    """Tasks of a split: the first `goals` instances of each class (all when None), for the
    classes given (all of the split when None), in benchmark order."""
    try:
        available = benchmark.classes(split)
    except ValueError as e:
        raise TaskSelectionError(str(e)) from None
    if classes is not None:
        unknown = [c for c in classes if c not in available]
        if unknown:
            raise TaskSelectionError(
                f"unknown task class(es) {unknown} for the {split} split of {benchmark.name}; "
                f"valid: {', '.join(available)}")
        chosen = [c for c in available if c in set(classes)]
    else:
        chosen = list(available)
    if goals is not None and goals < 1:
        raise TaskSelectionError(f"goals must be >= 1, got {goals}")
    out = [t for t in benchmark.tasks(split)
           if t.category in chosen and (goals is None or t.instance < goals)]
    return tuple(out)


def find_task(benchmark: Benchmark, task_id: str, split: str | None = None) -> TaskSpec:
    """The task "push-v3/17" (or "test:push-v3/17"); a class name alone means instance 0.

    With split None both splits are searched; an id found in both (ML1, smoke) needs a split.
    """
    text = task_id.strip()
    if ":" in text:
        split, text = text.split(":", 1)
    name, _, inst = text.partition("/")
    try:
        instance = int(inst) if inst else 0
    except ValueError:
        raise TaskSelectionError(f"bad task id {task_id!r}: expected CLASS/INSTANCE, "
                                 "e.g. push-v3/3") from None
    splits = [split] if split else ["train", "test"]
    hits = []
    for s in splits:
        try:
            hits += [t for t in benchmark.tasks(s) if t.category == name and t.instance == instance]
        except ValueError as e:
            raise TaskSelectionError(str(e)) from None
    if not hits:
        valid = ", ".join(c for s in splits for c in benchmark.classes(s))
        n = {s: sum(1 for t in benchmark.tasks(s) if t.category == name) for s in splits}
        extra = (f" ({name} has instances 0..{max(n.values()) - 1})" if max(n.values()) else "")
        raise TaskSelectionError(f"unknown task {task_id!r} in {benchmark.name}"
                                 f" {'/'.join(splits)}{extra}; classes: {valid}")
    if len(hits) > 1:
        raise TaskSelectionError(f"task {task_id!r} is in both splits of {benchmark.name}; "
                                 f"write train:{text} or test:{text}")
    return hits[0]


class TaskSampler:
    """Draws the n_envs tasks of an iteration: groups of `per_category` instances of one category,
    so the local contrastive loss has negatives (other tasks of the same category)."""

    def __init__(self, tasks: tuple[TaskSpec, ...], n_envs: int, per_category: int, seed: int):
        self.by_category: dict[str, list[TaskSpec]] = {}
        for task in tasks:
            self.by_category.setdefault(task.category, []).append(task)
        self.n_envs = n_envs
        self.per_category = max(1, min(per_category, n_envs))
        self.rng = np.random.default_rng(seed)

    def sample(self) -> list[TaskSpec]:
        names = list(self.by_category)
        n_groups = math.ceil(self.n_envs / self.per_category)
        # Distinct categories while there are enough; more groups than categories reuse them.
        order = np.concatenate([self.rng.permutation(len(names))
                                for _ in range(math.ceil(n_groups / len(names)))])[:n_groups]
        counts: dict[str, int] = {}
        for g, c in enumerate(order):
            n = min(self.per_category, self.n_envs - g * self.per_category)
            counts[names[c]] = counts.get(names[c], 0) + n
        chosen: list[TaskSpec] = []
        for name, n in counts.items():
            pool = self.by_category[name]
            idx = self.rng.choice(len(pool), size=n, replace=n > len(pool))
            chosen.extend(pool[i] for i in idx)
        return chosen
