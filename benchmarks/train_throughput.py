"""Trainer env-steps/s on ML10 against a CleanRL-style PPO and the sampler's random-action rate,
in one run, with the CPU time each part takes (what bounds the rest on a small machine).

    .venv/bin/python benchmarks/train_throughput.py [--iterations 3] [--variants cfohlr varibad]
        [--meta-episodes 5] [--peer-iterations 2] [--device cuda]
        [--sdvt-ratio 1.0] [--no-peer] [--update-threads 1] [--before "$SHIPPED_VAE"]

sdvt and ldm (issue 34) go in --variants like the others: sdvt with every timed iteration virtual
(--sdvt-ratio 1: the cost of SDVT's virtual iterations; its own schedule makes almost none
virtual at these budgets), ldm with its default one mixture env of ten. million (issue 35): its
acting is the collect phase, its V-MPO update the "PPO" column (it has no VAE).

Rows, all on the ML10 train mix (one task of each of the 10 classes, goal hidden):
- the sampler with random actions (10 envs, the config's workers), over --meta-episodes;
- the trainer per variant, end to end (collection + VAE update + PPO update; the first iteration,
  which builds the envs, is left out);
- benchmarks/cleanrl_ppo.py, a plain single-file PPO (SyncVectorEnv over the same 10 envs in one
  process, 256-256 MLP, 2048 steps per env, 10 epochs x 32 minibatches), first iteration left out;
- the ratios trainer / peer and trainer / random.
CPU columns: seconds of CPU per 10,000 env steps in the main process (all its threads) and in
the sampler's workers, split by phase. On C cores, (main + workers) / C bounds the wall time of
perfectly overlapped work from below. Peak RSS of the main process and the largest worker.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import math
import os
import resource
import shlex
import statistics
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from cfohlr.cli.config_args import parse_config
from cfohlr.config import VirtualConfig, preset
from cfohlr.million_train import MillionTrainer
from cfohlr.tasks import Sampler, load_benchmark
from cfohlr.train import Trainer

_TICK = os.sysconf("SC_CLK_TCK")


def cpu_of(pids: list[int]) -> float:
    """CPU seconds (user + system) used so far by the processes `pids` (Linux /proc)."""
    total = 0
    for pid in pids:
        with open(f"/proc/{pid}/stat") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
        total += int(fields[11]) + int(fields[12])  # utime, stime
    return total / _TICK


def ml10_mix(cfg) -> list:
    by_class = {}
    for t in load_benchmark(cfg.env).train_tasks:
        by_class.setdefault(t.category, t)
    return list(by_class.values())[: cfg.env.n_envs]


def random_action_rate(cfg, meta_episodes: int) -> tuple[float, float]:
    """(steps/s, worker CPU-s per 10k steps) of random actions over whole meta-episodes."""
    tasks = ml10_mix(cfg)
    rng = np.random.default_rng(0)
    with Sampler.from_config(cfg.env, cfg.launch, 0) as sampler:
        sampler.set_tasks(tasks)
        sampler.reset()
        sampler.step(rng.uniform(-1, 1, (cfg.env.n_envs, 4)).astype(np.float32))  # warm-up
        cpu0, t0, steps = cpu_of(sampler.worker_pids()), time.perf_counter(), 0
        for _ in range(meta_episodes):
            sampler.set_tasks(tasks)
            sampler.reset()
            for _ in range(cfg.env.meta_episode_len):
                sampler.step(rng.uniform(-1, 1, (cfg.env.n_envs, 4)).astype(np.float32))
                steps += cfg.env.n_envs
        wall = time.perf_counter() - t0
        return steps / wall, 1e4 * (cpu_of(sampler.worker_pids()) - cpu0) / steps


class PhaseClock:
    """Wall and CPU time of the trainer's phases, by wrapping its bound methods."""

    def __init__(self, trainer: Trainer) -> None:
        self.wall: dict[str, float] = defaultdict(float)
        self.cpu: dict[str, float] = defaultdict(float)
        self.workers = 0.0
        self.trainer = trainer
        for name in ("collect", "update_vae", "update_policy"):
            if hasattr(trainer, name):  # million has no VAE
                setattr(trainer, name, self._timed(name, getattr(trainer, name)))

    def _timed(self, name, fn):
        def run(*args, **kwargs):
            w0, c0 = time.perf_counter(), time.process_time()
            k0 = cpu_of(self.trainer.sampler.worker_pids()) if name == "collect" else 0.0
            out = fn(*args, **kwargs)
            self.wall[name] += time.perf_counter() - w0
            self.cpu[name] += time.process_time() - c0
            if name == "collect":
                self.workers += cpu_of(self.trainer.sampler.worker_pids()) - k0
            return out
        return run

    def reset(self) -> None:
        self.wall.clear()
        self.cpu.clear()
        self.workers = 0.0


