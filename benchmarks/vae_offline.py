"""Offline benchmark of the task VAE on ML1 reach: which VAE settings make the belief hold the goal?

Answers in minutes what a training run answers in hours, on fixed data (issue 32, item 1):

    # 1. a fixed set of meta-episodes (2 rollouts x 500 steps) per policy, saved under runs/
    .venv/bin/python benchmarks/vae_offline.py collect --source checkpoints/ml1-reach-cfohlr-s0 \
        --fit-per-goal 6 --out runs/vae_offline/cfohlr-s0.pt
    .venv/bin/python benchmarks/vae_offline.py collect --source explorer --fit-per-goal 6 \
        --out runs/vae_offline/explorer.pt
    # 2. a fresh task encoder + decoders trained on them with a config's VAE settings
    .venv/bin/python benchmarks/vae_offline.py fit runs/vae_offline/cfohlr-s0.pt --arm today
    .venv/bin/python benchmarks/vae_offline.py fit runs/vae_offline/cfohlr-s0.pt \
        runs/vae_offline/explorer.pt --arm sdvt --sources cfohlr-s0,explorer --set vae.lr=3e-3
    # 3. the last report of each arm as a markdown table
    .venv/bin/python benchmarks/vae_offline.py table runs/vae_offline/*.json

Timing (2 shared cores, 1 torch thread per arm, two arms at a time): 1.2-1.7 s per update on a quiet
machine, 3-8 s under load, for today's and SDVT's settings alike; 200 updates take 5-25 minutes.

collect: `--source` is a shipped checkpoint folder (its policy acts as in training, sampled
actions, through cfohlr.rollout.run_meta_episodes, the project's one acting loop), `explorer` (a
scripted policy that moves the hand between random way-points of the reachable box around the
goal space) or `random` (uniform random actions). Each file holds `--fit-per-goal` meta-episodes
of every train goal (the VAE's data) and, with `--probe` (default on), one meta-episode of every
train goal and every test goal (the read-out's data; mean actions for a checkpoint). Goals are
Meta-World's `_target_pos` of each task (metres); test goals are never fitted on.

fit: the VAE alone (encoder, prior, decoders of a fresh `varibad`-variant agent of the ml1
preset as the shipped checkpoints were trained, `shipped_ml1`; the project's `vae_update` on a
`VAEBuffer`). `--arm` picks a named set of VAE settings (ARMS);
`--set section.field=value` overrides any config field on top. `--sources` picks which files'
fit episodes the buffer holds (the trajectory-diversity option); the buffer holds
`vae.buffer_meta_episodes` of them (a fixed random subset, drawn once). `--mask-objects` zeroes the
puck columns (OBJECT_COLUMNS) in everything the VAE sees. The first file's probes are scored
(`--probe-source` picks another); the other files' probes get the read-out too (columns
`...@<source>`). Every `--report-every`
updates it prints one line and appends a row to runs/vae_offline/<name>.csv (a JSON of the last
report beside it):

- `readout_cm_t{50,200,500}`: ridge regression (inputs standardised, strength chosen by
  leave-one-out on the train goals) from the posterior mean of z after t transitions of the probe
  meta-episodes of the 50 train goals to their goals; its mean Euclidean error in cm on the
  probe meta-episodes of the held-out test goals. t = 500 is the end of rollout 1.
  `readout_cm_mean_goal`: the same error for the mean train goal (no information).
- `decode_own` / `decode_other`: on the test-goal probe meta-episodes, the reward decoder's
  squared error over all 1,000 transitions from the episode's own posterior mean after 500 steps,
  against the mean over every other test episode's posterior mean (what the latent knows about
  the task; equal when it knows nothing). `decode_ratio` = other / own.
- `post_std`, `mean_spread`: posterior std averaged over dims, and the std across test episodes of
  the posterior means averaged over dims, both at t = 500; `std_over_spread` their ratio.
- `kl_prior_nats`: KL(q(z | h_500) || N(0, I)) in nats (test probe episodes, mean), the
  information the posterior holds against the prior. `kl_elbo_nats`: sum over t = 1..1000 of
  KL(q_t || q_{t-1}), q_0 = N(0, I): the ELBO's KL per meta-episode (vae.kl_to "previous").
- `train_reward_mse`: the decoded reward error per transition on the training batches
  (mean since the last report); `s_per_update`.

Shapes: N meta-episodes, T = n_roll * H = 1000 steps, obs 39, actions 4.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from cfohlr.config import Config, preset, to_dict, with_fields  # noqa: E402

SEQ_KEYS = ("prev_obs", "actions", "rewards", "next_obs", "rollout_done")
READOUT_STEPS = (50, 200, 500)
"""Transitions after which the goal is read out of the belief; 500 = the end of rollout 1."""
FIT, PROBE = 0, 1
"""Roles of a meta-episode in a data file: the VAE's training data, or the read-out's."""
TRAIN, TEST = 0, 1
"""Splits of the goals."""

# Region the explorer's way-points are drawn from: the goal space of reach-v3
# (x [-0.1, 0.1], y [0.8, 0.9], z [0.05, 0.3]) widened by 5 cm in x and y, plus the hand's start.
EXPLORER_LOW = np.array([-0.15, 0.55, 0.05])
EXPLORER_HIGH = np.array([0.15, 0.95, 0.32])


# ------------------------------------------------------------------------------------ collect
class Explorer:
    """Scripted exploration policy for reach: each env's hand (obs[0:3]) moves to a random
    way-point in [EXPLORER_LOW, EXPLORER_HIGH] (action = gain x the offset, clipped to [-1, 1],
    plus Gaussian noise of std `noise`), and draws a new one on arrival (within `radius` m) or
    after `patience` steps. Batched: obs (B, 39) -> actions (B, 4); the gripper action is 0."""

    def __init__(self, n_envs: int, seed: int, gain: float = 30.0, noise: float = 0.3,
                 radius: float = 0.02, patience: int = 60) -> None:
        self.rng = np.random.default_rng(seed)
        self.gain, self.noise, self.radius, self.patience = gain, noise, radius, patience
        self.waypoints = self._draw(n_envs)
        self.age = np.zeros(n_envs, dtype=np.int64)

    def _draw(self, n: int) -> np.ndarray:
        return self.rng.uniform(EXPLORER_LOW, EXPLORER_HIGH, size=(n, 3))

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """obs (B, 39) raw -> actions (B, 4) in [-1, 1]."""
        hand = obs[:, 0:3]
        done = (np.linalg.norm(self.waypoints - hand, axis=1) < self.radius) | (self.age >= self.patience)
        if done.any():
            self.waypoints[done] = self._draw(int(done.sum()))
            self.age[done] = 0
        self.age += 1
        move = self.gain * (self.waypoints - hand) + self.noise * self.rng.standard_normal(hand.shape)
        actions = np.zeros((len(obs), 4))
        actions[:, :3] = np.clip(move, -1.0, 1.0)
        return actions


def _record(agent: Any, tasks: Sequence[Any], sampler: Any, instr: Any, obs_rms: Any,
            deterministic: bool, seed: int) -> dict[str, Tensor]:
    """One meta-episode per task through cfohlr.rollout.run_meta_episodes; the VAE's inputs
    (N, T, ...) float32: prev_obs, actions (as sent to the env), rewards, next_obs (pre-reset),
    rollout_done; success (N, n_roll)."""
    from cfohlr.rollout import AgentStep, run_meta_episodes
    from cfohlr.tasks import StepResult

    n, T = len(tasks), sampler.n_roll * sampler.horizon
    obs_dim, act_dim = 39, 4
    out = {"prev_obs": torch.zeros(n, T, obs_dim), "actions": torch.zeros(n, T, act_dim),
           "rewards": torch.zeros(n, T), "next_obs": torch.zeros(n, T, obs_dim),
           "rollout_done": torch.zeros(n, T, dtype=torch.bool)}

    def hook(res: StepResult, step: AgentStep) -> None:
        rows = slice(step.task_offset, step.task_offset + step.n_valid)
        v = step.n_valid
        out["prev_obs"][rows, step.t] = step.obs[:v].cpu()
        out["actions"][rows, step.t] = step.env_action[:v].cpu().float()
        out["rewards"][rows, step.t] = torch.from_numpy(res.reward[:v])
        out["next_obs"][rows, step.t] = torch.from_numpy(res.next_obs[:v])
        out["rollout_done"][rows, step.t] = torch.from_numpy(res.rollout_done[:v])

    res = run_meta_episodes(agent, tasks, sampler, instr, obs_rms, deterministic=deterministic,
                            seed=seed, on_step=hook)
    out["success"] = torch.from_numpy(res.success)
    return out


def collect(source: str, fit_per_goal: int, probe: bool, out: Path, seed: int,
            n_envs: int) -> None:
    """Write a data file of `source`'s meta-episodes: fit_per_goal per train goal (role FIT,
    sampled actions) and, when probe, one per train and test goal (role PROBE, mean actions)."""
    from cfohlr import checkpoint as ckpt_io
    from cfohlr.language import embed_instructions
    from cfohlr.rollout import ScriptedPolicy
    from cfohlr.tasks import load_benchmark, open_sampler, select_tasks
    from cfohlr.tasks.goals import task_goals

    torch.set_num_threads(1)
    if source in ("explorer", "random"):
        cfg, ck = preset("ml1"), None
    else:
        ck = ckpt_io.load(source, device="cpu")
        cfg = ck.cfg
        if cfg.env.benchmark != "ml1" or cfg.env.ml1_class != "reach-v3":
            raise SystemExit(f"{source} was not trained on ML1 reach-v3")
    bench = load_benchmark(cfg.env)
    train, test = select_tasks(bench, "train"), select_tasks(bench, "test")
    parts: list[tuple[str, tuple, int, int, bool]] = []  # (name, tasks, split, role, deterministic)
    if probe:
        parts.append(("probe-train", train, TRAIN, PROBE, True))
        parts.append(("probe-test", test, TEST, PROBE, True))
    if fit_per_goal:
        parts.append(("fit", tuple(t for _ in range(fit_per_goal) for t in train), TRAIN, FIT, False))
    if not parts:
        raise SystemExit("nothing to collect: give --fit-per-goal > 0 or --probe")
    pieces: list[dict[str, Tensor]] = []
    t0 = time.perf_counter()
    with open_sampler(cfg, 10**6, n_envs=n_envs, n_workers=0) as sampler:
        for i, (name, tasks, split, role, deterministic) in enumerate(parts):
            if ck is None:
                rng = np.random.default_rng(seed + 1000 * i)
                policy = (Explorer(sampler.n_envs, seed + 1000 * i) if source == "explorer" else
                          (lambda o, rng=rng: rng.uniform(-1.0, 1.0, size=(len(o), 4))))
                agent, instr, obs_rms = ScriptedPolicy(policy, batched=True), None, None
            else:
                agent = ck.agent
                emb, _ = embed_instructions(cfg, bench.instructions)
                instr = emb if cfg.use_language else None
                obs_rms = ck.policy_obs_rms
            rec = _record(agent, tasks, sampler, instr, obs_rms, deterministic, seed + i)
            rec["goals"] = torch.from_numpy(task_goals(tasks))
            rec["instance"] = torch.tensor([t.instance for t in tasks])
            rec["split"] = torch.full((len(tasks),), split)
            rec["role"] = torch.full((len(tasks),), role)
            pieces.append(rec)
            print(f"{source}: {name}: {len(tasks)} meta-episodes, success r1 / r2 "
                  f"{rec['success'][:, 0].mean():.2f} / {rec['success'][:, 1].mean():.2f}, "
                  f"{time.perf_counter() - t0:.0f} s", flush=True)
    data = {k: torch.cat([p[k] for p in pieces]) for k in pieces[0]}
    meta = {"source": source, "seed": seed, "horizon": cfg.env.horizon, "n_roll": cfg.env.n_roll,
            "benchmark_seed": cfg.env.benchmark_seed, "ml1_class": cfg.env.ml1_class,
            "fit_per_goal": fit_per_goal, "probe": probe}
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"tensors": data, "meta": meta}, out)
    print(f"{len(data['goals'])} meta-episodes -> {out}")


def load_data(path: str | Path) -> tuple[dict[str, Tensor], dict[str, Any]]:
    """A collect file: (tensors, meta), loaded with weights_only=True."""
    blob = torch.load(path, weights_only=True)
    return blob["tensors"], blob["meta"]


# ---------------------------------------------------------------------------------------- arms
ARMS: dict[str, dict[str, Any]] = {
    # The ml1 preset as the shipped checkpoints were trained (shipped_ml1).
    "today": {},
    # SDVT's ML10 config (config/ml10/args_ml10_SDVT.py) on the VAE side, for the Gaussian
    # latent ML1 has (one train class): means over ELBO timesteps, decodes and trajectories,
    # reward x10, state x1000, KL x1 (gauss and cat coefficients 1), lr 1e-3, clip 1.0 on encoder
    # and decoders, TBPTT 50, 1,000 trajectories in the buffer, batches of 10, 100 x 100 ELBO
    # terms x decodes, decoders 64-64-32, s_{t+1} in the reward decoder, dropout 0.7 on the
    # decoders' s/a embeddings.
    "sdvt": {"vae.reduction": "sdvt", "vae.reward_loss_coef": 10.0, "vae.state_loss_coef": 1000.0,
             "vae.kl_weight": 1.0, "vae.lr": 1e-3, "vae.grad_clip": 1.0, "vae.tbptt": 50,
             "vae.buffer_meta_episodes": 1000, "vae.batch_meta_episodes": 10,
             "vae.elbo_timesteps": 100, "vae.decode_timesteps": 100,
             "model.decoder_hidden": (64, 64, 32), "vae.decoder_next_state": True,
             "vae.decoder_dropout": 0.7},
    # SDVT's VariBAD config (config/ml10/args_ml10_VariBAD.py, vae.py): SDVT's set without the
    # dropout; its KL, 0.1 summed over 10 trajectories, is kl_weight 1 averaged over a batch of 10.
    "sdvt-varibad": {"vae.reduction": "sdvt", "vae.reward_loss_coef": 10.0,
                     "vae.state_loss_coef": 1000.0, "vae.kl_weight": 1.0, "vae.lr": 1e-3,
                     "vae.grad_clip": 1.0, "vae.tbptt": 50, "vae.buffer_meta_episodes": 1000,
                     "vae.batch_meta_episodes": 10, "vae.elbo_timesteps": 100,
                     "vae.decode_timesteps": 100, "model.decoder_hidden": (64, 64, 32),
                     "vae.decoder_next_state": True},
    # lmzintgraf/varibad (config/mujoco/args_cheetah_vel_varibad.py): sums over ELBO timesteps
    # and decodes, KL summed over the batch too, kl_weight 0.1, lr 1e-3, clip 1.0, TBPTT 50, a
    # buffer of 10,000 trajectories, batches of 10, 50 x 50 ELBO terms x decodes, decoders 64-32,
    # s_{t+1} in the reward decoder. Cheetah-vel does not decode states; here the state decoder
    # stays on at weight 1 (mean over dimensions, VariBAD's), as in the ml1 preset.
    "varibad": {"vae.reduction": "varibad", "vae.kl_weight": 0.1, "vae.lr": 1e-3,
                "vae.grad_clip": 1.0, "vae.tbptt": 50, "vae.buffer_meta_episodes": 10000,
                "vae.batch_meta_episodes": 10, "vae.elbo_timesteps": 50,
                "vae.decode_timesteps": 50, "vae.decoder_next_state": True},
    # Single differences from today, each SDVT's value.
    "elbo-sdvt": {"vae.reduction": "sdvt", "vae.reward_loss_coef": 10.0,
                  "vae.state_loss_coef": 1000.0, "vae.kl_weight": 1.0},
    "kl-per-decode-sdvt": {"vae.kl_weight": 6.4},  # 0.1 per decoded reward error, as SDVT
    "lr-1e-3": {"vae.lr": 1e-3},
    "clip-1": {"vae.grad_clip": 1.0},
    "buffer-1000": {"vae.buffer_meta_episodes": 1000},
    "next-state-dropout": {"vae.decoder_next_state": True, "vae.decoder_dropout": 0.7},
    "next-state": {"vae.decoder_next_state": True},
    "tbptt-50": {"vae.tbptt": 50},
}
"""Named sets of config overrides ("section.field": value) for `fit --arm`, on shipped_ml1 (the
ml1 preset as the shipped checkpoints were trained)."""


def arm_config(arm: str, sets: Sequence[str], variant: str) -> tuple[Config, dict[str, Any]]:
    """shipped_ml1() with `variant`, the arm's overrides and then `sets` ("key=value")
    -> (config, every override applied)."""
    if arm not in ARMS:
        raise SystemExit(f"unknown arm {arm!r}; choose one of {', '.join(ARMS)}")
    overrides: dict[str, Any] = {"variant": variant, **ARMS[arm]}
    for item in sets:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--set needs key=value, got {item!r}")
        overrides[key.strip()] = value.strip()
    return with_fields(shipped_ml1(), overrides), overrides


def shipped_ml1() -> Config:
    """The ml1 preset as the shipped ML1 checkpoints were trained (VAEConfig's defaults, 4 VAE
    updates per iteration, decoders 64-32): the arms' base. The preset itself now holds the
    references' settings (the "sdvt" / "sdvt-varibad" arms)."""
    from cfohlr.config import ModelConfig, VAEConfig

    cfg = preset("ml1")
    return dataclasses.replace(cfg, vae=dataclasses.replace(VAEConfig(), updates_per_iter=4),
                               model=dataclasses.replace(
                                   cfg.model, decoder_hidden=ModelConfig().decoder_hidden))


