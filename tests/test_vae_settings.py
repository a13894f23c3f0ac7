"""The reference VAE settings (vae.grad_clip, vae.tbptt, vae.reduction, vae.decoder_next_state,
vae.decoder_dropout) against hand computations on tiny tensors."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from cfohlr.algo.vae_update import (
    VAE_CLIP_PARTS,
    VAEBatch,
    VAEBuffer,
    clip_vae_gradients,
    reference_reduction,
    vae_loss,
    vae_update,
)
from cfohlr.config import (
    Config,
    ConfigError,
    VAEConfig,
    from_dict,
    preset,
    to_dict,
    validate,
    with_fields,
)
from cfohlr.config_migration import upgrade_config
from cfohlr.models import Agent
from cfohlr.models.decoder import TransitionDecoder, build_reward_decoder
from cfohlr.models.task_encoder import TaskEncoder

OBS, ACT, INSTR = 39, 4, 384
NEW_FIELDS = {"reduction": "ours", "grad_clip": 0.0, "tbptt": 0, "decoder_next_state": False,
              "decoder_dropout": 0.0}


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def small_cfg(variant: str = "varibad", **vae) -> Config:
    base = preset("smoke")
    return dataclasses.replace(base, variant=variant, vae=dataclasses.replace(base.vae, **vae))


def make_agent(cfg: Config, seed: int = 0) -> Agent:
    torch.manual_seed(seed)
    agent = Agent(cfg, OBS, ACT, INSTR, 1 if not cfg.use_mixture else 2)
    if cfg.vae.decoder_next_state:
        agent.reward_decoder = build_reward_decoder(cfg.model, cfg.vae, OBS, ACT)
    return agent


def make_batch(t: int = 12, b: int = 4, seed: int = 1) -> VAEBatch:
    g = torch.Generator().manual_seed(seed)
    return VAEBatch(prev_obs=torch.randn(t, b, OBS, generator=g),
                    actions=torch.rand(t, b, ACT, generator=g) * 2 - 1,
                    rewards=torch.rand(t, b, 1, generator=g) * 10,
                    next_obs=torch.randn(t, b, OBS, generator=g),
                    rollout_done=torch.zeros(t, b, dtype=torch.bool),
                    category=torch.zeros(b, dtype=torch.long), task_id=torch.arange(b))


# ---------------------------------------------------------------- defaults and old checkpoints


def test_defaults_are_the_shipped_checkpoints_behaviour() -> None:
    vae = VAEConfig()
    assert {k: getattr(vae, k) for k in NEW_FIELDS} == NEW_FIELDS
    assert {k: getattr(preset("smoke").vae, k) for k in NEW_FIELDS} == NEW_FIELDS


# SDVT's args_ml10_SDVT.py / args_ml10_VariBAD.py on the VAE side (docs/method.md).
REFERENCE = {"reduction": "sdvt", "reward_loss_coef": 10.0, "state_loss_coef": 1000.0,
             "kl_weight": 1.0, "lr": 1e-3, "grad_clip": 1.0, "tbptt": 50,
             "buffer_meta_episodes": 1000, "batch_meta_episodes": 10, "elbo_timesteps": 100,
             "decode_timesteps": 100, "decoder_next_state": True, "decoder_dropout": None}


@pytest.mark.parametrize("name,env_steps_per_iter,updates", [("ml1", 5_000, 1), ("ml10", 10_000, 2),
                                                             ("ml45", 15_000, 3)])
def test_benchmark_presets_hold_the_references_vae(name: str, env_steps_per_iter: int,
                                                   updates: int) -> None:
    cfg = preset(name)
    assert {k: getattr(cfg.vae, k) for k in REFERENCE} == REFERENCE
    assert cfg.model.decoder_hidden == (64, 64, 32)
    assert cfg.steps_per_iter == env_steps_per_iter
    assert cfg.vae.updates_per_iter == updates  # SDVT: 10 VAE updates per 50,000 env steps
    # The dropout is the variant's: SDVT's 0.7 for the mixture variants, none for varibad.
    for variant in ("cfohlr", "no_c2f", "no_hlc", "gmvae"):
        assert dataclasses.replace(cfg, variant=variant).decoder_dropout_rate == 0.7
    assert dataclasses.replace(cfg, variant="varibad").decoder_dropout_rate == 0.0
    # An explicit value wins, and "none" on the command line asks for the variant's.
    explicit = with_fields(cfg, {"vae.decoder_dropout": "0.2", "variant": "varibad"})
    assert explicit.decoder_dropout_rate == 0.2
    assert with_fields(explicit, {"vae.decoder_dropout": "none"}).vae.decoder_dropout is None


def test_a_config_json_without_the_new_fields_loads_with_todays_behaviour() -> None:
    data = to_dict(preset("ml1"))
    for k in NEW_FIELDS:
        del data["vae"][k]
    cfg = from_dict(upgrade_config(data))
    assert {k: getattr(cfg.vae, k) for k in NEW_FIELDS} == NEW_FIELDS


@pytest.mark.parametrize("field,value", [("grad_clip", -1.0), ("tbptt", -1),
                                         ("decoder_dropout", 1.5), ("decoder_dropout", -0.1),
                                         ("reduction", "median")])
def test_out_of_range_values_are_refused(field: str, value: object) -> None:
    with pytest.raises(ConfigError, match=f"vae.{field}"):
        validate(small_cfg(**{field: value}))


# ---------------------------------------------------------------- reduction conventions


def test_reference_reductions_by_hand() -> None:
    g = torch.Generator().manual_seed(0)
    M, D, B = 2, 3, 2
    r = torch.rand(M, D, B, generator=g)
    s = torch.rand(M, D, B, generator=g)
    kl = torch.rand(M, B, generator=g)
    # varibad: sum over ELBO timesteps and decodes, mean over trajectories; KL summed over all.
    hand_r = sum(sum(r[m, d, b] for m in range(M) for d in range(D)) for b in range(B)) / B
    hand_s = sum(sum(s[m, d, b] for m in range(M) for d in range(D)) for b in range(B)) / B
    hand_kl = sum(kl[m, b] for m in range(M) for b in range(B))
    got = reference_reduction("varibad", r, s, kl)
    torch.testing.assert_close(torch.stack(got), torch.stack([hand_r, hand_s, hand_kl]))
    # sdvt: every term averaged over everything.
    n = M * D * B
    got = reference_reduction("sdvt", r, s, kl)
    torch.testing.assert_close(torch.stack(got), torch.stack(
        [sum(r.flatten()) / n, sum(s.flatten()) / n, sum(kl.flatten()) / (M * B)]))
    # no state decoder: a zero state term
    assert float(reference_reduction("sdvt", r, None, kl)[1]) == 0.0
    with pytest.raises(ValueError, match="unknown ELBO reduction"):
        reference_reduction("ours", r, s, kl)


@pytest.mark.parametrize("reduction", ["varibad", "sdvt"])
def test_vae_loss_applies_the_reduction_to_the_same_draws(reduction: str) -> None:
    # The reduction comes after every random draw, so with one seed "ours" and the reference
    # conventions see the same errors: the reported per-transition MSE and mean KL agree, and the
    # reference terms are those means times the counts the convention sums over.
    cfg_ours = small_cfg(reward_loss_coef=2.0, state_loss_coef=3.0, kl_weight=0.5)
    cfg_ref = small_cfg(reward_loss_coef=2.0, state_loss_coef=3.0, kl_weight=0.5,
                        reduction=reduction)
    batch = make_batch()
    outs = []
    for cfg in (cfg_ours, cfg_ref):
        agent = make_agent(cfg)
        torch.manual_seed(5)
        outs.append(vae_loss(agent, batch, cfg)[1])
    ours, ref = outs
    assert ref["reward_mse"] == pytest.approx(ours["reward_mse"], rel=1e-6)
    assert ref["kl_z"] == pytest.approx(ours["kl_z"], rel=1e-6)
    T, B = batch.actions.shape[:2]
    M, D = min(cfg_ref.vae.elbo_timesteps, T + 1), min(cfg_ref.vae.decode_timesteps, T)
    scale_r, scale_kl = (M * D, M * B) if reduction == "varibad" else (1, 1)
    # kl metric is the mean over (M, B); reward_mse the mean over (M, D, B)
    assert ref["reward_loss"] == pytest.approx(scale_r * ours["reward_mse"], rel=1e-5)
    elbo = (2.0 * ref["reward_loss"] + 3.0 * ref["state_loss"]
            + 0.5 * scale_kl * ours["kl_z"])
    assert ref["elbo"] == pytest.approx(elbo, rel=1e-5)
    # ours: the reward summed over decodes, averaged over (M, B)
    assert ours["reward_loss"] == pytest.approx(D * ours["reward_mse"], rel=1e-5)


# ---------------------------------------------------------------- gradient clipping


def test_grad_clip_clips_each_part_to_the_limit() -> None:
    cfg = small_cfg()
    agent = make_agent(cfg)
    loss, _ = vae_loss(agent, make_batch(), cfg)
    loss.backward()
    before = {}
    for name in VAE_CLIP_PARTS:
        part = getattr(agent, name)
        if part is not None:
            grads = [p.grad for p in part.parameters() if p.grad is not None]
            if grads:
                before[name] = float(torch.linalg.vector_norm(torch.stack(
                    [torch.linalg.vector_norm(gr) for gr in grads])))
    assert set(before) >= {"encoder", "reward_decoder", "state_decoder"}
    limit = 0.5 * min(before.values())
    norms = clip_vae_gradients(agent, limit)
    for name, norm in before.items():
        assert norms[f"grad_norm_{name}"] == pytest.approx(norm, rel=1e-5)
        part = getattr(agent, name)
        after = torch.linalg.vector_norm(torch.stack(
            [torch.linalg.vector_norm(p.grad) for p in part.parameters() if p.grad is not None]))
        assert float(after) == pytest.approx(limit, rel=1e-4)


def test_vae_update_steps_with_the_clipped_gradient() -> None:
    # Plain SGD with lr 1: each part moves by exactly its clipped gradient, so by the limit.
    limit = 1e-3
    moved = {}
    for clip in (0.0, limit):
        cfg = small_cfg(grad_clip=clip, updates_per_iter=1)
        agent = make_agent(cfg)
        start = {k: v.clone() for k, v in agent.state_dict().items()}
        buffer = VAEBuffer(8)
        b = make_batch(b=4)
        buffer.add(b.prev_obs, b.actions, b.rewards[..., 0], b.next_obs, b.rollout_done,
                   b.category, b.task_id)
        opt = torch.optim.SGD(agent.vae_parameters(), lr=1.0)
        torch.manual_seed(3)
        metrics = vae_update(agent, opt, buffer, cfg, generator=torch.Generator().manual_seed(0))
        assert ("vae/grad_norm_encoder" in metrics) == (clip > 0)
        moved[clip] = float(torch.linalg.vector_norm(torch.stack(
            [torch.linalg.vector_norm(v - start[k]) for k, v in agent.state_dict().items()
             if k.startswith("encoder.")])))
    assert moved[limit] == pytest.approx(limit, rel=1e-3)
    assert moved[0.0] > 10 * limit


# ---------------------------------------------------------------- truncated BPTT


def test_tbptt_keeps_the_values_and_cuts_the_gradient() -> None:
    cfg = preset("smoke").model
    torch.manual_seed(0)
    enc = TaskEncoder(OBS, ACT, cfg, 1)
    b = make_batch(t=10, b=2)
    nxt = b.next_obs.clone().requires_grad_(True)
    full = enc.sequence(nxt, b.actions, b.rewards)
    cut = enc.sequence(nxt, b.actions, b.rewards, detach_every=4)
    torch.testing.assert_close(cut, full)
    assert cut.shape == full.shape == (11, 2, cfg.gru_hidden)
    # The last hidden (after 10 transitions; chunks [0, 4), [4, 8), [8, 10)) depends on inputs
    # 8 and 9 only through gradients; untruncated, on every input.
    (grad_cut,) = torch.autograd.grad(cut[-1].sum(), nxt, retain_graph=True)
    (grad_full,) = torch.autograd.grad(full[-1].sum(), nxt)
    per_step_cut = grad_cut.abs().sum((1, 2))
    assert torch.all(per_step_cut[:8] == 0) and torch.all(per_step_cut[8:] > 0)
    assert torch.all(grad_full.abs().sum((1, 2)) > 0)
    # Inside a chunk the gradient is the full one: hidden after 6 transitions sees inputs 4, 5.
    (g6,) = torch.autograd.grad(cut[6].sum(), nxt)
    assert torch.all(g6.abs().sum((1, 2))[:4] == 0) and torch.all(g6.abs().sum((1, 2))[4:6] > 0)


def test_tbptt_zero_or_longer_than_the_sequence_is_one_pass() -> None:
    torch.manual_seed(0)
    enc = TaskEncoder(OBS, ACT, preset("smoke").model, 1)
    b = make_batch(t=6, b=2)
    full = enc.sequence(b.next_obs, b.actions, b.rewards)
    for n in (0, 6, 50):
        assert torch.equal(enc.sequence(b.next_obs, b.actions, b.rewards, detach_every=n), full)


# ---------------------------------------------------------------- decoder: s' and dropout


def test_decoder_without_options_is_the_concatenation() -> None:
    torch.manual_seed(0)
    dec = TransitionDecoder(5, OBS, ACT, 1, (16, 8), 32, 16)
    g = torch.Generator().manual_seed(1)
    z, s = torch.randn(7, 5, generator=g), torch.randn(7, OBS, generator=g)
    a = torch.randn(7, ACT, generator=g)
    x = torch.cat([z, torch.relu(dec.state_embed(s)), torch.relu(dec.action_embed(a))], -1)
    hand = dec.rest(torch.relu(dec.first(x)))
    torch.testing.assert_close(dec(z, s, a), hand)


def test_next_state_decoder_reads_s_prime_through_the_shared_state_embedding() -> None:
    torch.manual_seed(0)
    dec = TransitionDecoder(5, OBS, ACT, 1, (16, 8), 32, 16, next_state=True)
    assert dec.first.in_features == 5 + 32 + 16 + 32
    g = torch.Generator().manual_seed(1)
    z, s, a, s2 = (torch.randn(7, 5, generator=g), torch.randn(7, OBS, generator=g),
                   torch.randn(7, ACT, generator=g), torch.randn(7, OBS, generator=g))
    e = lambda x: torch.relu(dec.state_embed(x))  # noqa: E731
    x = torch.cat([z, e(s), torch.relu(dec.action_embed(a)), e(s2)], -1)
    torch.testing.assert_close(dec(z, s, a, next_obs=s2), dec.rest(torch.relu(dec.first(x))))
    with pytest.raises(ValueError, match="next_obs"):
        dec(z, s, a)
    # decode_pairs gathers the same transitions
    T, B, M = 6, 3, 2
    zs, obs = torch.randn(M, B, 5, generator=g), torch.randn(T, B, OBS, generator=g)
    act, nxt = torch.randn(T, B, ACT, generator=g), torch.randn(T, B, OBS, generator=g)
    idx = torch.tensor([[0, 3, 5], [1, 2, 4]])
    pairs = dec.decode_pairs(zs, obs, act, idx, next_obs=nxt)
    for m in range(M):
        for d in range(3):
            j = idx[m, d]
            torch.testing.assert_close(pairs[m, d], dec(zs[m], obs[j], act[j], next_obs=nxt[j]))


def test_vae_loss_refuses_next_state_without_such_a_decoder() -> None:
    cfg = small_cfg(decoder_next_state=True)
    torch.manual_seed(0)
    agent = Agent(small_cfg(), OBS, ACT, INSTR, 1)  # an agent of a config without s'
    assert not agent.reward_decoder.next_state
    with pytest.raises(ValueError, match="decoder_next_state"):
        vae_loss(agent, make_batch(), cfg)
    built = Agent(cfg, OBS, ACT, INSTR, 1)  # the Agent builds the decoder its config asks for
    assert built.reward_decoder.next_state
    loss, _ = vae_loss(built, make_batch(), cfg)
    assert torch.isfinite(loss)


def test_dropout_is_off_at_eval_and_per_pair_in_training() -> None:
    torch.manual_seed(0)
    dec = TransitionDecoder(5, OBS, ACT, 1, (16, 8), 32, 16)
    g = torch.Generator().manual_seed(1)
    T, B, M = 6, 3, 4
    z = torch.randn(1, B, 5, generator=g).expand(M, B, 5)  # the same latent in every row
    obs, act = torch.randn(T, B, OBS, generator=g), torch.randn(T, B, ACT, generator=g)
    idx = torch.zeros(M, 2, dtype=torch.long)               # every row decodes transition 0
    plain = dec.decode_pairs(z, obs, act, idx)
    dec.eval()
    assert torch.equal(dec.decode_pairs(z, obs, act, idx, dropout=0.7), plain)
    assert torch.equal(dec(z[0], obs[0], act[0], dropout=0.7), dec(z[0], obs[0], act[0]))
    dec.train()
    torch.manual_seed(2)
    dropped = dec.decode_pairs(z, obs, act, idx, dropout=0.7)
    assert not torch.allclose(dropped, plain)
    # every (latent, transition) pair has its own mask: identical inputs, different outputs
    assert not torch.allclose(dropped[0], dropped[1])
    assert torch.equal(dec.decode_pairs(z, obs, act, idx, dropout=0.0), plain)



def test_grad_norm_columns_are_the_same_with_and_without_a_step() -> None:
    cfg = small_cfg(grad_clip=1.0, updates_per_iter=1)
    agent = make_agent(cfg)
    buffer = VAEBuffer(8)
    b = make_batch(b=4)
    buffer.add(b.prev_obs, b.actions, b.rewards[..., 0], b.next_obs, b.rollout_done,
               b.category, b.task_id)
    opt = torch.optim.Adam(agent.vae_parameters(), lr=1e-3)
    stepped = vae_update(agent, opt, buffer, cfg)
    frozen = vae_update(agent, opt, buffer, cfg, train=False)
    assert list(stepped) == list(frozen)
    assert frozen["vae/grad_norm_encoder"] == 0.0 < stepped["vae/grad_norm_encoder"]
