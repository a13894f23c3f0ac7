"""V-MPO as Million's reference computes it (issue 35 item 2), against hand values
(../shared/baselines.md section 3) and closed-form Gaussian KLs; per-task PopArt."""

import math

import pytest
import torch
from torch.distributions import Normal, kl_divergence

from cfohlr.algo.vmpo import (
    MULTIPLIER_FLOOR,
    Multipliers,
    policy_kl_parts,
    top_half_mask,
    vmpo_loss,
)
from cfohlr.models.normalization import PopArt


def test_top_half_psi_and_temperature_loss_match_the_hand_values():
    """A = [2, 1, 0, -1], eta = 1, eps_eta = 0.01: the top half is {2, 1}, psi = [0.7311,
    0.2689, 0, 0] and L_eta = 0.01 + (logsumexp(2, 1) - ln 2) = 1.6301."""
    adv = torch.tensor([2.0, 1.0, 0.0, -1.0])
    valid = torch.ones(4, dtype=torch.bool)
    assert top_half_mask(adv, valid).tolist() == [True, True, False, False]
    log_prob = torch.zeros(4, requires_grad=True)
    zero = torch.zeros(4)
    terms = vmpo_loss(log_prob, adv, valid, Multipliers(), zero, zero, zero, zero, eps_eta=0.01)
    assert float(terms.temperature.detach()) == pytest.approx(1.6301, abs=1e-4)
    terms.policy.backward()
    psi = -log_prob.grad
    assert psi.tolist() == pytest.approx([0.7311, 0.2689, 0.0, 0.0], abs=1e-4)


def test_invalid_steps_never_enter_the_top_half():
    adv = torch.tensor([5.0, 1.0, 0.5, 0.2])
    valid = torch.tensor([False, True, True, True])
    assert top_half_mask(adv, valid).tolist() == [False, True, False, False]


@pytest.mark.parametrize("covariance", ["gaussian", "reference"])
def test_the_kl_parts_are_the_closed_form_gaussian_kls(covariance):
    """Mean part = KL(N(mu_old, c_old) || N(mu, c_old)), covariance part = KL(N(mu_old, c_old)
    || N(mu_old, c)), with c = std^2 (the paper's) or c = std (the reference's convention)."""
    g = torch.Generator().manual_seed(0)
    mean, old_mean = torch.randn(5, 3, generator=g), torch.randn(5, 3, generator=g)
    std, old_std = torch.rand(5, 3, generator=g) + 0.3, torch.rand(5, 3, generator=g) + 0.3
    mu_kl, sigma_kl = policy_kl_parts(mean, std, old_mean, old_std, covariance)
    sd = (lambda s: s.sqrt()) if covariance == "reference" else (lambda s: s)
    want_mu = kl_divergence(Normal(old_mean, sd(old_std)), Normal(mean, sd(old_std))).sum(-1)
    want_sigma = kl_divergence(Normal(old_mean, sd(old_std)), Normal(old_mean, sd(std))).sum(-1)
    assert torch.allclose(mu_kl, want_mu, atol=1e-5)
    assert torch.allclose(sigma_kl, want_sigma, atol=1e-5)
    same = policy_kl_parts(mean, std, mean, std, covariance)
    assert all(float(x.abs().max()) < 1e-6 for x in same)


def test_the_multiplier_losses_push_each_alpha_by_its_constraint_and_clamp():
    m = Multipliers()
    kl_small, kl_big = torch.full((4,), 1e-6), torch.full((4,), 1.0)
    zero = torch.zeros(4)
    valid = torch.ones(4, dtype=torch.bool)
    terms = vmpo_loss(zero, zero, valid, m, kl_big, kl_small, zero, zero)
    terms.alpha.backward()
    # d/d alpha_mu = eps - KL < 0 (KL over its bound: alpha_mu grows under descent); the
    # covariance KL under its bound: alpha_sigma shrinks.
    assert m.alpha_mu.grad < 0 and m.alpha_sigma.grad > 0
    with torch.no_grad():
        m.eta.fill_(-1.0)
    m.clamp_()
    assert float(m.eta.detach()) == pytest.approx(MULTIPLIER_FLOOR)


def test_popart_keeps_each_tasks_outputs_while_it_renormalises():
    torch.manual_seed(0)
    head = PopArt(6, n_tasks=3)
    x = torch.randn(8, 6)
    task = torch.tensor([0, 0, 1, 1, 2, 2, 0, 1])
    before, _ = head(x, task)
    returns = torch.where(task == 0, 100.0 + torch.randn(8), torch.randn(8))
    for _ in range(50):
        head.update(returns, task)
    after, normalised = head(x, task)
    assert torch.allclose(before, after, atol=1e-4)
    assert float(head.mu[0]) > float(head.mu[1])  # per task, not pooled
    assert torch.allclose(head.normalize(returns, task),
                          (returns - head.mu[task]) / head.sigma[task])
    assert math.isclose(float(head.sigma[2]), 1.0, abs_tol=0.01)
