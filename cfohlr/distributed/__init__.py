"""Beyond one machine: the Ray rollout backend (`--launch.backend ray`, docs/distributed.md).

`open_collector` starts (or joins) Ray and places rollout actors, each owning a contiguous group
of the iteration's n_envs envs and a copy of the acting agent; `RayCollector.collect` broadcasts
the weights once per iteration through the object store, every actor runs its whole meta-episode
with cfohlr.rollout.run_batch and returns its trajectories, and the learner gets the storage the
local sampler would have filled. Ray is an optional extra: without it `open_collector` raises
RayMissing (a ConfigError, one line, naming the pip command).
"""

from cfohlr.distributed.collector import (
    RayCollector,
    RayMissing,
    RolloutWorkerError,
    env_blocks,
    import_ray,
    init_ray,
    n_actors_for,
    open_collector,
    workers_per_actor,
)

__all__ = ["RayCollector", "RayMissing", "RolloutWorkerError", "env_blocks", "import_ray",
           "init_ray", "n_actors_for", "open_collector", "workers_per_actor"]
