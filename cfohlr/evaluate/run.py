"""Planning and running an evaluation: plan_evaluation -> run_evaluation -> assemble_report
(evaluate_checkpoint is the three in a row, then store_evaluation). Imports torch and Meta-World
only inside the functions that run episodes."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cfohlr import checkpoint as ckpt_io
from cfohlr.evaluate.instructions import INSTRUCTION_DESCRIPTIONS, instruction_texts
from cfohlr.evaluate.store import (
    SCHEMA,
    SCHEMA_VERSION,
    EvaluationError,
    store_evaluation,
    validate_eval,
)
from cfohlr.progress import Progress, step_counter

if TYPE_CHECKING:
    from cfohlr.tasks import Benchmark, TaskSpec

SPLIT_CHOICES = ("train", "test", "both")


def _splits(split: str) -> list[str]:
    if split not in SPLIT_CHOICES:
        raise EvaluationError(f"unknown split {split!r}; choose one of {', '.join(SPLIT_CHOICES)}")
    return ["train", "test"] if split == "both" else [split]


def check_benchmark(ck: ckpt_io.Checkpoint, benchmark: str | None) -> str:
    """The checkpoint's benchmark; EvaluationError if `benchmark` names another one."""
    trained = str(ck.meta.get("benchmark", ck.cfg.env.benchmark))
    if benchmark is not None and benchmark != trained:
        raise EvaluationError(
            f"{ck.path} was trained on {trained}, not {benchmark}: its experts, mixture components "
            f"and task classes belong to {trained}; evaluate it on {trained} (drop --benchmark)")
    return trained


@dataclass(frozen=True)
class EvaluationPlan:
    """What an evaluation of one checkpoint runs, its inputs validated (plan_evaluation)."""

    benchmark: Benchmark
    tasks: dict[str, tuple[TaskSpec, ...]]
    """{split: tasks}, in evaluation order; a split with none of `classes` is left out."""
    goals: int
    """Instances per class asked for (a class may have fewer; see notes)."""
    seeds: list[int]
    deterministic: bool
    classes: list[str] | None
    horizon: int
    """Steps per rollout."""
    n_roll: int
    notes: list[str]

    @property
    def env_steps(self) -> int:
        """Env steps the evaluation takes: tasks x seeds x horizon x n_roll."""
        return sum(len(t) for t in self.tasks.values()) * len(self.seeds) * self.horizon * self.n_roll


@dataclass(frozen=True)
class EvaluationRun:
    """What run_evaluation measured: eval.json's "splits" and "episodes" blocks, and timing."""

    splits: dict[str, Any]
    """{split: {"classes": {class: ClassScore}, "mean": SplitScore}}."""
    episodes: dict[str, Any]
    """{split: {"task_id", "seed", "success" (E, n_roll), "return" (E, n_roll)}} as lists."""
    env_steps: int
    wall_time_s: float
    layout: tuple[int, int] | None
    """(n_envs, n_workers) of the samplers used; None when nothing ran."""


def plan_evaluation(ck: ckpt_io.Checkpoint, *, split: str = "test", goals: int = 40,
                    seeds: Sequence[int] = (0,), deterministic: bool = True,
                    classes: Sequence[str] | None = None, horizon: int | None = None,
                    benchmark: str | None = None) -> EvaluationPlan:
    """Check an evaluation request against the checkpoint and choose its tasks: the first
    `goals` instances of each class (all classes of the split(s), or `classes`), with a note
    for every class that has fewer. Raises EvaluationError with one line."""
    check_benchmark(ck, benchmark)
    splits = _splits(split)
    seeds = [int(s) for s in seeds] or [0]
    if goals < 1:
        raise EvaluationError(f"--goals must be >= 1, got {goals}")
    from cfohlr.tasks import TaskSelectionError, load_benchmark, select_tasks

    bench = load_benchmark(ck.cfg.env)
    notes: list[str] = []
    if classes is not None:
        known = [c for s in splits for c in bench.classes(s)]
        unknown = [c for c in classes if c not in known]
        if unknown:
            raise EvaluationError(f"unknown task class(es) {unknown} for the {'/'.join(splits)} "
                                  f"split of {bench.name}; valid: {', '.join(known)}")
    tasks_by_split = {}
    for s in splits:
        wanted = None if classes is None else [c for c in classes if c in bench.classes(s)]
        if wanted == []:
            continue  # --split both with classes of one split only
        try:
            tasks_by_split[s] = select_tasks(bench, s, wanted, goals)
        except TaskSelectionError as e:
            raise EvaluationError(str(e)) from None
        per_class = _count_by_class(tasks_by_split[s])
        short = {c: n for c, n in per_class.items() if n < goals}
        if short:
            notes.append(f"{s}: fewer than {goals} goals available for "
                         + ", ".join(f"{c} ({n})" for c, n in short.items()))
    if deterministic and len(seeds) > 1:
        notes.append("deterministic policy and deterministic Meta-World resets: every seed "
                     "repeats the same episodes")
    return EvaluationPlan(bench, tasks_by_split, int(goals), seeds, bool(deterministic),
                          None if classes is None else list(classes),
                          horizon or ck.cfg.env.horizon, ck.cfg.env.n_roll, notes)


