"""Batched lock-step stepping of B Meta-World envs (one task each) through whole meta-episodes.

Layout (measured in docs/benchmarks.md, "Sampler"): n_workers processes, each stepping a
contiguous block of envs; actions and results travel through shared memory, and a pipe per worker
carries one command byte per step. n_workers=0 steps every env in the calling process. Workers
import no torch.

A meta-episode is n_roll rollouts of H steps on the same task. At each rollout boundary inside it
the sampler resets every env on its task (reset is deterministic per task) and returns the
post-reset observation in StepResult.obs and the pre-reset one in StepResult.next_obs. At the end
of the meta-episode nothing is reset: call set_tasks (optional) and reset() to start the next.

Workers start with 'forkserver' by default: a clean server process (no torch, no threads of the
parent) forks them. multiprocessing would also re-run the parent's __main__ script in each
worker ('forkserver' and 'spawn' do), which fails for a script or `python -m` module without an
`if __name__ == "__main__":` guard and costs the imports of a guarded one; the workers run only
this module's code, so they are started without it (_main_left_out) and no guard is needed.
"""

from __future__ import annotations

import contextlib
import math
import os
import pickle
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from multiprocessing import connection as mp_connection
from typing import TYPE_CHECKING, Self

import numpy as np
from metaworld.env_dict import ALL_V3_ENVIRONMENTS
from metaworld.types import Task

from cfohlr.tasks import fast_quaternion

if TYPE_CHECKING:
    from cfohlr.config import Config, EnvConfig, LaunchConfig
    from cfohlr.tasks.benchmarks import TaskSpec

OBS_DIM = 39
"""Meta-World v3 observation width (hand, gripper, objects, the previous frame, goal)."""
ACT_DIM = 4
"""Meta-World v3 action width (xyz displacement, gripper effort), each in [-1, 1]."""
MAX_PATH_LENGTH = 500
"""Meta-World envs refuse to step past 500 steps without a reset, so H <= 500."""

# Generous: a worker's death is detected at once (its sentinel), these only catch a hang.
# Building an env costs ~150 ms, so a first set_tasks of many classes takes seconds.
_STEP_TIMEOUT_S = 60.0
_SET_TASKS_TIMEOUT_S = 600.0
_WAIT_SLICE_S = 1.0
_OVERSLEEP_S = 1.0
"""A wait that returns this much later than its timeout counts as a suspension, not a delay."""


class SamplerError(RuntimeError):
    """A sampler worker died, failed or stopped answering; the sampler is closed."""


@dataclass(frozen=True)
class StepResult:
    """One lock-step of all B envs. Arrays are owned (not views of shared memory)."""

    obs: np.ndarray
    """(B, obs_dim) float32: what the agent acts on next (post-reset at a rollout boundary)."""
    next_obs: np.ndarray
    """(B, obs_dim) float32: what this step produced (pre-reset)."""
    reward: np.ndarray
    """(B,) float32: reward of this step."""
    success: np.ndarray
    """(B,) float32: info["success"] of this step (1.0 or 0.0)."""
    rollout_done: np.ndarray
    """(B,) bool: this step ended a rollout (every H steps, the meta-episode's last step too)."""
    meta_done: np.ndarray
    """(B,) bool: this step ended the meta-episode (n_roll * H steps)."""
    rollout_index: int
    """0..n_roll-1: the rollout this step belonged to."""


# --------------------------------------------------------------------------------------------
# The envs of one process


def _with_observability(task: Task, goal_observable: bool) -> Task:
    # The ML benchmarks pickle partially_observable=True into every task and set_task reads it
    # from there, so the goal-observable option rewrites that one field (metaworld's mechanism).
    if not goal_observable:
        return task
    data = pickle.loads(task.data)
    data["partially_observable"] = False
    return Task(env_name=task.env_name, data=pickle.dumps(data))


