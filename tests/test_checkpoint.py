"""Checkpoint folders: round trip, clear errors for bad folders, and atomic saves under kill -9."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from cfohlr import checkpoint as ckpt_io
from cfohlr.config import preset
from cfohlr.models.factory import build_modules

SIZES = {"obs_dim": 39, "act_dim": 4, "instr_dim": 8, "n_components": 3}


def make(variant: str = "cfohlr", policy_belief: str = "posterior"):
    cfg = dataclasses.replace(preset("smoke"), variant=variant)
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, policy_belief=policy_belief))
    # The belief and VAE-state normalisers on, so that their statistics make the round trip too.
    cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, norm_belief=True),
                              vae=dataclasses.replace(cfg.vae, norm_obs=True))
    if policy_belief == "posterior+goal":  # reads the task decoder
        cfg = dataclasses.replace(cfg, vae=dataclasses.replace(cfg.vae, task_loss_coef=1.0))
    torch.manual_seed(0)
    sizes = dict(SIZES, instr_dim=SIZES["instr_dim"] if cfg.use_language else 0,
                 n_components=cfg.n_components_for(SIZES["n_components"]))
    agent, obs_rms, scaler = build_modules(cfg, **sizes)
    obs_rms.update(torch.randn(50, 39) * 3 + 1)  # non-trivial statistics must survive the trip
    agent.update_belief_stats(torch.randn(50, agent.latent_feat_dim) * 0.3 + 0.5)
    agent.update_vae_obs_stats(torch.randn(50, 39) * 0.1 + 0.6)
    meta = {**sizes, "variant": variant, "benchmark": "smoke", "seed": 0, "iteration": 3,
            "env_steps": 960, "wall_time_s": 1.0}
    return cfg, meta, agent, obs_rms, scaler


def actions_of(agent, obs_rms, cfg, instr_dim):
    torch.manual_seed(1)
    obs = torch.randn(5, 39)
    feat, hidden = agent.prior(5)
    feat, hidden = agent.encoder_step(obs, torch.rand(5, 4) * 2 - 1, torch.rand(5, 1), hidden)
    instr = torch.randn(5, instr_dim)
    with torch.no_grad():
        a, _, v = agent.act(obs_rms.normalize(obs), feat, instr, deterministic=True)
    return a, v


@pytest.mark.parametrize("variant, policy_belief", [
    ("cfohlr", "posterior"), ("varibad", "posterior"), ("no_c2f", "posterior"),
    ("varibad", "posterior+gru"), ("cfohlr", "posterior+goal")])
def test_save_load_gives_identical_actions(tmp_path, variant, policy_belief):
    cfg, meta, agent, obs_rms, scaler = make(variant, policy_belief)
    ckpt_io.save(tmp_path / "ck", cfg, meta, agent, obs_rms, scaler)
    ck = ckpt_io.load(tmp_path / "ck")
    assert ck.cfg == cfg and ck.meta["env_steps"] == 960
    agent.eval()
    a0, v0 = actions_of(agent, obs_rms, cfg, meta["instr_dim"])
    a1, v1 = actions_of(ck.agent, ck.obs_rms, cfg, meta["instr_dim"])
    assert torch.equal(a0, a1) and torch.equal(v0, v1)
    assert torch.equal(ck.obs_rms.mean, obs_rms.mean)
    assert torch.equal(ck.agent.belief_rms.mean, agent.belief_rms.mean)
    assert torch.equal(ck.agent.vae_obs_rms.var, agent.vae_obs_rms.var)


def test_checkpoint_from_before_belief_normalisation_loads_without_it(tmp_path):
    """config.json without ppo.norm_belief, env.hide_objects and env.goal_observable (checkpoints
    shipped before the options) loads with them off."""
    cfg, meta, agent, obs_rms, scaler = make("varibad")
    old_cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, norm_belief=False),
                                  vae=dataclasses.replace(cfg.vae, norm_obs=False))
    torch.manual_seed(0)
    old_agent, _, _ = build_modules(old_cfg, **{k: meta[k] for k in SIZES})
    assert old_agent.belief_rms is None
    ckpt_io.save(tmp_path / "ck", old_cfg, meta, old_agent, obs_rms, scaler)
    data = json.loads((tmp_path / "ck" / "config.json").read_text())
    del data["ppo"]["norm_belief"]
    del data["env"]["hide_objects"]
    del data["env"]["goal_observable"]
    del data["vae"]["norm_obs"]
    (tmp_path / "ck" / "config.json").write_text(json.dumps(data))
    ck = ckpt_io.load(tmp_path / "ck")
    assert ck.cfg.ppo.norm_belief is False and ck.agent.belief_rms is None
    assert ck.cfg.env.hide_objects is False and ck.cfg.env.goal_observable is False
    assert ck.cfg.vae.norm_obs is False and ck.agent.vae_obs_rms is None
    a0, _ = actions_of(old_agent.eval(), obs_rms, old_cfg, 0)
    a1, _ = actions_of(ck.agent, ck.obs_rms, old_cfg, 0)
    assert torch.equal(a0, a1)


def test_vae_state_normalisation_is_what_the_encoder_and_decoders_read():
    """With vae.norm_obs the encoder reads (s - mean) / max(std, 1 cm), the decoders too, and
    the reward and state targets stay raw: the same agent without the statistics, fed the
    standardised states by hand, gives the same beliefs and losses."""
    from cfohlr.models.agent import VAEBatch

    cfg, meta, agent, obs_rms, scaler = make("varibad")
    off = dataclasses.replace(cfg, vae=dataclasses.replace(cfg.vae, norm_obs=False))
    torch.manual_seed(0)
    plain, _, _ = build_modules(off, **{k: meta[k] for k in SIZES})
    plain.load_state_dict({k: v for k, v in agent.state_dict().items()
                           if not k.startswith("vae_obs_rms.")})
    rms = agent.vae_obs_rms
    std = (rms.var + 1e-8).sqrt().clamp_min(0.01).float()
    by_hand = lambda s: ((s - rms.mean.float()) / std).clamp(-10, 10)  # noqa: E731
    g = torch.Generator().manual_seed(2)
    T, B = 6, 3
    obs = torch.randn(T, B, 39, generator=g) * 0.1 + 0.6
    nxt = torch.randn(T, B, 39, generator=g) * 0.1 + 0.6
    act, rew = torch.rand(T, B, 4, generator=g) * 2 - 1, torch.rand(T, B, 1, generator=g) * 10
    with torch.no_grad():
        f_norm, _ = agent.encode_sequence(nxt, act, rew)
        f_hand, _ = plain.encode_sequence(by_hand(nxt), act, rew)
        f_raw, _ = plain.encode_sequence(nxt, act, rew)
    torch.testing.assert_close(f_norm, f_hand)
    assert not torch.allclose(f_norm, f_raw)
    step_feat, _ = agent.encoder_step(nxt[0], act[0], rew[0], agent.prior(B)[1])
    torch.testing.assert_close(step_feat, f_norm[1])
    batch = dict(actions=act, rewards=rew, rollout_done=torch.zeros(T, B, dtype=torch.bool),
                 category=torch.zeros(B, dtype=torch.long), task_id=torch.arange(B))
    torch.manual_seed(5)
    _, m_norm = agent.vae_loss(VAEBatch(prev_obs=obs, next_obs=nxt, **batch), cfg.vae, False)
    # plain fed the standardised states by hand (so its state targets are standardised too)
    hand_batch = VAEBatch(prev_obs=by_hand(obs), next_obs=by_hand(nxt), **batch)
    torch.manual_seed(5)
    _, m_hand = plain.vae_loss(hand_batch, off.vae, False)
    assert m_norm["reward_loss"] == pytest.approx(m_hand["reward_loss"], rel=1e-5)
    assert m_norm["kl_z"] == pytest.approx(m_hand["kl_z"], rel=1e-5)
    assert m_norm["state_loss"] != pytest.approx(m_hand["state_loss"], rel=1e-3)  # raw targets


def test_belief_normalisation_is_what_the_policy_sees():
    """With norm_belief the policy acts on (feat - mean) / std of the running statistics."""
    cfg, meta, agent, obs_rms, scaler = make("varibad")
    off = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, norm_belief=False))
    torch.manual_seed(0)
    plain, _, _ = build_modules(off, **{k: meta[k] for k in SIZES})
    plain.load_state_dict({k: v for k, v in agent.state_dict().items()
                           if not k.startswith("belief_rms.")})
    obs, feat = torch.randn(5, 39), torch.randn(5, agent.latent_feat_dim)
    with torch.no_grad():
        a_norm, _, v_norm = agent.act(obs, feat, None, deterministic=True)
        a_hand, _, v_hand = plain.act(obs, agent.belief_rms.normalize(feat), None, deterministic=True)
        a_raw, _, _ = plain.act(obs, feat, None, deterministic=True)
    assert torch.allclose(a_norm, a_hand) and torch.allclose(v_norm, v_hand)
    assert not torch.allclose(a_norm, a_raw)
    assert torch.allclose(agent.value(obs, feat), v_norm)


def test_run_folder_resolves_to_its_checkpoint(tmp_path):
    cfg, meta, agent, obs_rms, scaler = make()
    ckpt_io.save(tmp_path / "run" / "checkpoint", cfg, meta, agent, obs_rms, scaler)
    assert ckpt_io.load(tmp_path / "run").path == tmp_path / "run" / "checkpoint"


def one_line_error(path) -> str:
    with pytest.raises(ckpt_io.CheckpointError) as info:
        ckpt_io.load(path)
    msg = str(info.value)
    assert "\n" not in msg
    return msg


def test_bad_checkpoints_give_one_clear_line(tmp_path):
    assert "does not exist" in one_line_error(tmp_path / "nothing")
    cfg, meta, agent, obs_rms, scaler = make()
    good = ckpt_io.save(tmp_path / "good", cfg, meta, agent, obs_rms, scaler)

    def copy(name):
        dst = tmp_path / name
        subprocess.run(["cp", "-r", str(good), str(dst)], check=True)
        return dst

    truncated = copy("truncated")
    data = (truncated / "model.safetensors").read_bytes()
    (truncated / "model.safetensors").write_bytes(data[: len(data) // 2])
    assert "truncated or corrupt" in one_line_error(truncated)

    missing = copy("missing")
    (missing / "config.json").unlink()
    assert "missing config.json" in one_line_error(missing)

    foreign = copy("foreign")
    (foreign / "meta.json").write_text(json.dumps({"format": "sb3-zip"}))
    assert "not a CFOHLR checkpoint" in one_line_error(foreign)

    newer = copy("newer")
    m = json.loads((newer / "meta.json").read_text())
    m["format_version"] = ckpt_io.FORMAT_VERSION + 1
    (newer / "meta.json").write_text(json.dumps(m))
    assert "upgrade cfohlr" in one_line_error(newer)

    garbage = copy("garbage")
    (garbage / "meta.json").write_text("{not json")
    assert "not JSON" in one_line_error(garbage)

    other_model = copy("other_model")
    c = json.loads((other_model / "config.json").read_text())
    c["model"]["gru_hidden"] = 7
    (other_model / "config.json").write_text(json.dumps(c))
    assert "does not fit" in one_line_error(other_model)


SAVER = r"""
import sys, torch
from tests.test_checkpoint import make
from cfohlr import checkpoint as ckpt_io
cfg, meta, agent, obs_rms, scaler = make()
path = sys.argv[1]
ckpt_io.save(path, cfg, meta, agent, obs_rms, scaler)
print("first", flush=True)
big = {"blob": torch.randn(4_000_000)}  # slow enough that a kill lands mid-write
i = 0
while True:
    i += 1
    ckpt_io.save(path, cfg, dict(meta, iteration=i), agent, obs_rms, scaler, optim_state=big)
