"""The information-gain reward bonus: KL between consecutive beliefs, and its use in training."""

from __future__ import annotations

import csv
import dataclasses
import math

import torch

from cfohlr.config import TrainConfig, preset
from cfohlr.models.factory import build_modules
from cfohlr.train import Trainer


def test_belief_change_is_the_gaussian_kl_of_the_feature_moments():
    cfg = dataclasses.replace(preset("smoke"), variant="varibad")
    agent, _, _ = build_modules(cfg, 39, 4, 384, 1)
    L = agent.latent_dim
    before = torch.zeros(2, agent.latent_feat_dim)
    after = torch.zeros(2, agent.latent_feat_dim)
    after[0, 0] = 1.0              # mean moved by 1 in one dim, unit variances
    after[1, L:2 * L] = math.log(0.25)  # variances shrank to 1/4 in every dim, means unchanged
    kl = agent.belief_change(before, after)
    # KL(N(m1, v1) || N(m0, v0)) = 0.5 * (log v0/v1 + (v1 + (m1 - m0)^2) / v0 - 1) per dim
    assert torch.allclose(kl[0], torch.tensor(0.5))
    assert torch.allclose(kl[1], torch.tensor(L * 0.5 * (math.log(4.0) + 0.25 - 1.0)))
    assert torch.equal(agent.belief_change(after, after), torch.zeros(2))


def test_training_with_the_bonus_logs_it(tmp_path):
    base = preset("smoke")
    cfg = dataclasses.replace(base, ppo=dataclasses.replace(base.ppo, info_gain_coef=1.0),
                              train=TrainConfig(total_env_steps=2 * base.steps_per_iter))
    Trainer(cfg, tmp_path / "run", quiet=True).run()
    with open(tmp_path / "run" / "progress.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 2
    assert all(float(r["info_gain"]) > 0 for r in rows)  # the encoder's belief moves in any episode
