"""Where an ML1-reach policy puts the hand, against the hidden goal: does it use what it inferred?

    .venv/bin/python benchmarks/reach_traces.py RUN_OR_CHECKPOINT [--goals 50] [--stochastic]

Runs one meta-episode per train goal (mean actions unless --stochastic) and prints
- the hand-goal distance at the end of each rollout and its minimum over rollout 1, recovered
  from the reward (reach-v3: r = 10 * tolerance(d, (0, 0.05), margin=|hand_init - goal|,
  long_tail), so d = 0.05 + margin * sqrt((10 / r - 1) / 9) for r < 10), the distance the
  success test uses;
- per axis, the slope and correlation of the final end-effector position on the goal: a policy
  that knows the goal has slope ~1, one that goes to the same place for every goal has slope 0,
  and a slope between says the hand follows the goal only partly (a posterior mean shrunk
  toward the middle of the goal region);
- the mean of (end position - goal) per axis (it includes the fixed end-effector-to-fingertip
  offset, a few cm in z).
"""

from __future__ import annotations

import argparse
import pickle

import numpy as np

from cfohlr import checkpoint as ckpt_io
from cfohlr.rollout import open_sampler, run_meta_episodes, select_tasks
from cfohlr.tasks import load_benchmark
from cfohlr.train import embed_instructions

HAND_INIT = np.array([0.0, 0.6, 0.2])  # reach-v3's hand_init_pos


def distance_from_reward(reward: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Fingertip-goal distance (m) from reach-v3 rewards (N, T) for goals (N, 3); <= 0.05
    where the reward is 10 (inside the success radius, where it carries no distance)."""
    margin = np.linalg.norm(HAND_INIT - goal, axis=-1)[..., None]
    r = np.clip(reward, 1e-6, 10.0)
    return 0.05 + margin * np.sqrt(np.maximum(10.0 / r - 1.0, 0.0) / 9.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--goals", type=int, default=50)
    ap.add_argument("--stochastic", action="store_true", help="sample actions (seed 0)")
    args = ap.parse_args()

    ck = ckpt_io.load(args.checkpoint, device="cpu")
    if ck.cfg.env.benchmark != "ml1" or ck.cfg.env.ml1_class != "reach-v3":
        raise SystemExit(f"{args.checkpoint} was not trained on ML1 reach-v3")
    bench = load_benchmark(ck.cfg.env)
    tasks = select_tasks(bench, "train", None, args.goals)
    goals = np.array([np.asarray(pickle.loads(t.task.data)["rand_vec"])[3:6] for t in tasks])
    instr, _ = embed_instructions(ck.cfg, bench)
    H = ck.cfg.env.horizon
    hand = np.zeros((len(tasks), 2 * H, 3))
    reward = np.zeros((len(tasks), 2 * H))

    def hook(res, step) -> None:
        n, lo = step.n_valid, step.task_offset
        hand[lo:lo + n, step.t] = res.next_obs[:n, :3]
        reward[lo:lo + n, step.t] = res.reward[:n]

    with open_sampler(ck.cfg, len(tasks)) as sampler:
        res = run_meta_episodes(ck.agent, tasks, sampler, instr if ck.cfg.use_language else None,
                                ck.obs_rms if ck.cfg.ppo.norm_obs else None,
                                deterministic=not args.stochastic, seed=0, on_step=hook)
    dist = distance_from_reward(reward, goals)
    mode = "sampled actions" if args.stochastic else "mean actions"
    print(f"{args.checkpoint}: {len(tasks)} train goals, {mode}, "
          f"env steps {ck.meta.get('env_steps')}")
    print(f"success (any step)   rollout 1 {res.success[:, 0].mean():.0%}   "
          f"rollout 2 {res.success[:, 1].mean():.0%}")
    for name, d in (("end of rollout 1", dist[:, H - 1]), ("end of rollout 2", dist[:, -1]),
                    ("min over rollout 1", dist[:, :H].min(1))):
        print(f"distance {name:<19} mean {d.mean():.3f} m  median {np.median(d):.3f} m  "
              f"<= 5 cm {np.mean(d <= 0.0501):.0%}")
    end = hand[:, -1]
    print(f"goal spread (std)  {np.array2string(goals.std(0), precision=3)} m;  "
          f"end spread {np.array2string(end.std(0), precision=3)} m")
    for k, axis in enumerate("xyz"):
        slope = np.polyfit(goals[:, k], end[:, k], 1)[0]
        corr = np.corrcoef(goals[:, k], end[:, k])[0, 1]
        print(f"axis {axis}: slope of end position on goal {slope:+.2f}, correlation {corr:+.2f}, "
              f"mean (end - goal) {np.mean(end[:, k] - goals[:, k]):+.3f} m")


if __name__ == "__main__":
    main()
