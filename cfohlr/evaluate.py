"""Zero-shot evaluation: success and return per task class and rollout, eval.json, tables.

Per task (one goal of a class) and rollout k: success = info["success"] at any step of the
rollout, return = the sum of its raw rewards. Rollout 1 is zero-shot; rollout 2 has seen one
rollout of the task; "max" is success in either (the paper's maximum success rate). A class's
score is the mean over its goals (and evaluation seeds); a split's is the mean over its classes.
Across checkpoints of one variant (training seeds): mean with a 95% t-interval, optionally the
IQM with a bootstrap interval (cfohlr.stats).

An evaluation (schema "cfohlr-eval", version 1) is stored as its own file beside the
checkpoint, evals/<splits>-<goals>g-<seeds>s-<policy>-<time>.json (store_evaluation);
the checkpoint's eval.json (a shipped evaluation: what the card and the report show) is
written only when there is none, or when asked for by name (cfohlr evaluate --out):
    schema, schema_version, created_at
    checkpoint: path, variant, benchmark, seed, iteration, env_steps, saved_at
    settings:   splits, goals, seeds, deterministic, policy ("mean action" | "sampled"), horizon,
                n_roll, classes, n_envs, n_workers, device, command
    splits:     {split: {"classes": {class: ClassScore}, "mean": SplitScore}}
        ClassScore: n_goals, n_episodes, success [r1..], success_max, return [r1..]
        SplitScore: n_classes, success [r1..], success_max, return [r1..]
    episodes:   {split: {"task_id": [...], "seed": [...], "success": [[r1..]...], "return": [...]}}
    timing:     wall_time_s, env_steps, steps_per_s
    notes:      [str]  (clamped goal counts, repeated deterministic seeds, ...)
    instructions (optional): {"shuffled" | "constant": {"description": str, "splits": {...},
                "episodes": {...}}}: the same episodes with other instructions for the expert
                gate (does the instruction matter?); "splits" and "episodes" as above, in the
                own instructions' episode order, so the two pair goal by goal (files written
                before 2026-12-16 lack "episodes")
Success values are fractions in [0, 1]; returns are raw Meta-World rewards summed over H steps.
"""

from __future__ import annotations

import copy
import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cfohlr import checkpoint as ckpt_io
from cfohlr import stats
from cfohlr.progress import Progress, step_counter

if TYPE_CHECKING:
    from cfohlr.tasks import Benchmark, TaskSpec

# The eval.json side (store, read, describe, aggregate) imports no torch and no Meta-World:
# readers such as the workbench's first page use it; running an evaluation imports them.

SCHEMA = "cfohlr-eval"
SCHEMA_VERSION = 1
SUMMARY_SCHEMA = "cfohlr-eval-summary"
EVAL_FILE = "eval.json"
EVALS_DIR = "evals"
"""Beside a checkpoint (or its run folder): every evaluation run, one file each."""
SPLIT_CHOICES = ("train", "test", "both")
INSTRUCTION_ABLATIONS = ("shuffled", "constant")
"""Other instructions for the gate: "shuffled" gives each class the next class's instruction (in
benchmark order, so no class keeps its own), "constant" gives every class CONSTANT_INSTRUCTION."""
CONSTANT_INSTRUCTION = "Complete the task."
INSTRUCTION_DESCRIPTIONS = {
    "shuffled": "each class's gate read the next class's instruction (benchmark order)",
    "constant": f"every class's gate read {CONSTANT_INSTRUCTION!r}",
}


class EvaluationError(ValueError):
    """Bad evaluation request or unreadable eval.json; one line saying what and how to fix."""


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