# ------------------------------------------------------------------------------------ fit
@dataclasses.dataclass
class Dataset:
    """Meta-episodes in the VAE's layout, episode-major: prev_obs, next_obs (N, T, 39), actions
    (N, T, 4), rewards (N, T), rollout_done (N, T); goals (N, 3) m; instance, split, role,
    source (N,) long (source indexes `sources`)."""

    tensors: dict[str, Tensor]
    sources: list[str]

    def mask_columns(self, spans: Sequence[tuple[int, int]]) -> None:
        """Zero the observation columns [lo, hi) of every span in prev_obs and next_obs, in place
        (what the VAE then sees; the policy that collected the data saw them)."""
        for lo, hi in spans:
            for key in ("prev_obs", "next_obs"):
                self.tensors[key][..., lo:hi] = 0.0

    def standardise(self, fit_mask: Tensor) -> dict[str, list[float]]:
        """Standardise the observations (per column) and rewards in place by the mean and std of
        the episodes where fit_mask holds (what the VAE then sees, as if its inputs went through
        a fixed normalisation layer; constant columns are only centred) -> the statistics."""
        obs = self.tensors["next_obs"][fit_mask].reshape(-1, self.tensors["next_obs"].shape[-1])
        mu, sd = obs.mean(0), obs.std(0)
        sd = torch.where(sd > 1e-6, sd, torch.ones_like(sd))
        r = self.tensors["rewards"][fit_mask]
        r_mu, r_sd = r.mean(), r.std().clamp_min(1e-6)
        for key in ("prev_obs", "next_obs"):
            self.tensors[key] = (self.tensors[key] - mu) / sd
        self.tensors["rewards"] = (self.tensors["rewards"] - r_mu) / r_sd
        return {"obs_mean": mu.tolist(), "obs_std": sd.tolist(), "reward_mean": float(r_mu),
                "reward_std": float(r_sd)}

    @classmethod
    def load(cls, paths: Sequence[str | Path]) -> Dataset:
        """Concatenate collect files; each file's stem names its source."""
        parts, names = [], []
        for i, path in enumerate(paths):
            data, _ = load_data(path)
            data["source"] = torch.full((len(data["goals"]),), i)
            parts.append(data)
            names.append(Path(path).stem)
        keys = [k for k in parts[0] if k != "success"]
        return cls({k: torch.cat([p[k] for p in parts]) for k in keys}, names)

    def select(self, mask: Tensor) -> dict[str, Tensor]:
        """The episodes where mask (N,) bool holds, every key."""
        return {k: v[mask] for k, v in self.tensors.items()}

    def source_mask(self, names: Sequence[str]) -> Tensor:
        """(N,) bool: episodes of the named sources."""
        unknown = sorted(set(names) - set(self.sources))
        if unknown:
            raise SystemExit(f"unknown source(s) {unknown}; the data has {self.sources}")
        ids = torch.tensor([self.sources.index(n) for n in names])
        return torch.isin(self.tensors["source"], ids)


