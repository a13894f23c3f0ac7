"""Sampler: rollout boundaries, per-rollout success, determinism, task swaps, worker failures."""

from __future__ import annotations

import os
import signal
import time
import warnings

import numpy as np
import pytest
from metaworld.policies import SawyerReachV3Policy
from metaworld.types import Task

from cfohlr.config import EnvConfig, LaunchConfig
from cfohlr.rollout import ScriptedPolicy, run_meta_episodes
from cfohlr.tasks import (
    MetaEpisodeStats,
    Sampler,
    SamplerError,
    StepResult,
    TaskSpec,
    load_benchmark_by_name,
)


@pytest.fixture(scope="module")
def reach() -> tuple[TaskSpec, ...]:
    return load_benchmark_by_name("smoke", ml1_class="reach-v3", smoke_instances=4).train_tasks


@pytest.fixture(scope="module")
def mix(reach) -> list[TaskSpec]:
    push = load_benchmark_by_name("smoke", ml1_class="push-v3", smoke_instances=2).train_tasks
    return [reach[0], push[0], reach[1], push[1]]


def _actions(n: int, steps: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, (steps, n, 4)).astype(np.float32)


def _trajectory(sampler: Sampler, tasks, actions: np.ndarray) -> list[StepResult]:
    sampler.set_tasks(tasks)
    first = sampler.reset()
    out = [StepResult(first, first, np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), -1)]
    for a in actions:
        out.append(sampler.step(a))
    return out


def _assert_same(a: list[StepResult], b: list[StepResult]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b):
        for name in ("obs", "next_obs", "reward", "success", "rollout_done",
                     "meta_done"):
            np.testing.assert_array_equal(getattr(x, name), getattr(y, name), err_msg=name)
        assert x.rollout_index == y.rollout_index


def test_rollout_boundaries(reach):
    H, n_roll = 5, 3
    with Sampler(2, 0, H, n_roll, seed=0) as s:
        s.set_tasks(reach[:2])
        first = s.reset()
        assert first.shape == (2, s.obs_dim) and first.dtype == np.float32
        acts = _actions(2, H * n_roll)
        results = [s.step(a) for a in acts]
        with pytest.raises(RuntimeError, match="meta-episode is over"):
            s.step(acts[0])
    for t, r in enumerate(results, start=1):
        assert r.rollout_index == (t - 1) // H
        assert r.rollout_done.tolist() == [t % H == 0] * 2
        assert r.meta_done.tolist() == [t == H * n_roll] * 2
        assert r.obs.dtype == r.next_obs.dtype == np.float32 and r.reward.shape == (2,)
        if t % H == 0 and t < H * n_roll:
            # reset on the same task: deterministic, so back at the first observation
            np.testing.assert_array_equal(r.obs, first)
            assert not np.array_equal(r.next_obs, first)
        else:
            np.testing.assert_array_equal(r.obs, r.next_obs)
    # the same actions in each rollout give the same rewards: every rollout starts alike
    with Sampler(2, 0, H, n_roll, seed=0) as s:
        s.set_tasks(reach[:2])
        s.reset()
        same = np.concatenate([acts[:H]] * n_roll)
        rewards = np.stack([s.step(a).reward for a in same]).reshape(n_roll, H, 2)
    np.testing.assert_array_equal(rewards[0], rewards[1])
    np.testing.assert_array_equal(rewards[0], rewards[2])


def test_goal_hidden_by_default_and_observable_on_request(reach):
    with Sampler(2, 0, 10, 1) as hidden, Sampler(2, 0, 10, 1, goal_observable=True) as shown:
        hidden.set_tasks(reach[:2])
        shown.set_tasks(reach[:2])
        assert all(env._partially_observable for env in hidden._block.active)
        assert not any(env._partially_observable for env in shown._block.active)
        h, o = hidden.reset(), shown.reset()
    assert np.all(h[:, -3:] == 0)
    assert np.all(np.abs(o[:, -3:]).sum(1) > 0) and not np.array_equal(o[0, -3:], o[1, -3:])
    np.testing.assert_array_equal(h[:, :-3], o[:, :-3])


def test_expert_reach_succeeds_in_both_rollouts(reach):
    expert = SawyerReachV3Policy()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the expert warns that its gains exceed [-1, 1]
        with Sampler(4, 2, horizon=150, n_roll=2, goal_observable=True) as s:
            stats = run_meta_episodes(ScriptedPolicy(expert.get_action), reach, s)
    assert stats.env_steps == 4 * 300
    np.testing.assert_array_equal(stats.success, np.ones((4, 2)))
    assert stats.returns.shape == (4, 2) and np.all(stats.returns > 0)
    np.testing.assert_allclose(stats.returns[:, 0], stats.returns[:, 1])  # same start, same policy


