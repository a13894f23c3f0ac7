"""Success of one task class along a path from its own instruction to another class's.

    .venv/bin/python benchmarks/gate_path.py CHECKPOINT --task window-open-v3 --toward sweep-v3
        [--points 5] [--goals 40]

The gate reads e(lambda) = normalise((1 - lambda) e_own + lambda e_other) for the task's class
(the other classes keep theirs); everything else is the checkpoint's evaluation (train split, the
first --goals goals, mean action, H = 500, seed 0). At lambda = 0 the rows reproduce eval.json's
own-instruction success of the class, at lambda = 1 the success with the other class's text (the
shuffled ablation where that is the text the class got). Between them: whether success changes
monotonically as the gate moves from one expert mix to the other, i.e. whether a gradient step
on the gate from the own mix leads towards the better one. Returns are raw reward sums per
rollout (what PPO maximises, where success is what the benchmark scores).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from cfohlr import checkpoint as ckpt_io
from cfohlr.language import embed_instructions
from cfohlr.rollout import run_meta_episodes
from cfohlr.tasks import load_benchmark, open_sampler, select_tasks


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--task", required=True, help="the task class evaluated, e.g. window-open-v3")
    ap.add_argument("--toward", required=True, help="the class whose instruction the path ends at")
    ap.add_argument("--points", type=int, default=5, help="lambdas from 0 to 1 (default 5)")
    ap.add_argument("--goals", type=int, default=40, help="goals of the class (default 40)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    ck = ckpt_io.load(args.checkpoint, device="cpu")
    if ck.agent.gate is None:
        raise SystemExit(f"{args.checkpoint}: the {ck.cfg.variant} variant has no instruction gate")
    bench = load_benchmark(ck.cfg.env)
    for c in (args.task, args.toward):
        if c not in bench.categories:
            raise SystemExit(f"unknown task class {c!r}; choose from {', '.join(bench.categories)}")
    instr, _ = embed_instructions(ck.cfg, bench.instructions)
    tasks = select_tasks(bench, "train", [args.task], args.goals)
    own, other = instr[args.task], instr[args.toward]
    obs_rms = ck.policy_obs_rms
    print(f"{args.checkpoint}: {args.task} ({len(tasks)} goals) with its instruction moved "
          f"towards {args.toward}'s")
    print(f"{'lambda':>6}  {'gate (experts 0..K-1)':<30} {'success r1 %':>12} {'success r2 %':>12} "
          f"{'return r1':>10} {'return r2':>10}")
    for lam in np.linspace(0.0, 1.0, args.points):
        e = torch.nn.functional.normalize((1 - lam) * own + lam * other, dim=-1)
        with torch.no_grad():
            alpha = ck.agent.gate_weights(e[None])[0]
        with open_sampler(ck.cfg, len(tasks), seed=0) as sampler:
            res = run_meta_episodes(ck.agent, tasks, sampler, {**instr, args.task: e}, obs_rms,
                                    deterministic=True, seed=0)
        success = np.asarray(res.success, dtype=np.float64).mean(axis=0)
        returns = np.asarray(res.returns, dtype=np.float64).mean(axis=0)
        gate = " ".join(f"{a:.2f}" for a in alpha.tolist())
        print(f"{lam:>6.2f}  {gate:<30} {100 * success[0]:>12.1f} {100 * success[1]:>12.1f} "
              f"{returns[0]:>10.1f} {returns[1]:>10.1f}", flush=True)


if __name__ == "__main__":
    main()
