"""Models against hand computations on tiny tensors (cfohlr/models)."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
import torch.nn.functional as F
from torch.distributions import Normal, kl_divergence

from cfohlr.algo.vae_update import VAEBatch, vae_loss
from cfohlr.config import VARIANTS, Config, preset
from cfohlr.experimental import task_decoder
from cfohlr.models import Agent
from cfohlr.models.contrastive import holistic_contrastive_loss, local_contrastive_loss
from cfohlr.models.decoder import MixturePrior, categorical_kl_uniform, gaussian_kl
from cfohlr.models.experts import InstructionGate, SkillExperts, StackedLinear, mixture_of_experts
from cfohlr.models.hyper_policy import HyperHead
from cfohlr.models.task_encoder import mixture_moments

OBS, ACT, INSTR = 39, 4, 384


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    # Tiny tensors: extra threads only add contention on the shared 2-core machine.
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def small_cfg(variant: str = "cfohlr", task_decoder_coef: float = 0.0, **vae) -> Config:
    base = preset("smoke")
    return dataclasses.replace(
        base, variant=variant, vae=dataclasses.replace(base.vae, **vae),
        experimental=dataclasses.replace(base.experimental,
                                         task_decoder=task_decoder.Settings(task_decoder_coef)))


def make_agent(variant: str = "cfohlr", n_components: int = 3, seed: int = 0,
               task_decoder_coef: float = 0.0, **vae) -> Agent:
    cfg = small_cfg(variant, task_decoder_coef, **vae)
    torch.manual_seed(seed)
    return Agent(cfg, OBS, ACT, INSTR, n_components if cfg.use_mixture else 1)


def make_batch(t: int = 12, category=(0, 0, 1, 1), task=(0, 1, 2, 3), seed: int = 1) -> VAEBatch:
    g = torch.Generator().manual_seed(seed)
    b = len(category)
    return VAEBatch(prev_obs=torch.randn(t, b, OBS, generator=g),
                    actions=torch.rand(t, b, ACT, generator=g) * 2 - 1,
                    rewards=torch.rand(t, b, 1, generator=g) * 10,
                    next_obs=torch.randn(t, b, OBS, generator=g),
                    rollout_done=torch.zeros(t, b, dtype=torch.bool),
                    category=torch.tensor(category), task_id=torch.tensor(task))


# ---------------------------------------------------------------- every variant


@pytest.mark.parametrize("variant", VARIANTS)
def test_variant_builds_acts_and_trains(variant: str) -> None:
    agent = make_agent(variant)
    cfg = small_cfg(variant)
    n = 4
    feat, hidden = agent.prior(n)
    assert feat.shape == (n, agent.latent_feat_dim) and hidden.shape == (n, cfg.model.gru_hidden)
    feat, hidden = agent.encoder_step(torch.randn(n, OBS), torch.randn(n, ACT),
                                      torch.randn(n, 1), hidden)
    obs, instr = torch.randn(n, OBS), F.normalize(torch.randn(n, INSTR), dim=-1)
    action, logp, value = agent.act(obs, feat, instr)
    assert action.shape == (n, ACT) and logp.shape == (n,) and value.shape == (n,)
    lp, ent, v = agent.evaluate_actions(obs, feat, instr, action)
    torch.testing.assert_close(lp, logp)
    torch.testing.assert_close(v, value)
    assert ent.shape == (n,)
    assert agent.value(obs, feat, instr).shape == (n,)
    gate = agent.gate_weights(instr)
    assert (gate is None) == (not cfg.use_c2f)

    loss, metrics = vae_loss(agent, make_batch(), cfg)
    loss.backward()
    sdvt_terms = {"occupancy", "dispersion"} if variant == "sdvt" else set()
    assert set(metrics) == {"reward_loss", "reward_mse", "state_loss", "kl_z", "kl_y", "elbo", "hcr",
                            "lcr", "total"} | sdvt_terms
    assert all(math.isfinite(x) for x in metrics.values())
    assert metrics["total"] == pytest.approx(float(loss.detach()))
    assert all(p.grad is not None for p in agent.encoder.parameters())

    policy = {id(p) for p in agent.policy_parameters()}
    vae = {id(p) for p in agent.vae_parameters()}
    assert not policy & vae
    assert policy | vae == {id(p) for p in agent.parameters()}
    counts = agent.parameter_counts()
    assert counts["total"] == sum(p.numel() for p in agent.parameters())
    assert counts["policy"] == sum(p.numel() for p in agent.policy_parameters())


def test_feat_width_per_variant() -> None:
    lat = small_cfg().model.latent_dim
    assert make_agent("varibad").latent_feat_dim == 2 * lat
    for variant in ("cfohlr", "no_c2f", "no_hlc", "gmvae"):
        assert make_agent(variant, n_components=3).latent_feat_dim == 2 * lat + 3
    assert make_agent("gmvae", n_components=1).latent_feat_dim == 2 * lat


def test_varibad_needs_one_component() -> None:
    with pytest.raises(ValueError, match="n_components must be 1"):
        Agent(small_cfg("varibad"), OBS, ACT, INSTR, 3)


def test_constructor_deterministic_and_state_dict_is_safetensors_ready(tmp_path) -> None:
    from safetensors.torch import load_file, save_file

    a, b = make_agent(seed=5), make_agent(seed=5)
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert all(isinstance(v, torch.Tensor) for v in sa.values())
    save_file(sa, tmp_path / "model.safetensors")  # fails on shared or non-tensor entries
    c = make_agent(seed=6)
    c.load_state_dict(load_file(tmp_path / "model.safetensors"))
    assert all(torch.equal(c.state_dict()[k], sa[k]) for k in sa)


# ---------------------------------------------------------------- encoder


@pytest.mark.parametrize("n_components", [1, 3])
def test_gru_sequence_equals_stepping(n_components: int) -> None:
    agent = make_agent("gmvae" if n_components > 1 else "varibad", n_components)
    batch = make_batch(t=9)
    feats, hiddens = agent.encode_sequence(batch.next_obs, batch.actions, batch.rewards)
    feat, hidden = agent.prior(4)
    torch.testing.assert_close(feats[0], feat)
    for t in range(9):
        feat, hidden = agent.encoder_step(batch.next_obs[t], batch.actions[t], batch.rewards[t],
                                          hidden)
        torch.testing.assert_close(hiddens[t + 1], hidden, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(feats[t + 1], feat, atol=1e-5, rtol=1e-5)


def test_feat_layout_is_moment_matched_mixture() -> None:
    agent = make_agent("gmvae", n_components=3)
    lat = agent.latent_dim
    hidden = torch.randn(6, agent.encoder.hidden_dim)
    post = agent.encoder.posterior(hidden)
    feat = agent.encoder.features(post)
    p, mu, var = post.probs, post.mean, post.logvar.exp()
    mean = (p.unsqueeze(-1) * mu).sum(1)
    second = (p.unsqueeze(-1) * (var + mu**2)).sum(1)
    torch.testing.assert_close(feat[:, :lat], mean)
    torch.testing.assert_close(feat[:, lat:2 * lat].exp(), second - mean**2, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(feat[:, 2 * lat:], p)
    torch.testing.assert_close(feat[:, 2 * lat:].sum(-1), torch.ones(6))


def test_mixture_moments_single_component_is_identity() -> None:
    mu, logvar = torch.randn(5, 1, 3), torch.randn(5, 1, 3)
    m, lv = mixture_moments(torch.ones(5, 1), mu, logvar)
    torch.testing.assert_close(m, mu[:, 0])
    torch.testing.assert_close(lv, logvar[:, 0])


def test_decode_pairs_equals_decoding_each_pair() -> None:
    from cfohlr.models.decoder import TransitionDecoder

    dec = TransitionDecoder(3, OBS, ACT, 2, (8, 6), 5, 4)
    z, obs, act = torch.randn(4, 2, 3), torch.randn(7, 2, OBS), torch.randn(7, 2, ACT)
    idx = torch.tensor([[0, 6], [1, 2], [3, 3], [5, 4]])
    out = dec.decode_pairs(z, obs, act, idx)
    assert out.shape == (4, 2, 2, 2)
    for m in range(4):
        for d in range(2):
            j = int(idx[m, d])
            torch.testing.assert_close(out[m, d], dec(z[m], obs[j], act[j]))


# ---------------------------------------------------------------- KL terms


def test_gaussian_kl_closed_form() -> None:
    mq, lq, mp, lp = (torch.randn(7, 4) for _ in range(4))
    expected = kl_divergence(Normal(mq, (0.5 * lq).exp()), Normal(mp, (0.5 * lp).exp())).sum(-1)
    torch.testing.assert_close(gaussian_kl(mq, lq, mp, lp), expected)
    # By hand for one dim: KL(N(1, 4) || N(0, 1)) = (log(1/4) + 4 + 1 - 1) / 2.
    kl = gaussian_kl(torch.tensor([1.0]), torch.tensor([math.log(4.0)]), torch.zeros(1),
                     torch.zeros(1))
    assert float(kl) == pytest.approx(0.5 * (math.log(0.25) + 4.0))


def test_categorical_kl_uniform_closed_form() -> None:
    q = torch.tensor([0.7, 0.2, 0.1])
    expected = sum(p * math.log(p / (1 / 3)) for p in q.tolist())
    assert float(categorical_kl_uniform(q.log())) == pytest.approx(expected, rel=1e-5)
    assert float(categorical_kl_uniform(torch.zeros(4))) == pytest.approx(0.0, abs=1e-6)


def test_prior_k1_is_standard_normal_and_mixture_is_learned() -> None:
    p1 = MixturePrior(1, 3)
    assert list(p1.parameters()) == []
    mq, lq = torch.randn(5, 1, 3), torch.randn(5, 1, 3)
    torch.testing.assert_close(p1.kl(mq, lq), gaussian_kl(mq, lq, torch.zeros(3), torch.zeros(3)))
    pk = MixturePrior(4, 3)
    mq, lq = torch.randn(5, 4, 3), torch.randn(5, 4, 3)
    kl = pk.kl(mq, lq)
    assert kl.shape == (5, 4)
    for k in range(4):
        torch.testing.assert_close(kl[:, k], gaussian_kl(mq[:, k], lq[:, k], pk.mean[k],
                                                         pk.logvar[k]))


def _kl_by_hand(mq: list[float], lq: list[float], mp: list[float], lp: list[float]) -> float:
    """KL(N(mq, e^lq) || N(mp, e^lp)) of diagonal Gaussians, one dimension at a time."""
    return sum(0.5 * (b - a + (math.exp(a) + (m - n) ** 2) / math.exp(b) - 1.0)
               for m, a, n, b in zip(mq, lq, mp, lp))


@pytest.mark.parametrize("kl_to", ["previous", "prior"])
def test_elbo_matches_a_hand_computation_in_varibads_convention(kl_to: str) -> None:
    """Every ELBO timestep and every transition decoded: per (t, b) the reward error summed over
    the transitions, the state error averaged over dimensions and summed over transitions, the
    KL to the posterior one step earlier (N(0, I) before the first) or to N(0, I); the ELBO the
    mean over (t, b) of coef-weighted reconstruction + kl_weight x KL."""
    base = small_cfg("varibad", elbo_timesteps=100, decode_timesteps=100)
    cfg = dataclasses.replace(base, vae=dataclasses.replace(base.vae, kl_to=kl_to, kl_weight=0.3,
                                                            state_loss_coef=2.0))
    torch.manual_seed(0)
    agent = Agent(cfg, OBS, ACT, INSTR, 1)
    batch = make_batch(t=3, category=(0, 1), task=(0, 1))
    drawn = []
    sample = agent.encoder.sample_with_y
    agent.encoder.sample_with_y = lambda post: drawn.append(sample(post)[0]) or (drawn[-1], None)
    loss, metrics = vae_loss(agent, batch, cfg)
    (z,) = drawn                                                        # (T + 1, B, L)
    with torch.no_grad():
        post = agent.encoder.posterior(agent.encoder.sequence(batch.next_obs, batch.actions,
                                                              batch.rewards))
        mean, logvar = post.mean[..., 0, :].tolist(), post.logvar[..., 0, :].tolist()
        T, B = 3, 2
        total, rec_r, kls = 0.0, 0.0, 0.0
        for t in range(T + 1):
            for b in range(B):
                r_sum = s_sum = 0.0
                for d in range(T):
                    s, a = batch.prev_obs[d, b], batch.actions[d, b]
                    r_sum += float((agent.reward_decoder(z[t, b], s, a) - batch.rewards[d, b]) ** 2)
                    s_sum += float(((agent.state_decoder(z[t, b], s, a) - batch.next_obs[d, b]) ** 2
                                    ).mean())
                zero = [0.0] * len(mean[t][b])
                if kl_to == "previous" and t > 0:
                    kl = _kl_by_hand(mean[t][b], logvar[t][b], mean[t - 1][b], logvar[t - 1][b])
                else:
                    kl = _kl_by_hand(mean[t][b], logvar[t][b], zero, zero)
                total += r_sum + 2.0 * s_sum + 0.3 * kl
                rec_r += r_sum
                kls += kl
        n = (T + 1) * B
    assert metrics["elbo"] == pytest.approx(total / n, rel=1e-5)
    assert metrics["reward_loss"] == pytest.approx(rec_r / n, rel=1e-5)
    assert metrics["reward_mse"] == pytest.approx(rec_r / (n * T), rel=1e-5)
    assert metrics["kl_z"] == pytest.approx(kls / n, rel=1e-5)
    assert float(loss.detach()) == pytest.approx(total / n, rel=1e-5)  # varibad: no HLC


def test_vae_kl_metrics_match_closed_form() -> None:
    agent = make_agent("gmvae", n_components=3, elbo_timesteps=100)  # every latent step
    batch = make_batch(t=6)
    _, metrics = vae_loss(agent, batch, small_cfg("gmvae", elbo_timesteps=100))
    with torch.no_grad():
        post = agent.encoder.posterior(agent.encode_sequence(batch.next_obs, batch.actions,
                                                             batch.rewards)[1])
        kl_k = gaussian_kl(post.mean, post.logvar, agent.latent_prior.mean,
                           agent.latent_prior.logvar)
        kl_z = (post.probs * kl_k).sum(-1).mean()
        q = post.probs
        kl_y = (q * (q * 3).log()).sum(-1).mean()
    assert metrics["kl_z"] == pytest.approx(float(kl_z), rel=1e-5)
    assert metrics["kl_y"] == pytest.approx(float(kl_y), rel=1e-4, abs=1e-7)


def test_hlc_switch_adds_weighted_contrastive_terms() -> None:
    cfg = small_cfg()
    agent = make_agent()
    batch = make_batch()
    torch.manual_seed(3)
    loss_on, m_on = vae_loss(agent, batch, cfg)
    torch.manual_seed(3)
    loss_off, m_off = vae_loss(agent, batch, dataclasses.replace(cfg, variant="no_hlc"))
    assert m_on["hcr"] == pytest.approx(m_off["hcr"]) and m_on["lcr"] == pytest.approx(m_off["lcr"])
    extra = cfg.vae.lambda_hcr * m_on["hcr"] + cfg.vae.lambda_lcr * m_on["lcr"]
    assert float((loss_on - loss_off).detach()) == pytest.approx(extra, rel=1e-4, abs=1e-6)


def fit_vae(agent: Agent, batch: VAEBatch, cfg: Config, steps: int, metric: str
            ) -> tuple[float, float]:
    """Adam (3e-3) on one batch: (first, last) value of a vae_loss metric (cfg without HLC)."""
    assert not cfg.use_hlc
    opt = torch.optim.Adam(agent.vae_parameters(), lr=3e-3)
    first = None
    for _ in range(steps):
        loss, metrics = vae_loss(agent, batch, cfg)
        first = first if first is not None else metrics[metric]
        opt.zero_grad()
        loss.backward()
        opt.step()
    return first, metrics[metric]


def test_vae_loss_decreases_with_training() -> None:
    cfg = small_cfg("varibad", elbo_timesteps=100, decode_timesteps=100)
    torch.manual_seed(0)
    agent = Agent(cfg, OBS, ACT, INSTR, 1)
    first, last = fit_vae(agent, make_batch(t=8), cfg, 40, "reward_loss")
    assert last < 0.5 * first


# ---------------------------------------------------------------- contrastive losses


def _cos(u: list[float], v: list[float]) -> float:
    dot = sum(a * b for a, b in zip(u, v))
    return dot / (math.sqrt(sum(a * a for a in u)) * math.sqrt(sum(b * b for b in v)))


def _sim(u: list[float], v: list[float], similarity: str) -> float:
    return _cos(u, v) if similarity == "cosine" else sum(a * b for a, b in zip(u, v))


def _mean(xs: list[float]) -> float:
    return sum(xs) / len(xs)


def hcr_loop(reps: torch.Tensor, cat: list[int], tau: float, form: str, mean: str = "per_category",
             similarity: str = "cosine") -> float:
    """Eq. 6-7 written out: prototypes = category means over meta-episodes and steps; the terms
    averaged per category, then over categories (as printed), or pooled."""
    r = reps.tolist()
    b_n, m_n = len(r), len(r[0])
    protos = {}
    for c in sorted(set(cat)):
        rows = [r[b][t] for b in range(b_n) if cat[b] == c for t in range(m_n)]
        protos[c] = [sum(col) / len(rows) for col in zip(*rows)]
    terms: dict[int, list[float]] = {}
    for b in range(b_n):
        for t in range(m_n):
            pos = math.exp(_sim(r[b][t], protos[cat[b]], similarity) / tau)
            negs = [math.exp(_sim(r[b][t], protos[c], similarity) / tau) for c in protos if c != cat[b]]
            if not negs:
                continue
            denom = sum(negs) + (pos if form == "standard" else 0.0)
            terms.setdefault(cat[b], []).append(-math.log(pos / denom))
    if not terms:
        return 0.0
    if mean == "pooled":
        return _mean([x for v in terms.values() for x in v])
    return _mean([_mean(v) for v in terms.values()])


def lcr_loop(reps: torch.Tensor, cat: list[int], task: list[int], tau: float, form: str,
             mean: str = "per_category", similarity: str = "cosine") -> float:
    """Eq. 8 written out: positives the same task at another step, negatives the other tasks of
    the category at any step; one term per (query, positive), averaged per task, then per
    category, then over categories (as printed), or pooled."""
    r = reps.tolist()
    items = [(b, t) for b in range(len(r)) for t in range(len(r[0]))]
    terms: dict[int, dict[int, list[float]]] = {}
    for b, t in items:
        q = r[b][t]
        negs = [math.exp(_sim(q, r[b2][t2], similarity) / tau) for b2, t2 in items
                if cat[b2] == cat[b] and task[b2] != task[b]]
        if not negs:
            continue
        for b2, t2 in items:
            if task[b2] == task[b] and (b2, t2) != (b, t):
                pos = math.exp(_sim(q, r[b2][t2], similarity) / tau)
                denom = sum(negs) + (pos if form == "standard" else 0.0)
                terms.setdefault(cat[b], {}).setdefault(task[b], []).append(-math.log(pos / denom))
    if not terms:
        return 0.0
    if mean == "pooled":
        return _mean([x for c in terms.values() for v in c.values() for x in v])
    return _mean([_mean([_mean(v) for v in c.values()]) for c in terms.values()])


# category 2 has a single task (no LCR negatives); episodes 1 and 2 are the same task; the
# categories hold different numbers of meta-episodes, so the averagings differ.
CAT = [0, 0, 0, 1, 1, 2]
TASK = [0, 1, 1, 2, 3, 4]
CASES = [(form, mean, sim) for form in ("paper", "standard") for mean in ("per_category", "pooled")
         for sim in ("cosine", "dot")]


@pytest.mark.parametrize("form, mean, similarity", CASES)
def test_hcr_equals_loop(form: str, mean: str, similarity: str) -> None:
    reps = torch.randn(6, 3, 4, generator=torch.Generator().manual_seed(0))
    got = holistic_contrastive_loss(reps, torch.tensor(CAT), 0.5, form, mean, similarity)
    assert float(got) == pytest.approx(hcr_loop(reps, CAT, 0.5, form, mean, similarity), rel=1e-5)


@pytest.mark.parametrize("form, mean, similarity", CASES)
def test_lcr_equals_loop(form: str, mean: str, similarity: str) -> None:
    reps = torch.randn(6, 3, 4, generator=torch.Generator().manual_seed(1))
    got = local_contrastive_loss(reps, torch.tensor(CAT), torch.tensor(TASK), 0.5, form, mean,
                                 similarity)
    assert float(got) == pytest.approx(lcr_loop(reps, CAT, TASK, 0.5, form, mean, similarity),
                                       rel=1e-5)


def test_per_category_and_pooled_means_differ_on_unbalanced_batches() -> None:
    reps = torch.randn(6, 3, 4, generator=torch.Generator().manual_seed(0))
    cat, task = torch.tensor(CAT), torch.tensor(TASK)
    assert float(holistic_contrastive_loss(reps, cat, 0.5)) != pytest.approx(
        float(holistic_contrastive_loss(reps, cat, 0.5, mean="pooled")), rel=1e-4)
    assert float(local_contrastive_loss(reps, cat, task, 0.5)) != pytest.approx(
        float(local_contrastive_loss(reps, cat, task, 0.5, mean="pooled")), rel=1e-4)


def _shuffled(x: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    b, m, d = x.shape
    return x.reshape(b * m, d)[torch.randperm(b * m, generator=g)].reshape(b, m, d)


@pytest.mark.parametrize("form", ["paper", "standard"])
def test_hcr_lower_when_clustered_by_category(form: str) -> None:
    g = torch.Generator().manual_seed(2)
    cat = torch.tensor([0, 0, 1, 1, 2, 2])
    centre = torch.randn(3, 8, generator=g)
    clustered = centre[cat].unsqueeze(1) + 0.2 * torch.randn(6, 4, 8, generator=g)
    loss = [float(holistic_contrastive_loss(x, cat, 0.1, form))
            for x in (clustered, _shuffled(clustered, g))]
    assert loss[0] < loss[1]


@pytest.mark.parametrize("form", ["paper", "standard"])
def test_lcr_lower_when_clustered_by_instance(form: str) -> None:
    g = torch.Generator().manual_seed(3)
    cat, task = torch.tensor([0, 0, 0, 1, 1, 1]), torch.arange(6)
    centre = torch.randn(6, 8, generator=g)
    clustered = centre.unsqueeze(1) + 0.2 * torch.randn(6, 4, 8, generator=g)
    loss = [float(local_contrastive_loss(x, cat, task, 0.1, form))
            for x in (clustered, _shuffled(clustered, g))]
    assert loss[0] < loss[1]


def test_contrastive_without_negatives_is_zero_with_graph() -> None:
    reps = torch.randn(3, 2, 4, requires_grad=True)
    hcr = holistic_contrastive_loss(reps, torch.tensor([1, 1, 1]), 0.1)
    lcr = local_contrastive_loss(reps, torch.tensor([0, 1, 2]), torch.tensor([0, 1, 2]), 0.1)
    for loss in (hcr, lcr):
        assert float(loss.detach()) == 0.0 and loss.requires_grad
        loss.backward()
    assert reps.grad is not None and torch.all(reps.grad == 0)


def test_lcr_gradients_finite_with_lonely_category() -> None:
    reps = torch.randn(6, 3, 4, requires_grad=True)
    local_contrastive_loss(reps, torch.tensor(CAT), torch.tensor(TASK), 0.1).backward()
    assert torch.isfinite(reps.grad).all()
    assert torch.all(reps.grad[5] == 0)  # the lonely task is neither query nor negative


# ---------------------------------------------------------------- coarse policy


def test_stacked_linear_matches_separate_layers() -> None:
    layer = StackedLinear(3, 5, 2)
    x = torch.randn(4, 5)
    out = layer(x)
    for k in range(3):
        torch.testing.assert_close(out[k], x @ layer.weight[k] + layer.bias[k, 0])


def test_moe_is_gate_weighted_sum_of_experts() -> None:
    experts = SkillExperts(OBS, (16, 8), 6, n_experts=3)
    gate = InstructionGate(10, 3)
    obs, instr = torch.randn(5, OBS), torch.randn(5, 10)
    alpha = gate(instr)
    torch.testing.assert_close(alpha, torch.softmax(instr @ gate.proj.weight.T, -1))
    torch.testing.assert_close(alpha.sum(-1), torch.ones(5))
    outs = experts(obs)
    # Each expert by hand from its slice of the stacked weights.
    e = torch.tanh(obs @ experts.state_embed.weight.T + experts.state_embed.bias)
    for j in range(3):
        x = e
        for layer in experts.layers:
            x = torch.tanh(x @ layer.weight[j] + layer.bias[j, 0])
        torch.testing.assert_close(outs[j], x)
    expected = sum(alpha[:, j:j + 1] * outs[j] for j in range(3))
    torch.testing.assert_close(mixture_of_experts(alpha, outs), expected)


@pytest.fixture(scope="module")
def minilm():
    from cfohlr.language import SentenceEncoder

    return SentenceEncoder()


def test_gate_sums_to_one_and_follows_instruction(minilm) -> None:
    agent = make_agent("cfohlr")
    instr = minilm.encode(["Push the puck to the goal position.", "Open the drawer by pulling."])
    alpha = agent.gate_weights(instr)
    assert alpha.shape == (2, small_cfg().model.n_experts)
    torch.testing.assert_close(alpha.sum(-1), torch.ones(2))
    assert (alpha[0] - alpha[1]).abs().max() > 1e-4
    obs, feat = torch.randn(2, OBS), agent.prior(2)[0]
    mean_a = agent.act(obs, feat, instr, deterministic=True)[0]
    mean_b = agent.act(obs, feat, instr.flip(0), deterministic=True)[0]
    assert not torch.allclose(mean_a, mean_b)  # the instruction steers the action


# ---------------------------------------------------------------- fine policy


def test_hypernet_init_is_an_ordinary_layer_for_any_z() -> None:
    torch.manual_seed(0)
    in_dim, out_dim = 64, 4
    hyper = HyperHead(feat_dim=13, in_dim=in_dim, out_dim=out_dim, hidden=32)
    with torch.no_grad():
        w, b = hyper.generate(torch.randn(6, 13) * 3)
    bound = 1 / math.sqrt(in_dim)  # nn.Linear default: U(-1/sqrt(fan_in), 1/sqrt(fan_in))
    for i in range(1, 6):
        torch.testing.assert_close(w[i], w[0])
        torch.testing.assert_close(b[i], b[0])
    assert float(w.abs().max()) <= bound and float(b.abs().max()) <= bound
    assert float(w[0].std()) == pytest.approx(bound / math.sqrt(3), rel=0.15)
    assert abs(float(w[0].mean())) < 0.3 * bound
    ref = torch.nn.Linear(in_dim, out_dim)
    assert float(w[0].std()) == pytest.approx(float(ref.weight.detach().std()), rel=0.25)


def test_hypernet_learns_to_depend_on_z() -> None:
    torch.manual_seed(0)
    hyper = HyperHead(feat_dim=3, in_dim=8, out_dim=2, hidden=16)
    z, x = torch.randn(64, 3), torch.randn(64, 8)
    target = torch.stack([z[:, 0] * x[:, 0], z[:, 1] * x[:, 1]], -1)   # needs W(z)
    probe_x = torch.randn(1, 8).expand(2, 8)
    probe_z = torch.tensor([[1.0, -1.0, 0.5], [-1.0, 1.0, -0.5]])
    y0 = hyper(probe_z, probe_x)
    torch.testing.assert_close(y0[0], y0[1])  # at init the head ignores z
    opt = torch.optim.Adam(hyper.parameters(), lr=1e-2)
    for step in range(60):
        loss = (hyper(z, x) - target).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        if step == 0:
            assert torch.all(hyper.hidden.weight.grad == 0)  # output weights are still zero
            assert hyper.out.weight.grad.abs().sum() > 0     # ... but they are trained
        if step == 1:
            assert hyper.hidden.weight.grad.abs().sum() > 0  # now gradients reach H's body
        opt.step()
    y1 = hyper(probe_z, probe_x)
    assert (y1[0] - y1[1]).abs().max() > 0.1


def test_policy_distribution_and_squashing() -> None:
    agent = make_agent("cfohlr")
    n = 5
    obs, feat, instr = torch.randn(n, OBS) * 10, agent.prior(n)[0], torch.randn(n, INSTR)
    mean, logp_mean, _ = agent.act(obs, feat, instr, deterministic=True)
    assert float(mean.detach().abs().max()) <= 1.0
    std = agent.log_std.exp()
    dist = Normal(mean, std)
    torch.testing.assert_close(logp_mean, dist.log_prob(mean).sum(-1))
    torch.manual_seed(0)
    action, logp, _ = agent.act(obs, feat, instr)
    torch.testing.assert_close(logp, dist.log_prob(action).sum(-1))
    lp, ent, _ = agent.evaluate_actions(obs, feat, instr, action)
    torch.testing.assert_close(lp, dist.log_prob(action).sum(-1))
    torch.testing.assert_close(ent, dist.entropy().sum(-1))
    assert torch.all(agent.log_std == small_cfg().model.init_log_std)


def _sdvt_policy_agent(variant: str, n_components: int = 3, seed: int = 0, embed: int = 8,
                       std: tuple[float, float] = (0.5, 1.5), norm_belief: bool = True) -> Agent:
    cfg = small_cfg(variant)
    cfg = dataclasses.replace(
        cfg, model=dataclasses.replace(cfg.model, belief_embed_dim=embed, action_std_min=std[0],
                                       action_std_max=std[1]),
        ppo=dataclasses.replace(cfg.ppo, norm_belief=norm_belief))
    torch.manual_seed(seed)
    return Agent(cfg, OBS, ACT, INSTR, n_components if cfg.use_mixture else 1)


def test_action_std_is_soft_clipped_in_log_space_like_sdvt() -> None:
    """std = exp(tanh((log_std - mid) / half) * half + mid), mid and half of [log 0.5, log 1.5]
    (SDVT's DiagGaussian._softclip, alpha 1); log-probabilities and entropy use that std."""
    agent = _sdvt_policy_agent("no_c2f", embed=0)
    lo, hi = math.log(0.5), math.log(1.5)
    with torch.no_grad():
        agent.log_std.copy_(torch.tensor([-20.0, 0.0, 0.3, 20.0]))
    half, mid = (hi - lo) / 2, (hi + lo) / 2
    expect = [math.exp(math.tanh((x - mid) / half) * half + mid) for x in (-20.0, 0.0, 0.3, 20.0)]
    std = agent.action_log_std().detach().exp()
    torch.testing.assert_close(std, torch.tensor(expect))
    assert 0.5 <= float(std.min()) and float(std.max()) <= 1.5
    assert abs(float(std[0]) - 0.5) < 1e-6 and abs(float(std[3]) - 1.5) < 1e-6
    n = 5
    obs, feat = torch.randn(n, OBS), agent.prior(n)[0]
    torch.manual_seed(0)
    action, logp, _ = agent.act(obs, feat, None)
    mean, _, _ = agent.act(obs, feat, None, deterministic=True)
    dist = Normal(mean, std)
    torch.testing.assert_close(logp, dist.log_prob(action).sum(-1))
    lp, ent, _ = agent.evaluate_actions(obs, feat, None, action)
    torch.testing.assert_close(lp, dist.log_prob(action).sum(-1))
    torch.testing.assert_close(ent, dist.entropy().sum(-1))
    unbounded = make_agent("no_c2f")
    assert torch.equal(unbounded.action_log_std(), unbounded.log_std)


@pytest.mark.parametrize(("variant", "n_components", "parts"),
                         [("cfohlr", 3, 2), ("cfohlr", 1, 1), ("varibad", 1, 1)])
def test_embedded_belief_is_tanh_of_each_normalised_part(variant: str, n_components: int,
                                                         parts: int) -> None:
    """policy_feat = [tanh(W_z norm([mean, logvar]) + b_z), tanh(W_y norm(q(y)) + b_y)]; the
    hypernetwork / MLP policy and the critic read that width."""
    agent = _sdvt_policy_agent(variant, n_components, embed=8)
    n, L = 6, agent.latent_dim
    feat = torch.randn(n, agent.latent_feat_dim) * 3 + 1
    agent.update_belief_stats(feat)
    norm = agent.belief_rms.normalize(feat)
    emb = agent.belief_embed
    expect = [torch.tanh(norm[:, :2 * L] @ emb.latent.weight.T + emb.latent.bias)]
    if parts == 2:
        expect.append(torch.tanh(norm[:, 2 * L:] @ emb.probs.weight.T + emb.probs.bias))
    seen = agent.policy_feat(feat)
    assert seen.shape == (n, 8 * parts)
    torch.testing.assert_close(seen, torch.cat(expect, -1))
    action, _, value = agent.act(torch.randn(n, OBS), feat, torch.randn(n, INSTR))
    assert action.shape == (n, ACT) and value.shape == (n,)
    assert {id(p) for p in emb.parameters()} <= {id(p) for p in agent.policy_parameters()}


def test_sdvt_policy_options_off_leave_every_weight_of_a_seed() -> None:
    """Off (the shipped checkpoints), the agent is the one a seed gave before the options; on,
    the parts that do not read the belief keep their weights (the embedding is built last)."""
    plain = make_agent("cfohlr", seed=3)
    off = _sdvt_policy_agent("cfohlr", seed=3, embed=0, std=(0.0, 0.0), norm_belief=False)
    sp, so = plain.state_dict(), off.state_dict()
    assert sp.keys() == so.keys() and all(torch.equal(sp[k], so[k]) for k in sp)
    on = _sdvt_policy_agent("cfohlr", seed=3, embed=8)
    sn = on.state_dict()
    same = [k for k in sp if k.split(".")[0] in ("encoder", "latent_prior", "reward_decoder",
                                                 "state_decoder", "experts", "gate")]
    assert same and all(torch.equal(sp[k], sn[k]) for k in same)
    assert any(k.startswith("belief_embed.") for k in sn)


@pytest.mark.parametrize(("variant", "embed"), [("cfohlr", 0), ("no_c2f", 0), ("cfohlr", 8),
                                                ("varibad", 8)])
def test_policy_loss_never_reaches_encoder(variant: str, embed: int) -> None:
    agent = make_agent(variant) if not embed else _sdvt_policy_agent(variant, embed=embed)
    n = 6
    feat, hidden = agent.prior(n)
    for _ in range(3):  # feat carries the encoder's graph: no detach here on purpose
        feat, hidden = agent.encoder_step(torch.randn(n, OBS), torch.randn(n, ACT),
                                          torch.randn(n, 1), hidden)
    assert feat.requires_grad
    obs, instr = torch.randn(n, OBS), torch.randn(n, INSTR)
    action, old_logp, old_value = agent.act(obs, feat, instr)
    logp, entropy, value = agent.evaluate_actions(obs, feat, instr, action.detach())
    adv = torch.randn(n)
    ratio = torch.exp(logp - old_logp.detach())
    ppo = -torch.min(ratio * adv, ratio.clamp(0.9, 1.1) * adv).mean()
    loss = (ppo + 0.5 * (value - 1.0).pow(2).mean() - 0.01 * entropy.mean()
            + old_logp.sum() + old_value.sum() + agent.value(obs, feat, instr).sum())
    loss.backward()
    for p in agent.vae_parameters():
        assert p.grad is None or torch.all(p.grad == 0)
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in agent.policy_parameters())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_agent_on_cuda() -> None:
    agent = make_agent("cfohlr").to("cuda")
    cfg = small_cfg()
    feat, hidden = agent.prior(4)
    feat, hidden = agent.encoder_step(*(torch.randn(4, d, device="cuda") for d in (OBS, ACT, 1)),
                                      hidden)
    action, _, _ = agent.act(torch.randn(4, OBS, device="cuda"), feat,
                             torch.randn(4, INSTR, device="cuda"))
    assert action.device.type == "cuda"
    loss, _ = vae_loss(agent, make_batch().to("cuda"), cfg)
    loss.backward()