"""


def test_kill_9_during_save_leaves_a_loadable_checkpoint(tmp_path):
    root = Path(__file__).resolve().parent.parent
    path = tmp_path / "ck"
    for delay in (0.05, 0.2, 0.45, 0.7):
        proc = subprocess.Popen([sys.executable, "-c", SAVER, str(path)], cwd=root,
                                stdout=subprocess.PIPE, text=True)
        assert proc.stdout.readline().strip() == "first"
        time.sleep(delay)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        ck = ckpt_io.load(path)  # recovers a half-renamed save too
        assert ck.meta["variant"] == "cfohlr"


def test_training_with_belief_normalisation_saves_its_statistics(tmp_path):
    """The trainer folds each iteration's beliefs into belief_rms, and the checkpoint keeps them."""
    from cfohlr.config import TrainConfig
    from cfohlr.train import Trainer

    base = preset("smoke")
    cfg = dataclasses.replace(base, ppo=dataclasses.replace(base.ppo, norm_belief=True),
                              train=TrainConfig(total_env_steps=2 * base.steps_per_iter))
    Trainer(cfg, tmp_path / "run", quiet=True).run()
    ck = ckpt_io.load(tmp_path / "run")
    T = cfg.env.meta_episode_len
    assert ck.cfg.ppo.norm_belief
    # two iterations of B meta-episodes of T steps (plus the initial epsilon count)
    assert round(float(ck.agent.belief_rms.count)) == 2 * cfg.env.n_envs * T
    assert float(ck.agent.belief_rms.var.min()) < 1.0  # real statistics, not the initial ones