class _EnvBlock:
    """The envs of a contiguous block of sampler slots, held in one process.

    Envs are pooled per class: swapping tasks reuses an idle env of the class (an env stays in
    its slot while the slot's class is unchanged), so envs are only built for a class the
    process has not held that often at once. At most max_idle idle envs are kept (the least
    recently used go first; an env holds ~27 MB, and 64 cover every ML45 class).
    """

    def __init__(self, n: int, seed: int, goal_observable: bool, max_idle: int = 64) -> None:
        fast_quaternion.install()  # the same observations, faster (docs/benchmarks.md)
        self.n = n
        self.seed = seed
        self.goal_observable = goal_observable
        self.max_idle = max_idle
        self.active: list = [None] * n
        self.active_class: list[str | None] = [None] * n
        self.idle: list[tuple[str, object]] = []  # (class, env), least recently used first
        self.n_built = 0

    def _build(self, name: str):
        env = ALL_V3_ENVIRONMENTS[name]()
        # Seeded for reproducibility; Meta-World draws nothing from it once a task is set.
        env.seed(self.seed * 100_003 + self.n_built)
        self.n_built += 1
        return env

    def _acquire(self, name: str):
        for j in range(len(self.idle) - 1, -1, -1):
            if self.idle[j][0] == name:
                return self.idle.pop(j)[1]
        return self._build(name)

    def set_tasks(self, tasks: Sequence[Task]) -> None:
        if len(tasks) != self.n:
            raise ValueError(f"expected {self.n} tasks, got {len(tasks)}")
        for i, t in enumerate(tasks):
            if self.active[i] is not None and self.active_class[i] != t.env_name:
                self.idle.append((self.active_class[i], self.active[i]))
                self.active[i] = None
        for i, t in enumerate(tasks):
            if self.active[i] is None:
                self.active[i] = self._acquire(t.env_name)
                self.active_class[i] = t.env_name
            env = self.active[i]
            env.set_task(_with_observability(t, self.goal_observable))
            if env._partially_observable == self.goal_observable:
                raise RuntimeError(f"{t.env_name}: the env's goal observability is not the one "
                                   f"asked for (goal_observable={self.goal_observable})")
        while len(self.idle) > self.max_idle:
            self.idle.pop(0)[1].close()

    def reset(self, obs: np.ndarray) -> None:
        """obs (n, obs_dim) out."""
        for i, env in enumerate(self.active):
            if env is None:
                raise RuntimeError("reset before set_tasks")
            obs[i] = env.reset()[0]

    def step(self, actions: np.ndarray, obs: np.ndarray, next_obs: np.ndarray,
             reward: np.ndarray, success: np.ndarray, reset_after: bool) -> None:
        """actions (n, act_dim) in; next_obs, reward, success out; obs out if reset_after."""
        for i, env in enumerate(self.active):
            o, r, _terminated, _truncated, info = env.step(actions[i])
            next_obs[i] = o
            reward[i] = r
            success[i] = float(info["success"])
            if reset_after:
                obs[i] = env.reset()[0]

    def close(self) -> None:
        for env in self.active + [e for _, e in self.idle]:
            if env is not None:
                env.close()
        self.active = [None] * self.n
        self.idle = []


# --------------------------------------------------------------------------------------------
# Worker processes

_WIDTHS = {"actions": ACT_DIM, "obs": OBS_DIM, "next_obs": OBS_DIM, "reward": 1, "success": 1}


class _Buffers:
    """Numpy views (B, ...) float32 over the (shared or local) arrays."""

    def __init__(self, raw: dict, n_envs: int) -> None:
        def view(name: str) -> np.ndarray:
            a = np.frombuffer(raw[name], dtype=np.float32).reshape(n_envs, _WIDTHS[name])
            return a if _WIDTHS[name] > 1 else a[:, 0]

        self.actions = view("actions")
        self.obs = view("obs")
        self.next_obs = view("next_obs")
        self.reward = view("reward")
        self.success = view("success")


_STARTING = threading.local()
"""`.active` is True while this thread starts sampler workers (see _main_left_out)."""


def _preparation_data_without_main(original: Callable[[str], dict]) -> Callable[[str], dict]:
    """multiprocessing.spawn.get_preparation_data, less the parent's __main__ while this thread
    starts sampler workers; unchanged for every other process anyone starts."""

    def get_preparation_data(name: str) -> dict:
        data = original(name)
        if getattr(_STARTING, "active", False):
            # These keys make the child re-run the parent's main script (or `-m` module) as
            # __mp_main__ before it unpickles its target. Without a guard that re-run calls the
            # library again and dies in multiprocessing's bootstrap check (an empty-looking
            # RuntimeError, then "worker died"); with one it still costs the script's imports.
            data.pop("init_main_from_path", None)
            data.pop("init_main_from_name", None)
        return data

    get_preparation_data.__wrapped__ = original
    get_preparation_data.__doc__ = original.__doc__
    get_preparation_data.cfohlr_main_left_out = True  # installed once, however many samplers
    return get_preparation_data