# ---------------------------------------------------------------- task decoder (experimental)


def _with_goals(batch: VAEBatch, seed: int = 7) -> VAEBatch:
    g = torch.Generator().manual_seed(seed)
    goals = torch.tensor([0.0, 0.85, 0.15]) + 0.05 * torch.randn(batch.category.shape[0], 3,
                                                                  generator=g)
    return dataclasses.replace(batch, task_goal=goals)


def test_task_decoder_is_built_last_and_only_when_asked() -> None:
    """Off by default; on, it adds the decoder and its goal statistics and leaves every other
    weight as a seed gives it without the decoder."""
    plain, decoded = make_agent(seed=4), make_agent(seed=4, task_decoder_coef=1.0)
    assert plain.task_decoder is None and decoded.task_decoder is not None
    sp, sd = plain.state_dict(), decoded.state_dict()
    extra = set(sd) - set(sp)
    assert extra and all(k.startswith("task_decoder.") for k in extra)
    assert {"task_decoder.goal_mean", "task_decoder.goal_std"} <= extra
    assert all(torch.equal(sp[k], sd[k]) for k in sp)
    assert {id(p) for p in decoded.task_decoder.parameters()} <= {id(p) for p in
                                                                   decoded.vae_parameters()}


def test_task_loss_matches_a_hand_computation() -> None:
    coef = 2.0
    cfg = small_cfg("varibad", task_decoder_coef=coef, elbo_timesteps=100)
    torch.manual_seed(0)
    agent = Agent(cfg, OBS, ACT, INSTR, 1)
    batch = _with_goals(make_batch(t=6))
    agent.task_decoder.set_goal_stats(batch.task_goal)
    drawn = []
    sample = agent.encoder.sample_with_y
    agent.encoder.sample_with_y = lambda post: drawn.append(sample(post)[0]) or (drawn[-1], None)
    loss, metrics = vae_loss(agent, batch, cfg)
    (z,) = drawn                                                   # (M, B, L)
    with torch.no_grad():
        mean = batch.task_goal.mean(0)
        std = batch.task_goal.std(0, correction=0)
        pred = agent.task_decoder(z)                               # standardised goals
        by_hand = sum(float((pred[m, b] - (batch.task_goal[b] - mean) / std).pow(2).sum())
                      for m in range(z.shape[0]) for b in range(z.shape[1])) / (z.shape[0] * z.shape[1])
        error = (pred * std + mean - batch.task_goal).norm(dim=-1).mean()
    assert metrics["task_loss"] == pytest.approx(by_hand, rel=1e-5)
    assert metrics["task_error_m"] == pytest.approx(float(error), rel=1e-5)
    rest = (metrics["reward_loss"] + metrics["state_loss"]
            + cfg.vae.kl_weight * (metrics["kl_z"] + metrics["kl_y"]))
    assert float(loss.detach()) == pytest.approx(rest + coef * by_hand, rel=1e-5)


