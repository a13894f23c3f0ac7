"""experimental.vae_input_norm: statistics fitted once on the first iteration and frozen, the
encoder and the VAE update see standardised inputs, and checkpoints keep the statistics."""

from __future__ import annotations

import dataclasses

import torch

from cfohlr import checkpoint as ckpt_io
from cfohlr.algo.vae_update import VAEBatch, vae_loss
from cfohlr.config import Config, TrainConfig, preset
from cfohlr.experimental import vae_input_norm
from cfohlr.models import Agent
from cfohlr.train import Trainer

OBS, ACT, INSTR = 39, 4, 384


def lever_cfg(enabled: bool = True, iterations: int = 1) -> Config:
    base = preset("smoke")
    return dataclasses.replace(
        base, variant="varibad", train=TrainConfig(total_env_steps=iterations * base.steps_per_iter),
        experimental=dataclasses.replace(base.experimental,
                                         vae_input_norm=vae_input_norm.Settings(enabled)))


def test_off_by_default_and_no_buffers() -> None:
    agent = Agent(preset("smoke"), OBS, ACT, INSTR, 1)
    assert agent.vae_input_norm is None
    assert not any("vae_input_norm" in k for k in agent.state_dict())


def test_fit_once_standardises_and_then_stays_frozen() -> None:
    norm = vae_input_norm.InputNorm(3)
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(50, 4, 3, generator=g) * torch.tensor([0.01, 2.0, 0.0]) + 5.0
    rewards = torch.rand(50, 4, generator=g) * 10
    assert norm.fit_once(obs, rewards)
    z = norm.obs(obs).reshape(-1, 3)
    torch.testing.assert_close(z[:, :2].mean(0), torch.zeros(2), atol=1e-5, rtol=0)
    torch.testing.assert_close(z[:, :2].std(0), torch.ones(2), atol=1e-4, rtol=0)
    # A constant column is only centred (std 1), not divided by ~0.
    assert float(norm.obs_std[2]) == 1.0
    torch.testing.assert_close(z[:, 2], obs.reshape(-1, 3)[:, 2] - 5.0)
    r = norm.reward(rewards.unsqueeze(-1)).reshape(-1)
    assert abs(float(r.mean())) < 1e-5 and abs(float(r.std()) - 1.0) < 1e-4
    before = {k: v.clone() for k, v in norm.state_dict().items()}
    assert not norm.fit_once(obs * 3, rewards + 1)  # frozen: a second fit does nothing
    assert all(torch.equal(before[k], v) for k, v in norm.state_dict().items())


def test_the_vae_update_and_the_encoder_see_the_standardised_inputs() -> None:
    """vae_loss with the lever equals vae_loss without it on the standardised batch; the
    encoder's acting step likewise."""
    on, off = lever_cfg(True), lever_cfg(False)
    torch.manual_seed(0)
    agent = Agent(on, OBS, ACT, INSTR, 1)
    plain = Agent(off, OBS, ACT, INSTR, 1)
    plain.load_state_dict({k: v for k, v in agent.state_dict().items()
                           if not k.startswith("vae_input_norm")})
    g = torch.Generator().manual_seed(1)
    t, b = 6, 3
    batch = VAEBatch(prev_obs=torch.randn(t, b, OBS, generator=g) * 0.1 + 0.5,
                     actions=torch.rand(t, b, ACT, generator=g) * 2 - 1,
                     rewards=torch.rand(t, b, 1, generator=g) * 10,
                     next_obs=torch.randn(t, b, OBS, generator=g) * 0.1 + 0.5,
                     rollout_done=torch.zeros(t, b, dtype=torch.bool),
                     category=torch.zeros(b, dtype=torch.long), task_id=torch.arange(b))
    agent.vae_input_norm.fit_once(batch.next_obs, batch.rewards)
    norm = agent.vae_input_norm
    standardised = dataclasses.replace(batch, prev_obs=norm.obs(batch.prev_obs),
                                       next_obs=norm.obs(batch.next_obs),
                                       rewards=norm.reward(batch.rewards))
    torch.manual_seed(2)
    loss_on, _ = vae_loss(agent, batch, on)
    torch.manual_seed(2)
    loss_off, _ = vae_loss(plain, standardised, off)
    torch.testing.assert_close(loss_on, loss_off)
    hidden = agent.encoder.initial_hidden(b)
    feat_on, _ = agent.encoder_step(batch.next_obs[0], batch.actions[0], batch.rewards[0], hidden)
    feat_off, _ = plain.encoder_step(standardised.next_obs[0], batch.actions[0],
                                     standardised.rewards[0], hidden)
    torch.testing.assert_close(feat_on, feat_off)


def test_training_fits_on_the_first_iteration_and_the_checkpoint_keeps_it(tmp_path) -> None:
    trainer = Trainer(lever_cfg(True, 1), tmp_path / "run", quiet=True)
    trainer.run()
    norm = trainer.agent.vae_input_norm
    assert float(norm.fitted) == 1.0 and float(norm.reward_std) != 1.0
    ck = ckpt_io.load(tmp_path / "run")
    for name, value in norm.state_dict().items():
        assert torch.equal(getattr(ck.agent.vae_input_norm, name), value), name
    # --resume goes on from the saved statistics (not refitted on the second iteration).
    resumed = Trainer(lever_cfg(True, 2), tmp_path / "run", resume=True, quiet=True)
    resumed.run()
    for name, value in norm.state_dict().items():
        assert torch.equal(getattr(resumed.agent.vae_input_norm, name), value), name