def fill_buffer(episodes: dict[str, Tensor], capacity: int, seed: int) -> Any:
    """A VAEBuffer of min(capacity, N) of the episodes (a random subset drawn with `seed`;
    category 0, task_id = the goal's instance, task_goal = the goal)."""
    from cfohlr.algo.vae_update import VAEBuffer

    n = len(episodes["goals"])
    keep = torch.randperm(n, generator=torch.Generator().manual_seed(seed))[:min(capacity, n)]
    buffer = VAEBuffer(capacity)
    for lo in range(0, len(keep), 50):
        idx = keep[lo:lo + 50]
        seq = {k: episodes[k][idx].transpose(0, 1) for k in SEQ_KEYS}         # (T, b, ...)
        buffer.add(seq["prev_obs"], seq["actions"], seq["rewards"], seq["next_obs"],
                   seq["rollout_done"].float(), torch.zeros(len(idx), dtype=torch.long),
                   episodes["instance"][idx].long(), episodes["goals"][idx].float())
    return buffer


def _ridge_readout(x_fit: np.ndarray, y_fit: np.ndarray, x: np.ndarray, y: np.ndarray) -> float:
    """Mean Euclidean error (same units as y) on (x, y) of a ridge regression fitted on (x_fit,
    y_fit), inputs standardised by the fit set, strength chosen by leave-one-out on the fit set."""
    from sklearn.linear_model import RidgeCV

    mu, sd = x_fit.mean(0), x_fit.std(0)
    sd = np.where(sd > 1e-8, sd, 1.0)
    model = RidgeCV(alphas=np.logspace(-3, 3, 13)).fit((x_fit - mu) / sd, y_fit)
    return float(np.linalg.norm(model.predict((x - mu) / sd) - y, axis=1).mean())


