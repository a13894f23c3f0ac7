"""The one acting loop: an agent (or a scripted policy) run through meta-episodes on given tasks.

Training (`Trainer.collect`, through run_batch's on_step hook), evaluation, latents,
counterfactual gates, the replay and the tests all call this module; nothing else re-implements
the loop. One step:
    obs (raw) -> obs_rms.normalize -> agent.act(policy_obs, feat, instr) -> clip to [-1, 1] -> env
    agent.encoder_step(next_obs raw, env action, raw reward, hidden) -> the belief for t + 1
The encoder memory runs across the rollout boundary and restarts (agent.prior) at each
meta-episode. Everything runs under torch.no_grad().

Two levels:
- `run_batch`: one meta-episode on the sampler's B envs, with a per-step hook receiving the
  StepResult and the agent's outputs (`AgentStep`): what the trainer's storage holds.
- `run_meta_episodes`: any number of tasks, in batches of B (the last padded), recording
  success and returns per rollout and, on request, the latents and gate weights.

Shapes: N tasks, B envs, T = n_roll * H steps, F latent features, L latent_dim, D instruction
width, K experts.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from cfohlr.algo.storage import MetaEpisodeStorage
from cfohlr.tasks import Sampler, StepResult, TaskSelectionError, TaskSpec
from cfohlr.tasks.meta_episode import MetaEpisodeStats

if TYPE_CHECKING:
    from cfohlr.models.normalization import RunningMeanStd


# --------------------------------------------------------------------------------------------
# Per-step data


@dataclass(frozen=True)
class AgentStep:
    """What the agent did at step t of a batch. Tensors (B, ...) on the agent's device."""

    t: int
    """0..T-1: step within the meta-episode."""
    obs: Tensor
    """(B, obs_dim) raw observation acted on."""
    policy_obs: Tensor
    """(B, obs_dim) the observation given to act (normalised when obs_rms is given)."""
    feat: Tensor
    """(B, F) belief before this step (what the policy saw)."""
    action: Tensor
    """(B, act_dim) unclipped action (for log-probabilities)."""
    env_action: Tensor
    """(B, act_dim) the action clipped to [-1, 1], as sent to the env."""
    logp: Tensor
    """(B,) log-probability of `action`."""
    value: Tensor
    """(B,) critic value of (policy_obs, feat)."""
    next_feat: Tensor
    """(B, F) belief after this transition."""
    task_offset: int = 0
    """Index of this batch's first task in the caller's task list (run_meta_episodes)."""
    n_valid: int = 0
    """Envs 0..n_valid-1 hold the caller's tasks; the rest are padding (run_meta_episodes)."""
    reward: Tensor | None = None
    """(B, 1) raw reward the encoder read for this transition, when a reward hook replaced the
    env's on some rows (virtual rewards); None = the env's (StepResult.reward)."""


StepHook = Callable[[StepResult, AgentStep], None]
"""Called after every sampler step with the StepResult and the agent's outputs."""

RewardHook = Callable[[Tensor, Tensor, Tensor, Tensor, Tensor], Tensor]
"""Called between the env step and the encoder step: (obs (B, obs_dim) raw s_t, env_action
(B, act_dim), next_obs (B, obs_dim) raw s_{t+1}, reward (B, 1) the env's, hidden (B, H) the
encoder memory before the transition) -> (B, 1) the reward the encoder reads and the policy is
trained on (the sdvt / ldm variants' virtual rewards, cfohlr.algo.virtual)."""


@dataclass
class BatchResult:
    """One meta-episode on B envs."""

    tasks: tuple[TaskSpec, ...]
    stats: MetaEpisodeStats
    """Per-rollout returns and success (B, n_roll)."""
    final_obs: Tensor
    """(B, obs_dim) raw obs the last step produced (to bootstrap the value of the truncation)."""
    final_feat: Tensor
    """(B, F) belief after the last transition."""
    final_hidden: Tensor
    """(B, H) encoder memory after the last transition."""
    feats: Tensor | None
    """(T + 1, B, F) on the CPU when record_feats: row 0 the prior, row t after t transitions."""
    instr: Tensor | None
    """(B, D) instruction embeddings used."""


def storage_hook(storage: MetaEpisodeStorage) -> StepHook:
    """run_batch's on_step hook that writes each step into the trainer's storage (T, B, ...) on
    the CPU: what Trainer.collect and the ray backend's actors keep of a step."""

    def fill(res: StepResult, step: AgentStep) -> None:
        env_reward = torch.from_numpy(res.reward)
        reward = env_reward if step.reward is None else step.reward.reshape(-1).cpu()
        storage.insert(policy_obs=step.policy_obs.cpu(), prev_obs=step.obs.cpu(),
                       next_obs=torch.from_numpy(res.next_obs), actions=step.action.cpu(),
                       env_actions=step.env_action.cpu(), logps=step.logp.cpu(),
                       values=step.value.cpu(), rewards=reward, env_rewards=env_reward,
                       successes=torch.from_numpy(res.success), feats=step.feat.cpu(),
                       rollout_done=torch.from_numpy(res.rollout_done).float())

    return fill


