"""The acting loop (cfohlr.rollout): per-rollout success on scripted policies, batching and
padding, the trainer's step semantics, latents, task selection errors."""

import dataclasses

import numpy as np
import pytest
import torch

from cfohlr.config import preset
from cfohlr.models.factory import build_modules
from cfohlr.rollout import ScriptedPolicy, expert_policy, run_batch, run_meta_episodes
from cfohlr.tasks import (
    Sampler,
    TaskSelectionError,
    find_task,
    load_benchmark,
    load_benchmark_by_name,
    open_sampler,
    select_tasks,
)

# Meta-World's experts warn about their own gains at every step.
pytestmark = pytest.mark.filterwarnings("ignore:Constant.s. may be too high")


@pytest.fixture(scope="module")
def reach():
    return load_benchmark_by_name("smoke", ml1_class="reach-v3")


def zero_policy(obs):
    return np.zeros(4)


def test_expert_succeeds_and_zero_action_fails_in_every_rollout(reach):
    tasks = select_tasks(reach, "train")
    # The scripted experts read the goal from the observation: goal-observable envs.
    with Sampler(len(tasks), 0, horizon=80, n_roll=2, goal_observable=True) as sampler:
        expert = run_meta_episodes(ScriptedPolicy(expert_policy("reach-v3")), tasks, sampler)
        zero = run_meta_episodes(ScriptedPolicy(zero_policy), tasks, sampler)
    assert expert.success.shape == (len(tasks), 2)
    assert expert.success.tolist() == [[1.0, 1.0]] * len(tasks)
    assert zero.success.tolist() == [[0.0, 0.0]] * len(tasks)
    assert np.all(expert.max_success == 1.0)
    assert np.all(expert.returns > zero.returns)
    assert expert.env_steps == len(tasks) * 2 * 80


def test_success_is_counted_per_rollout(reach):
    """Zero actions in rollout 1, the expert in rollout 2: success (0, 1), max 1."""
    H = 80
    tasks = select_tasks(reach, "train", goals=2)
    expert = expert_policy("reach-v3")
    steps = {"t": 0}

    def switching(obs_batch):
        t = steps["t"]
        steps["t"] += 1
        if t < H:
            return np.zeros((len(obs_batch), 4))
        return np.stack([expert(o) for o in obs_batch])

    with Sampler(2, 0, horizon=H, n_roll=2, goal_observable=True) as sampler:
        res = run_meta_episodes(ScriptedPolicy(switching, batched=True), tasks, sampler)
    assert res.success.tolist() == [[0.0, 1.0], [0.0, 1.0]]
    assert res.max_success.tolist() == [1.0, 1.0]


def test_batches_are_padded_and_results_keep_task_order(reach):
    tasks = select_tasks(reach, "train")[:3]
    expert = ScriptedPolicy(expert_policy("reach-v3"))
    with Sampler(2, 0, horizon=30, n_roll=1, goal_observable=True) as sampler:
        batched = run_meta_episodes(expert, tasks, sampler)
    assert batched.env_steps == 2 * 2 * 30  # two batches of 2 envs, the last one padded
    for i, task in enumerate(tasks):
        with Sampler(1, 0, horizon=30, n_roll=1, goal_observable=True) as sampler:
            alone = run_meta_episodes(expert, [task], sampler)
        np.testing.assert_allclose(batched.returns[i], alone.returns[0])


def _agent(variant="no_c2f"):
    cfg = dataclasses.replace(preset("smoke"), variant=variant)
    torch.manual_seed(0)
    agent, obs_rms, _ = build_modules(cfg, 39, 4, 8 if cfg.use_language else 0, 2)
    return cfg, agent, obs_rms


