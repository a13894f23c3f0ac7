"""Million's gated transformer (cfohlr/models/gated_transformer.py): cached acting equals the
reference's recompute of the window, attention is causal, and envs at different positions of
their segments act as they would alone (baselines.md section 3, "Causality and cache")."""

from __future__ import annotations

import torch

from cfohlr.models.gated_transformer import ActingState, GatedTransformer, TransformerShape

SHAPE = TransformerShape(in_dim=3, dim=8, heads=2, layers=2, window=4)


def model(seed: int = 0) -> GatedTransformer:
    torch.manual_seed(seed)
    m = GatedTransformer(SHAPE).double()  # its states follow its dtype
    with torch.no_grad():  # relative terms and gate biases away from their zero / constant init
        for layer in m.layers:
            layer.rel.normal_()
            layer.gate_attn.b_g.normal_()
    return m.eval()


def recompute(m: GatedTransformer, tokens: torch.Tensor) -> torch.Tensor:
    """The reference's acting: at every step, the current segment so far through forward()
    with the previous segment's layer inputs as memory; the output at the newest token."""
    B, T, _ = tokens.shape
    W = SHAPE.window
    memory, outs = m.empty_memory(B), []
    for t in range(T):
        start = t - t % W
        y, inputs = m(tokens[:, start:t + 1], memory)
        outs.append(y[:, -1])
        if t % W == W - 1:
            memory = inputs
    return torch.stack(outs, dim=1)


def test_cached_acting_equals_the_recomputed_window() -> None:
    m = model()
    tokens = torch.randn(3, 11, SHAPE.in_dim, dtype=torch.float64)  # 2 segments and 3 tokens
    state, outs = m.initial_state(3), []
    for t in range(tokens.shape[1]):
        y, state = m.step(tokens[:, t], state)
        outs.append(y)
    assert torch.allclose(torch.stack(outs, dim=1), recompute(m, tokens), atol=1e-10)
    assert state.length.tolist() == [3, 3, 3]


def test_attention_is_causal_and_reaches_the_previous_segment() -> None:
    m = model(1)
    tokens = torch.randn(2, SHAPE.window, SHAPE.in_dim, dtype=torch.float64)
    memory = torch.randn(SHAPE.layers, 2, SHAPE.window, SHAPE.dim, dtype=torch.float64)
    y, _ = m(tokens, memory)
    later = tokens.clone()
    later[:, 2:] += torch.randn_like(later[:, 2:])
    y2, _ = m(later, memory)
    assert torch.equal(y[:, :2], y2[:, :2])
    assert not torch.allclose(y[:, 2:], y2[:, 2:])
    y3, _ = m(tokens, memory + 1.0)  # every token reads the memory
    assert (y3 - y).abs().amax(dim=-1).min() > 1e-6


def test_envs_at_different_positions_act_as_they_would_alone() -> None:
    m = model(2)
    torch.manual_seed(3)
    alone = []
    for n in [0, 2, 5]:  # tokens already read: 0, 2 and a segment plus 1
        state = m.initial_state(1)
        for _ in range(n):
            _, state = m.step(torch.randn(1, SHAPE.in_dim, dtype=torch.float64), state)
        alone.append(state)
    batch = ActingState.cat(alone)
    assert batch.length.tolist() == [0, 2, 1]
    token = torch.randn(3, SHAPE.in_dim, dtype=torch.float64)
    y, after = m.step(token, batch)
    for b, state in enumerate(alone):
        y1, after1 = m.step(token[b:b + 1], state)
        assert torch.allclose(y[b:b + 1], y1, atol=1e-12)
        assert torch.equal(after.rows(torch.tensor([b])).memory, after1.memory)
