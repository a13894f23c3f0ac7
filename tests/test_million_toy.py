"""Million's stack end to end on a task without MuJoCo that only the instruction and the memory
can solve (issue 35 item 5; ../shared/baselines.md section 3, check 1): the instruction is one
of two random word vectors; then T steps, each rewarded 1 when sign(a_0) is the sign the word
stands for. The observations say nothing of it, and T + 1 tokens span two segments, so the
late steps read the word through the memory. The optimum is T; a policy that ignores the word
gets T / 2."""

from __future__ import annotations

import pytest
import torch

from cfohlr.algo.token_windows import TokenRecorder
from cfohlr.algo.vmpo import Multipliers, vmpo_update
from cfohlr.models.gated_transformer import TransformerShape
from cfohlr.models.million import MillionAgent

SHAPE = TransformerShape(in_dim=8, dim=32, heads=4, layers=2, window=32)
T = 40  # steps after the word: 41 tokens, two segments of 32 (steps 31.. read it from memory)
B = 32  # episodes per iteration
EPOCHS, EPS_MU, EPS_SIGMA, LR = 4, 0.1, 0.01, 1e-3


def episode_batch(agent: MillionAgent, words: torch.Tensor, read_instruction: bool,
                  gen: torch.Generator) -> tuple[TokenRecorder, float]:
    """B episodes in lock-step; their recorder and the mean return."""
    c = torch.randint(0, 2, (B,), generator=gen)
    sign = 1.0 - 2.0 * c
    rec = TokenRecorder(B, agent.act_dim, SHAPE.window, torch.zeros(B, dtype=torch.long))
    state = agent.initial_state(B)
    rows = torch.arange(B)
    if read_instruction:
        rec.read(rows, words[c], state)
        _, state = agent.read(words[c], state)
    total = torch.zeros(B)
    for t in range(T):
        token = agent.observation_token(torch.zeros(B, agent.obs_dim), torch.full((B,), t / T),
                                        torch.zeros(B), generator=gen)
        rec.read(rows, token, state)
        out, state = agent.read(token, state)
        action, _, mean, std = agent.act(out)
        rec.acted(action, mean, std)
        reward = (torch.sign(action[:, 0]) == sign).float()
        rec.rewarded(reward)
        total += reward
    return rec, float(total.mean())


def train(read_instruction: bool, iterations: int, seed: int = 0) -> list[float]:
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    agent = MillionAgent(obs_dim=1, act_dim=2, n_tasks=1, shape=SHAPE)
    words = torch.randn(2, SHAPE.in_dim, generator=gen)
    multipliers = Multipliers()
    opt = torch.optim.Adam([*agent.parameters(), *multipliers.parameters()], lr=LR)
    returns = []
    for _ in range(iterations):
        rec, ret = episode_batch(agent, words, read_instruction, gen)
        returns.append(ret)
        # Bounds looser than Million's (0.0075, 1e-5): those let the std shrink by ~0.6% an
        # iteration, which needs thousands of iterations to make sign(a_0) near certain.
        vmpo_update(agent, rec.windows(), multipliers, opt, epochs=EPOCHS, minibatch=32,
                    eps_alpha_mu=EPS_MU, eps_alpha_sigma=EPS_SIGMA)
    return returns


@pytest.mark.slow
def test_the_stack_learns_what_only_the_instruction_says_and_not_without_it() -> None:
    """80 iterations each (~2 x 100 s on a free core). Measured on 2026-12-24: with the word
    20.2 -> 39.4 of 40 (last 10 iterations >= 37); without it 17-26, mean 20 at the end."""
    full = train(True, 80)
    blind = train(False, 80)
    print("with the word", [round(r, 1) for r in full[::10]])
    print("without", [round(r, 1) for r in blind[::10]])
    assert sum(full[-10:]) / 10 >= 0.9 * T
    assert abs(sum(blind[-10:]) / 10 - T / 2) < 0.15 * T
