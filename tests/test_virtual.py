"""The sdvt and ldm variants: SDVT's occupancy and dispersion losses, its virtual-training schedule
and plan, LDM's latent mixing, the acting loop's reward hook, and the trainer keeping virtual
meta-episodes out of the VAE buffer but in the PPO batch, resumable bit for bit (issue 34).
Hand values are those of ../shared/baselines.md."""

import dataclasses
import math

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from test_train import rows

from cfohlr import train as train_module
from cfohlr.algo import virtual
from cfohlr.algo.vae_update import dispersion_loss, occupancy_coefficients, occupancy_loss
from cfohlr.config import (
    ConfigError,
    EnvConfig,
    LaunchConfig,
    ModelConfig,
    TrainConfig,
    VirtualConfig,
    preset,
    validate,
)
from cfohlr.models.factory import build_modules
from cfohlr.train import Trainer


def smoke(variant: str, iterations: int, virtual_cfg: VirtualConfig | None = None,
          n_components: int = 0, **launch) -> object:
    cfg = preset("smoke")
    virtual_cfg = virtual_cfg or VirtualConfig()
    return dataclasses.replace(
        cfg, variant=variant, virtual=virtual_cfg,
        model=dataclasses.replace(cfg.model, n_components=n_components),
        train=TrainConfig(total_env_steps=iterations * cfg.steps_per_iter),
        launch=dataclasses.replace(cfg.launch, **launch))


# ------------------------------------------------------------------ SDVT's losses
def test_occupancy_costs_are_sdvts_exp_coefficients():
    """T1: K = 4, c_k = ln 4 * e^(k - 4): one-hot y at k costs c_k; a uniform y their mean."""
    expected = [0.0690, 0.1876, 0.5100, 1.3863]
    assert occupancy_coefficients(4).tolist() == pytest.approx(expected, abs=1e-4)
    for k in range(4):
        assert float(occupancy_loss(torch.eye(4)[k].expand(3, 2, 4))) == pytest.approx(
            expected[k], abs=1e-4)
    assert float(occupancy_loss(torch.full((5, 4), 0.25))) == pytest.approx(0.5382, abs=1e-4)


def test_dispersion_loss_is_the_mean_square_and_teaches_the_layer_not_the_encoder():
    """T4: mean over every element of (h_hat - h)^2; the GRU state is a detached target."""
    h_hat = torch.tensor([[1.0, 2.0], [0.0, -1.0]], requires_grad=True)
    h = torch.tensor([[0.0, 0.0], [1.0, 1.0]], requires_grad=True)
    loss = dispersion_loss(h_hat, h)
    assert float(loss.detach()) == pytest.approx((1 + 4 + 1 + 4) / 4)
    loss.backward()
    assert h.grad is None and torch.allclose(h_hat.grad, (h_hat - h).detach() / 2)


