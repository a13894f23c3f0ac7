"""Oracle tests of GAE, the PPO loss and the normalisers against plain computations."""

import math

import torch

from cfohlr.algo.gae import compute_gae
from cfohlr.algo.ppo import PPOBatch, ppo_loss
from cfohlr.config import PPOConfig
from cfohlr.models.normalization import RewardScaler, RunningMeanStd


def plain_gae(rewards, values, last_value, gamma, lam):
    """One env, lists: a meta-episode of two rollouts, the boundary between them not terminal,
    the end a truncation bootstrapped with last_value."""
    T = len(rewards)
    adv = [0.0] * T
    running = 0.0
    for t in reversed(range(T)):
        next_v = last_value if t == T - 1 else values[t + 1]
        delta = rewards[t] + gamma * next_v - values[t]
        running = delta + gamma * lam * running
        adv[t] = running
    return adv


def test_gae_matches_plain_loop_across_rollout_boundary_and_truncation():
    torch.manual_seed(0)
    H, n_roll, B = 3, 2, 4
    T = H * n_roll
    rewards, values, last = torch.randn(T, B), torch.randn(T, B), torch.randn(B)
    adv, ret = compute_gae(rewards, values, last, gamma=0.9, lam=0.8)
    for b in range(B):
        expected = plain_gae(rewards[:, b].tolist(), values[:, b].tolist(), float(last[b]), 0.9, 0.8)
        assert torch.allclose(adv[:, b], torch.tensor(expected), atol=1e-6)
    assert torch.allclose(ret, adv + values)
    # The step before the rollout boundary (t = H - 1) looks through it to V(s_H): not terminal.
    t = H - 1
    assert torch.allclose(adv[t], rewards[t] + 0.9 * values[t + 1] - values[t] + 0.9 * 0.8 * adv[t + 1])
    # Truncation: the last step bootstraps from last_value.
    assert torch.allclose(adv[-1], rewards[-1] + 0.9 * last - values[-1])


def test_gae_terminal_cuts_bootstrap():
    rewards = torch.tensor([[1.0], [1.0]])
    values = torch.tensor([[0.5], [0.5]])
    last = torch.tensor([100.0])
    adv, _ = compute_gae(rewards, values, last, 1.0, 1.0, terminals=torch.tensor([[0.0], [1.0]]))
    assert torch.allclose(adv[:, 0], torch.tensor([1.0 + 1.0 - 0.5, 0.5]))


def test_ppo_loss_matches_hand_computation():
    cfg = PPOConfig(clip=0.2, value_coef=0.5, entropy_coef=0.01, clip_value=True)
    old_logp = torch.tensor([0.0, 0.0, 0.0])
    new_logp = torch.log(torch.tensor([1.5, 0.5, 1.1]))  # ratios 1.5, 0.5, 1.1
    adv = torch.tensor([1.0, -1.0, 2.0])
    old_v = torch.tensor([0.0, 1.0, 2.0])
    new_v = torch.tensor([0.5, 1.05, 1.0])
    returns = torch.tensor([1.0, 1.0, 1.0])
    entropy = torch.tensor([1.0, 2.0, 3.0])
    mb = PPOBatch(obs=torch.zeros(3, 1), feat=torch.zeros(3, 1), instr=torch.zeros(3, 0),
                  actions=torch.zeros(3, 1), old_logp=old_logp, old_value=old_v, advantages=adv,
                  returns=returns)
    loss, parts = ppo_loss(new_logp, entropy, new_v, mb, cfg)

    mean = sum(adv.tolist()) / 3
    std = math.sqrt(sum((a - mean) ** 2 for a in adv.tolist()) / 3)
    a = [(x - mean) / (std + 1e-8) for x in adv.tolist()]
    ratios = [1.5, 0.5, 1.1]
    pol = sum(max(-ai * r, -ai * min(max(r, 0.8), 1.2)) for ai, r in zip(a, ratios)) / 3
    vals = []
    for ov, nv, R in zip(old_v.tolist(), new_v.tolist(), returns.tolist()):
        clipped = ov + min(max(nv - ov, -0.2), 0.2)
        vals.append(0.5 * max((nv - R) ** 2, (clipped - R) ** 2))
    val = sum(vals) / 3
    expected = pol + 0.5 * val - 0.01 * 2.0
    assert math.isclose(float(parts["policy_loss"]), pol, rel_tol=1e-5)
    assert math.isclose(float(parts["value_loss"]), val, rel_tol=1e-5)
    assert math.isclose(float(loss), expected, rel_tol=1e-5)


def test_running_mean_std_matches_numpy_over_batches():
    torch.manual_seed(0)
    data = torch.randn(300, 3) * torch.tensor([1.0, 5.0, 0.1]) + torch.tensor([2.0, -1.0, 0.0])
    rms = RunningMeanStd((3,), epsilon=0.0)
    rms.count.fill_(0.0)
    rms.var.fill_(0.0)
    for chunk in data.split(70):
        rms.update(chunk)
    assert torch.allclose(rms.mean, data.double().mean(0), atol=1e-9)
    assert torch.allclose(rms.var, data.double().var(0, unbiased=False), atol=1e-9)
    assert torch.allclose(rms.normalize(data).mean(0), torch.zeros(3), atol=1e-5)


def test_reward_scaler_divides_by_return_std():
    scaler = RewardScaler(gamma=0.5)
    rewards = torch.tensor([[1.0, 2.0], [1.0, 2.0], [1.0, 2.0]])
    scaled = scaler.scale_meta_episode(rewards)
    returns = torch.tensor([[1.0, 2.0], [1.5, 3.0], [1.75, 3.5]], dtype=torch.float64)
    rms = RunningMeanStd(())
    rms.update(returns)
    assert torch.allclose(scaled, (rewards / torch.sqrt(rms.var + 1e-8)).float(), atol=1e-6)
