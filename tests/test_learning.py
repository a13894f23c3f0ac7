"""A tiny meta-RL task that only task inference solves, trained by the real Trainer.

Each task hides a goal g in {-0.8, +0.8}; the observation is constant, the reward is
1 - |a_0 - g| and a step succeeds when |a_0 - g| < 0.25. A policy without a working belief
(a broken gradient sign, a latent that is not fed from the encoder's updated memory) acts the
same on both goals and succeeds on at most half of them; inferring g from the first rewards
solves rollout 2.
"""

import dataclasses

import numpy as np
import pytest

from cfohlr.config import EnvConfig, PPOConfig, TrainConfig, preset
from cfohlr.rollout import run_meta_episodes
from cfohlr.tasks import Benchmark, StepResult, TaskSpec
from cfohlr.train import Trainer

GOALS = (-0.8, 0.8)
SOLVED = 0.9
"""Mean-action success of the best rollout that counts as solved (a memoryless policy: 0.5)."""
CHECK_EVERY = 5


class GoalBandit:
    """Stands in for cfohlr.tasks.Sampler (same methods and StepResult)."""

    obs_dim, act_dim = 39, 4

    def __init__(self, n_envs: int, horizon: int, n_roll: int):
        self.n_envs, self.horizon, self.n_roll = n_envs, horizon, n_roll

    def set_tasks(self, tasks):
        self.goal = np.array([GOALS[t.instance % 2] for t in tasks], dtype=np.float32)

    def reset(self):
        self.t = 0
        return np.zeros((self.n_envs, self.obs_dim), np.float32)

    def step(self, actions):
        err = np.abs(actions[:, 0] - self.goal)
        rollout = self.t // self.horizon
        self.t += 1
        done = self.t % self.horizon == 0
        obs = np.zeros((self.n_envs, self.obs_dim), np.float32)
        full = np.full(self.n_envs, True)
        return StepResult(obs=obs, next_obs=obs.copy(), reward=(1.0 - err).astype(np.float32),
                          success=(err < 0.25).astype(np.float32),
                          rollout_done=full & done,
                          meta_done=full & (self.t == self.horizon * self.n_roll), rollout_index=rollout)

    def close(self):
        pass


def bandit_benchmark(n: int) -> Benchmark:
    tasks = tuple(TaskSpec("goal-bandit", 0, i, "train", "move to the hidden goal", None) for i in range(n))
    return Benchmark("goal-bandit", ("goal-bandit",), (), tasks, ())


def mean_action_success(trainer: Trainer, n_envs: int) -> np.ndarray:
    """Success per rollout (n_roll,) with mean actions over both goals."""
    tasks = bandit_benchmark(n_envs).train_tasks
    res = run_meta_episodes(trainer.agent, tasks, trainer.sampler, trainer.instr, trainer.obs_rms,
                            deterministic=True)
    return res.success.mean(0)


@pytest.mark.parametrize("variant", ["varibad", "cfohlr"])
def test_task_inference_solves_the_goal_bandit(tmp_path, variant):
    n_envs, H = 16, 4
    base = preset("smoke")
    cfg = dataclasses.replace(
        base, variant=variant, seed=1,
        env=EnvConfig(benchmark="smoke", horizon=H, n_roll=2, n_envs=n_envs,
                      instances_per_category=n_envs),
        ppo=PPOConfig(lr=3e-3, epochs=4, minibatches=2, entropy_coef=0.0, gae_lambda=0.9),
        vae=dataclasses.replace(base.vae, buffer_meta_episodes=64, batch_meta_episodes=32,
                                elbo_timesteps=9, decode_timesteps=8, lr=3e-3),
        train=TrainConfig(total_env_steps=n_envs * 2 * H * 150),
        launch=dataclasses.replace(base.launch, n_workers=0, checkpoint_every=10_000),
    )
    trainer = Trainer(cfg, tmp_path / variant, quiet=True, benchmark=bandit_benchmark(n_envs),
                      sampler=GoalBandit(n_envs, H, 2))
    # Stop once solved (asked every CHECK_EVERY iterations; seed 1 solves it at about 60 of the
    # 150 allowed), so that the test costs what learning takes, not the worst case.
    trainer.run(until=lambda t: t.state.iteration % CHECK_EVERY == 0
                and mean_action_success(t, n_envs).max() >= SOLVED)
    success = mean_action_success(trainer, n_envs)
    # Memoryless bound: one mean action serves one of the two goals, i.e. 0.5 in every rollout.
    # With a working belief the policy switches after the first rewards of rollout 1.
    assert success.max() >= SOLVED, (success, trainer.state.iteration)
