"""Million's agent behind the acting loop's interface (issue 35 item 1): `prior`, `act` and
`encoder_step` as cfohlr.rollout calls them, for one batch of tasks, with Million's instruction
phase (yaoxt3/MILLION language_meta_world.py).

- `prior(B, obs=...)`: each env reads its instruction word by word (no env step), then the first
  observation token. The instruction is redrawn from the class's variants (Million's table) at
  every reading; its `goal_pos` is the task's goal when `goal_in_instruction` (Million's own
  setting), left out otherwise (goal hidden, comparable to cfohlr).
- `act`: the policy after the newest token; the value is the task's PopArt head.
- `encoder_step(..., step=StepResult)`: the next observation token [obs, 0, t / H, success so
  far, noise]. At a rollout's end an env whose rollout failed reads its instruction again first
  (Million re-reads after a failed trial, not after a success); then the new rollout's first
  observation. Nothing is read after the meta-episode's last step (the newest output is
  returned again).

With a recorder (cfohlr.algo.token_windows.TokenRecorder; this module knows only its methods),
every token read, action and reward goes into it (the learner's windows).
`action_repeat` is the loop's: each action is sent that many times; the loop sums the rewards
and ors the successes. Times in the tokens count agent steps.

Shapes: B envs, d the transformer's width, A = act_dim.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np
import torch
from torch import Tensor, nn

from cfohlr.models.gated_transformer import ActingState
from cfohlr.models.million import MillionAgent
from cfohlr.tasks.benchmarks import TaskSpec
from cfohlr.tasks.million_language import draw_instruction, instruction_tokens
from cfohlr.tasks.sampler import StepResult


class TokenRecorder(Protocol):
    """What records an actor's token streams for the learner (cfohlr.algo.token_windows)."""

    def read(self, rows: Tensor, tokens: Tensor, state: ActingState) -> None: ...
    def acted(self, action: Tensor, mean: Tensor, std: Tensor) -> None: ...
    def rewarded(self, reward: Tensor) -> None: ...