@contextlib.contextmanager
def _main_left_out() -> Iterator[None]:
    """While active (this thread only), processes started through 'forkserver' or 'spawn' do not
    import the parent's __main__.

    Safe because a worker needs nothing from it: its target is _worker_main of this module and its
    arguments are shared arrays, a pipe and numbers. multiprocessing has no option for this, so
    its module-level get_preparation_data (looked up at each start by popen_forkserver and
    popen_spawn_posix) is wrapped once; the wrapper is a pass-through outside this block, and a
    thread-local flag (not a swap of sys.modules["__main__"], which Streamlit reassigns from its
    own threads) keeps other threads' process starts as they were.
    """
    from multiprocessing import spawn

    if not getattr(spawn.get_preparation_data, "cfohlr_main_left_out", False):
        spawn.get_preparation_data = _preparation_data_without_main(spawn.get_preparation_data)
    previous = getattr(_STARTING, "active", False)
    _STARTING.active = True
    try:
        yield
    finally:
        _STARTING.active = previous


def _limit_threads() -> None:
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = "1"
    # A worker never needs torch; but a 'fork' child inherits it (a 'forkserver' one does not:
    # the parent's __main__ is left out), and its threads would then compete with the others.
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)


_CMD_STEP = b"s"
_CMD_STEP_RESET = b"r"
_CMD_RESET = b"0"
_CMD_TASKS = b"t"
_CMD_QUIT = b"q"
_OK = b"k"
_ERR = b"e"


def _worker_main(conn, parent_end, raw: dict, n_envs: int, lo: int, hi: int, seed: int,
                 goal_observable: bool) -> None:
    if parent_end is not None:
        parent_end.close()  # 'fork': drop the inherited parent end, so EOF reaches us
    # Ctrl-C (SIGINT to the terminal's process group) and a SIGTERM sent to the whole group
    # (`kill -- -PGID`, batch schedulers) are the trainer's to handle: it finishes the iteration
    # on these workers, saves and closes them. A worker still ends when the trainer goes (EOF on
    # its pipe) or is SIGKILLed.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    _limit_threads()
    buf = _Buffers(raw, n_envs)
    sl = slice(lo, hi)
    block = _EnvBlock(hi - lo, seed, goal_observable)
    try:
        while True:
            try:
                msg = conn.recv_bytes()
            except (EOFError, OSError):
                return  # the parent is gone
            cmd = msg[:1]
            try:
                if cmd == _CMD_STEP or cmd == _CMD_STEP_RESET:
                    block.step(buf.actions[sl], buf.obs[sl], buf.next_obs[sl], buf.reward[sl],
                               buf.success[sl], cmd == _CMD_STEP_RESET)
                elif cmd == _CMD_RESET:
                    block.reset(buf.obs[sl])
                elif cmd == _CMD_TASKS:
                    block.set_tasks(pickle.loads(msg[1:]))
                elif cmd == _CMD_QUIT:
                    conn.send_bytes(_OK)
                    return
                else:
                    raise ValueError(f"unknown command {cmd!r}")
                conn.send_bytes(_OK)
            except Exception:  # noqa: BLE001 - any failure goes back to the parent, with traceback
                conn.send_bytes(_ERR + traceback.format_exc().encode())
    finally:
        block.close()


def _exit_description(exitcode: int | None) -> str:
    if exitcode is None:
        return "no exit code yet"
    if exitcode < 0:
        try:
            return f"killed by {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"killed by signal {-exitcode}"
    return f"exit code {exitcode}"


# --------------------------------------------------------------------------------------------
# The sampler


