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
  offset, a few cm in z);
- how much of the goal a linear read-out of the belief (posterior mean and log-variance) gives:
  leave-one-out least squares from the belief after 50 / 500 / 1000 steps to the goal, as a
  mean error in metres against always predicting the mean goal;
- for an agent with a task decoder (--experimental.task-decoder.coef > 0), how far the decoder's goal estimate
  at the posterior mean is from the goal after 1 / 50 / 500 / 1000 steps (what a
  "posterior+goal" policy is given), against where the policy took the hand.
"""

from __future__ import annotations

import argparse
import pickle

import numpy as np
import torch

from cfohlr import checkpoint as ckpt_io
from cfohlr.language import embed_instructions
from cfohlr.rollout import run_meta_episodes
from cfohlr.tasks import load_benchmark, open_sampler, select_tasks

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
    ap.add_argument("--trace", type=int, default=0, metavar="N",
                    help="also print hand position, reward and action of the first N goals at "
                         "a few steps")
    args = ap.parse_args()

    ck = ckpt_io.load(args.checkpoint, device="cpu")
    if ck.cfg.env.benchmark != "ml1" or ck.cfg.env.ml1_class != "reach-v3":
        raise SystemExit(f"{args.checkpoint} was not trained on ML1 reach-v3")
    bench = load_benchmark(ck.cfg.env)
    tasks = select_tasks(bench, "train", None, args.goals)
    goals = np.array([np.asarray(pickle.loads(t.task.data)["rand_vec"])[3:6] for t in tasks])
    instr, _ = embed_instructions(ck.cfg, bench.instructions)
    H = ck.cfg.env.horizon
    hand = np.zeros((len(tasks), 2 * H, 3))
    reward = np.zeros((len(tasks), 2 * H))
    action = np.zeros((len(tasks), 2 * H, 4))

    def hook(res, step) -> None:
        n, lo = step.n_valid, step.task_offset
        hand[lo:lo + n, step.t] = res.next_obs[:n, :3]
        reward[lo:lo + n, step.t] = res.reward[:n]
        action[lo:lo + n, step.t] = step.env_action[:n].cpu().numpy()

    with open_sampler(ck.cfg, len(tasks)) as sampler:
        res = run_meta_episodes(ck.agent, tasks, sampler, instr if ck.cfg.use_language else None,
                                ck.policy_obs_rms,
                                deterministic=not args.stochastic, seed=0, on_step=hook,
                                record_latents=True)
    dist = distance_from_reward(reward, goals)
    fmt = {"float_kind": lambda v: f"{v:+.3f}"}
    for i in range(min(args.trace, len(tasks))):
        print(f"goal {np.array2string(goals[i], formatter=fmt)}  success r1 / r2 "
              f"{res.success[i, 0]:.0f} / {res.success[i, 1]:.0f}")
        for t in (0, 10, 20, 40, 80, 150, 300, H - 1, H + 40, 2 * H - 1):
            print(f"  step {t:4d}  hand {np.array2string(hand[i, t], formatter=fmt)}  "
                  f"reward {reward[i, t]:5.2f}  action {np.array2string(action[i, t], formatter=fmt)}")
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
    L = ck.agent.latent_dim
    base = np.linalg.norm(goals - goals.mean(0), axis=1).mean()
    for t in (50, H, 2 * H):
        err = loo_linear_error(res.feats[:, t, :2 * L].astype(np.float64), goals)
        print(f"belief after {t:>4} steps: linear read-out of the goal, leave-one-out error "
              f"{err:.3f} m (predicting the mean goal: {base:.3f} m)")
    agent = ck.agent
    if agent.task_decoder is not None:
        # After 1 step the encoder has seen one transition: what it knows then comes from the
        # observation (objects included), not from rewards along a path.
        for t in (1, 50, H, 2 * H):
            with torch.no_grad():  # feats[..., :L] is the (moment-matched) posterior mean
                g = agent.task_decoder(torch.as_tensor(res.feats[:, t, :L]).float())
                g = (g * agent.task_decoder.goal_std + agent.task_decoder.goal_mean).numpy()
            d = np.linalg.norm(g - goals, axis=-1)
            print(f"decoded goal after {t:>4} steps: error mean {d.mean():.3f} m  median "
                  f"{np.median(d):.3f} m  <= 5 cm {np.mean(d <= 0.05):.0%}")


def loo_linear_error(x: np.ndarray, y: np.ndarray) -> float:
    """Mean Euclidean error of leave-one-out least squares y ~ [x, 1]: x (N, F), y (N, 3)."""
    x1 = np.hstack([x, np.ones((len(x), 1))])
    errs = []
    for i in range(len(x)):
        keep = np.arange(len(x)) != i
        w, *_ = np.linalg.lstsq(x1[keep], y[keep], rcond=None)
        errs.append(np.linalg.norm(x1[i] @ w - y[i]))
    return float(np.mean(errs))


if __name__ == "__main__":
    main()