def trainer_rate(cfg, iterations: int) -> dict[str, float]:
    cfg = dataclasses.replace(
        cfg, train=dataclasses.replace(cfg.train, total_env_steps=10**9),
        launch=dataclasses.replace(cfg.launch, checkpoint_every=10**6))
    with tempfile.TemporaryDirectory() as tmp:
        trainer = (MillionTrainer if cfg.variant == "million" else Trainer)(
            cfg, Path(tmp) / "run", quiet=True)
        clock = PhaseClock(trainer)
        try:
            trainer.iteration()  # builds the envs, warms up
            clock.reset()
            t0 = time.perf_counter()
            c0 = time.process_time()
            for _ in range(iterations):
                trainer.iteration()
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        finally:
            trainer.close()
            trainer.folder.release()
    steps = iterations * cfg.steps_per_iter
    per = 1e4 / steps
    return {"steps_per_s": steps / wall, "collect_share": clock.wall["collect"] / wall,
            "main_cpu": per * cpu, "workers_cpu": per * clock.workers,
            "collect_cpu": per * clock.cpu["collect"], "vae_cpu": per * clock.cpu["update_vae"],
            "ppo_cpu": per * clock.cpu["update_policy"], "vae_wall": per * clock.wall["update_vae"],
            "ppo_wall": per * clock.wall["update_policy"], "collect_wall": per * clock.wall["collect"]}


def peer_rate(cfg, iterations: int) -> dict[str, float]:
    import cleanrl_ppo

    c0 = time.process_time()
    rates = cleanrl_ppo.train([t.task for t in ml10_mix(cfg)], iterations + 1)
    cpu = time.process_time() - c0
    steps = cleanrl_ppo.Args().num_envs * cleanrl_ppo.Args().num_steps
    kept = rates[1:]
    return {"steps_per_s": statistics.fmean(kept) if kept else rates[0],
            "main_cpu": 1e4 * cpu / (steps * len(rates))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=3,
                        help="trainer iterations per variant, after one warm-up")
    parser.add_argument("--variants", nargs="+", default=["cfohlr", "varibad"])
    parser.add_argument("--meta-episodes", type=int, default=5, help="random-action meta-episodes")
    parser.add_argument("--peer-iterations", type=int, default=2,
                        help="CleanRL-style PPO iterations after one warm-up")
    parser.add_argument("--sdvt-ratio", type=float, default=1.0,
                        help="sdvt's probability that a timed iteration is virtual (virtual.ratio)")
    parser.add_argument("--no-peer", action="store_true",
                        help="skip the random-action and CleanRL-style rows (ratios to them blank)")
    parser.add_argument("--update-threads", type=int, default=0,
                        help="launch.update_threads (0: all cores; 1 as the budget runs train)")
    parser.add_argument("--before", default="", metavar="FLAGS",
                        help="also time each variant with these `cfohlr train` config flags, in the "
                             "same run (e.g. \"$SHIPPED_VAE\": the VAE settings before issue 32)")
    parser.add_argument("--device", default="cpu",
                        help="the trainer's device (cuda: acting and updates on the GPU)")
    args = parser.parse_args()
    cfg = preset("ml10")
    cfg = dataclasses.replace(cfg, launch=dataclasses.replace(
        cfg.launch, device=args.device, update_threads=args.update_threads))
    print(f"load average at start: {os.getloadavg()[0]:.1f}; {os.cpu_count()} CPUs; device {args.device}")
    print(f"{'what':<38} {'steps/s':>8} {'/peer':>6} {'/random':>8}  CPU-s per 10k steps")
    if args.no_peer:
        random_rate, peer = math.nan, {"steps_per_s": math.nan}
    else:
        random_rate, random_cpu = random_action_rate(cfg, args.meta_episodes)
        peer = peer_rate(cfg, args.peer_iterations)
        print(f"{'sampler, random actions':<38} {random_rate:>8,.0f} "
              f"{random_rate / peer['steps_per_s']:>6.2f} {1:>8.2f}  workers {random_cpu:.1f}")
        print(f"{'CleanRL-style PPO (one process)':<38} {peer['steps_per_s']:>8,.0f} {1:>6.2f} "
              f"{peer['steps_per_s'] / random_rate:>8.2f}  main {peer['main_cpu']:.1f}")
    settings = [("", cfg)]
    if args.before:
        settings.append((" (--before)", parse_config(cfg, shlex.split(args.before),
                                                      prog="train_throughput.py --before")))
    for variant, (label, base) in itertools.product(args.variants, settings):
        virtual = (VirtualConfig(ratio=args.sdvt_ratio, ratio_per_1e8=0.0)
                   if variant == "sdvt" else VirtualConfig())
        r = trainer_rate(dataclasses.replace(base, variant=variant, virtual=virtual),
                         max(1, args.iterations))
        name = f"trainer {variant}{label}"
        split = f" (acting {r['collect_cpu']:.1f}, VAE {r['vae_cpu']:.1f}, PPO {r['ppo_cpu']:.1f})"
        print(f"{name:<38} {r['steps_per_s']:>8,.0f} {r['steps_per_s'] / peer['steps_per_s']:>6.2f} "
              f"{r['steps_per_s'] / random_rate:>8.2f}  main {r['main_cpu']:.1f}{split} + workers "
              f"{r['workers_cpu']:.1f}; wall s: collect {r['collect_wall']:.1f}"
              + f", VAE {r['vae_wall']:.1f}, PPO {r['ppo_wall']:.1f}")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024**2
    bound = peak + cfg.launch.n_workers * children
    print(f"peak RSS: main process {peak:.2f} GB, largest worker {children:.2f} GB "
          f"(ML10 training: main + {cfg.launch.n_workers} workers <= {bound:.2f} GB)")
    print(f"load average at end: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
