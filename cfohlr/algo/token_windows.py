"""One iteration's token streams for Million's V-MPO (issue 35): what each env read, acted and
received, cut into the transformer's segments with the memory each segment started from.

A stream starts at a meta-episode's start (the transformer's first segment), so window k of an
env is its tokens k W .. (k + 1) W - 1, and the memory snapshot is the acting state's memory at
its first token: the learner recomputes exactly what the actor computed, under new weights.
Words carry no action and no reward; the last window is padded (`real` False).

Shapes: N windows, W tokens, L layers, d transformer dim, A action dims.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import torch
from torch import Tensor

from cfohlr.models.gated_transformer import ActingState


@dataclass
class Windows:
    """The windows of one iteration, every field with N rows (memory: L, N, W, d)."""

    tokens: Tensor
    """(N, W, in_dim)."""
    memory: Tensor
    """(L, N, W, d): the layer inputs of the segment before each window (zeros for the first)."""
    acted: Tensor
    """(N, W) bool: an observation token the agent acted after."""
    action: Tensor
    """(N, W, A) the action sent (before clipping); zeros where not acted."""
    mean: Tensor
    std: Tensor
    """(N, W, A) the acting policy's mean and std."""
    reward: Tensor
    """(N, W) the reward after the token's action (summed over action repeats); 0 for words."""
    done: Tensor
    """(N, W) bool: the stream's last token (its meta-episode ended)."""
    real: Tensor
    """(N, W) bool: False on the last window's padding."""
    task: Tensor
    """(N,) long: the task index (PopArt's head) of the env the window comes from."""

    def __len__(self) -> int:
        return self.tokens.shape[0]

    def to(self, device: torch.device | str) -> Windows:
        return Windows(*(getattr(self, f.name).to(device) for f in fields(self)))

    def rows(self, index: Tensor) -> Windows:
        return Windows(*(getattr(self, f.name)[:, index] if f.name == "memory"
                         else getattr(self, f.name)[index] for f in fields(self)))


@dataclass
class _Stream:
    tokens: list[Tensor] = field(default_factory=list)
    memories: list[Tensor] = field(default_factory=list)
    acted: list[bool] = field(default_factory=list)
    action: list[Tensor] = field(default_factory=list)
    mean: list[Tensor] = field(default_factory=list)
    std: list[Tensor] = field(default_factory=list)
    reward: list[float] = field(default_factory=list)


class TokenRecorder:
    """Collects the streams of B envs as the acting loop reads tokens, acts and steps."""

    def __init__(self, B: int, act_dim: int, window: int, task: Tensor) -> None:
        self.act_dim, self.window = act_dim, window
        self.task = task.long()
        self.streams = [_Stream() for _ in range(B)]

    def read(self, rows: Tensor, tokens: Tensor, state: ActingState) -> None:
        """Envs `rows` (R,) read tokens (R, in_dim) from `state` (the state before the token,
        R rows): a token at a segment's start snapshots the state's memory."""
        for i, b in enumerate(rows.tolist()):
            s = self.streams[b]
            if len(s.tokens) % self.window == 0:
                s.memories.append(state.memory[:, i].clone())
            s.tokens.append(tokens[i].clone())
            s.acted.append(False)
            s.reward.append(0.0)
            zero = torch.zeros(self.act_dim)
            s.action.append(zero)
            s.mean.append(zero)
            s.std.append(zero + 1.0)

    def acted(self, action: Tensor, mean: Tensor, std: Tensor) -> None:
        """Every env acted after its newest token: (B, A) each."""
        for b, s in enumerate(self.streams):
            s.acted[-1] = True
            s.action[-1], s.mean[-1], s.std[-1] = action[b].clone(), mean[b].clone(), std[b].clone()

    def rewarded(self, reward: Tensor) -> None:
        """The rewards (B,) of the actions just taken."""
        for b, s in enumerate(self.streams):
            s.reward[-1] = float(reward[b])

    def windows(self) -> Windows:
        """Every stream cut into windows of W (the last one padded)."""
        W, out = self.window, {f.name: [] for f in fields(Windows)}
        for b, s in enumerate(self.streams):
            n = len(s.tokens)
            k = -(-n // W)
            pad = k * W - n

            out["tokens"].append(_padded(s.tokens, pad).view(k, W, -1))
            out["memory"].append(torch.stack(s.memories, dim=1))  # (L, k, W, d)
            out["acted"].append(_padded([torch.tensor(a) for a in s.acted], pad).view(k, W))
            for name in ("action", "mean"):
                out[name].append(_padded(getattr(s, name), pad).view(k, W, -1))
            out["std"].append(_padded(s.std, pad, 1.0).view(k, W, -1))
            out["reward"].append(_padded([torch.tensor(r) for r in s.reward], pad).view(k, W))
            done = torch.zeros(k * W, dtype=torch.bool)
            done[n - 1] = True
            out["done"].append(done.view(k, W))
            out["real"].append((torch.arange(k * W) < n).view(k, W))
            out["task"].append(self.task[b].repeat(k))
        return Windows(**{name: torch.cat(v, dim=1 if name == "memory" else 0)
                          for name, v in out.items()})


def _padded(xs: list[Tensor], pad: int, fill: float = 0.0) -> Tensor:
    """The rows xs stacked, then `pad` rows of `fill`."""
    t = torch.stack(xs)
    return torch.cat([t, torch.full((pad, *t.shape[1:]), fill, dtype=t.dtype)])


def window_returns(reward: Tensor, done: Tensor, bootstrap: Tensor, gamma: float) -> Tensor:
    """n-step discounted returns within each window, as the reference computes them
    (rlpyt discount_return over a window, bootstrapped with the value at its last token):
    R_t = r_t + gamma (1 - done_t) R_{t+1} for t < W - 1, R_{W-1} = bootstrap unless done.
    reward, done (N, W); bootstrap (N,) the value at the last token -> (N, W)."""
    W = reward.shape[1]
    ret = torch.empty_like(reward)
    ret[:, -1] = torch.where(done[:, -1], reward[:, -1], bootstrap)
    for t in range(W - 2, -1, -1):
        ret[:, t] = reward[:, t] + gamma * (~done[:, t]).to(reward) * ret[:, t + 1]
    return ret