@torch.no_grad()
def probe_report(agent: Any, probe: dict[str, Tensor], steps: Sequence[int] = READOUT_STEPS
                 ) -> dict[str, float]:
    """The report of the module docstring on probe meta-episodes (split TRAIN: the read-out's
    fit set; TEST: where it is scored and everything else is measured)."""
    from cfohlr.models.decoder import gaussian_kl

    was_training = agent.training
    agent.eval()
    enc = agent.encoder
    seq = {k: probe[k].transpose(0, 1) for k in SEQ_KEYS}                         # (T, N, ...)
    hs = enc.sequence(seq["next_obs"], seq["actions"], seq["rewards"].unsqueeze(-1))
    mean, logvar = enc.moments(enc.posterior(hs))                                 # (T+1, N, L)
    goals = probe["goals"].numpy().astype(np.float64)
    train = (probe["split"] == TRAIN).numpy()
    test = ~train
    out: dict[str, float] = {}
    for t in (*steps, hs.shape[0] - 1):
        out[f"readout_cm_t{t}"] = 100 * _ridge_readout(mean[t, train].double().numpy(), goals[train],
                                                       mean[t, test].double().numpy(), goals[test])
    out["readout_cm_mean_goal"] = 100 * float(
        np.linalg.norm(goals[test] - goals[train].mean(0), axis=1).mean())

    t_end = min(500, hs.shape[0] - 1)
    idx_test = torch.from_numpy(np.flatnonzero(test))
    m, lv = mean[t_end, idx_test], logvar[t_end, idx_test]                        # (n, L)
    obs, act = seq["prev_obs"][:, idx_test], seq["actions"][:, idx_test]
    nxt, rew = seq["next_obs"][:, idx_test], seq["rewards"][:, idx_test]
    dec = agent.reward_decoder
    T, n = obs.shape[0], len(idx_test)
    all_t = torch.arange(T).unsqueeze(0)                                          # (1, T)
    kw = {"next_obs": nxt} if dec.next_state else {}

    def decode_error(z: Tensor) -> float:
        r_hat = dec.decode_pairs(z.unsqueeze(0), obs, act, all_t, **kw)[0, ..., 0]  # (T, n)
        return float((r_hat - rew).pow(2).mean())

    own = decode_error(m)
    other = float(np.mean([decode_error(m.roll(k, 0)) for k in range(1, n)]))
    out |= {"decode_own": own, "decode_other": other, "decode_ratio": other / max(own, 1e-12)}
    std = float((0.5 * lv).exp().mean())
    spread = float(m.std(0).mean())
    out |= {"post_std": std, "mean_spread": spread, "std_over_spread": std / max(spread, 1e-12)}
    zeros = torch.zeros_like(m)
    out["kl_prior_nats"] = float(gaussian_kl(m, lv, zeros, zeros).mean())
    mt, lt = mean[:, idx_test], logvar[:, idx_test]                              # (T+1, n, L)
    first = gaussian_kl(mt[0], lt[0], torch.zeros_like(mt[0]), torch.zeros_like(lt[0]))
    steps_kl = gaussian_kl(mt[1:], lt[1:], mt[:-1], lt[:-1]).sum(0)
    out["kl_elbo_nats"] = float((first + steps_kl).mean())
    agent.train(was_training)
    return out


