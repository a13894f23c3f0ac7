"""How much of the hidden goal the belief holds: the posterior the policy sees, or the GRU state?

    .venv/bin/python benchmarks/belief_probe.py RUN_OR_CHECKPOINT [--goals 50]

Runs one meta-episode (mean actions) per goal of the ML1-reach train and test splits, records the
belief features the policy reads (posterior mean and log-variance, (2 L,)) and the encoder's GRU
state ((H,), what an RL2-style policy would read) after t transitions, fits a ridge regression
from each to the goal on the train goals and prints its mean error (m) on the test goals, for a
few ridge strengths (inputs standardised with the train statistics). A read-out error well
below the success radius (5 cm) says the information is there for the policy to use.
"""

from __future__ import annotations

import argparse
import pickle

import numpy as np
import torch

from cfohlr import checkpoint as ckpt_io
from cfohlr.language import embed_instructions
from cfohlr.rollout import open_sampler, run_meta_episodes, select_tasks
from cfohlr.tasks import load_benchmark

STEPS = (50, 200, 500, 1000)
RIDGE = (1.0, 10.0, 100.0)


def collect(ck: ckpt_io.Checkpoint, split: str, goals: int
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """-> goals (N, 3), belief features (N, T + 1, 2 L), GRU states (N, T, H), success (N, 2)."""
    bench = load_benchmark(ck.cfg.env)
    tasks = select_tasks(bench, split, None, goals)
    goal = np.array([np.asarray(pickle.loads(t.task.data)["rand_vec"])[3:6] for t in tasks])
    instr, _ = embed_instructions(ck.cfg, bench.instructions)
    states: list[torch.Tensor] = []
    step = ck.agent.encoder_step

    def recording_step(next_obs, action, reward, hidden):
        feat, hidden = step(next_obs, action, reward, hidden)
        states.append(hidden.cpu().clone())
        return feat, hidden

    ck.agent.encoder_step = recording_step
    try:
        with open_sampler(ck.cfg, len(tasks)) as sampler:
            B = sampler.n_envs
            res = run_meta_episodes(ck.agent, tasks, sampler,
                                    instr if ck.cfg.use_language else None,
                                    ck.obs_rms if ck.cfg.ppo.norm_obs else None,
                                    deterministic=True, seed=0, record_latents=True)
    finally:
        ck.agent.encoder_step = step
    T = ck.cfg.env.n_roll * ck.cfg.env.horizon
    hs = torch.stack(states).view(-1, T, B, states[0].shape[-1])       # (batches, T, B, H)
    hs = hs.permute(0, 2, 1, 3).reshape(-1, T, hs.shape[-1])[: len(tasks)].numpy()
    L = ck.agent.latent_dim
    return goal, res.feats[..., : 2 * L], hs, res.success


def ridge_error(x_fit: np.ndarray, y_fit: np.ndarray, x: np.ndarray, y: np.ndarray,
                strength: float) -> float:
    """Mean Euclidean error on (x, y) of ridge y ~ [x, 1] fit on (x_fit, y_fit), x standardised."""
    # Inputs (nearly) constant on the fit goals carry nothing to fit, and standardising them
    # would blow up their test values (a saturated GRU unit): leave them out.
    sd = x_fit.std(0)
    keep = sd > 1e-4 * max(float(sd.max()), 1e-12)
    x_fit, x, sd = x_fit[:, keep], x[:, keep], sd[keep]
    mu = x_fit.mean(0)
    a = np.hstack([(x_fit - mu) / sd, np.ones((len(x_fit), 1))])
    b = np.hstack([(x - mu) / sd, np.ones((len(x), 1))])
    reg = strength * np.eye(a.shape[1])
    reg[-1, -1] = 0.0  # no penalty on the intercept
    w = np.linalg.solve(a.T @ a + reg, a.T @ y_fit)
    return float(np.linalg.norm(b @ w - y, axis=1).mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--goals", type=int, default=50)
    args = ap.parse_args()
    ck = ckpt_io.load(args.checkpoint, device="cpu")
    if ck.cfg.env.benchmark != "ml1" or ck.cfg.env.ml1_class != "reach-v3":
        raise SystemExit(f"{args.checkpoint} was not trained on ML1 reach-v3")
    g_fit, f_fit, h_fit, s_fit = collect(ck, "train", args.goals)
    g, f, h, s = collect(ck, "test", args.goals)
    print(f"{args.checkpoint}: env steps {ck.meta.get('env_steps')}, mean actions; success "
          f"r1 / r2: train {s_fit[:, 0].mean():.0%} / {s_fit[:, 1].mean():.0%}, "
          f"test {s[:, 0].mean():.0%} / {s[:, 1].mean():.0%}")
    base = np.linalg.norm(g - g_fit.mean(0), axis=1).mean()
    print(f"read-out fit on {len(g_fit)} train goals, error on {len(g)} test goals "
          f"(the mean train goal errs by {base:.3f} m)")
    print(f"{'after t steps':>13}  {'ridge':>6}  {'posterior (2L)':>15}  {'GRU state (H)':>14}")
    for t in STEPS:
        for lam in RIDGE:
            e_post = ridge_error(f_fit[:, t], g_fit, f[:, t], g, lam)
            e_gru = ridge_error(h_fit[:, t - 1], g_fit, h[:, t - 1], g, lam)
            print(f"{t:>13}  {lam:>6g}  {e_post:>13.3f} m  {e_gru:>12.3f} m")


if __name__ == "__main__":
    main()
