"""Million in the acting loop (cfohlr/models/million_policy.py, cfohlr/rollout.py): the
instruction phase steps no env, a failed rollout is followed by the instruction again and a
successful one is not, action repeat sends each action twice and counts env steps, and the
recorded windows replay what the actor computed (baselines.md section 3, "Instruction phase")."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cfohlr.algo.token_windows import TokenRecorder
from cfohlr.models.gated_transformer import TransformerShape
from cfohlr.models.million import MillionAgent
from cfohlr.models.million_policy import MillionActor, MillionPolicy
from cfohlr.rollout import run_batch, run_meta_episodes
from cfohlr.tasks import OBS_DIM, Sampler, load_benchmark_by_name
from cfohlr.tasks.million_language import instruction_tokens, word_vector
from cfohlr.tasks.sampler import StepResult

SHAPE = TransformerShape(in_dim=50, dim=16, heads=2, layers=2, window=8)


@pytest.fixture(scope="module")
def smoke():
    return load_benchmark_by_name("smoke")


def agent() -> MillionAgent:
    torch.manual_seed(0)
    return MillionAgent(OBS_DIM, 4, n_tasks=1, shape=SHAPE).eval()


def test_goal_pos_reads_the_goal_and_a_hidden_goal_is_not_read() -> None:
    """Baselines.md: "reach to goal_pos" with goal (0.1, 0.8, 0.2) reads [G(reach), G(to),
    (0.1, 0.8, 0.2, 0, ...)]; with the goal hidden, only the two words."""
    tokens = instruction_tokens("reach to goal_pos", np.array([0.1, 0.8, 0.2]))
    assert tokens.shape == (3, 50)
    assert np.array_equal(tokens[0], word_vector("reach"))
    assert np.array_equal(tokens[1], word_vector("to"))
    assert np.allclose(tokens[2, :3], [0.1, 0.8, 0.2]) and not tokens[2, 3:].any()
    assert instruction_tokens("reach to goal_pos", None).shape == (2, 50)


def step_result(success: list[float], B: int = 2) -> StepResult:
    z = np.zeros((B, OBS_DIM), np.float32)
    return StepResult(z, z + 1, np.zeros(B, np.float32), np.array(success, np.float32),
                      np.ones(B, bool), np.zeros(B, bool), 0)


def test_a_failed_rollout_reads_the_instruction_again_and_a_success_does_not(smoke) -> None:
    tasks = smoke.tasks("train")[:2]
    rec = TokenRecorder(2, 4, SHAPE.window, torch.zeros(2, dtype=torch.long))
    actor = MillionActor(agent(), tasks, horizon=2, n_roll=2, goals=None, action_repeat=2,
                         recorder=rec)
    feat, state = actor.prior(2, obs=torch.zeros(2, OBS_DIM))
    n_words = [len(s.tokens) - 1 for s in rec.streams]  # the words, then one observation
    assert n_words[0] == n_words[1] > 0
    actor.act(torch.zeros(2, OBS_DIM), feat, None)
    # One agent step per rollout (horizon 2, repeat 2): env 0 succeeded, env 1 did not.
    feat, state = actor.encoder_step(torch.zeros(2, OBS_DIM), torch.zeros(2, 4),
                                     torch.zeros(2, 1), state, step=step_result([1.0, 0.0]))
    after = [len(s.tokens) for s in rec.streams]
    assert after[0] == n_words[0] + 2  # its observation token only
    assert after[1] > n_words[1] + 2  # words again, then the observation
    assert int(state.length[0]) != int(state.length[1])  # at different positions now
    actor.act(torch.zeros(2, OBS_DIM), feat, None)
    _, _ = actor.encoder_step(torch.zeros(2, OBS_DIM), torch.zeros(2, 4), torch.zeros(2, 1),
                              state, step=step_result([0.0, 0.0]))
    assert [len(s.tokens) for s in rec.streams] == after  # the meta-episode is over


def test_the_loop_repeats_each_action_and_the_instruction_steps_no_env(smoke) -> None:
    tasks = smoke.tasks("train")[:2]
    rec = TokenRecorder(2, 4, SHAPE.window, torch.zeros(2, dtype=torch.long))
    actor = MillionActor(agent(), tasks, horizon=6, n_roll=2, goals=None, action_repeat=2,
                         recorder=rec)
    with Sampler(2, 0, horizon=6, n_roll=2, seed=0) as sampler:
        steps = []
        res = run_batch(actor, sampler, tasks, None, record_feats=True,
                        on_step=lambda r, s: steps.append(s.t))
    assert res.stats.steps == 12  # env steps: 2 rollouts x 6, each action sent twice
    assert steps == list(range(6))  # agent steps
    assert res.feats.shape[0] == 7
    acted = [sum(s.acted) for s in rec.streams]
    assert acted == [6, 6]
    # The learner's recompute equals what the actor read (words, re-read words, observations).
    w = rec.windows()
    with torch.no_grad():
        out, mean, _ = actor.agent.evaluate_windows(w.tokens, w.memory)
    assert int(w.acted.sum()) == 12
    assert torch.allclose(mean[w.acted], w.mean[w.acted], atol=1e-5)


def test_evaluation_runs_a_million_policy_with_the_goal_given(smoke) -> None:
    policy = MillionPolicy(agent(), goal_in_instruction=True, action_repeat=2)
    tasks = smoke.tasks("test")[:3]
    with Sampler(2, 0, horizon=4, n_roll=2, seed=0) as sampler:
        seen: list[int] = []
        res = run_meta_episodes(policy, tasks, sampler, None, record_latents=True,
                                progress=seen.append)
    assert res.success.shape == (3, 2) and res.feats.shape == (3, 5, SHAPE.dim)
    assert sum(seen) == 3 * 2 * 4  # env steps of the caller's tasks
