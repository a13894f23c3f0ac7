"""Offline fit of the task VAE on logged meta-episodes: how fast does the encoder learn the task?

Two steps, so that settings are compared on the same data:

    # 1. log meta-episodes with a trained run's policy (sampled actions, as in training)
    .venv/bin/python benchmarks/vae_fit.py collect runs/ml1-reach-varibad-s0 --iterations 20 \
        --out /tmp/vae-data.pt
    # 2. train a fresh VAE (varibad variant) on all but the last 50 of them, probe it on those 50
    .venv/bin/python benchmarks/vae_fit.py fit /tmp/vae-data.pt --updates 400 --truncate 200 --lr 1e-3
    .venv/bin/python benchmarks/vae_fit.py fit /tmp/vae-data.pt --updates 400 --truncate 200 --lr 3e-3

The probe, on the 50 held-out meta-episodes: the reward decoder's squared error on every
transition when it is given the episode's own posterior mean z_t after `--probe-step` steps,
against the same with another episode's z_t (what the latent knows about the task: with no task
information the two are equal); the mean posterior std against the spread of the posterior means
across episodes; and the error (cm) of a ridge regression from z_t to the goal position (ML1 reach:
the last 3 entries of the task's rand_vec), fitted on the training episodes.
"""

from __future__ import annotations

import argparse
import dataclasses
import pickle
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from cfohlr import checkpoint as ckpt_io
from cfohlr.algo.vae_update import VAEBuffer, vae_update
from cfohlr.config import preset
from cfohlr.models.factory import build_modules
from cfohlr.train import Trainer

SEQ_KEYS = ("prev_obs", "actions", "rewards", "next_obs", "rollout_done")


def collect(run: str, iterations: int, out: str) -> None:
    """Log `iterations` x n_envs meta-episodes with the run's policy; the run is not modified."""
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / "run"
        if not (Path(run) / "checkpoint").is_dir():
            raise SystemExit(f"{run} is not a run folder (no checkpoint/ inside)")
        shutil.copytree(run, copy, ignore=shutil.ignore_patterns("tb"))
        trainer = Trainer(ckpt_io.load(copy).cfg, copy, resume=True, quiet=True)
        parts = []
        for i in range(iterations):
            tasks = trainer.task_sampler.sample()
            storage, _ = trainer.collect(tasks)
            goals = np.stack([np.asarray(pickle.loads(t.task.data)["rand_vec"])[-3:] for t in tasks])
            parts.append({"prev_obs": storage.prev_obs, "actions": storage.env_actions,
                          "rewards": storage.rewards, "next_obs": storage.next_obs,
                          "rollout_done": storage.rollout_done,
                          "goals": torch.tensor(goals, dtype=torch.float32)})
            print(f"iteration {i + 1}/{iterations}", flush=True)
    data = {k: torch.cat([p[k] for p in parts], dim=0 if k == "goals" else 1) for k in parts[0]}
    torch.save(data, out)
    print(f"{data['goals'].shape[0]} meta-episodes -> {out}")