class Sampler:
    """Steps n_envs Meta-World envs in lock-step through meta-episodes of n_roll * horizon steps.

    n_workers=0 steps all envs in this process; otherwise n_workers processes (at most n_envs)
    each step a contiguous block of envs. goal_observable=True puts the goal into the obs (for
    tests with Meta-World's scripted experts); the default is the benchmarks' goal-hidden envs.
    step() = step_async() + step_wait(); between the two the caller may compute. Use as a
    context manager or call close().
    """

    obs_dim: int = OBS_DIM
    act_dim: int = ACT_DIM

    def __init__(
        self,
        n_envs: int,
        n_workers: int = 2,
        horizon: int = 500,
        n_roll: int = 2,
        seed: int = 0,
        *,
        goal_observable: bool = False,
        start_method: str = "forkserver",
    ) -> None:
        if n_envs < 1:
            raise ValueError(f"n_envs must be >= 1, got {n_envs}")
        if n_workers < 0:
            raise ValueError(f"n_workers must be >= 0 (0 = in-process), got {n_workers}")
        if not 1 <= horizon <= MAX_PATH_LENGTH:
            raise ValueError(f"horizon must be in 1..{MAX_PATH_LENGTH} (Meta-World's "
                             f"max_path_length), got {horizon}")
        if n_roll < 1:
            raise ValueError(f"n_roll must be >= 1, got {n_roll}")
        self.n_envs = n_envs
        self.n_workers = min(n_workers, n_envs)
        self.horizon = horizon
        self.n_roll = n_roll
        self.seed = seed
        self.goal_observable = goal_observable
        # Env rows [lo, hi) of each worker (one block of all envs in-process).
        self._bounds: list[tuple[int, int]] = [
            (int(b[0]), int(b[-1]) + 1)
            for b in np.array_split(np.arange(self.n_envs), max(self.n_workers, 1))]
        # Steps taken in this meta-episode (None: not reset yet), and the rollout index of the
        # step in flight (step_async without its step_wait yet; None: none).
        self._t: int | None = None
        self._in_flight: int | None = None
        self._tasks: tuple[TaskSpec, ...] | None = None
        self._closed = False
        self._procs: list = []
        self._conns: list = []
        self._block: _EnvBlock | None = None
        if self.n_workers == 0:
            local = {k: np.zeros(n_envs * w, np.float32) for k, w in _WIDTHS.items()}
            self._buf = _Buffers(local, n_envs)
            self._block = _EnvBlock(n_envs, seed, goal_observable)
        else:
            self._start_workers(start_method)

    @classmethod
    def from_config(cls, env: EnvConfig, launch: LaunchConfig, seed: int, *,
                    goal_observable: bool = False) -> Sampler:
        """A sampler laid out as an EnvConfig (n_envs, horizon, n_roll) and a LaunchConfig
        (n_workers) say; goal_observable: the experimental oracle (cfohlr.experimental.oracle)."""
        return cls(env.n_envs, launch.n_workers, env.horizon, env.n_roll, seed,
                   goal_observable=goal_observable)

    @classmethod
    def for_run(cls, cfg: Config) -> Sampler:
        """The sampler a training run's config implies: cfg.env's layout with cfg.launch's
        workers, seeded by cfg.seed, with goal-observable envs when the experimental oracle is on."""
        from cfohlr import experimental

        return cls.from_config(cfg.env, cfg.launch, cfg.seed,
                               goal_observable=experimental.goal_observable(cfg.experimental))

    def _start_workers(self, start_method: str) -> None:
        import multiprocessing as mp

        ctx = mp.get_context(start_method)
        if start_method == "forkserver":
            # The server imports metaworld once; each worker forks from it (no torch, no threads).
            ctx.set_forkserver_preload([__name__])
        raw = {k: ctx.RawArray("f", self.n_envs * w) for k, w in _WIDTHS.items()}
        self._buf = _Buffers(raw, self.n_envs)
        try:
            # No worker re-runs the caller's script: a notebook, a plain script or `python -m`
            # module without an `if __name__ == "__main__":` guard can create a Sampler.
            with _main_left_out():
                for w, (lo, hi) in enumerate(self._bounds):
                    parent_end, child_end = ctx.Pipe(duplex=True)
                    proc = ctx.Process(
                        target=_worker_main,
                        args=(child_end, parent_end if start_method == "fork" else None, raw,
                              self.n_envs, lo, hi, self.seed * 1000 + w, self.goal_observable),
                        name=f"cfohlr-sampler-{w}",
                        daemon=True,
                    )
                    proc.start()
                    child_end.close()  # so that the parent sees EOF once the worker is gone
                    self._procs.append(proc)
                    self._conns.append(parent_end)
        except BaseException:
            self._kill_workers()
            raise

    # -- public API ----------------------------------------------------------------------------

    @property
    def tasks(self) -> tuple[TaskSpec, ...] | None:
        """The tasks of the last set_tasks (None before)."""
        return self._tasks

    @property
    def t(self) -> int | None:
        """Steps taken in the current meta-episode (None before the first reset)."""
        return self._t

    @property
    def meta_episode_len(self) -> int:
        """T = n_roll * horizon steps."""
        return self.n_roll * self.horizon

    def worker_pids(self) -> list[int]:
        """Process ids of the workers (empty for n_workers=0)."""
        return [p.pid for p in self._procs]

    def set_tasks(self, tasks: Sequence[TaskSpec]) -> None:
        """Put one task on each env (len n_envs). Envs of a class seen before are reused, not
        rebuilt. Call reset() afterwards."""
        self._check_idle()
        tasks = tuple(tasks)
        if len(tasks) != self.n_envs:
            raise ValueError(f"set_tasks needs {self.n_envs} tasks (one per env), got {len(tasks)}")
        mw_tasks = [t.task for t in tasks]
        unknown = sorted({t.env_name for t in mw_tasks} - set(ALL_V3_ENVIRONMENTS))
        if unknown:
            raise ValueError(f"unknown Meta-World classes {unknown}; valid names are: "
                             + ", ".join(ALL_V3_ENVIRONMENTS))
        if self._block is not None:
            self._block.set_tasks(mw_tasks)
        else:
            for w, (lo, hi) in enumerate(self._bounds):
                self._send(w, _CMD_TASKS + pickle.dumps(mw_tasks[lo:hi]))
            self._collect(_SET_TASKS_TIMEOUT_S)
        self._tasks = tasks
        self._t = None

    def reset(self) -> np.ndarray:
        """Start a meta-episode on the current tasks: (B, obs_dim) float32 first observations."""
        self._check_idle()
        if self._tasks is None:
            raise RuntimeError("Sampler.reset() before set_tasks(): give every env a task first")
        if self._block is not None:
            self._block.reset(self._buf.obs)
        else:
            for w in range(self.n_workers):
                self._send(w, _CMD_RESET)
            self._collect(_STEP_TIMEOUT_S)
        self._t = 0
        return self._buf.obs.copy()

    def step(self, actions: np.ndarray) -> StepResult:
        """Step every env once with actions (B, act_dim) in [-1, 1] (clipped again here)."""
        self.step_async(actions)
        return self.step_wait()

    def step_async(self, actions: np.ndarray) -> None:
        """Send actions (B, act_dim) to the workers and return at once; finish with step_wait().
        (In-process, n_workers=0, the step runs here.)"""
        actions = np.asarray(actions, dtype=np.float32)
        if actions.shape != (self.n_envs, ACT_DIM):
            raise ValueError(f"actions must have shape ({self.n_envs}, {ACT_DIM}), "
                             f"got {actions.shape}")
        self._check_idle()
        if self._t is None:
            raise RuntimeError("Sampler.step() before reset(): call reset() to start a meta-episode")
        if self._t >= self.meta_episode_len:
            raise RuntimeError(f"the meta-episode is over ({self.meta_episode_len} steps); call "
                               "reset() (after set_tasks() to change tasks)")
        rollout_index = self._t // self.horizon
        self._t += 1
        reset_after = self._t % self.horizon == 0 and self._t < self.meta_episode_len
        buf = self._buf
        np.clip(actions, -1.0, 1.0, out=buf.actions)
        if self._block is not None:
            self._block.step(buf.actions, buf.obs, buf.next_obs, buf.reward, buf.success,
                             reset_after)
        else:
            cmd = _CMD_STEP_RESET if reset_after else _CMD_STEP
            for w in range(self.n_workers):
                self._send(w, cmd)
        self._in_flight = rollout_index

    def step_wait(self) -> StepResult:
        """Wait for the step started by step_async() and return its StepResult."""
        self._check_open()
        if self._in_flight is None:
            raise RuntimeError("step_wait() without a step_async() before it")
        if self._block is None:
            self._collect(_STEP_TIMEOUT_S)
        rollout_index, self._in_flight = self._in_flight, None
        assert self._t is not None
        rollout_end = self._t % self.horizon == 0
        meta_end = self._t == self.meta_episode_len
        buf = self._buf
        next_obs = buf.next_obs.copy()
        return StepResult(
            obs=buf.obs.copy() if rollout_end and not meta_end else next_obs.copy(),
            next_obs=next_obs,
            reward=buf.reward.copy(),
            success=buf.success.copy(),
            rollout_done=np.full(self.n_envs, rollout_end),
            meta_done=np.full(self.n_envs, meta_end),
            rollout_index=rollout_index,
        )

    def close(self) -> None:
        """Stop the workers and free the envs (idempotent)."""
        if self._closed:
            return
        self._closed = True
        if self._block is not None:
            self._block.close()
            return
        for conn in self._conns:
            try:
                conn.send_bytes(_CMD_QUIT)
            except OSError:
                pass
        deadline = time.monotonic() + 5.0
        for proc in self._procs:
            proc.join(timeout=max(0.0, deadline - time.monotonic()))
        self._kill_workers()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        # At interpreter exit the modules close() needs may already be gone.
        with contextlib.suppress(Exception):
            self.close()

    # -- worker plumbing -----------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise SamplerError("the sampler is closed; create a new one")

    def _check_idle(self) -> None:
        self._check_open()
        if self._in_flight is not None:
            raise RuntimeError("a step is in flight: call step_wait() first")

    def _kill_workers(self) -> None:
        for proc in self._procs:
            if proc.is_alive():
                proc.kill()
            proc.join(timeout=5.0)
        for conn in self._conns:
            conn.close()
        self._procs, self._conns = [], []

    def _fail(self, message: str) -> None:
        self._closed = True
        self._kill_workers()
        raise SamplerError(message + "; the sampler is closed, create a new one")

    def _describe(self, w: int) -> str:
        lo, hi = self._bounds[w]
        return f"sampler worker {w} (pid {self._procs[w].pid}, envs {lo}..{hi - 1})"

    def _died(self, w: int) -> None:
        self._procs[w].join(timeout=1.0)
        self._fail(f"{self._describe(w)} died ({_exit_description(self._procs[w].exitcode)})")

    def _send(self, w: int, msg: bytes) -> None:
        try:
            self._conns[w].send_bytes(msg)
        except OSError:
            self._died(w)

    def _collect(self, timeout: float) -> None:
        """Wait for the answer of every worker; raise SamplerError at once if one dies or fails."""
        ws = range(len(self._conns))
        pending = {w: self._conns[w] for w in ws}
        sentinels = {self._procs[w].sentinel: w for w in ws}
        deadline = time.monotonic() + timeout
        errors: list[str] = []
        try:
            self._wait_all(pending, sentinels, deadline, timeout, errors)
        except BaseException:
            # Interrupted (Ctrl-C) or failed: answers may still be in flight, so the workers can
            # no longer be trusted to be in step with us.
            if not self._closed:
                self._closed = True
                self._kill_workers()
            raise
        if errors:
            self._fail("\n".join(errors))

    def _wait_all(self, pending: dict, sentinels: dict, deadline: float, timeout: float,
                  errors: list[str]) -> None:
        while pending:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                names = ", ".join(self._describe(w) for w in pending)
                self._fail(f"{names} did not answer within {timeout:.0f} s")
            # Waits of at most _WAIT_SLICE_S: one that returns much later than asked means this
            # process was suspended (Ctrl-Z, SIGSTOP, a laptop's sleep), and that time is not
            # the workers' delay: they get the whole timeout again, so a resumed run carries on.
            asked = min(remaining, _WAIT_SLICE_S)
            began = time.monotonic()
            ready = mp_connection.wait(list(pending.values()) + list(sentinels), asked)
            if time.monotonic() - began - asked > _OVERSLEEP_S:
                deadline = time.monotonic() + timeout
            for w, conn in list(pending.items()):
                if conn in ready:
                    try:
                        msg = conn.recv_bytes()
                    except (EOFError, OSError):
                        self._died(w)
                    if msg[:1] == _ERR:
                        errors.append(f"{self._describe(w)} raised:\n{msg[1:].decode()}")
                    del pending[w]
            for r in ready:
                if r in sentinels:
                    self._died(sentinels[r])


def open_sampler(cfg: Config, n_tasks: int, *, n_envs: int | None = None,
                 n_workers: int | None = None, horizon: int | None = None,
                 n_roll: int | None = None, seed: int = 0, goal_observable: bool | None = None
                 ) -> Sampler:
    """A sampler for n_tasks meta-episodes laid out as the checkpoint's config says (n_envs at
    most n_tasks; horizon and n_roll overridable, e.g. short horizons in tests; goal_observable
    None = the config's)."""
    B = max(1, min(n_envs or cfg.env.n_envs, n_tasks))
    if n_workers is None:
        # Forkserver workers cost ~1 s to start: not worth it for a handful of envs.
        n_workers = cfg.launch.n_workers if B >= 4 else 0
    # Fewer envs per batch than tasks leaves envs idle in the last batch: balance the batches.
    B = math.ceil(n_tasks / math.ceil(n_tasks / B))
    if goal_observable is None:
        from cfohlr import experimental

        goal_observable = experimental.goal_observable(cfg.experimental)
    return Sampler(B, min(n_workers, B), horizon or cfg.env.horizon, n_roll or cfg.env.n_roll,
                   seed, goal_observable=goal_observable)
