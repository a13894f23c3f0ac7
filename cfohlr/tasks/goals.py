"""Where each task's goal is: the 3-d target position (metres, world frame) that the goal-hidden
observation leaves out, read from Meta-World as `env._target_pos` after `set_task` and `reset`
(deterministic per task).

Used only as the training target of the experimental task decoder
(`cfohlr.experimental.task_decoder`, VariBAD's `decode_task`): the policy never sees it, and
evaluation runs without it.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from cfohlr.tasks.benchmarks import TaskSpec

GOAL_DIM = 3
"""Width of a goal position (x, y, z)."""


def task_goals(tasks: Sequence[TaskSpec]) -> np.ndarray:
    """Goal positions of tasks: (N, GOAL_DIM) float32 in metres. One env is built per class."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    envs: dict[str, object] = {}
    out = np.zeros((len(tasks), GOAL_DIM), dtype=np.float32)
    try:
        for i, spec in enumerate(tasks):
            if spec.task is None or spec.category not in ALL_V3_ENVIRONMENTS:
                raise ValueError(f"task {spec.task_id} is not a Meta-World task, so it has no goal "
                                 "position to decode; set --experimental.task-decoder.coef 0")
            env = envs.get(spec.category)
            if env is None:
                env = envs[spec.category] = ALL_V3_ENVIRONMENTS[spec.category]()
            env.set_task(spec.task)
            env.reset()
            out[i] = np.asarray(env._target_pos, dtype=np.float32)[:GOAL_DIM]
    finally:
        for env in envs.values():
            env.close()
    return out
