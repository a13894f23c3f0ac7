"""How much of the hidden goal the belief holds: the posterior the policy sees, or the GRU state?

    .venv/bin/python benchmarks/belief_probe.py RUN_OR_CHECKPOINT [--goals 50]

Runs one meta-episode (mean actions) per goal of the ML1-reach train and test splits, records the
belief features the policy reads (posterior mean and log-variance, (2 L,)) and the encoder's GRU
state ((H,), what an RL2-style policy would read) after t transitions, fits a ridge regression
from each to the goal on the train goals and prints its mean error (m) on the test goals, for a
few ridge strengths (inputs standardised with the train statistics). A read-out error well
below the success radius (5 cm) says the information is there for the policy to use.

Then the object-hashing diagnostic: reach-v3's puck never moves, and its position (obs[4:7], and
its previous-frame copy obs[22:25]) differs per task, so it names the task from t = 1 without any
reward. The train meta-episodes are re-encoded with the puck columns of another episode (episode i
gets those of episode i + 1) and the posterior mean moves by `swap`; `between` is the mean
distance between two episodes' posterior means. swap / between near 1: the belief is a key of the
puck, not an estimate of the goal; near 0: the puck does not move it.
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

STEPS = (50, 200, 500, 1000)
PUCK_COLUMNS = (*range(4, 7), *range(22, 25))
"""reach-v3's object position in the observation, this frame and the previous one."""
RIDGE = (1.0, 10.0, 100.0)


def collect(ck: ckpt_io.Checkpoint, split: str, goals: int
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, tuple[torch.Tensor, ...]]:
    """-> goals (N, 3), belief features (N, T + 1, 2 L), GRU states (N, T, H), success (N, 2),
    and the encoder's inputs (next_obs (T, N, obs_dim), actions (T, N, act_dim), rewards
    (T, N, 1)) as it read them."""
    bench = load_benchmark(ck.cfg.env)
    tasks = select_tasks(bench, split, None, goals)
    goal = np.array([np.asarray(pickle.loads(t.task.data)["rand_vec"])[3:6] for t in tasks])
    instr, _ = embed_instructions(ck.cfg, bench.instructions)
    states: list[torch.Tensor] = []
    inputs: list[tuple[torch.Tensor, ...]] = []
    step = ck.agent.encoder_step

    def recording_step(next_obs, action, reward, hidden):
        feat, hidden = step(next_obs, action, reward, hidden)
        states.append(hidden.cpu().clone())
        inputs.append((next_obs.cpu().clone(), action.cpu().clone(), reward.cpu().clone()))
        return feat, hidden

    ck.agent.encoder_step = recording_step
    try:
        with open_sampler(ck.cfg, len(tasks)) as sampler:
            B = sampler.n_envs
            res = run_meta_episodes(ck.agent, tasks, sampler,
                                    instr if ck.cfg.use_language else None,
                                    ck.policy_obs_rms,
                                    deterministic=True, seed=0, record_latents=True)
    finally:
        ck.agent.encoder_step = step
    T = ck.cfg.env.n_roll * ck.cfg.env.horizon
    hs = torch.stack(states).view(-1, T, B, states[0].shape[-1])       # (batches, T, B, H)
    hs = hs.permute(0, 2, 1, 3).reshape(-1, T, hs.shape[-1])[: len(tasks)].numpy()

    def by_episode(k: int) -> torch.Tensor:  # (T, N, dim), the batches side by side
        x = torch.stack([i[k] for i in inputs]).view(-1, T, B, inputs[0][k].shape[-1])
        return x.permute(1, 0, 2, 3).reshape(T, -1, x.shape[-1])[:, : len(tasks)]

    L = ck.agent.latent_dim
    return goal, res.feats[..., : 2 * L], hs, res.success, tuple(by_episode(k) for k in range(3))


def puck_swap(ck: ckpt_io.Checkpoint, inputs: tuple[torch.Tensor, ...], t: int
              ) -> tuple[float, float]:
    """(swap, between) at t transitions: the mean distance between each episode's posterior mean
    and the one it gets with the next episode's puck columns, and the mean distance between the
    posterior means of two different episodes. inputs as collect returns them."""
    next_obs, actions, rewards = inputs
    swapped = next_obs.clone()
    cols = list(PUCK_COLUMNS)
    swapped[:, :, cols] = next_obs[:, :, cols].roll(1, dims=1)
    L = ck.agent.latent_dim
    with torch.no_grad():
        z = ck.agent.encode_sequence(next_obs, actions, rewards)[0][t, :, :L]
        z_swap = ck.agent.encode_sequence(swapped, actions, rewards)[0][t, :, :L]
    between = torch.cdist(z, z)
    n = len(z)
    return (float((z_swap - z).norm(dim=-1).mean()),
            float(between.sum() / max(n * (n - 1), 1)))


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
    g_fit, f_fit, h_fit, s_fit, inputs = collect(ck, "train", args.goals)
    g, f, h, s, _ = collect(ck, "test", args.goals)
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
    print("puck swap (train episodes re-encoded with the next episode's puck columns):")
    print(f"{'after t steps':>13}  {'swap':>6}  {'between':>7}  {'swap / between':>14}")
    for t in STEPS:
        moved, between = puck_swap(ck, inputs, t)
        print(f"{t:>13}  {moved:>6.3f}  {between:>7.3f}  {moved / max(between, 1e-12):>14.2f}")


if __name__ == "__main__":
    main()
