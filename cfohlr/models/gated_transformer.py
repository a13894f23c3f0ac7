"""Million's policy core (issue 35): a GRU-gated transformer with segment memory, as the
"medium" CompressiveTransformer of yaoxt3/MILLION (vmpo/compressive_transformer.py,
models/compressive_transformer_pytorch.py) runs it.

Tokens come in segments of `window` (64) steps. A token attends causally to the earlier tokens
of its segment and to the whole previous segment, kept per layer as memory (Transformer-XL's
segment recurrence): 65 to 128 tokens of context. Per layer (PreNorm, GRU-gated residuals):

    n = LN(x);  a = LN(n + W_o attn(q = W_q n, k, v = W_kv [memory_l, n]))
    x = gate(x, relu(a));  x = gate(x, relu(FF(LN(x))))       FF: d -> 4d -> d, ReLU

    gate(x, y): r = s(W_r y + U_r x), z = s(W_z y + U_z x - b_g), h = tanh(W_g y + U_g (r x)),
                (1 - z) x + z h,  b_g = 2 at init               (Parisotto et al. 2019)

memory_l is n of the previous segment (what the layer's attention read, after its LayerNorm),
zeros before the first. Position enters as a learned relative term: head h adds
q_i . E_h[d] / sqrt(d_head) for a key d steps before the query (d = 0 .. 2 window - 1), E = 0
at init. This is the reference's `shift` of q . pos_emb written as a lookup by distance.

Declared deviations: no compressed memory (the reference computes one but passes none to
attention, so it never reaches the policy; its reconstruction loss trains only the compression).
Acting caches keys and values one token at a time (`step`), where the reference recomputes
the window every step; with causal attention and memory that changes only at a segment's end,
the two agree (tests/test_gated_transformer.py).

Shapes: B envs, T tokens, L layers, W = window, d = dim, H heads, d_h = d / H.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
import torch.nn.functional as F
from torch import Tensor, nn


@dataclass(frozen=True)
class TransformerShape:
    """Sizes of the gated transformer (MILLION's "medium": d 64, 4 heads, 6 layers, window 64)."""

    in_dim: int = 50
    """Width of an input token (Million: 50, a GloVe vector or the padded observation)."""
    dim: int = 64
    heads: int = 4
    layers: int = 6
    window: int = 64
    """Tokens per segment; the memory holds the previous segment, so also the memory length."""
    ff_mult: int = 4


class GruGate(nn.Module):
    """GRU-type gating of a residual: gate(x, y) with x the stream and y the sublayer's output."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.w = nn.Linear(dim, 3 * dim, bias=False)  # W_r, W_z, W_g on y
        self.u_rz = nn.Linear(dim, 2 * dim, bias=False)  # U_r, U_z on x
        self.u_g = nn.Linear(dim, dim, bias=False)
        self.b_g = nn.Parameter(torch.full((dim,), 2.0))  # starts near the identity (z ~ 0.12)

    def forward(self, x: Tensor, y: Tensor) -> Tensor:
        wr, wz, wg = self.w(y).chunk(3, dim=-1)
        ur, uz = self.u_rz(x).chunk(2, dim=-1)
        r = torch.sigmoid(wr + ur)
        z = torch.sigmoid(wz + uz - self.b_g)
        h = torch.tanh(wg + self.u_g(r * x))
        return (1 - z) * x + z * h


class GatedLayer(nn.Module):
    """One layer: memory attention and a feed-forward block, each PreNorm and GRU-gated."""

    def __init__(self, shape: TransformerShape) -> None:
        super().__init__()
        d, self.heads = shape.dim, shape.heads
        if d % shape.heads:
            raise ValueError(f"dim {d} is not divisible by heads {shape.heads}")
        self.norm_attn = nn.LayerNorm(d)
        self.to_q = nn.Linear(d, d, bias=False)
        self.to_kv = nn.Linear(d, 2 * d, bias=False)
        self.to_out = nn.Linear(d, d)
        self.norm_out = nn.LayerNorm(d)
        self.rel = nn.Parameter(torch.zeros(shape.heads, 2 * shape.window, d // shape.heads))
        self.gate_attn = GruGate(d)
        self.norm_ff = nn.LayerNorm(d)
        self.ff = nn.Sequential(nn.Linear(d, shape.ff_mult * d), nn.ReLU(),
                                nn.Linear(shape.ff_mult * d, d))
        self.gate_ff = GruGate(d)

    def split(self, t: Tensor) -> Tensor:
        """(B, T, d) -> (B, H, T, d_h)."""
        B, T, d = t.shape
        return t.view(B, T, self.heads, d // self.heads).transpose(1, 2)

    def keys_values(self, n: Tensor) -> tuple[Tensor, Tensor]:
        """Normalised inputs (B, T, d) -> keys and values (B, H, T, d_h) each."""
        k, v = self.to_kv(n).chunk(2, dim=-1)
        return self.split(k), self.split(v)

    def attend(self, x: Tensor, n: Tensor, k: Tensor, v: Tensor, distance: Tensor) -> Tensor:
        """The layer's output for the stream x (B, T, d) with normalised inputs n (B, T, d),
        over keys and values (B, H, K, d_h) that lie distance (B or 1, T, K) steps before each
        query; a negative distance is masked (a later token, or a slot not written yet)."""
        q = self.split(self.to_q(n))
        scale = q.shape[-1] ** -0.5
        dots = q @ k.transpose(-1, -2)  # (B, H, T, K)
        # The relative term for every distance, then picked per key: (B, H, T, 2W) -> (B, H, T, K).
        rel = torch.einsum("bhtd,hrd->bhtr", q, self.rel)
        index = distance.clamp(0, self.rel.shape[1] - 1).unsqueeze(1)
        dots = (dots + rel.gather(-1, index.expand(q.shape[0], self.heads, -1, -1))) * scale
        dots = dots.masked_fill((distance < 0).unsqueeze(1), float("-inf"))
        out = (dots.softmax(-1) @ v).transpose(1, 2).reshape(x.shape)
        x = self.gate_attn(x, F.relu(self.norm_out(n + self.to_out(out))))
        return self.gate_ff(x, F.relu(self.ff(self.norm_ff(x))))


@dataclass
class ActingState:
    """What `GatedTransformer.step` keeps per env between tokens (B rows in every field).

    memory, window: (L, B, W, d) each layer's normalised inputs of the previous segment and of
    the current one so far (the training windows start from `memory`); k, v: (L, B, H, 2W, d_h)
    their keys and values under the acting weights, the memory's W slots then the segment's;
    length: (B,) tokens of the current segment written. `step` updates a state in place."""

    memory: Tensor
    window: Tensor
    k: Tensor
    v: Tensor
    length: Tensor

    @staticmethod
    def cat(states: list[ActingState]) -> ActingState:
        """The states of several groups of envs as one, in order (a copy)."""
        return ActingState(*(torch.cat([getattr(st, f.name) for st in states],
                                       dim=0 if f.name == "length" else 1)
                             for f in fields(ActingState)))

    def rows(self, index: Tensor) -> ActingState:
        """The state of the envs `index` (a row index or mask over B; a copy)."""
        return ActingState(*(getattr(self, f.name)[:, index] if f.name != "length"
                             else self.length[index] for f in fields(self)))

    def put(self, index: Tensor, part: ActingState) -> ActingState:
        """This state with the envs `index` (a row index over B) replaced by `part`'s rows."""
        out = []
        for f in fields(self):
            whole = getattr(self, f.name).clone()
            if f.name == "length":
                whole[index] = part.length
            else:
                whole[:, index] = getattr(part, f.name)
            out.append(whole)
        return ActingState(*out)


class GatedTransformer(nn.Module):
    """Input LayerNorm and projection, then L gated layers with segment memory."""

    def __init__(self, shape: TransformerShape) -> None:
        super().__init__()
        self.shape = shape
        self.norm_in = nn.LayerNorm(shape.in_dim)
        self.embed = nn.Linear(shape.in_dim, shape.dim)
        self.layers = nn.ModuleList(GatedLayer(shape) for _ in range(shape.layers))

    def empty_memory(self, B: int) -> Tensor:
        """Memory before the first segment: zeros (L, B, W, d), as the reference starts."""
        s = self.shape
        return self.embed.weight.new_zeros(s.layers, B, s.window, s.dim)

    def forward(self, tokens: Tensor, memory: Tensor) -> tuple[Tensor, Tensor]:
        """A segment (or its first T <= W tokens) at once, for training and as the reference.

        tokens (B, T, in_dim), memory (L, B, W, d) -> outputs (B, T, d) and the normalised
        layer inputs (L, B, T, d): the next segment's memory when T = W."""
        s = self.shape
        T = tokens.shape[1]
        if T > s.window:
            raise ValueError(f"{T} tokens exceed the window of {s.window}")
        i = torch.arange(T, device=tokens.device)
        j = torch.arange(s.window + T, device=tokens.device)
        distance = (i[:, None] + s.window - j[None, :]).unsqueeze(0)  # (1, T, W + T)
        x = self.embed(self.norm_in(tokens))
        inputs = []
        for layer, mem in zip(self.layers, memory):
            n = layer.norm_attn(x)
            inputs.append(n)
            k, v = layer.keys_values(torch.cat([mem, n], dim=1))
            x = layer.attend(x, n, k, v, distance)
        return x, torch.stack(inputs)

    def initial_state(self, B: int) -> ActingState:
        """Acting state of B new meta-episodes: zero memory, an empty segment."""
        s = self.shape
        memory = self.empty_memory(B)
        kv = memory.new_zeros(s.layers, B, s.heads, 2 * s.window, s.dim // s.heads)
        return ActingState(memory, memory.clone(), kv, kv.clone(),
                           torch.zeros(B, dtype=torch.long, device=memory.device))

    @torch.no_grad()
    def step(self, token: Tensor, state: ActingState) -> tuple[Tensor, ActingState]:
        """One token per env: token (B, in_dim) -> output (B, d) and the state after it.

        Writes the token's normalised inputs, keys and values into each env's segment at its
        own length (envs may be at different positions); a full segment becomes the memory.
        The state is updated in place (acting copies nothing per token) and returned."""
        s = self.shape
        W = s.window
        B = token.shape[0]
        rows = torch.arange(B, device=token.device)
        pos = state.length
        # Keys: the memory's W slots, then the segment's W slots; distance from this token.
        j = torch.arange(2 * W, device=token.device)
        distance = (pos[:, None] + W - j[None, :]).unsqueeze(1)  # (B, 1, 2W)
        x = self.embed(self.norm_in(token)).unsqueeze(1)  # (B, 1, d)
        for li, layer in enumerate(self.layers):
            n = layer.norm_attn(x)
            k, v = layer.keys_values(n)
            state.window[li, rows, pos] = n[:, 0]
            state.k[li, rows, :, W + pos] = k[:, :, 0]
            state.v[li, rows, :, W + pos] = v[:, :, 0]
            x = layer.attend(x, n, state.k[li], state.v[li], distance)
        state.length = pos + 1
        full = state.length == W  # a finished segment is the next one's memory
        if bool(full.any()):
            state.memory[:, full] = state.window[:, full]
            state.k[:, full, :, :W] = state.k[:, full, :, W:]
            state.v[:, full, :, :W] = state.v[:, full, :, W:]
            state.length = torch.where(full, 0, state.length)
        return x[:, 0], state
