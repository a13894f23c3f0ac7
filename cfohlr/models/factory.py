"""The agent factory: a fresh agent and its normalisers for a config and the env's sizes."""

from __future__ import annotations

from cfohlr.config import Config
from cfohlr.models.agent import Agent
from cfohlr.models.normalization import RewardScaler, RunningMeanStd


def build_modules(cfg: Config, obs_dim: int, act_dim: int, instr_dim: int, n_components: int
                  ) -> tuple[Agent, RunningMeanStd, RewardScaler]:
    """A fresh agent and normalisers of these sizes, on cfg.device."""
    agent = Agent(cfg, obs_dim=obs_dim, act_dim=act_dim, instr_dim=instr_dim,
                  n_components=n_components).to(cfg.device)
    obs_rms = RunningMeanStd((obs_dim,)).to(cfg.device)
    return agent, obs_rms, RewardScaler(cfg.ppo.gamma).to(cfg.device)