def test_run_batch_follows_the_trainer_step_semantics(reach):
    """The hook sees clipped env actions; the recorded beliefs equal the encoder run over the
    whole meta-episode (memory across the rollout boundary), and the gate variant gets instr."""
    _, agent, obs_rms = _agent("cfohlr")
    tasks = list(select_tasks(reach, "train"))
    instr = torch.randn(len(tasks), 8)
    seen = []

    def hook(res, step):
        assert torch.equal(step.env_action, step.action.clamp(-1, 1))
        assert torch.allclose(step.policy_obs, obs_rms.normalize(step.obs))
        seen.append((torch.from_numpy(res.next_obs), step.env_action.clone(),
                     torch.from_numpy(res.reward).unsqueeze(-1), res.rollout_done.copy()))

    with Sampler(len(tasks), 0, horizon=10, n_roll=2) as sampler:
        out = run_batch(agent, sampler, tasks, instr, obs_rms, deterministic=True,
                        record_feats=True, on_step=hook)
    assert len(seen) == 20
    assert [bool(s[3][0]) for s in seen].count(True) == 2
    next_obs, actions, rewards = (torch.stack([s[i] for s in seen]) for i in range(3))
    with torch.no_grad():
        feats, _ = agent.encode_sequence(next_obs, actions, rewards)
    assert out.feats.shape == (21, len(tasks), agent.latent_feat_dim)
    torch.testing.assert_close(out.feats, feats, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(out.final_feat, feats[-1], atol=1e-5, rtol=1e-4)


def test_latents_are_the_posterior_mean_features(reach):
    _, agent, obs_rms = _agent()
    tasks = select_tasks(reach, "train", goals=3)
    with Sampler(3, 0, horizon=5, n_roll=2) as sampler:
        res = run_meta_episodes(agent, tasks, sampler, None, obs_rms, record_latents=True)
    assert res.feats.shape == (3, 11, agent.latent_feat_dim)
    assert res.latents.shape == (3, 11, agent.latent_dim)
    np.testing.assert_array_equal(res.latents, res.feats[..., : agent.latent_dim])
    # Row 0 is the prior belief: the same for every task.
    np.testing.assert_allclose(res.latents[:, 0], res.latents[:1, 0].repeat(3, 0))


def test_stochastic_runs_repeat_for_a_seed_and_leave_the_callers_rng(reach):
    _, agent, obs_rms = _agent()
    tasks = select_tasks(reach, "train", goals=2)
    torch.manual_seed(123)
    state = torch.get_rng_state()
    with Sampler(2, 0, horizon=10, n_roll=1) as sampler:
        a = run_meta_episodes(agent, tasks, sampler, None, obs_rms, deterministic=False, seed=1)
        b = run_meta_episodes(agent, tasks, sampler, None, obs_rms, deterministic=False, seed=1)
        c = run_meta_episodes(agent, tasks, sampler, None, obs_rms, deterministic=False, seed=2)
    assert torch.equal(torch.get_rng_state(), state)
    np.testing.assert_array_equal(a.returns, b.returns)
    assert not np.array_equal(a.returns, c.returns)


def test_task_selection_errors_name_the_valid_choices(reach):
    with pytest.raises(TaskSelectionError, match="valid: reach-v3"):
        select_tasks(reach, "test", ["push-v3"])
    with pytest.raises(TaskSelectionError, match="unknown split"):
        select_tasks(reach, "validation")
    with pytest.raises(TaskSelectionError, match="goals must be"):
        select_tasks(reach, "train", goals=0)
    with pytest.raises(TaskSelectionError, match="both splits"):
        find_task(reach, "reach-v3/1")
    assert find_task(reach, "test:reach-v3/1").split == "test"
    assert find_task(reach, "reach-v3/1", split="train").instance == 1
    with pytest.raises(TaskSelectionError, match="instances 0..3"):
        find_task(reach, "train:reach-v3/9")
    with pytest.raises(TaskSelectionError, match="CLASS/INSTANCE"):
        find_task(reach, "reach-v3/x")
    with pytest.raises(TaskSelectionError, match="unknown task"):
        find_task(reach, "train:no-such-task-v3/0")
    with pytest.raises(TaskSelectionError, match="no tasks"), Sampler(1, 0, 5, 1) as sampler:
        run_meta_episodes(ScriptedPolicy(zero_policy), [], sampler)


def test_open_sampler_balances_batches():
    cfg = preset("smoke")
    with open_sampler(cfg, 5, n_envs=4, n_workers=0, horizon=7) as s:
        assert (s.n_envs, s.horizon, s.n_roll) == (3, 7, cfg.env.n_roll)  # 3 + 2, not 4 + 1
    with open_sampler(cfg, 1) as s:
        assert s.n_envs == 1 and s.n_workers == 0 and not s.goal_observable


def test_open_sampler_observes_as_the_checkpoint_was_trained():
    from cfohlr.experimental import oracle as oracle_lever

    base = preset("smoke")
    oracle = dataclasses.replace(base, experimental=dataclasses.replace(
        base.experimental, oracle=oracle_lever.Settings(goal_observable=True)))
    with open_sampler(oracle, 2, n_workers=0, horizon=7) as s:
        s.set_tasks(load_benchmark(oracle.env).train_tasks[:2])
        assert np.all(np.abs(s.reset()[:, -3:]).sum(1) > 0)  # the goal is in the observation
