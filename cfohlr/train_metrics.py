"""What one PPO training iteration holds and logs: the collected batch (`Collected`) and its
progress.csv row (`progress_row`): budget, speed, success and return per rollout, the losses,
the action std, the gate and belief diagnostics, and sdvt / ldm's virtual columns.

Success and return count the real envs only (NaN when every env of an iteration was virtual):
a virtual env's rewards are the decoder's, not the task's.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import torch

from cfohlr.algo import virtual
from cfohlr.algo.belief_diagnostics import GoalReadout, belief_metrics, gate_metrics
from cfohlr.algo.storage import MetaEpisodeStorage
from cfohlr.config import Config
from cfohlr.tasks import TaskSpec
from cfohlr.train_loop import TrainState


@dataclasses.dataclass
class Collected:
    """One iteration's meta-episodes: the tasks (B), the filled storage (T, B, ...), the
    instruction embeddings (B, D) and the critic's value of the final state (B,)."""

    tasks: list[TaskSpec]
    storage: MetaEpisodeStorage
    instr: torch.Tensor
    last_value: torch.Tensor
    plan: virtual.VirtualPlan | None = None
    """sdvt / ldm: which envs got virtual rewards this iteration (None: every env was real)."""

    @property
    def real(self) -> torch.Tensor:
        """(B,) bool: the envs whose rewards were the env's."""
        B = self.storage.rewards.shape[1]
        if self.plan is None:
            return torch.ones(B, dtype=torch.bool)
        return torch.from_numpy(~self.plan.mask)


@torch.no_grad()
def progress_row(batch: Collected, state: TrainState, agent: torch.nn.Module, cfg: Config, *,
                 elapsed: float, t_collect: float, lr: float, losses: Mapping[str, float],
                 class_instr: torch.Tensor, goal_readout: GoalReadout | None,
                 goal_of: Mapping[str, torch.Tensor], device: torch.device) -> dict[str, float]:
    """One progress.csv row after an iteration that took `elapsed` s (`t_collect` of them
    collecting) at PPO learning rate `lr`. losses: "ppo/*" and "vae/*" columns; class_instr
    (C, D): the train classes' instruction embeddings (the gate per class); goal_readout: the
    one-class benchmarks' read-out of the hidden goal (goal_of: task_id -> goal (3,)), fed here
    with the real envs' beliefs after one rollout; device: the agent's."""
    s, n_roll, H = batch.storage, cfg.env.n_roll, cfg.env.horizon
    T, B = s.rewards.shape
    real = batch.real
    succ = s.successes[:, real].reshape(n_roll, H, -1).amax(1)  # (n_roll, B'): any step succeeded
    ret = s.env_rewards[:, real].reshape(n_roll, H, -1).sum(1)
    row: dict[str, float] = {"iteration": state.iteration, "env_steps": state.env_steps,
                             "wall_time_s": round(state.wall_time_s, 2),
                             "steps_per_s": T * B / elapsed, "collect_steps_per_s": T * B / t_collect}
    for r in range(n_roll):
        row[f"return_r{r + 1}"] = float(ret[r].mean())
        row[f"success_r{r + 1}"] = float(succ[r].mean())
    row["success_max"] = float(succ.amax(0).mean())
    row |= losses
    row["ppo/lr"] = lr
    row["action_std"] = float(agent.action_log_std().detach().exp().mean())
    gates = agent.gate_weights(batch.instr.to(device))
    if gates is not None:
        row["gate_entropy"] = float(-(gates * gates.clamp_min(1e-12).log()).sum(-1).mean())
        row |= gate_metrics(agent.gate_weights(class_instr.to(device)).cpu())
    row |= belief_metrics(s.feats, agent.latent_dim, H)
    if goal_readout is not None:
        if bool(real.any()):  # a virtual env's belief is of the imagined task, not its goal
            rows = [t for t, r in zip(batch.tasks, real.tolist(), strict=True) if r]
            goal_readout.add(s.feats[min(H, T - 1), real, :agent.latent_dim],
                             torch.stack([goal_of[t.task_id] for t in rows]))
        row["belief/goal_readout_m"] = goal_readout.error_m()
    if cfg.virtual_kind is not None:
        row |= virtual_metrics(batch)
    return row


def virtual_metrics(batch: Collected) -> dict[str, float]:
    """The progress columns of the sdvt / ldm variants: virtual/frac (share of the iteration's
    envs that were virtual), virtual/p (sdvt: the schedule's probability; ldm: the share of
    mixture envs), virtual/reward_mean (the mean decoder reward a virtual env got, NaN when
    none) and virtual/env_reward_mean (the env's own reward on those rows, NaN when none)."""
    plan, s = batch.plan, batch.storage
    mask = ~batch.real
    nan = float("nan")
    return {"virtual/frac": float(mask.float().mean()),
            "virtual/p": nan if plan is None else float(plan.probability),
            "virtual/reward_mean": float(s.rewards[:, mask].mean()) if mask.any() else nan,
            "virtual/env_reward_mean": float(s.env_rewards[:, mask].mean()) if mask.any() else nan}
