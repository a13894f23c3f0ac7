"""Million's agent and its token windows (cfohlr/models/million.py, cfohlr/algo/token_windows.py):
the token layout, returns within a window by hand, and windows that let the learner recompute
exactly what the actor computed; one V-MPO update on them."""

from __future__ import annotations

import torch

from cfohlr.algo.token_windows import TokenRecorder, window_returns
from cfohlr.algo.vmpo import Multipliers, vmpo_update
from cfohlr.models.gated_transformer import TransformerShape
from cfohlr.models.million import MillionAgent

SHAPE = TransformerShape(in_dim=10, dim=8, heads=2, layers=2, window=4)


def test_an_observation_token_is_obs_phase_time_success_then_noise() -> None:
    agent = MillionAgent(obs_dim=5, act_dim=2, n_tasks=3, shape=SHAPE)
    obs = torch.arange(10.0).view(2, 5)
    tok = agent.observation_token(obs, torch.tensor([0.25, 0.5]), torch.tensor([0.0, 1.0]),
                                  generator=torch.Generator().manual_seed(0))
    assert tok.shape == (2, 10)
    assert torch.equal(tok[:, :5], obs)
    assert tok[:, 5:8].tolist() == [[0.0, 0.25, 0.0], [0.0, 0.5, 1.0]]
    assert bool(((tok[:, 8:] >= -1) & (tok[:, 8:] <= 1)).all())


def test_window_returns_by_hand() -> None:
    """gamma 0.5, rewards (1, 0, 2), bootstrap 5: R = (2.25, 2.5, 5); a stream ending at t = 1:
    R = (1, 0, -) and nothing is bootstrapped."""
    reward = torch.tensor([[1.0, 0.0, 2.0], [1.0, 0.0, 0.0]])
    done = torch.tensor([[False, False, False], [False, True, False]])
    ret = window_returns(reward, done, torch.tensor([5.0, 5.0]), 0.5)
    assert ret[0].tolist() == [2.25, 2.5, 5.0]
    assert ret[1, :2].tolist() == [1.0, 0.0]


def collect(agent: MillionAgent, n_obs: list[int]) -> tuple[TokenRecorder, list[list]]:
    """Env b reads one word, then n_obs[b] observation tokens (acting after each; envs that are
    done read no more). Returns the recorder and each env's acting outputs."""
    B = len(n_obs)
    torch.manual_seed(1)
    rec = TokenRecorder(B, agent.act_dim, SHAPE.window, torch.tensor([0, 2]))
    state = agent.initial_state(B)
    rows = torch.arange(B)
    word = torch.randn(B, SHAPE.in_dim)
    rec.read(rows, word, state)
    out, state = agent.read(word, state)
    outs: list[list] = [[o] for o in out]
    for t in range(max(n_obs)):
        live = torch.tensor([t < n for n in n_obs])
        token = agent.observation_token(torch.randn(B, agent.obs_dim), torch.full((B,), 0.1 * t),
                                        torch.zeros(B))
        sub = state.rows(live)
        rec.read(rows[live], token[live], sub)
        out, sub = agent.read(token[live], sub)
        for i, b in enumerate(rows[live].tolist()):
            outs[b].append(out[i])
            s = rec.streams[b]
            action, _, mean, std = agent.act(out[i:i + 1])
            s.acted[-1] = True
            s.action[-1], s.mean[-1], s.std[-1] = action[0], mean[0], std[0]
            s.reward[-1] = float(t)
        state = type(state).cat([state.rows(torch.tensor([b])) if not live[b] else
                                 sub.rows(torch.tensor([int(live[:b].sum())])) for b in range(B)])
    return rec, outs


def test_the_learner_recomputes_what_the_actor_computed() -> None:
    agent = MillionAgent(obs_dim=4, act_dim=2, n_tasks=3, shape=SHAPE).eval()
    rec, outs = collect(agent, [5, 2])  # 6 tokens (2 windows) and 3 tokens (1 window)
    w = rec.windows()
    assert len(w) == 3 and w.task.tolist() == [0, 0, 2]
    assert w.real.sum(1).tolist() == [4, 2, 3]
    assert w.acted.tolist()[0] == [False, True, True, True] and w.done[1, 1] and w.done[2, 2]
    assert torch.count_nonzero(w.memory[:, 0]) == 0 and torch.count_nonzero(w.memory[:, 1]) > 0
    with torch.no_grad():
        out, _, _ = agent.evaluate_windows(w.tokens, w.memory)
    acted = torch.cat([out[0], out[1, :2]]), out[2, :3]
    for b in range(2):
        assert torch.allclose(acted[b], torch.stack(outs[b]), atol=1e-5)


def test_one_update_moves_the_policy_and_keeps_the_multipliers_positive() -> None:
    agent = MillionAgent(obs_dim=4, act_dim=2, n_tasks=3, shape=SHAPE)
    rec, _ = collect(agent, [9, 7])
    multipliers = Multipliers()
    before = [p.clone() for p in agent.pi_head.parameters()]
    opt = torch.optim.Adam([*agent.parameters(), *multipliers.parameters()], lr=1e-2)
    stats = vmpo_update(agent, rec.windows(), multipliers, opt, epochs=2, minibatch=2)
    assert set(stats) >= {"policy", "temperature", "alpha", "value", "mu_kl", "sigma_kl", "eta"}
    assert any(not torch.equal(a, b) for a, b in zip(before, agent.pi_head.parameters()))
    assert min(float(p.detach()) for p in multipliers.parameters()) >= 1e-8
    assert bool((agent.value_head.mu[torch.tensor([0, 2])] != 0).all())
    assert float(agent.value_head.mu[1]) == 0.0  # a task absent from the batch keeps its stats