class MillionActor:
    """One batch of meta-episodes of a MillionAgent (one task per env)."""

    reads_steps = True
    """The acting loop passes prior the first observations and encoder_step the StepResult."""

    def __init__(self, agent: MillionAgent, tasks: Sequence[TaskSpec], horizon: int,
                 n_roll: int, *, goals: np.ndarray | None, action_repeat: int = 2,
                 rng: np.random.Generator | None = None, recorder: TokenRecorder | None = None,
                 generator: torch.Generator | None = None) -> None:
        """horizon: env steps per rollout (a multiple of action_repeat); goals (B, 3) the goal
        positions `goal_pos` reads, None for a goal-hidden run."""
        if horizon % action_repeat:
            raise ValueError(f"env.horizon {horizon} is not a multiple of action_repeat "
                             f"{action_repeat}: a rollout must end on an agent step")
        self.agent, self.tasks = agent, tuple(tasks)
        self.act_dim = agent.act_dim
        self.action_repeat = action_repeat
        self.steps_per_rollout = horizon // action_repeat
        self.n_roll = n_roll
        self.goals = goals
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.recorder = recorder
        self.generator = generator
        self.device = next(agent.parameters()).device
        self.task_index = torch.tensor([t.category_index for t in self.tasks], device=self.device)
        B = len(self.tasks)
        self.t = 0  # agent steps taken in this meta-episode
        self.success = torch.zeros(B)  # in the current rollout, so far
        self._out = torch.zeros(B, agent.shape.dim, device=self.device)  # the newest output

    # ------------------------------------------------------------------ reading
    def _read(self, rows: Tensor, tokens: Tensor, state: ActingState,
              out: Tensor) -> tuple[Tensor, ActingState]:
        """Envs `rows` read one token each; their outputs go into out (B, d)."""
        every = len(rows) == len(self.tasks)  # rows are then 0..B-1: no copy of the state
        sub = state if every else state.rows(rows)
        if self.recorder is not None:
            self.recorder.read(rows, tokens, sub)
        y, sub = self.agent.read(tokens.to(out), sub)
        out[rows] = y
        self._out = out
        return out, (sub if every else state.put(rows, sub))

    def _read_instructions(self, rows: Tensor, state: ActingState, out: Tensor
                           ) -> tuple[Tensor, ActingState]:
        """Envs `rows` read a freshly drawn instruction, one word per token (envs with fewer
        words finish first)."""
        words = {int(b): torch.from_numpy(instruction_tokens(
            draw_instruction(self.tasks[b].category, self.rng),
            None if self.goals is None else self.goals[b])) for b in rows.tolist()}
        for k in range(max((len(w) for w in words.values()), default=0)):
            live = torch.tensor([b for b in rows.tolist() if len(words[b]) > k], dtype=torch.long)
            if len(live):
                out, state = self._read(live, torch.stack([words[b][k] for b in live.tolist()]),
                                        state, out)
        return out, state

    def _observation(self, obs: Tensor) -> Tensor:
        t_frac = torch.full((obs.shape[0],), (self.t % self.steps_per_rollout)
                            / self.steps_per_rollout)
        return self.agent.observation_token(obs.float().cpu(), t_frac, self.success,
                                            generator=self.generator)

    # ------------------------------------------------------------------ the loop's interface
    def prior(self, batch: int, obs: Tensor) -> tuple[Tensor, ActingState]:
        """The instruction, then the first observation (B, obs_dim): (feat (B, d), state)."""
        if batch != len(self.tasks):
            raise ValueError(f"MillionActor was built for {len(self.tasks)} envs, not {batch}")
        state = self.agent.initial_state(batch)
        out = torch.zeros(batch, self.agent.shape.dim, device=self.device)
        rows = torch.arange(batch)
        out, state = self._read_instructions(rows, state, out)
        return self._read(rows, self._observation(obs), state, out)

    @torch.no_grad()
    def act(self, obs: Tensor, feat: Tensor, instr: Tensor | None, deterministic: bool = False,
            noise: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """The policy after the newest token (feat (B, d); obs and instr are in the tokens
        already) -> (action (B, A) unclipped, logp (B,), value (B,))."""
        feat = feat.to(self.device)
        action, logp, mean, std = self.agent.act(feat, deterministic, noise)
        value, _ = self.agent.value(feat, self.task_index)
        if self.recorder is not None:
            self.recorder.acted(action.cpu(), mean.cpu(), std.cpu())
        return action, logp, value

    def encoder_step(self, next_obs: Tensor, action: Tensor, reward: Tensor,
                     hidden: ActingState, step: StepResult | None = None
                     ) -> tuple[Tensor, ActingState]:
        """After one agent step (its env steps done): the next token(s). reward (B, 1) summed
        over the repeats; step: the last env step's StepResult, its success or-ed over them."""
        if step is None:
            raise ValueError("MillionActor needs the StepResult (the acting loop passes it)")
        if self.recorder is not None:
            self.recorder.rewarded(reward.reshape(-1).cpu())
        self.success = torch.maximum(self.success, torch.from_numpy(step.success).float())
        self.t += 1
        B = len(self.tasks)
        if self.t >= self.n_roll * self.steps_per_rollout:
            return self._out, hidden  # the meta-episode is over: nothing more is read
        out = torch.zeros(B, self.agent.shape.dim, device=self.device)
        obs = torch.from_numpy(step.next_obs)
        if self.t % self.steps_per_rollout == 0:  # a rollout ended: the env has been reset
            failed = torch.nonzero(self.success < 1).reshape(-1)
            if len(failed):
                out, hidden = self._read_instructions(failed, hidden, out)
            self.success = torch.zeros(B)
            obs = torch.from_numpy(step.obs)
        return self._read(torch.arange(B), self._observation(obs), hidden, out)


class MillionPolicy(nn.Module):
    """A MillionAgent with Million's settings, as the trainer saves it and evaluation, latents
    and the replay run it: the acting loop binds it to each batch of tasks (`bind`), which gives
    a MillionActor. The transformer's output stands for the belief (latent_dim = its width);
    there is no mixture latent and no expert gate."""

    reads_steps = True
    n_components = 1
    """No mixture latent (the value head has one PopArt head per task class instead)."""

    def __init__(self, agent: MillionAgent, *, goal_in_instruction: bool, action_repeat: int = 2,
                 seed: int = 0) -> None:
        super().__init__()
        self.agent = agent
        self.goal_in_instruction = goal_in_instruction
        self.action_repeat = action_repeat
        self.act_dim = agent.act_dim
        self.instr_dim = 0  # reads words, not a sentence embedding
        self.latent_feat_dim = agent.shape.dim
        self.latent_dim = agent.shape.dim
        self.rng = np.random.default_rng(seed)  # the instruction variants' draws

    def bind(self, tasks: Sequence[TaskSpec], horizon: int, n_roll: int, *,
             rng: np.random.Generator | None = None, recorder: TokenRecorder | None = None,
             generator: torch.Generator | None = None) -> MillionActor:
        """A MillionActor for these tasks (one per env); rng draws the instruction variants
        (default: the policy's own stream)."""
        from cfohlr.tasks.goals import task_goals

        goals = task_goals(tasks) if self.goal_in_instruction else None
        return MillionActor(self.agent, tasks, horizon, n_roll, goals=goals,
                            action_repeat=self.action_repeat, rng=rng or self.rng,
                            recorder=recorder, generator=generator)

    def prior(self, batch: int, obs: Tensor | None = None) -> tuple[Tensor, None]:
        """Before any token: zeros (B, d) (the replay's prior belief; acting binds first)."""
        return torch.zeros(batch, self.latent_feat_dim), None

    def gate_weights(self, instr: Tensor) -> None:
        """Million has no expert gate."""
        return None

    def parameter_counts(self) -> dict[str, int]:
        """Trainable parameters by part: transformer, policy head, value head."""
        a = self.agent
        parts = {"transformer": a.transformer, "policy head": a.pi_head,
                 "value head": nn.ModuleList([a.value_trunk, a.value_head])}
        counts = {k: sum(p.numel() for p in m.parameters() if p.requires_grad)
                  for k, m in parts.items()}
        total = sum(counts.values())
        return counts | {"vae": 0, "policy": total, "total": total}
