"""Does the policy use what the belief holds? Measurements of the policy side on ML1 reach.

    .venv/bin/python benchmarks/policy_belief.py CHECKPOINT [CHECKPOINT ...] [--goals 20]

Runs one meta-episode (mean actions) per train goal, records the normalised observations and
the raw beliefs the policy acted on, and prints, at a few steps t of rollout 2:
- belief share of the action: actions of every recorded state under every recorded belief
  (N states x N beliefs of the same t); the mean over states of the variance across beliefs,
  over the total variance. 0 = the action ignores the belief, 1 = it is the belief alone.
  The same for the critic's value.
- input scales: the std across tasks of the belief features the policy sees (after belief_rms
  when ppo.norm_belief) against that of the normalised observation (~1 per dim).
- sensitivity: mean Frobenius norm of d action / d belief and d action / d observation at the
  recorded points; for the hypernetwork head, the norm of the output layer's weight (the part of
  the generated head that depends on the belief; 0 at initialisation) against its bias.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from cfohlr import checkpoint as ckpt_io
from cfohlr.language import embed_instructions
from cfohlr.rollout import AgentStep, run_meta_episodes
from cfohlr.tasks import StepResult, load_benchmark, open_sampler, select_tasks

STEPS_INTO_ROLLOUT_2 = (0, 50, 200)


def record(ck: ckpt_io.Checkpoint, goals: int) -> tuple[np.ndarray, np.ndarray, torch.Tensor, float]:
    """-> policy obs (N, T, D), raw beliefs (N, T, F), instruction rows (N, Di), rollout-2 success."""
    bench = load_benchmark(ck.cfg.env)
    tasks = select_tasks(bench, "train", None, goals)
    instr, _ = embed_instructions(ck.cfg, bench.instructions)
    T = ck.cfg.env.meta_episode_len
    obs = np.zeros((len(tasks), T, ck.agent.obs_dim), np.float32)
    feat = np.zeros((len(tasks), T, ck.agent.latent_feat_dim), np.float32)

    def keep(res: StepResult, step: AgentStep) -> None:
        n = step.n_valid
        sl = slice(step.task_offset, step.task_offset + n)
        obs[sl, step.t] = step.policy_obs[:n].cpu().numpy()
        feat[sl, step.t] = step.feat[:n].cpu().numpy()

    with open_sampler(ck.cfg, len(tasks)) as sampler:
        res = run_meta_episodes(ck.agent, tasks, sampler, instr if ck.cfg.use_language else None,
                                ck.policy_obs_rms, deterministic=True,
                                seed=0, on_step=keep)
    rows = torch.stack([instr[t.category] for t in tasks]) if ck.cfg.use_language else None
    return obs, feat, rows, float(res.success[:, -1].mean())


@torch.no_grad()
def belief_share(ck: ckpt_io.Checkpoint, obs: np.ndarray, feat: np.ndarray,
                 instr: torch.Tensor | None) -> tuple[float, float]:
    """(action, value) variance share of the belief for states obs (N, D), beliefs feat (N, F)."""
    n = len(obs)
    o = torch.from_numpy(obs).repeat_interleave(n, 0)                   # state i, belief j
    f = torch.from_numpy(feat).repeat(n, 1)
    i = None if instr is None else instr[:1].expand(n * n, -1)
    action, _, value = ck.agent.act(o, f, i, deterministic=True)
    a = action.clamp(-1, 1).view(n, n, -1).numpy()
    v = value.view(n, n).numpy()
    share_a = a.var(axis=1).sum(-1).mean() / max(a.reshape(n * n, -1).var(0).sum(), 1e-12)
    share_v = v.var(axis=1).mean() / max(v.var(), 1e-12)
    return float(share_a), float(share_v)


def sensitivity(ck: ckpt_io.Checkpoint, obs: np.ndarray, feat: np.ndarray,
                instr: torch.Tensor | None) -> tuple[float, float]:
    """Mean Frobenius norms of d action / d belief and d action / d obs."""
    o = torch.from_numpy(obs).requires_grad_(True)
    f = torch.from_numpy(feat).requires_grad_(True)
    i = None if instr is None else instr[:1].expand(len(obs), -1)
    agent = ck.agent
    # act() detaches the belief (no policy gradient into the encoder), so differentiate the
    # action mean it computes, on the belief as the policy sees it.
    seen = f if agent.belief_rms is None else agent.belief_rms.normalize(f)
    seen = seen if agent.belief_embed is None else agent.belief_embed(seen)
    action = agent._action_mean(o, seen, i, torch.cat([o, seen], dim=-1))
    jf, jo = [], []
    for k in range(action.shape[-1]):
        gf, go = torch.autograd.grad(action[:, k].sum(), (f, o), retain_graph=True)
        jf.append(gf.pow(2).sum(-1))
        jo.append(go.pow(2).sum(-1))
    return float(torch.stack(jf).sum(0).sqrt().mean()), float(torch.stack(jo).sum(0).sqrt().mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("checkpoints", nargs="+")
    ap.add_argument("--goals", type=int, default=20)
    args = ap.parse_args()
    torch.set_num_threads(1)
    for path in args.checkpoints:
        ck = ckpt_io.load(path, device="cpu")
        if ck.cfg.env.benchmark != "ml1":
            raise SystemExit(f"{path} was not trained on an ML1 benchmark")
        obs, feat, instr, success = record(ck, args.goals)
        H, L = ck.cfg.env.horizon, ck.agent.latent_dim
        # The normalised belief before any embedding (the embedding's parts do not split by
        # mean and log-variance).
        seen = feat if ck.agent.belief_rms is None else ck.agent.belief_rms.normalize(
            torch.from_numpy(feat)).numpy()
        print(f"{path} ({ck.cfg.variant}, {ck.meta.get('env_steps'):,} env steps): mean-action "
              f"rollout-2 success on {len(obs)} train goals {success:.0%}")
        print(f"  input std across tasks at t = H: belief mean {seen[:, H, :L].std(0).mean():.3f}, "
              f"belief log-variance {seen[:, H, L:2 * L].std(0).mean():.3f}, "
              f"observation {obs[:, H].std(0).mean():.3f} (per dim, averaged)")
        for dt in STEPS_INTO_ROLLOUT_2:
            t = H + dt
            share_a, share_v = belief_share(ck, obs[:, t], feat[:, t], instr)
            d_feat, d_obs = sensitivity(ck, obs[:, t], feat[:, t], instr)
            print(f"  rollout 2, step {dt:>3}: belief share of action variance {share_a:.2f}, of "
                  f"value variance {share_v:.2f}; |d a / d belief| {d_feat:.3f}, "
                  f"|d a / d obs| {d_obs:.3f}")
        if ck.agent.hypernet is not None:
            out = ck.agent.hypernet.out
            print(f"  hypernetwork output layer: |weight| {out.weight.norm():.3f} (belief-dependent "
                  f"part, 0 at init) against |bias| {out.bias.norm():.3f}")


if __name__ == "__main__":
    main()
