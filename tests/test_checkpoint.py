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

SIZES = {"obs_dim": 39, "act_dim": 4, "instr_dim": 8, "n_components": 3}


def make(variant: str = "cfohlr"):
    cfg = dataclasses.replace(preset("smoke"), variant=variant)
    # The belief normaliser on, so that its statistics make the round trip too.
    cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, norm_belief=True))
    torch.manual_seed(0)
    sizes = dict(SIZES, instr_dim=SIZES["instr_dim"] if cfg.use_language else 0,
                 n_components=cfg.n_components_for(SIZES["n_components"]))
    agent, obs_rms, scaler = ckpt_io.build_modules(cfg, **sizes)
    obs_rms.update(torch.randn(50, 39) * 3 + 1)  # non-trivial statistics must survive the trip
    agent.update_belief_stats(torch.randn(50, agent.latent_feat_dim) * 0.3 + 0.5)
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


@pytest.mark.parametrize("variant", ["cfohlr", "varibad", "no_c2f"])
def test_save_load_gives_identical_actions(tmp_path, variant):
    cfg, meta, agent, obs_rms, scaler = make(variant)
    ckpt_io.save(tmp_path / "ck", cfg, meta, agent, obs_rms, scaler)
    ck = ckpt_io.load(tmp_path / "ck")
    assert ck.cfg == cfg and ck.meta["env_steps"] == 960
    agent.eval()
    a0, v0 = actions_of(agent, obs_rms, cfg, meta["instr_dim"])
    a1, v1 = actions_of(ck.agent, ck.obs_rms, cfg, meta["instr_dim"])
    assert torch.equal(a0, a1) and torch.equal(v0, v1)
    assert torch.equal(ck.obs_rms.mean, obs_rms.mean)
    assert torch.equal(ck.agent.belief_rms.mean, agent.belief_rms.mean)


def test_checkpoint_from_before_belief_normalisation_loads_without_it(tmp_path):
    """config.json without ppo.norm_belief, env.hide_objects and env.goal_observable (checkpoints
    shipped before the options) loads with them off."""
    cfg, meta, agent, obs_rms, scaler = make("varibad")
    old_cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, norm_belief=False))
    torch.manual_seed(0)
    old_agent, _, _ = ckpt_io.build_modules(old_cfg, **{k: meta[k] for k in SIZES})
    assert old_agent.belief_rms is None
    ckpt_io.save(tmp_path / "ck", old_cfg, meta, old_agent, obs_rms, scaler)
    data = json.loads((tmp_path / "ck" / "config.json").read_text())
    del data["ppo"]["norm_belief"]
    del data["env"]["hide_objects"]
    del data["env"]["goal_observable"]
    (tmp_path / "ck" / "config.json").write_text(json.dumps(data))
    ck = ckpt_io.load(tmp_path / "ck")
    assert ck.cfg.ppo.norm_belief is False and ck.agent.belief_rms is None
    assert ck.cfg.env.hide_objects is False and ck.cfg.env.goal_observable is False
    a0, _ = actions_of(old_agent.eval(), obs_rms, old_cfg, 0)
    a1, _ = actions_of(ck.agent, ck.obs_rms, old_cfg, 0)
    assert torch.equal(a0, a1)


def test_belief_normalisation_is_what_the_policy_sees():
    """With norm_belief the policy acts on (feat - mean) / std of the running statistics."""
    cfg, meta, agent, obs_rms, scaler = make("varibad")
    off = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, norm_belief=False))
    torch.manual_seed(0)
    plain, _, _ = ckpt_io.build_modules(off, **{k: meta[k] for k in SIZES})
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
    zero object columns, and the checkpoint evaluates with the objects hidden too."""
    from cfohlr.config import TrainConfig
    from cfohlr.rollout import open_sampler
    from cfohlr.tasks.sampler import OBJECT_COLUMNS
    from cfohlr.train import Trainer

    base = preset("smoke")
    cfg = dataclasses.replace(base, env=dataclasses.replace(base.env, hide_objects=True),
                              train=TrainConfig(total_env_steps=base.steps_per_iter))
    Trainer(cfg, tmp_path / "run", quiet=True).run()
    ck = ckpt_io.load(tmp_path / "run")
    assert ck.cfg.env.hide_objects
    mean, var = ck.obs_rms.mean, ck.obs_rms.var
    assert torch.all(mean[OBJECT_COLUMNS] == 0) and torch.all(var[OBJECT_COLUMNS] < 1e-6)
    assert float(var[:3].min()) > 1e-6  # the hand moved
    with open_sampler(ck.cfg, 1) as s:
        assert s.hide_objects