def instruction_texts(benchmark: Benchmark, mode: str = "own") -> dict[str, str]:
    """{category: the instruction its gate reads} for "own", "shuffled" or "constant"
    (INSTRUCTION_ABLATIONS). Raises EvaluationError for "shuffled" on one class."""
    own = benchmark.instructions
    if mode == "own":
        return own
    if mode == "constant":
        return {c: CONSTANT_INSTRUCTION for c in own}
    if mode != "shuffled":
        raise EvaluationError(f"unknown instructions {mode!r}; choose own, "
                              f"{', '.join(INSTRUCTION_ABLATIONS)}")
    names = list(own)
    if len(set(own.values())) < 2:
        raise EvaluationError(f"{benchmark.name} has one instruction, so there is nothing to "
                              "shuffle; use --instructions constant")
    return {c: own[names[(i + 1) % len(names)]] for i, c in enumerate(names)}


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
                     "device": str(ck.cfg.device),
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


# --------------------------------------------------------------------------------------------
# eval.json I/O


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


# --------------------------------------------------------------------------------------------
# Across checkpoints


def aggregate(reports: Sequence[dict[str, Any]], confidence: float = 0.95,
              with_iqm: bool = False) -> dict[str, Any]:
    """Summaries across runs (checkpoints of one variant and benchmark): for every split, class
    and rollout, stats.summarize of the runs' scores (mean + t-interval, IQM + bootstrap)."""
    if not reports:
        raise EvaluationError("no evaluations to aggregate")
    first = reports[0]
    keys = ("variant", "benchmark")
    for r in reports[1:]:
        for k in keys:
            if r["checkpoint"][k] != first["checkpoint"][k]:
                raise EvaluationError(f"cannot pool {k} {first['checkpoint'][k]!r} with "
                                      f"{r['checkpoint'][k]!r}; aggregate each separately")
        for k in ("splits", "goals", "deterministic", "horizon", "n_roll", "classes"):
            if r["settings"][k] != first["settings"][k]:
                raise EvaluationError(f"evaluations differ in {k} ({first['settings'][k]!r} vs "
                                      f"{r['settings'][k]!r}); evaluate them alike")

    def summ(values: list[float]) -> dict[str, Any]:
        return stats.summarize(values, confidence, with_iqm)

    n_roll = first["settings"]["n_roll"]
    splits: dict[str, Any] = {}
    for s in first["settings"]["splits"]:
        rows = {c: None for c in first["splits"][s]["classes"]}
        rows["mean"] = None
        block: dict[str, Any] = {"classes": {}, "mean": {}}
        for c in rows:
            scores = [r["splits"][s]["mean"] if c == "mean" else r["splits"][s]["classes"][c]
                      for r in reports]
            entry = {"success": [summ([x["success"][k] for x in scores]) for k in range(n_roll)],
                     "success_max": summ([x["success_max"] for x in scores]),
                     "return": [summ([x["return"][k] for x in scores]) for k in range(n_roll)]}
            if c == "mean":
                block["mean"] = entry
            else:
                block["classes"][c] = entry
        splits[s] = block
    return {"schema": SUMMARY_SCHEMA, "schema_version": SCHEMA_VERSION,
            "variant": first["checkpoint"]["variant"], "benchmark": first["checkpoint"]["benchmark"],
            "n_runs": len(reports), "confidence": confidence,
            "checkpoints": [r["checkpoint"]["path"] for r in reports],
            "env_steps": [r["checkpoint"]["env_steps"] for r in reports],
            "settings": {k: first["settings"][k] for k in
                         ("splits", "goals", "seeds", "deterministic", "policy", "horizon", "n_roll")},
            "splits": splits}


def instruction_splits(report: dict[str, Any], split: str) -> dict[str, dict[str, Any]]:
    """{instructions: the split's block ("classes", "mean")} of an eval dict: "own" first, then
    each ablation of its "instructions" that has the split; {} without the split."""
    if split not in report["splits"]:
        return {}
    ablations = report.get("instructions") or {}
    return {"own": report["splits"][split],
            **{m: a["splits"][split] for m, a in ablations.items() if split in a["splits"]}}


def instruction_means(report: dict[str, Any], split: str) -> list[tuple[str, dict[str, Any]]]:
    """[(instructions, the split's mean block)] of an eval dict: "own" first, then each ablation
    of its "instructions" that has the split; [] without ablations or the split."""
    if not report.get("instructions"):
        return []
    return [(m, block["mean"]) for m, block in instruction_splits(report, split).items()]


