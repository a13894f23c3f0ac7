"""Collection rate of the ray backend against the local shared-memory sampler, in one run.

    .venv/bin/python benchmarks/ray_throughput.py [--preset ml10] [--variant cfohlr] [--rounds 3]
        [--actors 0] [--n-envs B] [--horizon H]

One trainer (the preset's envs, workers and agent) collects the same tasks with the local sampler
and with Ray actors (started on this machine, or the RAY_ADDRESS cluster), alternating, the first
round of each a warm-up (envs built, actors started). Prints both rates in env steps/s, their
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="ml10", choices=list(PRESETS))
    parser.add_argument("--variant", default="cfohlr", choices=VARIANTS)
    parser.add_argument("--rounds", type=int, default=3, help="collects per backend, the first a warm-up")
    parser.add_argument("--actors", type=int, default=0, help="ray actors (0: one per CPU Ray has)")
    parser.add_argument("--n-envs", type=int, default=None, help="envs per collect (default the preset's)")
    parser.add_argument("--horizon", type=int, default=None, help="steps per rollout (default the preset's)")
    args = parser.parse_args()
    if args.rounds < 2:
        parser.error("--rounds must be >= 2 (the first is a warm-up)")
    base = preset(args.preset)
    cfg = dataclasses.replace(base, variant=args.variant, env=dataclasses.replace(
        base.env, horizon=args.horizon or base.env.horizon, n_envs=args.n_envs or base.env.n_envs,
        ray_actors=args.actors))
    steps = cfg.steps_per_iter
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(cfg, Path(tmp) / "run", quiet=True)
        remote = open_collector(cfg, **trainer.sizes)
        try:
            tasks = trainer.task_sampler.sample()
            times: dict[str, list[float]] = {"local": [], "ray": []}
            cpu: dict[str, list[float]] = {"local": [], "ray": []}
            actor_rates: list[float] = []
            workers = trainer.sampler.worker_pids()
            torch.set_num_threads(cfg.train.torch_threads)  # as Trainer.iteration collects
            for r in range(args.rounds):
                for name in ("local", "ray"):
                    trainer.remote = remote if name == "ray" else None
                    t0, c0, w0 = time.perf_counter(), time.process_time(), cpu_seconds(workers)
                    trainer.collect(tasks)
                    if r > 0:
                        times[name].append(time.perf_counter() - t0)
                        used = time.process_time() - c0
                        if name == "ray":
                            last = remote.last
                            actor_rates += [s / t for s, t in zip(last.actor_steps, last.actor_s)]
                            used += sum(last.actor_cpu_s)
                        else:
                            used += cpu_seconds(workers) - w0
                        cpu[name].append(used)
            stats = remote.last
        finally:
            trainer.remote = None
            remote.close()
            trainer.sampler.close()
            trainer.lock.release()
    rate = {k: steps / statistics.median(v) for k, v in times.items()}
    cpu_per_k = {k: 1000 * statistics.median(v) / steps for k, v in cpu.items()}
    result = {
        "preset": args.preset, "variant": args.variant, "n_envs": cfg.env.n_envs,
        "n_workers": cfg.env.n_workers, "horizon": cfg.env.horizon, "n_roll": cfg.env.n_roll,
        "actors": len(remote.blocks), "env_steps_per_collect": steps,
        "local_steps_per_s": round(rate["local"], 1), "ray_steps_per_s": round(rate["ray"], 1),
        "ratio_ray_over_local": round(rate["ray"] / rate["local"], 3),
        "actor_steps_per_s": round(statistics.median(actor_rates), 1),
        "cpu_s_per_1k_steps": {k: round(v, 3) for k, v in cpu_per_k.items()},
        "cpu_ratio_local_over_ray": round(cpu_per_k["local"] / cpu_per_k["ray"], 3),
        "weights_put_bytes": stats.weights_bytes, "noise_bytes": stats.noise_bytes,
        "trajectories_returned_bytes": stats.returned_bytes,
        "collect_s": {k: [round(x, 2) for x in v] for k, v in times.items()},
    }
    print(f"local sampler ({cfg.env.n_workers} workers): {rate['local']:8.0f} env steps/s")
    print(f"ray backend ({result['actors']} actors):     {rate['ray']:8.0f} env steps/s "
          f"({result['actor_steps_per_s']:.0f} per actor)")
    print(f"ratio ray / local: {result['ratio_ray_over_local']:.2f} (wall clock)")
    print(f"CPU per 1,000 env steps: local {cpu_per_k['local']:.3f} s, ray {cpu_per_k['ray']:.3f} s; "
          f"ratio on equal idle cores {result['cpu_ratio_local_over_ray']:.2f}")
    print(f"per iteration: weights put {stats.weights_bytes / 1e6:.2f} MB once, noise "
          f"{stats.noise_bytes / 1e6:.2f} MB, trajectories returned {stats.returned_bytes / 1e6:.2f} MB "
          f"({steps} env steps)")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