def fit(args: argparse.Namespace) -> None:
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)
    data = torch.load(args.data, weights_only=True)
    n = data["goals"].shape[0]
    n_train = n - args.held_out
    if args.truncate:
        data |= {k: data[k][: args.truncate] for k in SEQ_KEYS}
    if args.standardise:  # the VAE sees (s - mean) / std of the training episodes' states
        flat = data["prev_obs"][:, :n_train].reshape(-1, data["prev_obs"].shape[-1])
        mu, sd = flat.mean(0), flat.std(0).clamp_min(1e-2)
        data |= {k: (data[k] - mu) / sd for k in ("prev_obs", "next_obs")}
    cfg = preset("ml1")
    cfg = dataclasses.replace(
        cfg, variant="varibad",
        vae=dataclasses.replace(cfg.vae, lr=args.lr, kl_weight=args.kl, updates_per_iter=1))
    obs_dim, act_dim = data["prev_obs"].shape[-1], data["actions"].shape[-1]
    agent, _, _ = build_modules(cfg, obs_dim, act_dim, 384, 1)
    opt = torch.optim.Adam(agent.vae_parameters(), lr=args.lr)
    buffer = VAEBuffer(n_train)
    buffer.add(*(data[k][:, :n_train] for k in SEQ_KEYS[:3]), data["next_obs"][:, :n_train],
               data["rollout_done"][:, :n_train].float(), torch.zeros(n_train, dtype=torch.long),
               torch.arange(n_train))
    gen = torch.Generator().manual_seed(args.seed)
    t0 = time.perf_counter()
    losses = []
    for u in range(1, args.updates + 1):
        losses.append(vae_update(agent, opt, buffer, cfg, generator=gen)["vae/reward_loss"])
        if u % args.report_every == 0 or u == args.updates:
            p = probe(agent, data, n_train, args.probe_step)
            print(f"update {u}: train reward loss {np.mean(losses[-20:]):.3f} | held-out reward error "
                  f"own z {p['own']:.3f} / other z {p['other']:.3f} | posterior std {p['std']:.3f}, "
                  f"spread of means {p['spread']:.3f} | goal from z: {p['goal_cm']:.1f} cm "
                  f"(predicting the mean goal: {p['goal_cm_baseline']:.1f} cm) | "
                  f"{time.perf_counter() - t0:.0f} s",
                  flush=True)


@torch.no_grad()
def probe(agent, data: dict[str, torch.Tensor], n_train: int, step: int) -> dict[str, float]:
    from sklearn.linear_model import RidgeCV

    enc = agent.encoder
    hs = enc.sequence(data["next_obs"], data["actions"], data["rewards"].unsqueeze(-1))
    mean, logvar = enc.moments(enc.posterior(hs))                       # (T + 1, N, L)
    t = min(step, mean.shape[0] - 1)
    held = slice(n_train, None)
    z = mean[t, held]
    T = data["actions"].shape[0]
    idx = torch.arange(T).unsqueeze(0)
    dec = agent.reward_decoder
    r = data["rewards"][:, held]
    obs, act = data["prev_obs"][:, held], data["actions"][:, held]
    own = dec.decode_pairs(z.unsqueeze(0), obs, act, idx)
    other = dec.decode_pairs(z.roll(1, 0).unsqueeze(0), obs, act, idx)
    goals = data["goals"].numpy()
    ridge = RidgeCV(alphas=np.logspace(-3, 3, 13)).fit(mean[t, :n_train].numpy(), goals[:n_train])
    err = np.linalg.norm(ridge.predict(z.numpy()) - goals[n_train:], axis=1).mean() * 100
    base = np.linalg.norm(goals[n_train:] - goals[:n_train].mean(0), axis=1).mean() * 100
    return {"own": float(((own[0, ..., 0] - r) ** 2).mean()),
            "other": float(((other[0, ..., 0] - r) ** 2).mean()),
            "std": float((0.5 * logvar[t, held]).exp().mean()), "spread": float(z.std(0).mean()),
            "goal_cm": float(err), "goal_cm_baseline": float(base)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("collect", help="log meta-episodes with a trained run's policy")
    c.add_argument("run")
    c.add_argument("--iterations", type=int, default=20, help="batches of n_envs meta-episodes")
    c.add_argument("--out", required=True)
    f = sub.add_parser("fit", help="train a fresh VAE on logged meta-episodes and probe it")
    f.add_argument("data")
    f.add_argument("--updates", type=int, default=400)
    f.add_argument("--lr", type=float, default=1e-3)
    f.add_argument("--kl", type=float, default=0.1, help="kl_weight")
    f.add_argument("--truncate", type=int, default=0, help="use the first N steps of each meta-episode")
    f.add_argument("--held-out", type=int, default=50)
    f.add_argument("--probe-step", type=int, default=100, help="z_t after this many steps")
    f.add_argument("--report-every", type=int, default=100)
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--standardise", action="store_true",
                   help="feed the VAE standardised states (per column, training episodes' stats)")
    args = parser.parse_args()
    if args.cmd == "collect":
        collect(args.run, args.iterations, args.out)
    else:
        fit(args)


if __name__ == "__main__":
    main()