def test_training_with_hidden_objects_never_sees_them(tmp_path):
    """With env.hide_objects the trainer's observations (hence the saved obs statistics) have
    zero object columns, and the checkpoint evaluates with the objects hidden too. With
    vae.norm_obs the trainer folds every next state into the agent's VAE statistics."""
    from cfohlr.config import TrainConfig
    from cfohlr.rollout import open_sampler
    from cfohlr.tasks.sampler import OBJECT_COLUMNS
    from cfohlr.train import Trainer

    base = preset("smoke")
    cfg = dataclasses.replace(base, env=dataclasses.replace(base.env, hide_objects=True),
                              vae=dataclasses.replace(base.vae, norm_obs=True),
                              train=TrainConfig(total_env_steps=base.steps_per_iter))
    Trainer(cfg, tmp_path / "run", quiet=True).run()
    ck = ckpt_io.load(tmp_path / "run")
    assert ck.cfg.env.hide_objects
    mean, var = ck.obs_rms.mean, ck.obs_rms.var
    assert torch.all(mean[OBJECT_COLUMNS] == 0) and torch.all(var[OBJECT_COLUMNS] < 1e-6)
    assert float(var[:3].min()) > 1e-6  # the hand moved
    with open_sampler(ck.cfg, 1) as s:
        assert s.hide_objects
    vae_rms = ck.agent.vae_obs_rms
    assert round(float(vae_rms.count)) == cfg.env.n_envs * cfg.env.meta_episode_len
    assert torch.all(vae_rms.mean[OBJECT_COLUMNS] == 0) and float(vae_rms.var[:3].min()) > 1e-6
