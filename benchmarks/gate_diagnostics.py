"""Why are the expert gates flat? Measurements of the coarse policy of gated checkpoints.

    .venv/bin/python benchmarks/gate_diagnostics.py CHECKPOINT [CHECKPOINT ...] [--steps 100]

For each checkpoint with an instruction gate (cfohlr, no_hlc) it prints:
- how different the instructions are to the sentence encoder: cosine similarity of the
  embeddings of the train classes (off-diagonal mean, min, max);
- the gate logits W e at initialisation (the same seed's fresh agent) and after training: their
  spread within a class (std over the K experts) and the relative change of W;
- the gates (with the checkpoint's logit scale): mean entropy over the train classes (uniform:
  log K) and mean pairwise total variation; the mean entropy over all classes, test included;
- whether the experts compute different things: on the states of one short meta-episode per
  train class (mean actions, --steps per rollout), the mean distance of each expert's output from
  the experts' mean, relative to that mean's norm (0: all experts alike, so the gate has nothing
  to choose), and the norm of d action / d alpha (how much a change of the gate moves the action).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from cfohlr import checkpoint as ckpt_io
from cfohlr.algo.belief_diagnostics import gate_metrics
from cfohlr.language import embed_instructions
from cfohlr.models.experts import mixture_of_experts
from cfohlr.models.factory import build_modules
from cfohlr.rollout import AgentStep, run_meta_episodes
from cfohlr.tasks import StepResult, load_benchmark, open_sampler, select_tasks


def visited(ck: ckpt_io.Checkpoint, bench, instr, steps: int) -> tuple[torch.Tensor, torch.Tensor,
                                                                         torch.Tensor]:
    """(policy obs (N, D), beliefs (N, F), instruction rows (N, Di)) of one meta-episode per train
    class, H = steps."""
    tasks = select_tasks(bench, "train", None, 1)
    obs, feat, rows = [], [], []

    def keep(res: StepResult, step: AgentStep) -> None:
        n = step.n_valid
        obs.append(step.policy_obs[:n].cpu())
        feat.append(step.feat[:n].cpu())
        rows.append(torch.stack([instr[t.category] for t in tasks[step.task_offset:
                                                                   step.task_offset + n]]))

    with open_sampler(ck.cfg, len(tasks), horizon=steps) as sampler:
        run_meta_episodes(ck.agent, tasks, sampler, instr, ck.obs_rms if ck.cfg.ppo.norm_obs
                          else None, deterministic=True, seed=0, on_step=keep)
    return torch.cat(obs), torch.cat(feat), torch.cat(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("checkpoints", nargs="+")
    ap.add_argument("--steps", type=int, default=100, help="steps per rollout of the probe episodes")
    args = ap.parse_args()
    torch.set_num_threads(1)
    for path in args.checkpoints:
        ck = ckpt_io.load(path, device="cpu")
        agent = ck.agent
        if agent.gate is None:
            print(f"{path}: the {ck.cfg.variant} variant has no instruction gate")
            continue
        bench = load_benchmark(ck.cfg.env)
        instr, _ = embed_instructions(ck.cfg, bench.instructions)
        classes = bench.train_classes
        e = torch.stack([instr[c] for c in classes])                                  # (C, D)
        cos = (e / e.norm(dim=1, keepdim=True)) @ (e / e.norm(dim=1, keepdim=True)).T
        off = cos[~torch.eye(len(classes), dtype=torch.bool)]
        torch.manual_seed(ck.cfg.seed)
        fresh, _, _ = build_modules(ck.cfg, **{k: int(ck.meta[k]) for k in
                                               ("obs_dim", "act_dim", "instr_dim", "n_components")})
        w0, w = fresh.gate.proj.weight.detach(), agent.gate.proj.weight.detach()
        scale = agent.gate.logit_scale  # the gate's logits are scale * W e
        every = bench.categories  # train classes, then the test classes
        with torch.no_grad():
            logits0, logits = scale * e @ w0.T, scale * e @ w.T                       # (C, K)
            g0, g = gate_metrics(torch.softmax(logits0, -1)), gate_metrics(torch.softmax(logits, -1))
            g_all = gate_metrics(agent.gate_weights(torch.stack([instr[c] for c in every])))
        K = w.shape[0]
        print(f"{path} ({ck.cfg.variant}, {ck.meta.get('env_steps'):,} env steps, K = {K}, "
              f"{len(classes)} train classes)")
        print(f"  instruction embeddings: cosine between classes mean {off.mean():.3f}, "
              f"min {off.min():.3f}, max {off.max():.3f} (norm {e.norm(dim=1).mean():.2f})")
        print(f"  gate logits, std over experts within a class: init {logits0.std(1).mean():.4f}, "
              f"trained {logits.std(1).mean():.4f}; |W - W_init| / |W_init| "
              f"{(w - w0).norm() / w0.norm():.3f}")
        print(f"  gate entropy (log K = {np.log(K):.3f}): init {g0['gate/entropy_mean']:.3f}, "
              f"trained {g['gate/entropy_mean']:.3f}; pairwise TV: init "
              f"{g0.get('gate/tv_mean', float('nan')):.3f}, trained "
              f"{g.get('gate/tv_mean', float('nan')):.3f}" + (f" (logit scale {scale:g})"
                                                                if scale != 1.0 else ""))
        print(f"  over all {len(every)} classes (train and test): trained entropy "
              f"{g_all['gate/entropy_mean']:.3f} = {g_all['gate/entropy_mean'] / np.log(K):.2f} log K")
        obs, feat, rows = visited(ck, bench, instr, args.steps)
        with torch.no_grad():
            outs = agent.experts(obs)                                                  # (K, N, M)
            centre = outs.mean(0)
            spread = ((outs - centre).norm(dim=-1).mean(0) / centre.norm(dim=-1).clamp_min(1e-8))
        alpha = agent.gate(rows).detach().requires_grad_(True)
        seen = agent.policy_feat(feat)
        action = torch.tanh(agent.hypernet(seen, mixture_of_experts(alpha, outs)))
        jac = torch.stack([torch.autograd.grad(action[:, k].sum(), alpha, retain_graph=True)[0]
                           for k in range(action.shape[-1])], 1)                       # (N, A, K)
        print(f"  experts on {len(obs)} visited states: mean |o_j - o_mean| / |o_mean| "
              f"{spread.mean():.3f}; |d action / d alpha| {jac.norm(dim=(1, 2)).mean():.3f}")


if __name__ == "__main__":
    main()
