"""Collection rate of the ray backend against the local shared-memory sampler, in one run.

    .venv/bin/python benchmarks/ray_throughput.py [--preset ml10] [--variant cfohlr] [--rounds 3]
        [--actors 0 2] [--n-envs B] [--horizon H]

One trainer (the preset's envs, workers and agent) collects the same tasks with the local sampler
and with Ray actors (started on this machine, or the RAY_ADDRESS cluster), alternating, the first
round of each a warm-up (envs built, actors started); each ray layout of --actors in turn (by
default launch.ray_actors = 0, one actor per node stepping its envs in the preset's launch.n_workers
sampler processes, then two actors stepping their envs in-process). Prints both rates in env steps/s, their
ratio, each actor's own rate, and what one iteration moves through the object store (the weights
put once, the policy noise, the trajectories returned): the numbers docs/distributed.md plans
with. Rates are whole collects (Trainer.collect, bootstrap value included), not random actions.

On a machine shared with other work the wall-clock rates measure the share of the CPU each
layout wins as much as the layouts, so the CPU time each spends per 1,000 env steps is printed
too (local: the learner and its sampler workers; ray: the learner and the actors, Ray's own
daemons not counted) and the ratio of those, the rate each would have on equal, idle cores.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import tempfile
import time
from pathlib import Path

import torch

from cfohlr.config import PRESETS, VARIANTS, preset
from cfohlr.distributed import open_collector
from cfohlr.distributed.collector import cpu_seconds
from cfohlr.train import Trainer


def measure(trainer: Trainer, cfg, tasks: list, rounds: int) -> dict:
    """Alternate local and ray collects of the same tasks (ray: cfg.launch.ray_actors actors);
    the first round of each is a warm-up. Rates, CPU per 1k env steps, traffic."""
    steps = cfg.steps_per_iter
    remote = open_collector(cfg, **trainer.sizes)
    times: dict[str, list[float]] = {"local": [], "ray": []}
    cpu: dict[str, list[float]] = {"local": [], "ray": []}
    actor_rates: list[float] = []
    workers = trainer.sampler.worker_pids()
    try:
        for r in range(rounds):
            for name in ("local", "ray"):
                trainer.remote = remote if name == "ray" else None
                t0, c0, w0 = time.perf_counter(), time.process_time(), cpu_seconds(workers)
                trainer.collect(tasks)
                if r == 0:
                    continue
                times[name].append(time.perf_counter() - t0)
                used = time.process_time() - c0
                if name == "ray":
                    last = remote.last
                    actor_rates += [s / t for s, t in zip(last.actor_steps, last.actor_s)]
                    used += sum(last.actor_cpu_s)  # the actors and their sampler workers
                else:
                    used += cpu_seconds(workers) - w0
                cpu[name].append(used)
        stats = remote.last
    finally:
        trainer.remote = None
        remote.close()
    rate = {k: steps / statistics.median(v) for k, v in times.items()}
    cpu_per_k = {k: 1000 * statistics.median(v) / steps for k, v in cpu.items()}
    return {
        "actors": len(remote.blocks), "workers_per_actor": remote.n_workers,
        "local_steps_per_s": round(rate["local"], 1), "ray_steps_per_s": round(rate["ray"], 1),
        "ratio_ray_over_local": round(rate["ray"] / rate["local"], 3),
        "actor_steps_per_s": round(statistics.median(actor_rates), 1),
        "cpu_s_per_1k_steps": {k: round(v, 3) for k, v in cpu_per_k.items()},
        "cpu_ratio_local_over_ray": round(cpu_per_k["local"] / cpu_per_k["ray"], 3),
        "weights_put_bytes": stats.weights_bytes, "noise_bytes": stats.noise_bytes,
        "trajectories_returned_bytes": stats.returned_bytes,
        "collect_s": {k: [round(x, 2) for x in v] for k, v in times.items()},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="ml10", choices=list(PRESETS))
    parser.add_argument("--variant", default="cfohlr", choices=VARIANTS)
    parser.add_argument("--rounds", type=int, default=3, help="collects per backend, the first a warm-up")
    parser.add_argument("--actors", type=int, nargs="+", default=[0, 2],
                        help="ray layouts to measure, one after the other: actor counts (0: the "
                             "default, one per node); launch.n_workers is shared among the actors "
                             "(default 0 2)")
    parser.add_argument("--n-envs", type=int, default=None, help="envs per collect (default the preset's)")
    parser.add_argument("--horizon", type=int, default=None, help="steps per rollout (default the preset's)")
    args = parser.parse_args()
    if args.rounds < 2:
        parser.error("--rounds must be >= 2 (the first is a warm-up)")
    base = preset(args.preset)
    cfg = dataclasses.replace(base, variant=args.variant, env=dataclasses.replace(
        base.env, horizon=args.horizon or base.env.horizon, n_envs=args.n_envs or base.env.n_envs))
    steps = cfg.steps_per_iter
    layouts = []
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(cfg, Path(tmp) / "run", quiet=True)
        try:
            tasks = trainer.task_sampler.sample()
            torch.set_num_threads(cfg.launch.torch_threads)  # as Trainer.iteration collects
            for n in args.actors:
                layout = dataclasses.replace(cfg.launch, ray_actors=n)
                layouts.append(measure(trainer, dataclasses.replace(cfg, launch=layout), tasks,
                                       args.rounds))
        finally:
            trainer.sampler.close()
            trainer.lock.release()
    print(f"{args.preset} {args.variant}: {cfg.env.n_envs} envs x {cfg.env.meta_episode_len} steps "
          f"per collect, local sampler with {cfg.launch.n_workers} workers")
    for m in layouts:
        print(f"ray {m['actors']} actor(s) x {m['workers_per_actor']} sampler workers: "
              f"{m['ray_steps_per_s']:.0f} env steps/s ({m['actor_steps_per_s']:.0f} per actor); "
              f"local, interleaved: {m['local_steps_per_s']:.0f}; ratio {m['ratio_ray_over_local']:.2f} "
              f"(wall clock); CPU per 1,000 env steps ray {m['cpu_s_per_1k_steps']['ray']:.3f} s, "
              f"local {m['cpu_s_per_1k_steps']['local']:.3f} s: ratio on equal idle cores "
              f"{m['cpu_ratio_local_over_ray']:.2f}")
    m = layouts[-1]
    print(f"per iteration: weights put {m['weights_put_bytes'] / 1e6:.2f} MB once, noise "
          f"{m['noise_bytes'] / 1e6:.2f} MB, trajectories returned "
          f"{m['trajectories_returned_bytes'] / 1e6:.2f} MB ({steps} env steps)")
    print(json.dumps({"preset": args.preset, "variant": args.variant, "n_envs": cfg.env.n_envs,
                      "n_workers": cfg.launch.n_workers, "horizon": cfg.env.horizon,
                      "n_roll": cfg.env.n_roll, "env_steps_per_collect": steps, "layouts": layouts}))


if __name__ == "__main__":
    main()
