"""The belief diagnostics of every training iteration, against hand computations."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cfohlr.algo.belief_diagnostics import GoalReadout, belief_metrics


def test_belief_metrics_by_hand() -> None:
    """Row H of feats (T, B, [mean L, logvar L, extra]): posterior std, spread of means across
    tasks, KL to N(0, 1) per dim."""
    T, B, L, H = 6, 3, 2, 4
    feats = torch.zeros(T, B, 2 * L + 1)
    feats[H, :, :L] = torch.tensor([[0.0, 1.0], [1.0, 1.0], [2.0, 1.0]])
    feats[H, :, L:2 * L] = math.log(0.25)  # std 0.5
    m = belief_metrics(feats, L, H)
    assert m["belief/posterior_std"] == pytest.approx(0.5)
    assert m["belief/mean_spread"] == pytest.approx((np.std([0.0, 1.0, 2.0]) + 0.0) / 2)
    # KL(N(mu, 0.25) || N(0, 1)) = 0.5 * (0.25 + mu^2 - 1 - log 0.25)
    kl = [np.mean([0.5 * (0.25 + mu ** 2 - 1 - math.log(0.25)) for mu in col])
          for col in ([0.0, 1.0, 2.0], [1.0, 1.0, 1.0])]
    assert m["belief/kl_dim0"] == pytest.approx(kl[0]) and m["belief/kl_dim1"] == pytest.approx(kl[1])


def test_goal_readout_is_exact_for_a_linear_belief_and_poor_for_noise() -> None:
    g = torch.Generator().manual_seed(0)
    goals = torch.rand(10, 3, generator=g) * 0.3                      # 10 goals, metres
    a = torch.randn(3, 5, generator=g)
    linear, noise = GoalReadout(), GoalReadout()
    assert math.isnan(linear.error_m())
    for _ in range(3):                                                  # 3 episodes per goal
        linear.add(goals @ a, goals)
        noise.add(torch.randn(10, 5, generator=g), goals)
    assert linear.error_m() < 0.01
    spread = float((goals - goals.mean(0)).norm(dim=1).mean())
    assert noise.error_m() > 0.5 * spread  # held-out goals: no better than guessing the mean


def test_gate_metrics_by_hand() -> None:
    from cfohlr.algo.belief_diagnostics import gate_metrics

    alpha = torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.5, 0.5]])
    m = gate_metrics(alpha)
    assert m["gate/entropy_mean"] == pytest.approx(math.log(2) / 3)
    # pairs: (0, 1) TV 1, (0, 2) 0.5, (1, 2) 0.5
    assert m["gate/tv_mean"] == pytest.approx(2.0 / 3)
    assert (m["gate/usage0"], m["gate/usage1"]) == (pytest.approx(0.5), pytest.approx(0.5))
    assert "gate/tv_mean" not in gate_metrics(alpha[:1])


def test_diagnostics_figures_show_the_logged_columns_and_nothing_for_old_runs() -> None:
    from cfohlr.analysis.figures import diagnostics_figure

    steps = np.arange(1, 4) * 1000.0
    progress = {"env_steps": steps, "belief/posterior_std": np.ones(3),
                "belief/mean_spread": np.ones(3), "belief/kl_dim0": np.ones(3),
                "belief/kl_dim1": np.ones(3), "gate/entropy_mean": np.ones(3),
                "gate/usage0": np.ones(3), "gate/usage1": np.ones(3)}
    belief = diagnostics_figure(progress, "belief")
    names = {t.name for t in belief.data}
    assert {"run: belief/posterior_std", "run: belief/kl_dim1"} <= names
    gate = diagnostics_figure(progress, "gate")
    assert {t.name for t in gate.data} == {"run: gate/entropy_mean", "run: gate/usage0",
                                           "run: gate/usage1"}
    assert diagnostics_figure({"env_steps": steps, "success_r1": np.ones(3)}, "gate") is None