def run_evaluation(ck: ckpt_io.Checkpoint, plan: EvaluationPlan, *, n_envs: int | None = None,
                   n_workers: int | None = None, count: Callable[[int], Any] | None = None,
                   instructions: str = "own") -> EvaluationRun:
    """Run the plan's meta-episodes (one per task and seed, through cfohlr.rollout) and score
    them per class and split. count: called with the env steps of every step (a
    cfohlr.progress.step_counter). instructions: what the gate reads (instruction_texts)."""
    from cfohlr.language import embed_instructions
    from cfohlr.rollout import run_meta_episodes
    from cfohlr.tasks import open_sampler

    instr, _ = embed_instructions(ck.cfg, instruction_texts(plan.benchmark, instructions))
    instr = instr if ck.cfg.use_language else None
    obs_rms = ck.policy_obs_rms
    t0 = time.perf_counter()
    env_steps = 0
    layout: tuple[int, int] | None = None
    out_splits: dict[str, Any] = {}
    episodes: dict[str, Any] = {}
    for s, tasks in plan.tasks.items():
        succ, ret, ids, seed_col = [], [], [], []
        for seed in plan.seeds:
            with open_sampler(ck.cfg, len(tasks), n_envs=n_envs, n_workers=n_workers,
                              horizon=plan.horizon, seed=seed) as sampler:
                res = run_meta_episodes(ck.agent, tasks, sampler, instr, obs_rms,
                                        deterministic=plan.deterministic, seed=seed,
                                        progress=count)
            layout = (sampler.n_envs, sampler.n_workers)
            env_steps += res.env_steps
            succ.append(res.success)
            ret.append(res.returns)
            ids += [t.task_id for t in tasks]
            seed_col += [seed] * len(tasks)
        success = np.concatenate(succ)
        returns = np.concatenate(ret)
        out_splits[s] = _split_scores(ids, success, returns)
        episodes[s] = {"task_id": ids, "seed": seed_col, "success": success.tolist(),
                       "return": returns.tolist()}
    return EvaluationRun(out_splits, episodes, env_steps, time.perf_counter() - t0, layout)


def assemble_report(ck: ckpt_io.Checkpoint, plan: EvaluationPlan, run: EvaluationRun, *,
                    n_envs: int | None = None, n_workers: int | None = None,
                    command: str | None = None) -> dict[str, Any]:
    """The eval.json dict (schema in the module docstring) of a planned and run evaluation;
    n_envs / n_workers are what was asked, recorded when nothing ran."""
    wall = run.wall_time_s
    return {
        "schema": SCHEMA,
        "schema_version": SCHEMA_VERSION,
        "created_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "checkpoint": {"path": str(ck.path), "variant": ck.meta.get("variant", ck.cfg.variant),
                       "benchmark": ck.meta.get("benchmark", plan.benchmark.name),
                       "seed": ck.meta.get("seed"), "iteration": ck.meta.get("iteration"),
                       "env_steps": ck.meta.get("env_steps"), "saved_at": ck.meta.get("saved_at")},
        "settings": {"splits": list(plan.tasks), "goals": plan.goals, "seeds": plan.seeds,
                     "deterministic": plan.deterministic,
                     "policy": "mean action" if plan.deterministic else "sampled",
                     "horizon": plan.horizon, "n_roll": plan.n_roll,
                     "classes": plan.classes,
                     "n_envs": run.layout[0] if run.layout else n_envs,
                     "n_workers": run.layout[1] if run.layout else n_workers,
                     "device": str(ck.cfg.launch.device),
                     "command": command},
        "splits": run.splits,
        "episodes": run.episodes,
        "timing": {"wall_time_s": round(wall, 3), "env_steps": int(run.env_steps),
                   "steps_per_s": round(run.env_steps / wall, 1) if wall > 0 else None},
        "notes": list(plan.notes),
    }


