"""A plain single-file PPO in the style of CleanRL's ppo_continuous_action.py, written as the speed
peer of benchmarks/train_throughput.py (issue: "a trainer faster than a plain CleanRL PPO").

    .venv/bin/python benchmarks/cleanrl_ppo.py [--iterations 3]

One process; gymnasium's SyncVectorEnv over the ML10 train mix (one task of each of the 10
classes, goal hidden, 500-step episodes, Meta-World's truncation); CleanRL's wrappers (clip
action, normalise observation and reward, clip both at 10); a 256-256 tanh MLP actor and critic;
2048 steps per env (20,480 per iteration), GAE(0.99, 0.95), 10 epochs x 32 minibatches, clipped
surrogate 0.2, value clipping, entropy 0, Adam 3e-4 annealed, gradient norm 0.5. The same
Meta-World envs as the trainer's sampler, with the same fast quaternion conversion installed.
It learns nothing worth reporting in three iterations: it is here for its env-steps per second.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
from torch.distributions.normal import Normal


@dataclass(frozen=True)
class Args:
    num_envs: int = 10
    num_steps: int = 2048
    learning_rate: float = 3e-4
    anneal_lr: bool = True
    gamma: float = 0.99
    gae_lambda: float = 0.95
    num_minibatches: int = 32
    update_epochs: int = 10
    clip_coef: float = 0.2
    clip_vloss: bool = True
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    hidden: int = 256
    seed: int = 1


def make_env(task):
    """A thunk building one goal-hidden Meta-World env on `task` (a metaworld Task)."""

    def thunk():
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS

        from cfohlr.tasks import fast_quaternion

        fast_quaternion.install()
        env = ALL_V3_ENVIRONMENTS[task.env_name]()
        env.set_task(task)
        env = gym.wrappers.RecordEpisodeStatistics(env)
        env = gym.wrappers.ClipAction(env)
        env = gym.wrappers.NormalizeObservation(env)
        env = gym.wrappers.TransformObservation(env, lambda obs: np.clip(obs, -10, 10),
                                                env.observation_space)
        env = gym.wrappers.NormalizeReward(env, gamma=0.99)
        env = gym.wrappers.TransformReward(env, lambda reward: np.clip(reward, -10, 10))
        return env

    return thunk


def layer_init(layer: nn.Linear, std: float = np.sqrt(2), bias_const: float = 0.0) -> nn.Linear:
    torch.nn.init.orthogonal_(layer.weight, std)
    torch.nn.init.constant_(layer.bias, bias_const)
    return layer


class Agent(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: int):
        super().__init__()
        self.critic = nn.Sequential(
            layer_init(nn.Linear(obs_dim, hidden)), nn.Tanh(),
            layer_init(nn.Linear(hidden, hidden)), nn.Tanh(),
            layer_init(nn.Linear(hidden, 1), std=1.0))
        self.actor_mean = nn.Sequential(
            layer_init(nn.Linear(obs_dim, hidden)), nn.Tanh(),
            layer_init(nn.Linear(hidden, hidden)), nn.Tanh(),
            layer_init(nn.Linear(hidden, act_dim), std=0.01))
        self.actor_logstd = nn.Parameter(torch.zeros(1, act_dim))

    def get_value(self, x):
        return self.critic(x)

    def get_action_and_value(self, x, action=None):
        action_mean = self.actor_mean(x)
        probs = Normal(action_mean, self.actor_logstd.expand_as(action_mean).exp())
        if action is None:
            action = probs.sample()
        return action, probs.log_prob(action).sum(1), probs.entropy().sum(1), self.critic(x)


def train(tasks, iterations: int, args: Args = Args()) -> list[float]:
    """Run `iterations` PPO iterations on one env per task; env-steps/s of each iteration
    (collection + update), as CleanRL counts them."""
    torch.manual_seed(args.seed)
    envs = gym.vector.SyncVectorEnv([make_env(t) for t in tasks])
    obs_dim = envs.single_observation_space.shape[0]
    act_dim = envs.single_action_space.shape[0]
    agent = Agent(obs_dim, act_dim, args.hidden)
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)
    n, s = args.num_envs, args.num_steps
    batch_size = n * s
    minibatch_size = batch_size // args.num_minibatches
    obs = torch.zeros((s, n, obs_dim))
    actions = torch.zeros((s, n, act_dim))
    logprobs, rewards, dones, values = (torch.zeros((s, n)) for _ in range(4))
    next_obs, _ = envs.reset(seed=args.seed)
    next_obs, next_done = torch.Tensor(next_obs), torch.zeros(n)
    rates = []
    for iteration in range(1, iterations + 1):
        t0 = time.perf_counter()
        if args.anneal_lr:
            optimizer.param_groups[0]["lr"] = (1.0 - (iteration - 1.0) / iterations) * args.learning_rate
        for step in range(s):
            obs[step], dones[step] = next_obs, next_done
            with torch.no_grad():
                action, logprob, _, value = agent.get_action_and_value(next_obs)
                values[step] = value.flatten()
            actions[step], logprobs[step] = action, logprob
            next_obs, reward, terminations, truncations, _ = envs.step(action.cpu().numpy())
            next_done = np.logical_or(terminations, truncations)
            rewards[step] = torch.tensor(reward).view(-1)
            next_obs, next_done = torch.Tensor(next_obs), torch.Tensor(next_done)
        with torch.no_grad():
            next_value = agent.get_value(next_obs).reshape(1, -1)
            advantages = torch.zeros_like(rewards)
            lastgaelam = 0
            for t in reversed(range(s)):
                if t == s - 1:
                    nextnonterminal, nextvalues = 1.0 - next_done, next_value
                else:
                    nextnonterminal, nextvalues = 1.0 - dones[t + 1], values[t + 1]
                delta = rewards[t] + args.gamma * nextvalues * nextnonterminal - values[t]
                advantages[t] = lastgaelam = (delta + args.gamma * args.gae_lambda
                                              * nextnonterminal * lastgaelam)
            returns = advantages + values
        b_obs, b_logprobs = obs.reshape(-1, obs_dim), logprobs.reshape(-1)
        b_actions, b_advantages = actions.reshape(-1, act_dim), advantages.reshape(-1)
        b_returns, b_values = returns.reshape(-1), values.reshape(-1)
        b_inds = np.arange(batch_size)
        for _epoch in range(args.update_epochs):
            np.random.shuffle(b_inds)
            for start in range(0, batch_size, minibatch_size):
                mb = b_inds[start:start + minibatch_size]
                _, newlogprob, entropy, newvalue = agent.get_action_and_value(b_obs[mb], b_actions[mb])
                ratio = (newlogprob - b_logprobs[mb]).exp()
                mb_adv = b_advantages[mb]
                mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)
                pg_loss = torch.max(-mb_adv * ratio, -mb_adv * torch.clamp(
                    ratio, 1 - args.clip_coef, 1 + args.clip_coef)).mean()
                newvalue = newvalue.view(-1)
                if args.clip_vloss:
                    v_unclipped = (newvalue - b_returns[mb]) ** 2
                    v_clipped = b_values[mb] + torch.clamp(newvalue - b_values[mb],
                                                           -args.clip_coef, args.clip_coef)
                    v_loss = 0.5 * torch.max(v_unclipped, (v_clipped - b_returns[mb]) ** 2).mean()
                else:
                    v_loss = 0.5 * ((newvalue - b_returns[mb]) ** 2).mean()
                loss = pg_loss - args.ent_coef * entropy.mean() + v_loss * args.vf_coef
                optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
                optimizer.step()
        rates.append(batch_size / (time.perf_counter() - t0))
    envs.close()
    return rates


def ml10_mix(n_envs: int = 10):
    """One goal-hidden task of each ML10 train class (the trainer benchmark's task mix)."""
    from cfohlr.tasks import load_benchmark_by_name

    by_class = {}
    for t in load_benchmark_by_name("ml10").train_tasks:
        by_class.setdefault(t.category, t.task)
    return list(by_class.values())[:n_envs]


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=3)
    a = parser.parse_args()
    r = train(ml10_mix(), a.iterations)
    print("env-steps/s per iteration:", ", ".join(f"{x:,.0f}" for x in r))
