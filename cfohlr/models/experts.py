"""Coarse policy: K skill experts over a shared state embedding and the instruction gate
(paper eq. 4-5):

    alpha = softmax(W z_instr)                 (N, K)   eq. 4
    O_MoE = sum_j alpha_j expert_j(s)          (N, moe_dim)   eq. 5

Shapes: K = n_experts, D = instruction-embedding width, N rows (envs or minibatch samples).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class StackedLinear(nn.Module):
    """K independent Linear layers applied in one batched matmul.

    weight (K, in, out), bias (K, 1, out), each slice initialised like nn.Linear's default
    (U(-1/sqrt(in), 1/sqrt(in)) for weight and bias).
    """

    def __init__(self, n: int, in_dim: int, out_dim: int) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(in_dim)
        self.weight = nn.Parameter(torch.empty(n, in_dim, out_dim).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(n, 1, out_dim).uniform_(-bound, bound))

    def forward(self, x: Tensor) -> Tensor:
        """x (K, N, in) or (N, in) shared by all K -> (K, N, out)."""
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.weight.shape[0], -1, -1)
        return torch.baddbmm(self.bias, x, self.weight)


class SkillExperts(nn.Module):
    """K expert MLPs over a shared state embedding.

    Embedding: tanh(Linear(obs_dim, hidden[0])), shared by the experts. Expert j: an MLP with
    hidden sizes hidden[1:] and output moe_dim, tanh after every layer (the output is a bounded
    feature that the fine head maps to the action mean).
    """

    def __init__(self, obs_dim: int, hidden: Sequence[int], out_dim: int, n_experts: int) -> None:
        super().__init__()
        if n_experts < 1:
            raise ValueError(f"n_experts must be >= 1, got {n_experts}")
        if not hidden:
            raise ValueError("expert_hidden must have at least one layer (the state embedding)")
        self.n_experts = n_experts
        self.out_dim = out_dim
        self.state_embed = nn.Linear(obs_dim, hidden[0])
        widths = [*hidden, out_dim]
        self.layers = nn.ModuleList(StackedLinear(n_experts, a, b)
                                    for a, b in itertools.pairwise(widths))

    def forward(self, obs: Tensor) -> Tensor:
        """obs (N, obs_dim) normalised -> expert outputs (K, N, moe_dim)."""
        e = self.state_embed
        x = torch.tanh(F.linear(obs, e.weight, e.bias)).expand(self.n_experts, -1, -1)
        # Functional calls: on the acting path module-call overhead rivals these small matmuls.
        for layer in self.layers:
            x = torch.tanh(torch.baddbmm(layer.bias, x, layer.weight))
        return x


class InstructionGate(nn.Module):
    """alpha = softmax(s W z_instr) (eq. 4 is s = 1): W is a bias-free Linear over the sentence
    embedding, so the gate is a function of the instruction alone. logit_scale s is the gate's
    temperature (model.gate_logit_scale)."""

    def __init__(self, instr_dim: int, n_experts: int, logit_scale: float = 1.0) -> None:
        super().__init__()
        self.proj = nn.Linear(instr_dim, n_experts, bias=False)
        self.logit_scale = logit_scale

    def forward(self, instr: Tensor) -> Tensor:
        """instr (N, D) -> alpha (N, K), rows sum to 1."""
        logits = F.linear(instr, self.proj.weight)
        if self.logit_scale != 1.0:
            logits = logits * self.logit_scale
        return torch.softmax(logits, dim=-1)


def mixture_of_experts(alpha: Tensor, outputs: Tensor) -> Tensor:
    """O_MoE = sum_j alpha_j expert_j (eq. 5): alpha (N, K), outputs (K, N, M) -> (N, M)."""
    return torch.bmm(alpha.unsqueeze(1), outputs.transpose(0, 1)).squeeze(1)
