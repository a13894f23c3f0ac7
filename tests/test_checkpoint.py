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
from cfohlr.experimental import task_decoder
from cfohlr.models.factory import build_modules

SIZES = {"obs_dim": 39, "act_dim": 4, "instr_dim": 8, "n_components": 3}


def make(variant: str = "cfohlr", task_decoder_coef: float = 0.0, sdvt_policy: bool = False):
    cfg = dataclasses.replace(preset("smoke"), variant=variant)
    if sdvt_policy:  # SDVT's embedded belief and std range (issue 32 item 3)
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(
            cfg.model, belief_embed_dim=8, action_std_min=0.5, action_std_max=1.5))
    # The belief normaliser on, so that its statistics make the round trip too.
    cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, norm_belief=True),
                              experimental=dataclasses.replace(
                                  cfg.experimental,
                                  task_decoder=task_decoder.Settings(task_decoder_coef)))
    torch.manual_seed(0)
    sizes = dict(SIZES, instr_dim=SIZES["instr_dim"] if cfg.use_language else 0,
                 n_components=cfg.n_components_for(SIZES["n_components"]))
    agent, obs_rms, scaler = build_modules(cfg, **sizes)
    obs_rms.update(torch.randn(50, 39) * 3 + 1)  # non-trivial statistics must survive the trip
    agent.update_belief_stats(torch.randn(50, agent.latent_feat_dim) * 0.3 + 0.5)
    if agent.task_decoder is not None:
        agent.task_decoder.set_goal_stats(torch.randn(10, 3) * 0.1 + 0.5)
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


@pytest.mark.parametrize("variant, task_decoder_coef, sdvt_policy", [
    ("cfohlr", 0.0, False), ("varibad", 0.0, False), ("no_c2f", 0.0, False),
    ("cfohlr", 1.0, False), ("cfohlr", 0.0, True), ("varibad", 0.0, True)])
def test_save_load_gives_identical_actions(tmp_path, variant, task_decoder_coef, sdvt_policy):
    cfg, meta, agent, obs_rms, scaler = make(variant, task_decoder_coef, sdvt_policy)
    if sdvt_policy:  # a std inside the range's soft clip, so the clip is part of the trip
        with torch.no_grad():
            agent.log_std.copy_(torch.tensor([-0.9, -0.2, 0.1, 0.8]))
    ckpt_io.save(tmp_path / "ck", cfg, meta, agent, obs_rms, scaler)
    ck = ckpt_io.load(tmp_path / "ck")
    assert ck.cfg == cfg and ck.meta["env_steps"] == 960
    agent.eval()
    a0, v0 = actions_of(agent, obs_rms, cfg, meta["instr_dim"])
    a1, v1 = actions_of(ck.agent, ck.obs_rms, cfg, meta["instr_dim"])
    assert torch.equal(a0, a1) and torch.equal(v0, v1)
    assert torch.equal(ck.obs_rms.mean, obs_rms.mean)
    assert torch.equal(ck.agent.belief_rms.mean, agent.belief_rms.mean)
    if agent.task_decoder is not None:
        assert torch.equal(ck.agent.task_decoder.goal_std, agent.task_decoder.goal_std)


def _rewrite_config(folder, edit) -> None:
    data = json.loads((folder / "config.json").read_text())
    edit(data)
    (folder / "config.json").write_text(json.dumps(data))


def test_a_deleted_lever_loads_when_it_was_off_and_is_refused_when_it_was_on(tmp_path):
    """experimental.vae_input_norm was deleted after its run (docs/notebook/README.md): runs
    written while it existed name it; off, they load; on, a one-line error says why."""
    cfg, meta, agent, obs_rms, scaler = make("varibad")
    ckpt_io.save(tmp_path / "ck", cfg, meta, agent, obs_rms, scaler)
    _rewrite_config(tmp_path / "ck", lambda d: d["experimental"].update(
        vae_input_norm={"enabled": False}))
    assert ckpt_io.load(tmp_path / "ck").cfg.variant == "varibad"
    _rewrite_config(tmp_path / "ck", lambda d: d["experimental"].update(
        vae_input_norm={"enabled": True}))
    with pytest.raises(ckpt_io.CheckpointError, match="experimental.vae_input_norm"):
        ckpt_io.load(tmp_path / "ck")