def paired_differences(report: dict[str, Any], split: str, mode: str, rollout: int = 2
                       ) -> list[np.ndarray] | None:
    """Own minus `mode` success of rollout `rollout` (1-based) per episode, one array per task
    class (file order), from the episodes both kept; None when the ablation kept none (files
    before 2026-12-16) or they are not the own episodes' tasks and seeds."""
    own = (report.get("episodes") or {}).get(split)
    other = (((report.get("instructions") or {}).get(mode) or {}).get("episodes") or {}).get(split)
    if own is None or other is None or (own["task_id"], own["seed"]) != (other["task_id"],
                                                                          other["seed"]):
        return None
    diff = (np.asarray(own["success"], dtype=np.float64)[:, rollout - 1]
            - np.asarray(other["success"], dtype=np.float64)[:, rollout - 1])
    classes = [t.split("/")[0] for t in own["task_id"]]
    return [diff[[i for i, k in enumerate(classes) if k == c]] for c in dict.fromkeys(classes)]


def instruction_lines(reports: Sequence[dict[str, Any]]) -> list[str]:
    """One line per (checkpoint, split, instructions) of the reports that ran instruction
    ablations: mean success over classes per rollout, own instructions first."""
    lines = []
    for report in reports:
        name = Path(report["checkpoint"]["path"]).name
        for split in report["splits"]:
            for mode, mean in instruction_means(report, split):
                succ = " / ".join(f"{100 * v:.1f}" for v in mean["success"])
                lines.append(f"{name} {split} instructions {mode:<8}: success r1..r"
                             f"{len(mean['success'])} {succ} %, max {100 * mean['success_max']:.1f} %")
    return lines


def group_reports(reports: Sequence[dict[str, Any]]) -> dict[tuple[str, str], list[dict]]:
    """Reports grouped by (benchmark, variant), in first-seen order."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in reports:
        key = (str(r["checkpoint"]["benchmark"]), str(r["checkpoint"]["variant"]))
        groups.setdefault(key, []).append(r)
    return groups


def format_table(summary: dict[str, Any], iqm: bool = False) -> str:
    """A text table in the layout of the paper's per-task tables: one row per class, success
    (%) of rollout 1, 2 and max, and the mean returns; "mean +- half-width" across runs."""
    n_roll = summary["settings"]["n_roll"]
    stat = "iqm" if iqm else "mean"
    head = ([f"succ r{k + 1} %" for k in range(n_roll)] + ["succ max %"]
            + [f"return r{k + 1}" for k in range(n_roll)])
    title = (f"{summary['benchmark']} / {summary['variant']}: {summary['n_runs']} run(s), "
             f"{summary['settings']['goals']} goals per class, H={summary['settings']['horizon']}, "
             f"{summary['settings']['policy']}"
             + (f", {stat} +- {round(summary['confidence'] * 100)}% CI" if summary["n_runs"] > 1
                else ""))
    lines = [title]
    width = max([len(c) for s in summary["splits"].values() for c in s["classes"]] + [12])
    cell = 15
    lines.append(f"{'task':<{width}} " + " ".join(f"{h:>{cell}}" for h in head))

    def fmt(entry: dict[str, Any], scale: float, digits: int) -> str:
        est = entry.get(stat, entry["mean"])
        v = est["estimate"] * scale
        if est["low"] is None:
            return f"{v:.{digits}f}"
        return f"{v:.{digits}f} +- {(est['high'] - est['low']) / 2 * scale:.{digits}f}"

    for s, block in summary["splits"].items():
        lines.append(f"-- {s} " + "-" * (width + len(head) * (cell + 1) - 4 - len(s)))
        for c, entry in [*block["classes"].items(), (f"{s} mean", block["mean"])]:
            cells = ([fmt(e, 100, 1) for e in entry["success"]] + [fmt(entry["success_max"], 100, 1)]
                     + [fmt(e, 1, 0) for e in entry["return"]])
            lines.append(f"{c:<{width}} " + " ".join(f"{x:>{cell}}" for x in cells))
    return "\n".join(lines)

