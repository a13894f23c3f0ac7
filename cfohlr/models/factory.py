"""The agent factory: a fresh agent and its normalisers for a config and the env's sizes."""

from __future__ import annotations

from cfohlr.config import Config
from cfohlr.models.agent import Agent
from cfohlr.models.million import MillionAgent
from cfohlr.models.million_policy import MillionPolicy
from cfohlr.models.normalization import RewardScaler, RunningMeanStd


def build_modules(cfg: Config, obs_dim: int, act_dim: int, instr_dim: int, n_components: int
                  ) -> tuple[Agent | MillionPolicy, RunningMeanStd, RewardScaler]:
    """A fresh agent and normalisers of these sizes, on cfg.launch.device. For the million
    variant, n_components counts its value head's PopArt heads (one per task class of the
    benchmark) and the agent is a MillionPolicy; its normalisers stay unused (Million reads raw
    observations and no reward)."""
    if cfg.variant == "million":
        agent: Agent | MillionPolicy = MillionPolicy(
            MillionAgent(obs_dim, act_dim, n_tasks=n_components),
            goal_in_instruction=cfg.million.goal_in_instruction,
            action_repeat=cfg.million.action_repeat, seed=cfg.seed).to(cfg.launch.device)
    else:
        agent = Agent(cfg, obs_dim=obs_dim, act_dim=act_dim, instr_dim=instr_dim,
                      n_components=n_components).to(cfg.launch.device)
    obs_rms = RunningMeanStd((obs_dim,)).to(cfg.launch.device)
    return agent, obs_rms, RewardScaler(cfg.ppo.gamma).to(cfg.launch.device)