def test_checkpoint_from_before_the_redesign_loads(tmp_path):
    """A config.json of the old layout (no ppo.norm_belief; the levers in their old sections,
    the deleted ones off; tensor names before the task decoder moved) loads as it was trained."""
    cfg, meta, agent, obs_rms, scaler = make("varibad", task_decoder_coef=2.0)
    old_cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, norm_belief=False))
    torch.manual_seed(0)
    old_agent, _, _ = build_modules(old_cfg, **{k: meta[k] for k in SIZES})
    old_agent.task_decoder.set_goal_stats(torch.randn(10, 3) * 0.1 + 0.5)
    ckpt_io.save(tmp_path / "ck", old_cfg, meta, old_agent, obs_rms, scaler)

    def old_layout(data):
        del data["ppo"]["norm_belief"]
        del data["model"]["gate_logit_scale"]
        for name in ("action_std_min", "action_std_max", "belief_embed_dim"):
            del data["model"][name]
        del data["experimental"]
        # double_buffer only ordered the stepping: dropped whatever it was.
        data["env"] |= {"hide_objects": False, "goal_observable": False, "double_buffer": True}
        for name in ("reconstruction", "kl_to", "contrastive_mean", "similarity"):
            del data["vae"][name]
        data["vae"] |= {"norm_obs": False, "task_loss_coef": 2.0}
        data["model"] |= {"policy_belief": "posterior", "reward_decoder_input": "transition"}
        data["ppo"] |= {"info_gain_coef": 0.0, "success_bonus": 0.0, "target_distance_coef": 0.0}
        data["train"] |= {"freeze_encoder_at": 1000, "anneal_action_std_from": None,
                          "final_action_std": 0.1}

    _rewrite_config(tmp_path / "ck", old_layout)
    from safetensors.torch import load_file, save_file

    tensors = load_file(tmp_path / "ck" / "model.safetensors")
    renamed = {k.replace("agent.task_decoder.goal_", "agent.goal_")
               .replace("agent.task_decoder.net.layers.", "agent.task_decoder.layers."): v
               for k, v in tensors.items()}
    assert renamed.keys() != tensors.keys()
    save_file(renamed, tmp_path / "ck" / "model.safetensors")
    meta_file = tmp_path / "ck" / "meta.json"  # checkpoints of that time had no checksums
    meta_file.write_text(json.dumps({k: v for k, v in json.loads(meta_file.read_text()).items()
                                     if k != "checksums"}))
    ck = ckpt_io.load(tmp_path / "ck")
    assert ck.cfg.ppo.norm_belief is False and ck.agent.belief_rms is None
    assert ck.agent.belief_embed is None and torch.equal(ck.agent.action_log_std(),
                                                         ck.agent.log_std)
    assert ck.cfg.experimental.task_decoder.coef == 2.0
    assert (ck.cfg.vae.reconstruction, ck.cfg.vae.kl_to, ck.cfg.vae.contrastive_mean) == (
        "mean", "prior", "pooled")  # the objective it was trained with
    assert ck.cfg.experimental.encoder_freeze.at_env_steps == 1000
    assert ck.cfg.experimental.oracle.goal_observable is False
    assert ck.cfg.model.gate_logit_scale == 1.0  # eq. 4 as printed, before the scale existed
    assert torch.equal(ck.agent.task_decoder.goal_mean, old_agent.task_decoder.goal_mean)
    a0, _ = actions_of(old_agent.eval(), obs_rms, old_cfg, 0)
    a1, _ = actions_of(ck.agent, ck.obs_rms, old_cfg, 0)
    assert torch.equal(a0, a1)


@pytest.mark.parametrize("ray", [False, True], ids=["before-ray", "with-ray"])
def test_an_older_config_json_has_its_launch_fields_moved_into_launch(tmp_path, ray):
    """A config.json from before the launch section (issue 33: device at the top, n_workers in
    env, checkpoint_every and the threads in train) loads with those values under launch; one
    from before the ray backend gets LaunchConfig's local backend. Nothing else changes."""
    from cfohlr.config import LaunchConfig

    cfg, meta, agent, obs_rms, scaler = make("varibad")
    ckpt_io.save(tmp_path / "ck", cfg, meta, agent, obs_rms, scaler)

    def old_layout(data):
        del data["launch"]
        data["device"] = "cpu"
        data["env"]["n_workers"] = 1
        data["train"] |= {"checkpoint_every": 7, "torch_threads": 2, "update_threads": 1}
        if ray:
            data["env"] |= {"backend": "ray", "ray_actors": 3}

    _rewrite_config(tmp_path / "ck", old_layout)
    ck = ckpt_io.load(tmp_path / "ck")
    moved = {"backend": "ray", "ray_actors": 3} if ray else {}
    assert ck.cfg.launch == LaunchConfig(device="cpu", n_workers=1, checkpoint_every=7,
                                         torch_threads=2, update_threads=1, **moved)
    assert ck.cfg == dataclasses.replace(cfg, launch=ck.cfg.launch)


def test_a_graduated_lever_keeps_its_value_in_the_core_option(tmp_path):
    """A run trained while the gate scale was a lever (experimental.gate_scale.logit_scale) loads
    with model.gate_logit_scale set to it, and its gate gives the same weights."""
    cfg, meta, agent, obs_rms, scaler = make("cfohlr")
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, gate_logit_scale=7.0))
    torch.manual_seed(0)
    agent, _, _ = build_modules(cfg, **{k: meta[k] for k in SIZES})
    ckpt_io.save(tmp_path / "ck", cfg, meta, agent, obs_rms, scaler)

    def lever_layout(data):
        del data["model"]["gate_logit_scale"]
        for name in ("action_std_min", "action_std_max", "belief_embed_dim"):
            del data["model"][name]
        data["experimental"]["gate_scale"] = {"logit_scale": 7.0}

    _rewrite_config(tmp_path / "ck", lever_layout)
    ck = ckpt_io.load(tmp_path / "ck")
    assert ck.cfg.model.gate_logit_scale == 7.0 and ck.agent.gate.logit_scale == 7.0
    assert not hasattr(ck.cfg.experimental, "gate_scale")
    instr = torch.nn.functional.normalize(torch.randn(3, meta["instr_dim"]), dim=-1)
    assert torch.equal(ck.agent.gate_weights(instr), agent.gate_weights(instr))


def test_checkpoint_trained_with_a_deleted_lever_is_refused_in_one_line(tmp_path):
    cfg, meta, agent, obs_rms, scaler = make("varibad")
    ckpt_io.save(tmp_path / "ck", cfg, meta, agent, obs_rms, scaler)
    _rewrite_config(tmp_path / "ck", lambda d: d["ppo"].update(target_distance_coef=20.0))
    with pytest.raises(ckpt_io.CheckpointError, match="target_distance_coef") as e:
        ckpt_io.load(tmp_path / "ck")
    assert "\n" not in str(e.value) and "removed" in str(e.value)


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