# ------------------------------------------------------------------ SDVT's schedule and plan
def test_sdvt_schedule_follows_sdvt_or_stretches_to_the_budget():
    """T3: p(e) = min(1, r0 + inc * e / 1e8); "budget" reaches SDVT's final ratio at the run's
    budget (ML10 0.125, ML45 0.1)."""
    cfg = dataclasses.replace(preset("ml10"), variant="sdvt")
    assert virtual.sdvt_probability(cfg, 0) == 0.0
    assert virtual.sdvt_probability(cfg, 20_000_000) == pytest.approx(0.01)
    up = dataclasses.replace(cfg, virtual=VirtualConfig(ratio=0.2, ratio_per_1e8=100.0))
    assert virtual.sdvt_probability(up, 10**7) == 1.0
    budget = dataclasses.replace(cfg, virtual=VirtualConfig(schedule="budget"))
    total = cfg.train.total_env_steps
    assert virtual.sdvt_probability(budget, total) == pytest.approx(0.125)
    assert virtual.sdvt_probability(budget, total // 2) == pytest.approx(0.0625)
    ml45 = dataclasses.replace(preset("ml45"), variant="sdvt",
                               virtual=VirtualConfig(schedule="budget"))
    assert virtual.sdvt_probability(ml45, ml45.train.total_env_steps) == pytest.approx(0.1)


def test_sdvt_plan_is_all_or_none_with_one_dirichlet_weight_per_env():
    """T3: a plan marks every env or none; the share of virtual plans is p; w ~ Dir(alpha) rows
    sum to 1 and centre on alpha; a plan not allowed (empty VAE buffer) is real."""
    rng = np.random.default_rng(0)
    alpha = np.array([0.7, 0.2, 0.1])
    plans = [virtual.sdvt_plan(rng, 0.25, alpha, 5) for _ in range(2000)]
    assert all(p.mask.all() or not p.mask.any() for p in plans)
    share = np.mean([p.any for p in plans])
    assert abs(share - 0.25) < 4 * math.sqrt(0.25 * 0.75 / 2000)
    w = np.concatenate([p.weights for p in plans if p.any])
    assert w.shape[1] == 3 and np.allclose(w.sum(1), 1, atol=1e-5)
    assert np.allclose(w.mean(0), alpha, atol=0.03)
    assert not virtual.sdvt_plan(rng, 1.0, alpha, 5, allowed=False).any
    # A component q(y | h) never used does not break the draw.
    assert np.isfinite(virtual.dirichlet_rows(rng, np.array([1.0, 0.0, 0.0]), 4)).all()


# ------------------------------------------------------------------ LDM's mixing
def test_ldm_mixes_each_dimension_with_its_own_weights():
    """Z = [[1, 10], [3, 30]]; weights (0.1, 0.9) on dim 0 and (0.5, 0.5) on dim 1 give
    [2.8, 20]; beta = 2 turns Dir weights (0.1, 0.9) into (-0.3, 1.3): 3.6, outside [1, 3]."""
    z = torch.tensor([[1.0, 10.0], [3.0, 30.0]])
    w = torch.tensor([[[0.1, 0.9], [0.5, 0.5]]])
    assert virtual.mix_latents(z, w)[0].tolist() == pytest.approx([2.8, 20.0])
    d = np.array([0.1, 0.9])
    w2 = 2.0 * d - (2.0 - 1.0) / 2
    assert w2.tolist() == pytest.approx([-0.3, 1.3])
    assert float(virtual.mix_latents(z[:, :1], torch.tensor(w2, dtype=torch.float32)
                                     .view(1, 1, 2))) == pytest.approx(3.6)


def test_ldm_weights_sum_to_one_and_beta_one_stays_in_the_hull():
    rng = np.random.default_rng(1)
    for beta in (1.0, 2.0):
        w = virtual.ldm_mixing_weights(rng, 3, 5, 4, beta)
        assert w.shape == (3, 5, 4) and np.allclose(w.sum(-1), 1, atol=1e-5)
    w = virtual.ldm_mixing_weights(rng, 2, 5, 4, 1.0)
    assert (w >= 0).all()
    z = torch.randn(4, 5)
    mixed = virtual.mix_latents(z, torch.from_numpy(w))
    assert (mixed >= z.min(0).values - 1e-6).all() and (mixed <= z.max(0).values + 1e-6).all()
    plan = virtual.ldm_plan(rng, 10, 1, 5, 1.0)
    assert plan.mask.sum() == 1 and plan.weights.shape == (1, 5, 9)
    assert virtual.ldm_mixture_count(preset("ml10")) == 1


# ------------------------------------------------------------------ the reward hook
def _agent(variant: str, n_components: int):
    cfg = dataclasses.replace(preset("smoke"), variant=variant,
                              model=dataclasses.replace(preset("smoke").model,
                                                        n_components=n_components))
    torch.manual_seed(0)
    agent, _, _ = build_modules(cfg, 6, 2, 4, n_components if variant == "sdvt" else 1)
    return agent.eval(), cfg


def test_sdvt_hook_gives_the_decoder_reward_under_each_envs_weight():
    """T2: the virtual reward is clamp(dec(h_hat(z_w), s', a, s), 0, 10) with
    z_w = sum_k w_k mu_k + (sum_k w_k sigma_k) eps; K = 3, w = (0.2, 0.3, 0.5)."""
    agent, _ = _agent("sdvt", 3)
    assert agent.reward_decoder.next_state and agent.dispersion is not None
    B = 2
    w = np.array([[0.2, 0.3, 0.5], [1.0, 0.0, 0.0]], np.float32)
    plan = virtual.VirtualPlan("sdvt", np.ones(B, bool), w, 1.0)
    hook = virtual.reward_hook(agent, plan, dropout=0.7)
    obs, nxt, act = torch.randn(B, 6), torch.randn(B, 6), torch.rand(B, 2) * 2 - 1
    hidden = torch.randn(B, agent.encoder.hidden_dim)
    torch.manual_seed(5)
    out = hook(obs, act, nxt, torch.full((B, 1), 7.0), hidden)
    torch.manual_seed(5)
    eps = torch.randn(B, agent.latent_dim)
    post = agent.encoder.posterior(hidden)
    wt = torch.from_numpy(w)
    z = ((wt[..., None] * post.mean).sum(1)
         + (wt[..., None] * torch.exp(0.5 * post.logvar)).sum(1) * eps)
    assert torch.allclose(z[1], post.mean[1, 0] + torch.exp(0.5 * post.logvar[1, 0]) * eps[1])
    expected = agent.reward_decoder(agent.dispersion(z), obs, act, nxt).clamp(0, 10)
    assert torch.allclose(out, expected, atol=1e-6)
    assert virtual.reward_hook(agent, virtual.VirtualPlan("sdvt", np.zeros(B, bool), None, 0.0),
                               0.7) is None


def test_ldm_hook_relabels_the_mixture_row_only():
    agent, _ = _agent("ldm", 1)
    B = 3
    mask = np.array([False, True, False])
    weights = np.array([[[0.25, 0.75]] * agent.latent_dim], np.float32)  # (1, L, 2)
    hook = virtual.reward_hook(agent, virtual.VirtualPlan("ldm", mask, weights, 1 / 3), 0.7)
    obs, nxt, act = torch.randn(B, 6), torch.randn(B, 6), torch.rand(B, 2) * 2 - 1
    hidden = torch.randn(B, agent.encoder.hidden_dim)
    env_reward = torch.tensor([[1.0], [2.0], [3.0]])
    torch.manual_seed(3)
    out = hook(obs, act, nxt, env_reward, hidden)
    torch.manual_seed(3)
    post = agent.encoder.posterior(hidden[[0, 2]])
    z = post.mean[:, 0] + torch.exp(0.5 * post.logvar[:, 0]) * torch.randn(2, agent.latent_dim)
    z_mix = 0.25 * z[0] + 0.75 * z[1]
    expected = agent.reward_decoder(z_mix[None], obs[1:2], act[1:2], nxt[1:2]).clamp(0, 10)
    assert out[0, 0] == 1.0 and out[2, 0] == 3.0
    assert torch.allclose(out[1], expected[0], atol=1e-6)


# ------------------------------------------------------------------ the trainer
def test_virtual_meta_episodes_stay_out_of_the_vae_buffer_but_train_the_policy(tmp_path,
                                                                              monkeypatch):
    """Every iteration after the first is virtual (ratio 1; the first is real, the buffer being
    empty): the buffer holds the first iteration's 4 meta-episodes only, PPO gets all T * B rows,
    and the progress rows say which iterations were virtual."""
    seen = []
    real_update = train_module.ppo_update

    def spy(agent, opt, batch, cfg, generator=None):
        seen.append(batch.actions.shape[0])
        return real_update(agent, opt, batch, cfg, generator=generator)

    monkeypatch.setattr(train_module, "ppo_update", spy)
    cfg = smoke("sdvt", 3, VirtualConfig(ratio=1.0), n_components=2)
    trainer = Trainer(cfg, tmp_path / "sdvt", quiet=True)
    trainer.run()
    assert len(trainer.vae_buffer) == cfg.env.n_envs
    T, B = cfg.env.meta_episode_len, cfg.env.n_envs
    assert seen == [T * B] * 3
    progress = rows(tmp_path / "sdvt" / "progress.csv")
    assert [r["virtual/frac"] for r in progress] == ["0.0", "1.0", "1.0"]
    assert progress[1]["success_r1"] == "nan" and progress[0]["success_r1"] != "nan"
    assert 0 <= float(progress[1]["virtual/reward_mean"]) <= 10
    assert int(progress[-1]["env_steps"]) == 3 * T * B  # virtual steps count toward the budget

    ldm = Trainer(smoke("ldm", 2), tmp_path / "ldm", quiet=True)  # 4 envs, 1 mixture env
    ldm.run()
    assert len(ldm.vae_buffer) == 2 * (B - 1)  # (the smoke buffer holds 8)
    assert [r["virtual/frac"] for r in rows(tmp_path / "ldm" / "progress.csv")] == ["0.25"] * 2


@pytest.mark.parametrize("variant", ["sdvt", "ldm"])
def test_a_resumed_virtual_run_is_bit_identical(tmp_path, variant):
    skip = {"wall_time_s", "steps_per_s", "collect_steps_per_s"}
    vcfg = VirtualConfig(ratio=0.5) if variant == "sdvt" else VirtualConfig()
    k = 2 if variant == "sdvt" else 0

    def run(name, iterations, resume=False):
        cfg = smoke(variant, iterations, vcfg, n_components=k, checkpoint_every=1)
        Trainer(cfg, tmp_path / name, resume=resume, quiet=True).run()
        return [{key: v for key, v in r.items() if key not in skip}
                for r in rows(tmp_path / name / "progress.csv")]

    full = run("full", 4)
    run("cut", 2)
    assert run("cut", 4, resume=True) == full
    if variant == "sdvt":
        assert {r["virtual/frac"] for r in full} == {"0.0", "1.0"}  # both kinds happened
    wa = load_file(str(tmp_path / "full" / "checkpoint" / "model.safetensors"))
    wb = load_file(str(tmp_path / "cut" / "checkpoint" / "model.safetensors"))
    assert wa.keys() == wb.keys() and all(torch.equal(wa[key], wb[key]) for key in wa)


# ------------------------------------------------------------------ bad combinations
@pytest.mark.parametrize("changes, words", [
    ({"variant": "varibad", "virtual": VirtualConfig(ratio=0.5)}, "only sdvt and ldm"),
    ({"variant": "sdvt", "virtual": VirtualConfig(beta=2.0)}, "ldm's setting"),
    ({"variant": "ldm", "virtual": VirtualConfig(schedule="budget")}, "sdvt's setting"),
    ({"variant": "ldm", "env": EnvConfig(benchmark="smoke", n_envs=1)}, "at least 2"),
    ({"variant": "sdvt", "launch": LaunchConfig(backend="ray")}, "local collector"),
    ({"variant": "sdvt", "virtual": VirtualConfig(ratio=1.5)}, "virtual.ratio"),
    ({"variant": "ldm", "virtual": VirtualConfig(ratio=0.0)}, "varibad is ldm with none"),
])
def test_bad_virtual_settings_are_refused_in_one_line(changes, words):
    cfg = dataclasses.replace(preset("smoke"), **changes)
    with pytest.raises(ConfigError, match=words) as err:
        validate(cfg)
    assert "\n" not in str(err.value)


def test_sdvt_and_ldm_decode_rewards_from_the_next_state_with_dropout():
    for variant in ("sdvt", "ldm"):
        cfg = dataclasses.replace(preset("smoke"), variant=variant,
                                  model=ModelConfig())
        assert cfg.reward_decoder_next_state and cfg.decoder_dropout_rate == 0.7
    assert not dataclasses.replace(preset("smoke"), variant="varibad").reward_decoder_next_state


def test_the_cli_refuses_a_bad_combination_in_one_line_with_exit_2(tmp_path):
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "cfohlr", "train", "--preset", "smoke",
                           "--variant", "ldm", "--env.n-envs", "1", "--out", str(tmp_path / "r")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "at least 2" in proc.stderr
    assert not (tmp_path / "r").exists()