OBJECT_COLUMNS = ((4, 11), (22, 29))
"""reach-v3's object columns (puck position and quaternion, this frame and the previous one):
the puck's position is drawn per task, so for the 50 train goals it is a key of the task from
t = 1 (../shared/belief-audit.md), and reach's reward does not depend on it."""


def _write_reports(out_dir: Path, label: str, settings: dict[str, Any],
                   reports: list[dict[str, float]]) -> None:
    """out_dir/<label>.csv (one row per report, columns of the first) and out_dir/<label>.json
    (the settings and every report), rewritten after each report so a cut run keeps its curve."""
    with open(out_dir / f"{label}.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, list(reports[0]))
        writer.writeheader()
        writer.writerows(reports)
    (out_dir / f"{label}.json").write_text(json.dumps({"settings": settings, "reports": reports},
                                                      indent=1))


def fit(paths: Sequence[str], arm: str, sets: Sequence[str], variant: str, updates: int,
        report_every: int, sources: Sequence[str] | None, probe_source: str | None, seed: int,
        name: str | None, threads: int, out_dir: Path,
        mask: Sequence[tuple[int, int]] = (), standardise: bool = False
        ) -> list[dict[str, float]]:
    """Train a fresh VAE on the data with the arm's settings; report every report_every
    updates (printed, appended to out_dir/<name>.csv, and out_dir/<name>.json). mask: observation
    column spans [lo, hi) zeroed in everything the VAE sees (e.g. OBJECT_COLUMNS). -> the
    reports."""
    from cfohlr.algo.vae_update import vae_update
    from cfohlr.models.decoder import build_reward_decoder
    from cfohlr.models.factory import build_modules

    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    cfg, overrides = arm_config(arm, sets, variant)
    data = Dataset.load(paths)
    data.mask_columns(mask)
    t = data.tensors
    src = list(sources) if sources else [data.sources[0]]
    fit_mask = data.source_mask(src) & (t["role"] == FIT) & (t["split"] == TRAIN)
    if not bool(fit_mask.any()):
        raise SystemExit(f"no fit episodes of train goals in sources {src}")
    if standardise:
        data.standardise(fit_mask)
        t = data.tensors
    probe_name = probe_source or data.sources[0]
    probe_mask = data.source_mask([probe_name]) & (t["role"] == PROBE)
    probe = data.select(probe_mask)
    if not (bool((probe["split"] == TRAIN).any()) and bool((probe["split"] == TEST).any())):
        raise SystemExit(f"source {probe_name} has no probe episodes of both splits")
    # The other sources' probes: the same read-out on other behaviour (e.g. the explorer's, whose
    # path does not depend on the goal, so only the rewards can tell it).
    extra = {}
    for other in data.sources:
        sel = data.source_mask([other]) & (t["role"] == PROBE)
        if other != probe_name and bool((t["split"][sel] == TEST).any()) \
                and bool((t["split"][sel] == TRAIN).any()):
            extra[other] = data.select(sel)
    buffer = fill_buffer(data.select(fit_mask), cfg.vae.buffer_meta_episodes, seed)
    del data, t

    obs_dim, act_dim = probe["prev_obs"].shape[-1], probe["actions"].shape[-1]
    n_comp = cfg.n_components_for(1)
    agent, _, _ = build_modules(cfg, obs_dim, act_dim, 384, n_comp)
    if cfg.vae.decoder_next_state:
        agent.reward_decoder = build_reward_decoder(cfg.model, cfg.vae, obs_dim, act_dim)
    agent.train()
    opt = torch.optim.Adam(agent.vae_parameters(), lr=cfg.vae.lr)
    one = dataclasses.replace(cfg, vae=dataclasses.replace(cfg.vae, updates_per_iter=1))
    gen = torch.Generator().manual_seed(seed)

    label = name or arm
    out_dir.mkdir(parents=True, exist_ok=True)
    settings = {"arm": arm, "overrides": {k: list(v) if isinstance(v, tuple) else v
                                          for k, v in overrides.items()},
                "vae": to_dict(cfg)["vae"], "decoder_hidden": list(cfg.model.decoder_hidden),
                "fit_sources": src, "probe_source": probe_name, "buffer": len(buffer),
                "data": [str(p) for p in paths], "seed": seed, "threads": threads,
                "masked_obs_columns": [list(m) for m in mask], "standardised": standardise}
    print(f"{label}: {len(buffer)} meta-episodes in the buffer from {src}; probe {probe_name} "
          f"({int((probe['split'] == TRAIN).sum())} train / {int((probe['split'] == TEST).sum())} "
          f"test goals); overrides {settings['overrides']}", flush=True)
    reports: list[dict[str, float]] = []
    mse: list[float] = []
    t_train = 0.0
    for u in range(1, updates + 1):
        t0 = time.perf_counter()
        metrics = vae_update(agent, opt, buffer, one, generator=gen)
        t_train += time.perf_counter() - t0
        if not math.isfinite(metrics["vae/total"]):
            raise SystemExit(f"{label}: the VAE loss is not finite at update {u}")
        mse.append(metrics["vae/reward_mse"])
        if u % report_every and u != updates:
            continue
        row = {"update": u, "train_s": round(t_train, 1), "s_per_update": t_train / u,
               "train_reward_mse": float(np.mean(mse))} | probe_report(agent, probe)
        for other, episodes in extra.items():
            rep = probe_report(agent, episodes)
            row |= {f"{k}@{other}": v for k, v in rep.items()
                    if k.startswith("readout_cm") or k == "decode_ratio"}
        mse = []
        reports.append(row)
        _write_reports(out_dir, label, settings, reports)
        print(f"{label} u{u}: read-out cm t50 {row['readout_cm_t50']:.1f} t200 "
              f"{row['readout_cm_t200']:.1f} t500 {row['readout_cm_t500']:.1f} "
              f"t1000 {row['readout_cm_t1000']:.1f} (mean goal {row['readout_cm_mean_goal']:.1f})"
              f" | decode own {row['decode_own']:.3f} other {row['decode_other']:.3f} | std "
              f"{row['post_std']:.3f} spread {row['mean_spread']:.3f} | KL prior "
              f"{row['kl_prior_nats']:.1f} elbo {row['kl_elbo_nats']:.1f} nats | train mse "
              f"{row['train_reward_mse']:.3f} | {row['s_per_update']:.2f} s/update"
              + "".join(f" | @{o}: read-out t50 {row[f'readout_cm_t50@{o}']:.1f} t200 "
                        f"{row[f'readout_cm_t200@{o}']:.1f} t500 {row[f'readout_cm_t500@{o}']:.1f}"
                        f" (mean goal {row[f'readout_cm_mean_goal@{o}']:.1f}), decode ratio "
                        f"{row[f'decode_ratio@{o}']:.2f}" for o in extra), flush=True)
    return reports


# ---------------------------------------------------------------------------------------- bound
def bound(paths: Sequence[str], kind: str, arm: str, sets: Sequence[str], updates: int,
          report_every: int, sources: Sequence[str] | None, seed: int, threads: int,
          out_dir: Path, name: str | None = None, standardise: bool = False
          ) -> list[dict[str, float]]:
    """What bounds the read-out, measured with the goal as a training signal (a diagnostic, never
    the method: the benchmark hides the goal from the agent).

    kind "encoder": a fresh task encoder (the arm's architecture) and a linear head from its
    posterior mean to the goal, trained on the fit episodes by the squared goal error (m^2) at
    every t of the meta-episode (batches of vae.batch_meta_episodes, Adam at vae.lr). Its probe
    report is the fit's (the same ridge read-out of the posterior mean): what this encoder's
    belief can hold of the goal after that many updates, when the gradient asks for the goal.
    kind "decoder": the reward decoder alone, given z = the standardised true goal (zero-padded
    to the latent size) for every transition, trained by the squared reward error on the fit
    episodes: its error on the held-out test-goal probes against the fit's `decode_own`, what a
    belief that holds the goal would buy the ELBO's reward term.
    Reports go to out_dir/bound-<kind>.csv / .json like fit's."""
    from cfohlr.models.decoder import build_reward_decoder
    from cfohlr.models.factory import build_modules

    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    cfg, overrides = arm_config(arm, sets, "varibad")
    data = Dataset.load(paths)
    t = data.tensors
    src = list(sources) if sources else [data.sources[0]]
    fit_mask = data.source_mask(src) & (t["role"] == FIT) & (t["split"] == TRAIN)
    if standardise:
        data.standardise(fit_mask)
        t = data.tensors
    fit_eps = data.select(fit_mask)
    probe = data.select(data.source_mask([data.sources[0]]) & (t["role"] == PROBE))
    del data, t
    obs_dim, act_dim = probe["prev_obs"].shape[-1], probe["actions"].shape[-1]
    agent, _, _ = build_modules(cfg, obs_dim, act_dim, 384, 1)
    dec = build_reward_decoder(cfg.model, cfg.vae, obs_dim, act_dim)
    agent.reward_decoder = dec
    goal_mu = fit_eps["goals"].float().mean(0)
    goal_sd = fit_eps["goals"].float().std(0)
    L = cfg.model.latent_dim

    def oracle_z(goals: Tensor) -> Tensor:                                   # (n, 3) -> (n, L)
        z = torch.zeros(len(goals), L)
        z[:, :3] = (goals.float() - goal_mu) / goal_sd
        return z

    if kind == "encoder":
        head = torch.nn.Linear(L, 3)
        params = [*agent.encoder.parameters(), *head.parameters()]
    elif kind == "decoder":
        params = list(dec.parameters())
    else:
        raise SystemExit(f"unknown bound kind {kind!r}; choose encoder or decoder")
    opt = torch.optim.Adam(params, lr=cfg.vae.lr)
    gen = torch.Generator().manual_seed(seed)
    n, batch = len(fit_eps["goals"]), cfg.vae.batch_meta_episodes
    kw_of = (lambda e: {"next_obs": e}) if dec.next_state else (lambda e: {})

    @torch.no_grad()
    def heldout_decode() -> dict[str, float]:
        seq = {k: probe[k].transpose(0, 1) for k in SEQ_KEYS}
        test = probe["split"] == TEST
        z = oracle_z(probe["goals"][test])
        T = seq["prev_obs"].shape[0]
        r_hat = dec.decode_pairs(z.unsqueeze(0), seq["prev_obs"][:, test], seq["actions"][:, test],
                                 torch.arange(T).unsqueeze(0), **kw_of(seq["next_obs"][:, test]))
        return {"oracle_decode_test": float((r_hat[0, ..., 0] - seq["rewards"][:, test]).pow(2).mean())}

    out_dir.mkdir(parents=True, exist_ok=True)
    label = name or f"bound-{kind}"
    settings = {"kind": kind, "arm": arm, "overrides": overrides, "fit_sources": src,
                "standardised": standardise,
                "fit_episodes": n, "seed": seed, "data": [str(p) for p in paths]}
    reports: list[dict[str, float]] = []
    losses: list[float] = []
    t_train = 0.0
    for u in range(1, updates + 1):
        t0 = time.perf_counter()
        idx = torch.randint(0, n, (batch,), generator=gen)
        seq = {k: fit_eps[k][idx].transpose(0, 1) for k in SEQ_KEYS}         # (T, b, ...)
        goals = fit_eps["goals"][idx].float()
        if kind == "encoder":
            enc = agent.encoder
            hs = enc.sequence(seq["next_obs"], seq["actions"], seq["rewards"].unsqueeze(-1),
                              detach_every=cfg.vae.tbptt)
            mean, _ = enc.moments(enc.posterior(hs[1:]))                      # (T, b, L)
            loss = (head(mean) - goals).pow(2).sum(-1).mean()
        else:
            T = seq["prev_obs"].shape[0]
            d = torch.randint(0, T, (1, cfg.vae.decode_timesteps), generator=gen)
            r_hat = dec.decode_pairs(oracle_z(goals).unsqueeze(0), seq["prev_obs"],
                                     seq["actions"], d, **kw_of(seq["next_obs"]))  # (1, D, b, 1)
            loss = (r_hat[0, ..., 0] - seq["rewards"][d[0]]).pow(2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.vae.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(params, cfg.vae.grad_clip)
        opt.step()
        t_train += time.perf_counter() - t0
        losses.append(loss.item())
        if u % report_every and u != updates:
            continue
        row: dict[str, float] = {"update": u, "train_s": round(t_train, 1),
                                 "s_per_update": t_train / u, "train_loss": float(np.mean(losses))}
        row |= probe_report(agent, probe) if kind == "encoder" else heldout_decode()
        losses = []
        reports.append(row)
        _write_reports(out_dir, label, settings, reports)
        print(f"{label} u{u}: " + " ".join(f"{k} {v:.3f}" for k, v in row.items()
                                            if k not in ("update",)), flush=True)
    return reports


# ---------------------------------------------------------------------------------------- table
def _short(overrides: dict[str, Any]) -> str:
    """Overrides as "field=value" without the section names and the variant."""
    items = [f"{k.split('.')[-1]}={','.join(map(str, v)) if isinstance(v, list) else v}"
             for k, v in overrides.items() if k != "variant"]
    return " ".join(items) or "(ml1 as shipped)"


def table(paths: Sequence[str | Path]) -> str:
    """A markdown table of fit reports (the JSON files fit writes): per arm the last report."""
    head = ("| arm | settings | buffer (sources) | updates | read-out cm t50 / t200 / t500 / t1000 "
            "(mean goal) | decode own / other (ratio) | post std / spread (ratio) | KL to N(0,I) at "
            "t500, nats | ELBO KL per meta-episode, nats | s / update | read-out cm t50 / t200 / "
            "t500 on the other sources' probes |")
    lines = [head, "|" + "---|" * 11]
    for path in paths:
        blob = json.loads(Path(path).read_text())
        st, r = blob["settings"], blob["reports"][-1]
        lines.append(
            f"| {Path(path).stem} | {_short(st['overrides'])}"
            f"{' mask-objects' if st.get('masked_obs_columns') else ''} | {st['buffer']} "
            f"({'+'.join(st['fit_sources'])}) | {r['update']} | {r['readout_cm_t50']:.1f} / "
            f"{r['readout_cm_t200']:.1f} / {r['readout_cm_t500']:.1f} / {r['readout_cm_t1000']:.1f}"
            f" ({r['readout_cm_mean_goal']:.1f}) | {r['decode_own']:.2f} / {r['decode_other']:.2f} "
            f"({r['decode_ratio']:.2f}) | {r['post_std']:.3f} / {r['mean_spread']:.3f} "
            f"({r['std_over_spread']:.2f}) | {r['kl_prior_nats']:.1f} | {r['kl_elbo_nats']:.1f} | "
            f"{r['s_per_update']:.2f} | "
            + "; ".join(f"{k.split('@')[1]}: " + " / ".join(
                f"{r[k.replace('t500', f't{t}')]:.1f}" for t in READOUT_STEPS)
                for k in r if k.startswith("readout_cm_t500@")) + " |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------- main
def main(argv: Sequence[str] | None = None) -> None:
    """Command line: `collect` or `fit` (see the module docstring)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("collect", help="a fixed data file of one policy's meta-episodes")
    c.add_argument("--source", required=True,
                   help="a shipped ML1-reach checkpoint folder, 'explorer' or 'random'")
    c.add_argument("--fit-per-goal", type=int, default=16,
                   help="meta-episodes per train goal for the VAE (sampled actions)")
    c.add_argument("--no-probe", action="store_true",
                   help="leave out the read-out episodes (one per train and test goal)")
    c.add_argument("--out", type=Path, required=True)
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--n-envs", type=int, default=10, help="envs stepped in lock-step, in-process")
    f = sub.add_parser("fit", help="train a fresh VAE on data files and report its belief")
    f.add_argument("data", nargs="+", help="collect files; the first one's probes are scored")
    f.add_argument("--arm", default="today", help=f"named settings: {', '.join(ARMS)}")
    f.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override on top of the arm, e.g. vae.lr=1e-3 (repeatable)")
    f.add_argument("--variant", default="varibad", help="agent variant whose VAE is fitted")
    f.add_argument("--updates", type=int, default=1200)
    f.add_argument("--report-every", type=int, default=200)
    f.add_argument("--sources", default=None,
                   help="comma-separated data-file stems whose fit episodes fill the buffer "
                        "(trajectory diversity); default: the first file's")
    f.add_argument("--probe-source", default=None, help="stem of the file whose probes are "
                                                        "scored (default: the first file's)")
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--name", default=None, help="report name (default: the arm)")
    f.add_argument("--threads", type=int, default=1, help="torch threads")
    f.add_argument("--out-dir", type=Path, default=ROOT / "runs" / "vae_offline")
    f.add_argument("--mask-objects", action="store_true",
                   help="zero the object columns obs[4:11] and obs[22:29] (the puck, a key of "
                        "each train task) in everything the VAE sees")
    b = sub.add_parser("bound", help="what bounds the read-out: encoder or decoder trained with the "
                                     "true goal (a diagnostic)")
    b.add_argument("data", nargs="+", help="collect files; the first one's probes are scored")
    b.add_argument("--kind", required=True, choices=("encoder", "decoder"))
    b.add_argument("--arm", default="today", help=f"named settings: {', '.join(ARMS)}")
    b.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    b.add_argument("--updates", type=int, default=400)
    b.add_argument("--report-every", type=int, default=50)
    b.add_argument("--sources", default=None, help="as fit's")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--threads", type=int, default=1)
    b.add_argument("--name", default=None, help="report name (default: bound-KIND)")
    for sp in (f, b):
        sp.add_argument("--standardise", action="store_true",
                        help="standardise observations (per column) and rewards by the fit "
                             "episodes' mean and std in everything the VAE sees")
    b.add_argument("--out-dir", type=Path, default=ROOT / "runs" / "vae_offline")
    tb = sub.add_parser("table", help="markdown table of fit reports (their JSON files)")
    tb.add_argument("reports", nargs="+")
    args = ap.parse_args(argv)
    if args.cmd == "table":
        print(table(args.reports))
    elif args.cmd == "bound":
        bound(args.data, args.kind, args.arm, args.set, args.updates, args.report_every,
              args.sources.split(",") if args.sources else None, args.seed, args.threads,
              args.out_dir, args.name, args.standardise)
    elif args.cmd == "collect":
        collect(args.source, args.fit_per_goal, not args.no_probe, args.out, args.seed, args.n_envs)
    else:
        fit(args.data, args.arm, args.set, args.variant, args.updates, args.report_every,
            args.sources.split(",") if args.sources else None, args.probe_source, args.seed,
            args.name, args.threads, args.out_dir, OBJECT_COLUMNS if args.mask_objects else (),
            args.standardise)


if __name__ == "__main__":
    main()