def evaluate_checkpoint(checkpoint: str | Path | ckpt_io.Checkpoint, *, split: str = "test",
                        goals: int = 40, seeds: Sequence[int] = (0,), deterministic: bool = True,
                        classes: Sequence[str] | None = None, horizon: int | None = None,
                        n_envs: int | None = None, n_workers: int | None = None,
                        benchmark: str | None = None, device: str = "cpu",
                        progress: bool | Progress | None = True, write: bool = True,
                        command: str | None = None,
                        instructions: Sequence[str] = ()) -> dict[str, Any]:
    """Evaluate one checkpoint; returns the eval dict (stored as its own file in evals/ when
    write, see store_evaluation; an existing eval.json is never replaced). goals: instances
    per class (the first `goals`; clamped to what a class has, with a note); seeds: evaluation
    seeds (policy noise when not deterministic). progress: a tqdm bar (True), none (False), or
    a cfohlr.progress.Progress receiving the fraction done (the ablations' runs included).
    instructions: INSTRUCTION_ABLATIONS to run too, on the same tasks, beside the own
    instructions (eval.json's "instructions")."""
    ck = checkpoint if isinstance(checkpoint, ckpt_io.Checkpoint) else ckpt_io.load(checkpoint,
                                                                                 device=device)
    ablations = list(dict.fromkeys(instructions))
    if ablations and not ck.cfg.use_language:
        raise EvaluationError(f"the {ck.cfg.variant} variant does not read the instruction (no "
                              "expert gate), so --instructions changes nothing; use a cfohlr or "
                              "no_hlc checkpoint")
    plan = plan_evaluation(ck, split=split, goals=goals, seeds=seeds, deterministic=deterministic,
                           classes=classes, horizon=horizon, benchmark=benchmark)
    for mode in ablations:
        instruction_texts(plan.benchmark, mode)  # a one-line error before anything runs
    desc = f"eval {ck.meta.get('variant')} s{ck.meta.get('seed')}"
    with step_counter(progress, plan.env_steps * (1 + len(ablations)), desc) as count:
        run = run_evaluation(ck, plan, n_envs=n_envs, n_workers=n_workers, count=count)
        report = assemble_report(ck, plan, run, n_envs=n_envs, n_workers=n_workers,
                                 command=command)
        if ablations:
            report["instructions"] = {}
            for mode in ablations:
                other = run_evaluation(ck, plan, n_envs=n_envs, n_workers=n_workers, count=count,
                                       instructions=mode)
                report["instructions"][mode] = {"description": INSTRUCTION_DESCRIPTIONS[mode],
                                                "splits": other.splits,
                                                "episodes": other.episodes}
                report["timing"]["env_steps"] += int(other.env_steps)
    report = validate_eval(report)
    if write:
        store_evaluation(ck.path, report)
    return report


def _count_by_class(tasks: Sequence[TaskSpec]) -> dict[str, int]:
    out: dict[str, int] = {}
    for t in tasks:
        out[t.category] = out.get(t.category, 0) + 1
    return out


def _split_scores(ids: list[str], success: np.ndarray, returns: np.ndarray) -> dict[str, Any]:
    """success, returns (E, n_roll) of E episodes with task ids "class/instance" -> the split's
    class scores (means over the class's episodes) and the mean over classes."""
    cats = np.array([i.rsplit("/", 1)[0] for i in ids])
    classes: dict[str, Any] = {}
    for c in dict.fromkeys(cats.tolist()):
        m = cats == c
        classes[c] = {"n_goals": len({i for i, x in zip(ids, m) if x}),
                      "n_episodes": int(m.sum()),
                      "success": success[m].mean(0).tolist(),
                      "success_max": float(success[m].max(1).mean()),
                      "return": returns[m].mean(0).tolist()}
    per = list(classes.values())
    mean = {"n_classes": len(per),
            "success": np.mean([p["success"] for p in per], axis=0).tolist(),
            "success_max": float(np.mean([p["success_max"] for p in per])),
            "return": np.mean([p["return"] for p in per], axis=0).tolist()}
    return {"classes": classes, "mean": mean}