def test_random_policy_fails_reach(reach):
    rng = np.random.default_rng(0)
    with Sampler(4, 0, horizon=20, n_roll=2) as s:
        stats = run_meta_episodes(ScriptedPolicy(lambda obs: rng.uniform(-1, 1, (len(obs), 4)),
                                                 batched=True), reach, s)
    assert stats.success.shape == (4, 2) and stats.success.max() == 0


def test_meta_episode_stats_per_rollout():
    stats = MetaEpisodeStats(2, 2)
    z = np.zeros(2, bool)

    def res(k, reward, success, done=False):
        return StepResult(np.zeros((2, 39)), np.zeros((2, 39)), np.asarray(reward, np.float32),
                          np.asarray(success, np.float32), z,
                          np.full(2, done), k)

    stats.add(res(0, [1.0, 2.0], [0, 1]))
    stats.add(res(0, [1.0, 2.0], [0, 0]))  # success at any step of the rollout counts
    stats.add(res(1, [0.5, 0.0], [1, 0]))
    stats.add(res(1, [0.5, 0.0], [0, 0], done=True))
    assert stats.done and stats.steps == 4
    np.testing.assert_allclose(stats.returns, [[2.0, 1.0], [4.0, 0.0]])
    np.testing.assert_array_equal(stats.success, [[0, 1], [1, 0]])
    np.testing.assert_array_equal(stats.max_success, [1, 1])
    with pytest.raises(RuntimeError):
        stats.add(res(1, [0, 0], [0, 0]))


def test_same_trajectory_for_same_actions_in_every_layout(mix):
    acts = _actions(len(mix), 10)
    with Sampler(4, 0, 5, 2, seed=1) as s:
        ref = _trajectory(s, mix, acts)
        _assert_same(ref, _trajectory(s, mix, acts))  # envs reused, same trajectory
    with Sampler(4, 2, 5, 2, seed=1) as s:
        _assert_same(ref, _trajectory(s, mix, acts))
    with Sampler(4, 3, 5, 2, seed=7, start_method="fork") as s:
        _assert_same(ref, _trajectory(s, mix, acts))


def test_task_swap_reuses_envs(reach, mix):
    with Sampler(4, 0, 5, 1) as s:
        s.set_tasks(mix)
        assert s._block.n_built == 4
        s.set_tasks([mix[2], mix[3], mix[0], mix[1]])  # same classes per slot, other goals
        s.set_tasks([mix[1], mix[0], mix[3], mix[2]])  # classes move between slots
        assert s._block.n_built == 4
        s.set_tasks(list(reach))  # 4 reach envs needed, 2 built: two more
        assert s._block.n_built == 6
        s.set_tasks(mix)  # the idle push envs come back
        assert s._block.n_built == 6
        s._block.max_idle = 1
        s.set_tasks(list(reach))  # two push envs idle, one over the limit: the older is closed
        assert len(s._block.idle) == 1
        s.set_tasks(mix)
        assert s._block.n_built == 7
        s.reset()
        assert s.tasks == tuple(mix)


def test_parent_with_torch_threads(mix):
    torch = pytest.importorskip("torch")
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        torch.ones(256, 256) @ torch.ones(256, 256)  # start torch's thread pool before forking
        acts = _actions(4, 6)
        for method in ("fork", "forkserver"):
            with Sampler(4, 2, 3, 2, start_method=method) as s:
                res = _trajectory(s, mix, acts)
            assert res[-1].meta_done.all()
    finally:
        torch.set_num_threads(threads)


def test_workers_leave_sigint_and_sigterm_to_the_trainer(mix):
    """A signal sent to the whole process group (Ctrl-C, `kill -- -PGID`) must not kill the
    workers under a trainer that is about to finish its iteration and save."""
    with Sampler(4, 2, 50, 2) as s:
        s.set_tasks(mix)
        s.reset()
        for pid in s.worker_pids():
            os.kill(pid, signal.SIGTERM)
            os.kill(pid, signal.SIGINT)
        time.sleep(0.5)
        for _ in range(3):
            assert s.step(np.zeros((4, 4))).next_obs.shape == (4, s.obs_dim)


def test_a_suspended_run_carries_on_after_it_is_resumed(mix, monkeypatch):
    """Ctrl-Z / SIGSTOP of trainer and workers for longer than the hang timeout, then SIGCONT
    (the trainer first): the time stopped is not the workers' delay, so the step completes.
    A worker that stays stopped still fails the step after the timeout."""
    import subprocess

    from cfohlr.tasks import sampler as sampler_mod

    monkeypatch.setattr(sampler_mod, "_STEP_TIMEOUT_S", 1.0)
    monkeypatch.setattr(sampler_mod, "_WAIT_SLICE_S", 0.2)
    monkeypatch.setattr(sampler_mod, "_OVERSLEEP_S", 0.5)
    with Sampler(4, 2, 50, 2) as s:
        s.set_tasks(mix)
        s.reset()
        workers = s.worker_pids()
        for pid in workers:
            os.kill(pid, signal.SIGSTOP)  # they cannot answer the step until resumed
        ids = " ".join(str(p) for p in workers)
        script = (f"sleep 0.3; kill -STOP {os.getpid()}; sleep 2.5; kill -CONT {os.getpid()}; "
                  f"sleep 0.3; kill -CONT {ids}")
        resumer = subprocess.Popen(["bash", "-c", script])
        try:
            assert s.step(np.zeros((4, 4))).next_obs.shape == (4, s.obs_dim)
        finally:
            resumer.wait()
            for pid in workers:
                os.kill(pid, signal.SIGCONT)
        os.kill(workers[0], signal.SIGSTOP)
        with pytest.raises(SamplerError, match="did not answer within 1 s"):
            s.step(np.zeros((4, 4)))  # the failed sampler kills its workers, stopped or not


