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

One module per concern; the arrows are its imports inside the package (no cycles):
    run           plan_evaluation -> run_evaluation -> assemble_report, and
                  evaluate_checkpoint, the three in a row         -> instructions, store
    instructions  the instruction ablation: instruction_texts, instruction_splits,
                  instruction_means, paired_differences, instruction_lines   -> store
    aggregation   across checkpoints: aggregate, group_reports, format_table -> store
    store         the files: validate, write, read, merge, name and describe eval.json and
                  evals/*.json; EvaluationError
Every public name is re-exported here, so `from cfohlr.evaluate import X` reads as before.
"""

from __future__ import annotations

from cfohlr.evaluate.aggregation import SUMMARY_SCHEMA, aggregate, format_table, group_reports
from cfohlr.evaluate.instructions import (
    CONSTANT_INSTRUCTION,
    INSTRUCTION_ABLATIONS,
    INSTRUCTION_DESCRIPTIONS,
    instruction_lines,
    instruction_means,
    instruction_splits,
    instruction_texts,
    paired_differences,
)
from cfohlr.evaluate.run import (
    SPLIT_CHOICES,
    EvaluationPlan,
    EvaluationRun,
    assemble_report,
    check_benchmark,
    evaluate_checkpoint,
    plan_evaluation,
    run_evaluation,
)
from cfohlr.evaluate.store import (
    EVAL_FILE,
    EVALS_DIR,
    MERGE_KEYS,
    SCHEMA,
    SCHEMA_VERSION,
    EvaluationError,
    describe_evaluation,
    episode_count,
    evals_dir,
    evaluation_files,
    evaluation_name,
    is_stale,
    merge_evaluations,
    read_eval,
    run_folder,
    store_evaluation,
    validate_eval,
    write_eval,
)

__all__ = [
    "CONSTANT_INSTRUCTION",
    "EVALS_DIR",
    "EVAL_FILE",
    "INSTRUCTION_ABLATIONS",
    "INSTRUCTION_DESCRIPTIONS",
    "MERGE_KEYS",
    "SCHEMA",
    "SCHEMA_VERSION",
    "SPLIT_CHOICES",
    "SUMMARY_SCHEMA",
    "EvaluationError",
    "EvaluationPlan",
    "EvaluationRun",
    "aggregate",
    "assemble_report",
    "check_benchmark",
    "describe_evaluation",
    "episode_count",
    "evaluate_checkpoint",
    "evaluation_files",
    "evaluation_name",
    "evals_dir",
    "format_table",
    "group_reports",
    "instruction_lines",
    "instruction_means",
    "instruction_splits",
    "instruction_texts",
    "is_stale",
    "merge_evaluations",
    "paired_differences",
    "plan_evaluation",
    "read_eval",
    "run_evaluation",
    "run_folder",
    "store_evaluation",
    "validate_eval",
    "write_eval",
]
