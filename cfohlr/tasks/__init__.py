"""The benchmark layer: Meta-World task sets, instructions, meta-episodes and the batched sampler.

Nothing here imports torch (the sampler's worker processes must not carry it).
"""

from cfohlr.tasks.benchmarks import (
    BENCHMARKS,
    SPLITS,
    Benchmark,
    TaskSpec,
    load_benchmark,
    load_benchmark_by_name,
)
from cfohlr.tasks.instructions import ALL_CLASSES, load_instructions
from cfohlr.tasks.meta_episode import MetaEpisodeStats
from cfohlr.tasks.sampler import ACT_DIM, OBS_DIM, Sampler, SamplerError, StepResult, open_sampler
from cfohlr.tasks.selection import TaskSampler, TaskSelectionError, find_task, select_tasks

__all__ = [
    "ACT_DIM",
    "ALL_CLASSES",
    "BENCHMARKS",
    "OBS_DIM",
    "SPLITS",
    "Benchmark",
    "MetaEpisodeStats",
    "Sampler",
    "SamplerError",
    "StepResult",
    "TaskSampler",
    "TaskSelectionError",
    "TaskSpec",
    "find_task",
    "load_benchmark",
    "load_benchmark_by_name",
    "load_instructions",
    "open_sampler",
    "select_tasks",
]