@pytest.mark.parametrize("mid_step", [False, True])
def test_killed_worker_raises(mix, mid_step):
    s = Sampler(4, 2, 50, 2)
    s.set_tasks(mix)
    s.reset()
    s.step(np.zeros((4, 4)))
    victim = s.worker_pids()[1]
    if mid_step:
        s.step_async(np.zeros((4, 4)))
    os.kill(victim, signal.SIGKILL)
    # the sentinel reports the death at once ("died"), not the hang timeout ("did not answer")
    with pytest.raises(SamplerError, match=r"worker 1 .*died \(killed by SIGKILL\)"):
        for _ in range(20):
            if mid_step:
                # the worker may have finished this step before the kill: then the death shows
                # on a later step, so keep stepping with async/wait pairs
                s.step_wait()
                s.step_async(np.zeros((4, 4)))
            else:
                s.step(np.zeros((4, 4)))
    with pytest.raises(SamplerError, match="closed"):
        s.reset()
    s.close()


def test_worker_exception_is_reported(reach):
    push = load_benchmark_by_name("smoke", ml1_class="push-v3", smoke_instances=1).train_tasks[0]
    # a push env handed reach's task data: metaworld's set_task rejects it inside the worker
    wrong = TaskSpec("push-v3", 0, 0, "train", "x", Task("push-v3", reach[0].task.data))
    with Sampler(2, 1, 5, 1) as s, pytest.raises(SamplerError, match="raised:(.|\n)*set_task"):
        s.set_tasks([push, wrong])
    assert not s.worker_pids()


def test_close_stops_workers(mix):
    s = Sampler(4, 2, 5, 1)
    procs = list(s._procs)
    s.set_tasks(mix)
    s.close()
    s.close()
    assert not any(p.is_alive() for p in procs)


def test_argument_errors(reach):
    with pytest.raises(ValueError, match="horizon"):
        Sampler(2, 0, horizon=501)
    with pytest.raises(ValueError, match="n_workers"):
        Sampler(2, -1)
    with Sampler(2, 0, 5, 1) as s:
        with pytest.raises(RuntimeError, match="set_tasks"):
            s.reset()
        with pytest.raises(ValueError, match="2 tasks"):
            s.set_tasks(reach[:3])
        bogus = TaskSpec("reach-v9", 0, 0, "train", "x", Task("reach-v9", reach[0].task.data))
        with pytest.raises(ValueError, match="reach-v9.*valid names are: .*reach-v3"):
            s.set_tasks([reach[0], bogus])
        s.set_tasks(reach[:2])
        with pytest.raises(RuntimeError, match="reset"):
            s.step(np.zeros((2, 4)))
        s.reset()
        with pytest.raises(ValueError, match="shape"):
            s.step(np.zeros((3, 4)))


def test_from_config():
    cfg = EnvConfig(benchmark="smoke", horizon=40, n_roll=2, n_envs=3)
    launch = LaunchConfig(n_workers=0)
    with Sampler.from_config(cfg, launch, seed=0) as s:
        assert (s.n_envs, s.n_workers, s.horizon, s.n_roll) == (3, 0, 40, 2)
        assert s.meta_episode_len == 80
        assert not s.goal_observable
    with Sampler.from_config(cfg, launch, seed=0, goal_observable=True) as s:
        assert s.goal_observable


def test_for_run_seeds_by_the_run_and_shows_the_goal_only_with_the_oracle():
    import dataclasses

    from cfohlr.config import preset
    from cfohlr.experimental import oracle

    cfg = dataclasses.replace(preset("smoke"), seed=5)
    cfg = dataclasses.replace(cfg, launch=dataclasses.replace(cfg.launch, n_workers=0))
    with Sampler.for_run(cfg) as s:
        assert (s.n_envs, s.n_workers, s.horizon, s.seed, s.goal_observable) == (
            cfg.env.n_envs, 0, cfg.env.horizon, 5, False)
    on = dataclasses.replace(cfg, experimental=dataclasses.replace(
        cfg.experimental, oracle=oracle.Settings(goal_observable=True)))
    with Sampler.for_run(on) as s:
        assert s.goal_observable