# --------------------------------------------------------------------------------------------
# Scripted policies through the same loop


class ScriptedPolicy:
    """Agent-like wrapper of memoryless numpy policies (Meta-World's experts, zero actions), so
    that tests and baselines run through the same loop as the agent. Latent width 0, no gate.

    policies: one callable obs (obs_dim,) -> action (act_dim,) for every env, or a callable
    obs (B, obs_dim) -> actions (B, act_dim) when batched=True.
    """

    latent_dim = 0
    latent_feat_dim = 0

    def __init__(self, policies: Callable | Sequence[Callable], batched: bool = False) -> None:
        self.policies = policies
        self.batched = batched

    def prior(self, batch: int) -> tuple[Tensor, Tensor]:
        return torch.zeros(batch, 0), torch.zeros(batch, 0)

    def encoder_step(self, next_obs: Tensor, action: Tensor, reward: Tensor, hidden: Tensor
                     ) -> tuple[Tensor, Tensor]:
        return torch.zeros(next_obs.shape[0], 0), hidden

    def act(self, obs: Tensor, feat: Tensor, instr: Tensor | None, deterministic: bool = False,
            noise: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        x = obs.cpu().numpy().astype(np.float64)
        if self.batched:
            actions = np.asarray(self.policies(x), np.float32)
        elif callable(self.policies):
            actions = np.stack([np.asarray(self.policies(o), np.float32) for o in x])
        else:
            if len(self.policies) != len(x):
                raise ValueError(f"{len(self.policies)} scripted policies for {len(x)} envs")
            actions = np.stack([np.asarray(p(o), np.float32) for p, o in zip(self.policies, x)])
        zeros = torch.zeros(len(x))
        return torch.from_numpy(actions), zeros, zeros

    def gate_weights(self, instr: Tensor) -> None:
        return None


def expert_policy(category: str) -> Callable[[np.ndarray], np.ndarray]:
    """Meta-World's scripted expert of a class (needs goal-observable envs): obs -> action."""
    from metaworld.policies import ENV_POLICY_MAP

    if category not in ENV_POLICY_MAP:
        raise TaskSelectionError(f"no scripted expert for {category!r}")
    return ENV_POLICY_MAP[category]().get_action


# --------------------------------------------------------------------------------------------
# The loop


def _device_of(agent: Any) -> torch.device:
    try:
        return next(agent.parameters()).device
    except (AttributeError, StopIteration):
        return torch.device("cpu")


@torch.no_grad()
def run_batch(agent: Any, sampler: Sampler, tasks: Sequence[TaskSpec], instr: Tensor | None,
              obs_rms: RunningMeanStd | None = None, *, deterministic: bool = False,
              record_feats: bool = False, on_step: StepHook | None = None,
              on_reset: Callable[[np.ndarray], None] | None = None,
              task_offset: int = 0, n_valid: int | None = None,
              noise_generator: torch.Generator | None = None,
              reward_fn: RewardHook | None = None) -> BatchResult:
    """One meta-episode of `agent` on the sampler's envs, one task each (len n_envs).

    instr (B, D) or None (variants without a language gate); obs_rms normalises the policy's
    observations (None: raw). on_reset(obs (B, obs_dim)) is called after sampler.reset(), on_step
    after every step. The trainer's collect loop is this loop with an on_step that fills storage.
    noise_generator: draw the policy noise from it (one (B, act_dim) draw per step) instead of
    torch's global RNG, e.g. while another thread trains on the global one.
    reward_fn: replaces the reward the encoder reads (and the hook's AgentStep.reward) after each
    env step (virtual rewards); the stats keep the env's.
    """
    if hasattr(agent, "bind"):  # an agent that acts per batch of tasks (MillionPolicy)
        agent = agent.bind(tuple(tasks), sampler.horizon, sampler.n_roll)
    device = _device_of(agent)
    B = sampler.n_envs
    # Agents that act once per `action_repeat` env steps and read each step's flags (Million,
    # cfohlr.models.million_policy) declare it; every other agent acts at every env step.
    repeat = int(getattr(agent, "action_repeat", 1))
    reads_steps = bool(getattr(agent, "reads_steps", False))
    if sampler.horizon % repeat:
        raise ValueError(f"horizon {sampler.horizon} is not a multiple of the agent's "
                         f"action_repeat {repeat}")
    T = sampler.n_roll * sampler.horizon // repeat  # agent steps
    if len(tasks) != B:
        raise ValueError(f"run_batch needs {B} tasks (one per env), got {len(tasks)}")
    if instr is not None:
        instr = instr.to(device)
        if instr.shape[0] != B:
            raise ValueError(f"instr must have {B} rows, got {tuple(instr.shape)}")
    sampler.set_tasks(tasks)
    obs_np = sampler.reset()
    if on_reset is not None:
        on_reset(obs_np)
    obs = torch.from_numpy(obs_np).to(device)
    feat, hidden = agent.prior(B, obs=obs) if reads_steps else agent.prior(B)
    feat, hidden = feat.to(device), (hidden if reads_steps else hidden.to(device))
    feats = torch.empty(T + 1, B, feat.shape[-1]) if record_feats else None
    if feats is not None:
        feats[0] = feat.cpu()
    stats = MetaEpisodeStats(B, sampler.n_roll)
    draw = _noise_source(agent, B, deterministic, noise_generator, device)
    res: StepResult | None = None
    for t in range(T):
        policy_obs = obs_rms.normalize(obs) if obs_rms is not None else obs
        eps = draw() if noise_generator is not None else None  # else act draws it itself
        action, logp, value = agent.act(policy_obs, feat, instr, deterministic=deterministic,
                                        noise=eps)
        action = action.to(device)
        env_action = action.clamp(-1.0, 1.0)
        res = _send(sampler, env_action.cpu().numpy(), repeat, stats)
        next_obs = torch.from_numpy(res.next_obs).to(device)
        reward = torch.from_numpy(res.reward).to(device).unsqueeze(-1)
        if reward_fn is not None:
            reward = reward_fn(obs, env_action, next_obs, reward, hidden)
        next_feat, hidden = (agent.encoder_step(next_obs, env_action, reward, hidden, step=res)
                             if reads_steps else
                             agent.encoder_step(next_obs, env_action, reward, hidden))
        if feats is not None:
            feats[t + 1] = next_feat.cpu()
        if on_step is not None:
            on_step(res, AgentStep(t, obs, policy_obs, feat, action, env_action, logp, value,
                                   next_feat, task_offset, B if n_valid is None else n_valid,
                                   None if reward_fn is None else reward))
        feat = next_feat
        obs = torch.from_numpy(res.obs).to(device)
    assert res is not None  # T >= 1 (the sampler checks horizon and n_roll)
    return BatchResult(tuple(tasks), stats, torch.from_numpy(res.next_obs).to(device), feat,
                       hidden, feats, instr)


def _send(sampler: Sampler, action: np.ndarray, repeat: int, stats: MetaEpisodeStats
          ) -> StepResult:
    """One agent step: the action sent `repeat` times (an agent's action_repeat), every env step
    counted in stats. The result is the last env step's, with the rewards summed and the
    successes or-ed over the repeats (a rollout ends only on the last: the horizon is a
    multiple of repeat)."""
    res = sampler.step(action)
    stats.add(res)
    if repeat == 1:
        return res
    reward, success = res.reward.copy(), res.success.copy()
    for _ in range(repeat - 1):
        res = sampler.step(action)
        stats.add(res)
        reward += res.reward
        np.maximum(success, res.success, out=success)
    return dataclasses.replace(res, reward=reward, success=success)


def _noise_source(agent: Any, batch: int, deterministic: bool, generator: torch.Generator | None,
                  device: torch.device) -> Callable[[], Tensor | None]:
    """The per-step policy noise: () -> (B, act_dim) standard normals, or None when the policy
    acts without noise (deterministic, scripted). Agent.act's own draw (randn_like of the mean)
    takes the same numbers from the global RNG."""
    width = getattr(agent, "act_dim", None)  # scripted policies draw no noise

    def draw() -> Tensor | None:
        if deterministic or width is None:
            return None
        return torch.randn(batch, width, device=device, generator=generator)

    return draw


@dataclass
class RolloutResult:
    """Meta-episodes of N tasks (one each, in the order given)."""

    tasks: tuple[TaskSpec, ...]
    success: np.ndarray
    """(N, n_roll) float32: 1 where info["success"] was set at some step of the rollout."""
    returns: np.ndarray
    """(N, n_roll) float64: undiscounted sum of raw rewards of each rollout."""
    horizon: int
    n_roll: int
    deterministic: bool
    feats: np.ndarray | None = None
    """(N, T + 1, F) float32 latent features (record_latents): row 0 prior, row t after t steps."""
    latent_dim: int = 0
    """L: feats[..., :L] is the posterior mean of z (the Agent's feature layout)."""
    gates: np.ndarray | None = None
    """(N, K) gate weights alpha of each task's instruction (record_gates, gated variants)."""
    env_steps: int = 0
    """Env steps taken, padding included."""
    wall_time_s: float = 0.0

    @property
    def max_success(self) -> np.ndarray:
        """(N,) success in any rollout (the paper's "maximum success")."""
        return self.success.max(axis=1)

    @property
    def latents(self) -> np.ndarray | None:
        """(N, T + 1, L) posterior mean of z along each meta-episode, or None."""
        return None if self.feats is None else self.feats[..., : self.latent_dim]


def run_meta_episodes(agent: Any, tasks: Sequence[TaskSpec], sampler: Sampler,
                      instr: Tensor | Mapping[str, Tensor] | None = None,
                      obs_rms: RunningMeanStd | None = None, *, deterministic: bool = True,
                      seed: int | None = None, record_latents: bool = False,
                      record_gates: bool = False, on_step: StepHook | None = None,
                      on_reset: Callable[[np.ndarray], None] | None = None,
                      progress: Callable[[int], Any] | None = None,
                      torch_threads: int | None = 1) -> RolloutResult:
    """One meta-episode per task, in batches of sampler.n_envs (the last batch padded with
    repeats whose results are dropped).

    instr: (N, D) embeddings per task, a {category: (D,)} mapping, or None (no language).
    seed: seeds torch's RNG for the policy noise (stochastic mode) without disturbing the
    caller's RNG state; Meta-World's resets are deterministic per task. progress(n) is called
    after every sampler step with the env steps taken on the caller's tasks (e.g. tqdm.update).
    torch_threads: intra-op threads while acting (restored after; None leaves them): batches
    of a few envs are latency-bound, and extra threads only contend with the sampler's workers.
    """
    tasks = tuple(tasks)
    if not tasks:
        raise TaskSelectionError("no tasks to run")
    n, B = len(tasks), sampler.n_envs
    instr_rows = _instruction_rows(tasks, instr)
    repeat = int(getattr(agent, "action_repeat", 1))
    T = sampler.n_roll * sampler.horizon // repeat  # agent steps
    success = np.zeros((n, sampler.n_roll), np.float32)
    returns = np.zeros((n, sampler.n_roll), np.float64)
    feats = None
    if record_latents:
        feats = np.zeros((n, T + 1, int(agent.latent_feat_dim)), np.float32)
    gates = None
    if record_gates and instr_rows is not None:
        with torch.no_grad():
            g = agent.gate_weights(instr_rows.to(_device_of(agent)))
        gates = None if g is None else g.cpu().numpy().astype(np.float32)

    def hook(res: StepResult, step: AgentStep) -> None:
        if progress is not None:
            progress(step.n_valid * repeat)  # env steps; padding envs are not the caller's work
        if on_step is not None:
            on_step(res, step)

    t0 = time.perf_counter()
    steps = 0
    with _seeded(seed, _device_of(agent)), torch_threads_set(torch_threads):
        for lo in range(0, n, B):
            batch = list(tasks[lo:lo + B])
            n_valid = len(batch)
            batch += [batch[-1]] * (B - n_valid)
            rows = None
            if instr_rows is not None:
                idx = list(range(lo, lo + n_valid)) + [lo + n_valid - 1] * (B - n_valid)
                rows = instr_rows[idx]
            out = run_batch(agent, sampler, batch, rows, obs_rms, deterministic=deterministic,
                            record_feats=record_latents, on_step=hook, on_reset=on_reset,
                            task_offset=lo, n_valid=n_valid)
            success[lo:lo + n_valid] = out.stats.success[:n_valid]
            returns[lo:lo + n_valid] = out.stats.returns[:n_valid]
            if feats is not None and out.feats is not None:
                feats[lo:lo + n_valid] = out.feats[:, :n_valid].transpose(0, 1).numpy()
            steps += B * T
    return RolloutResult(tasks, success, returns, sampler.horizon, sampler.n_roll, deterministic,
                         feats, int(getattr(agent, "latent_dim", 0)), gates, steps,
                         time.perf_counter() - t0)


def _instruction_rows(tasks: tuple[TaskSpec, ...], instr: Tensor | Mapping[str, Tensor] | None
                      ) -> Tensor | None:
    if instr is None:
        return None
    if isinstance(instr, Mapping):
        missing = sorted({t.category for t in tasks} - set(instr))
        if missing:
            raise TaskSelectionError(f"no instruction embedding for {missing}")
        return torch.stack([instr[t.category] for t in tasks])
    if instr.shape[0] != len(tasks):
        raise ValueError(f"instr has {instr.shape[0]} rows for {len(tasks)} tasks")
    return instr


@contextlib.contextmanager
def torch_threads_set(n: int | None) -> Iterator[None]:
    """torch's intra-op thread count set to n inside the block (None: unchanged). Small
    forward passes (a few envs, one sentence) run fastest on one thread on a shared CPU."""
    if n is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@contextlib.contextmanager
def _seeded(seed: int | None, device: torch.device) -> Iterator[None]:
    if seed is None:
        yield
        return
    devices = [device.index or 0] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed(seed)
        yield