def test_task_decoder_needs_the_goals_and_learns_them() -> None:
    # The reconstruction is summed over the decoded transitions: weigh the goal term to match.
    cfg = small_cfg("varibad", task_decoder_coef=10.0, elbo_timesteps=100)
    torch.manual_seed(0)
    agent = Agent(cfg, OBS, ACT, INSTR, 1)
    with pytest.raises(ValueError, match="task_goal"):
        vae_loss(agent, make_batch(t=6), cfg)
    batch = _with_goals(make_batch(t=6))
    agent.task_decoder.set_goal_stats(batch.task_goal)
    first, last = fit_vae(agent, batch, cfg, 150, "task_loss")
    # The four episodes differ, so the encoder can tell their goals apart.
    assert last < 0.5 * first


def test_vae_buffer_keeps_the_goals_through_sampling_and_resume_state() -> None:
    from cfohlr.algo.vae_update import VAEBuffer

    batch = _with_goals(make_batch(t=5))
    buf = VAEBuffer(10)
    buf.add(batch.prev_obs, batch.actions, batch.rewards[..., 0], batch.next_obs,
            batch.rollout_done, batch.category, batch.task_id, batch.task_goal)
    restored = VAEBuffer(10)
    restored.load_state_tensors(buf.state_tensors())
    for b in (buf, restored):
        out = b.sample(4, generator=torch.Generator().manual_seed(0))
        order = [int(i) for i in out.task_id]
        torch.testing.assert_close(out.task_goal, batch.task_goal[order])
    plain = VAEBuffer(10)
    plain.add(batch.prev_obs, batch.actions, batch.rewards[..., 0], batch.next_obs,
              batch.rollout_done, batch.category, batch.task_id)
    assert plain.sample(4).task_goal is None


def test_gate_logit_scale_multiplies_the_logits() -> None:
    """model.gate_logit_scale: alpha = softmax(s W e); s = 1 is eq. 4 as printed, 30 the default."""
    base = small_cfg("cfohlr")
    assert base.model.gate_logit_scale == 30.0
    gates = {}
    for s in (1.0, 10.0):
        torch.manual_seed(3)
        cfg = dataclasses.replace(base, model=dataclasses.replace(base.model, gate_logit_scale=s))
        gates[s] = Agent(cfg, OBS, ACT, INSTR, 3)
    instr = F.normalize(torch.randn(5, INSTR), dim=-1)
    w = gates[1.0].gate.proj.weight
    assert torch.equal(w, gates[10.0].gate.proj.weight)  # the same weights for a seed
    torch.testing.assert_close(gates[1.0].gate_weights(instr), torch.softmax(instr @ w.T, -1))
    torch.testing.assert_close(gates[10.0].gate_weights(instr), torch.softmax(10.0 * instr @ w.T, -1))
