"""The Ray rollout backend: rollout actors that run whole meta-episodes, and the learner's side.

Layout of one iteration (B = env.n_envs envs, T = n_roll * H steps, A = act_dim, F latent
features; n actors, actor i owning the contiguous envs env_blocks(B, n)[i], like the local
sampler's worker blocks):

    learner: noise (T, B, A) drawn from torch's RNG; ray.put({agent weights, obs_rms}) once
    actor i: loads the weights, runs cfohlr.rollout.run_batch on its b_i envs (the one acting
             loop; the envs step in the actor's process or in sampler workers of its own) with
             noise[:, block], returns its (T, b_i, ...) trajectories as numpy arrays
    learner: concatenates the blocks along B into a MetaEpisodeStorage (T, B, ...)

Same seeds -> same trajectories as the local sampler: Meta-World's resets are deterministic per
task, and the only random numbers the local loop draws are the policy noise, one
torch.randn_like(mean) of (B, A) per step on the agent's device. The learner draws exactly those
T tensors, in that order, on that device, and hands each actor its columns, so every env acts
with the number it would get locally and the learner's RNG ends where a local collect leaves it.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from cfohlr import experimental
from cfohlr.algo.storage import MetaEpisodeStorage
from cfohlr.config import Config, ConfigError
from cfohlr.models.factory import build_modules
from cfohlr.rollout import run_batch, storage_hook
from cfohlr.tasks import Sampler, TaskSpec

if TYPE_CHECKING:
    from cfohlr.models.normalization import RunningMeanStd

INSTALL_HINT = "pip install -e '.[distributed]'"

# Ray reads this switch when it is imported: "0" makes a single-machine Ray use the loopback
# address for every port it opens (its default is the machine's reachable IP, for clusters).
_LOOPBACK_SWITCH = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"

# Read by the raylet it starts: the niceness of Ray's worker processes.
_NICENESS = "RAY_worker_niceness"

STORAGE_FIELDS = tuple(f.name for f in dataclasses.fields(MetaEpisodeStorage) if f.name != "step")
"""The (T, B, ...) tensors of MetaEpisodeStorage, the ones an actor returns."""


class RayMissing(ConfigError):
    """The ray backend or `cfohlr sweep` was asked for, but Ray is not installed; one line."""


class RolloutWorkerError(RuntimeError):
    """A rollout actor died or raised during collect; one line naming the actor and its node."""


# --------------------------------------------------------------------------------------------
# Ray itself


def import_ray() -> Any:
    """The ray module; raises RayMissing (naming the pip command) when it is not installed.

    A process that starts its own Ray (RAY_ADDRESS unset) binds it to 127.0.0.1: the switch for
    that must be in the environment before ray is first imported, so it is set here."""
    if "ray" not in sys.modules and not os.environ.get("RAY_ADDRESS"):
        os.environ.setdefault(_LOOPBACK_SWITCH, "0")
    try:
        import ray
    except ImportError:
        raise RayMissing(f"the ray backend needs Ray, which is not installed: {INSTALL_HINT}") from None
    return ray


def local_cpus() -> int:
    """CPUs this process may run on (its affinity mask; os.cpu_count() where there is none)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def init_ray(num_cpus: int | None = None) -> bool:
    """Join the cluster RAY_ADDRESS names, or start a Ray on this machine alone (num_cpus
    default: the CPUs this process may use; no dashboard; ports on 127.0.0.1; workers at nice 0;
    actor output in Ray's session logs, not on this terminal). Returns True when this call started or joined
    Ray (the caller shuts it down), False when Ray was already initialised in this process."""
    ray = import_ray()
    if ray.is_initialized():
        return False
    common = {"log_to_driver": False, "logging_level": "WARNING"}
    address = os.environ.get("RAY_ADDRESS")
    if address:
        ray.init(address=address, **common)
    else:
        # Ray starts its workers at nice 15 by default: on a machine shared with anything else
        # (the learner, other runs) the rollout actors then got a third of the CPU a process
        # gets (docs/distributed.md); they are this run's main work, so they run at nice 0.
        os.environ.setdefault(_NICENESS, "0")
        ray.init(address="local", num_cpus=num_cpus or local_cpus(), include_dashboard=False,
                 _node_ip_address="127.0.0.1", **common)
    return True


def cpu_seconds(pids: Sequence[int]) -> float:
    """User + system CPU time so far of other processes (e.g. sampler workers; Linux /proc, 0
    elsewhere)."""
    total = 0.0
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return total


def env_blocks(n_envs: int, n_blocks: int) -> list[tuple[int, int]]:
    """Contiguous [lo, hi) env ranges of n_blocks groups (sizes differ by at most one), in the
    order the local sampler gives its workers."""
    if not 1 <= n_blocks <= n_envs:
        raise ValueError(f"need 1..{n_envs} blocks for {n_envs} envs, got {n_blocks}")
    return [(int(b[0]), int(b[-1]) + 1) for b in np.array_split(np.arange(n_envs), n_blocks)]


# --------------------------------------------------------------------------------------------
# The actor


def _pad_rows(x: Tensor, lo: int, n: int) -> Tensor:
    """x (b, ...) placed at rows lo..lo+b-1 of an (n, ...) tensor; the other rows repeat x[0]."""
    fill = x[:1].expand(n - x.shape[0], *x.shape[1:])
    return torch.cat([fill[:lo], x, fill[lo:]])


class _AsInLearnerBatch:
    """The agent acting on envs lo..lo+b-1 of the learner's B as if it acted on all B.

    CPU matrix kernels round a row's result differently for different batch sizes (the last bit
    of float32 moves between B = 2 and B = 4), so the actor's b rows are computed at their own
    positions inside a B-row batch; a row's result does not depend on the other rows' values,
    only on B and its position, so every number is the one the learner's batch gives. The t-th
    act() uses noise[t] (b, act_dim), the learner's draw for these envs. Costs B instead of b
    rows per forward pass: small next to stepping b envs (docs/distributed.md)."""

    def __init__(self, agent: Any, noise: Tensor, lo: int, n_envs: int) -> None:
        self._agent, self._noise, self._t = agent, noise, 0
        self._lo, self._n = lo, n_envs

    def _pad(self, x: Tensor | None) -> Tensor | None:
        return None if x is None else _pad_rows(x, self._lo, self._n)

    def _rows(self, x: Tensor) -> Tensor:
        return x[self._lo:self._lo + self._noise.shape[1]]

    def prior(self, batch: int) -> tuple[Tensor, Tensor]:
        feat, hidden = self._agent.prior(self._n)
        return self._rows(feat), self._rows(hidden)

    def encoder_step(self, next_obs: Tensor, action: Tensor, reward: Tensor, hidden: Tensor
                     ) -> tuple[Tensor, Tensor]:
        feat, hidden = self._agent.encoder_step(self._pad(next_obs), self._pad(action),
                                                self._pad(reward), self._pad(hidden))
        return self._rows(feat), self._rows(hidden)

    def act(self, obs: Tensor, feat: Tensor, instr: Tensor | None, deterministic: bool = False,
            noise: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        # The learner's draw for step t, whatever the loop offers (it draws none of its own for
        # an actor's in-process sampler, which steps lock-step).
        eps = self._noise[self._t]
        self._t += 1
        out = self._agent.act(self._pad(obs), self._pad(feat), self._pad(instr),
                              deterministic=deterministic, noise=self._pad(eps))
        return tuple(self._rows(x) for x in out)  # type: ignore[return-value]

    def __getattr__(self, name: str) -> Any:
        return getattr(self._agent, name)


class RolloutWorker:
    """A Ray actor: b envs and a CPU copy of the acting agent, loaded with the learner's weights
    at every collect. The envs step in the actor's own process (n_workers 0, one CPU), or in
    n_workers sampler processes of its own, as the local sampler steps them (n_workers CPUs)."""

    def __init__(self, cfg: Config, sizes: dict[str, int], block: tuple[int, int], seed: int,
                 n_workers: int = 0) -> None:
        """sizes: obs_dim, act_dim, instr_dim, n_components (the learner's); block: the [lo, hi)
        of cfg.env.n_envs this actor steps; seed: its envs'; n_workers: its sampler processes."""
        self.lo, n_envs, self.n_batch = block[0], block[1] - block[0], cfg.env.n_envs
        torch.set_num_threads(1)  # the actor acts on one thread; its CPUs step envs
        cpu_cfg = dataclasses.replace(cfg, launch=dataclasses.replace(cfg.launch, device="cpu"))
        self.agent, self.obs_rms, _ = build_modules(cpu_cfg, sizes["obs_dim"], sizes["act_dim"],
                                                    sizes["instr_dim"], sizes["n_components"])
        self.sampler = Sampler(n_envs, n_workers, cfg.env.horizon, cfg.env.n_roll, seed,
                               goal_observable=experimental.goal_observable(cfg.experimental))

    def node_id(self) -> str:
        """The Ray node this actor runs on."""
        import ray

        return ray.get_runtime_context().get_node_id()

    @torch.no_grad()
    def collect(self, weights: dict[str, Any], tasks: Sequence[TaskSpec], instr: Tensor | None,
                noise: np.ndarray) -> dict[str, Any]:
        """One meta-episode on this actor's envs. weights: {"agent": state_dict, "obs_rms":
        state_dict or None (raw policy obs), "training": the agent's mode}; tasks (b); instr
        (b, D) or None; noise (T, b, act_dim) float32. Returns {"storage": {field: (T, b, ...)},
        "final_obs": (b, obs_dim), "final_feat": (b, F)} as numpy, and "node_id", "collect_s"
        (wall) and "cpu_s" (CPU time of this process and its sampler workers)."""
        workers = self.sampler.worker_pids()
        t0, c0 = time.perf_counter(), time.process_time() + cpu_seconds(workers)
        self.agent.load_state_dict(weights["agent"])
        self.agent.train(weights["training"])
        obs_rms = None
        if weights["obs_rms"] is not None:
            self.obs_rms.load_state_dict(weights["obs_rms"])
            obs_rms = self.obs_rms
        T, b = noise.shape[:2]
        storage = MetaEpisodeStorage.empty(T, b, self.sampler.obs_dim, self.sampler.act_dim,
                                           self.agent.latent_feat_dim)
        agent = _AsInLearnerBatch(self.agent, torch.from_numpy(np.array(noise)), self.lo,
                                  self.n_batch)
        out = run_batch(agent, self.sampler, tasks, instr, obs_rms, on_step=storage_hook(storage))
        return {"storage": {f: getattr(storage, f).numpy() for f in STORAGE_FIELDS},
                "final_obs": out.final_obs.numpy(), "final_feat": out.final_feat.numpy(),
                "node_id": self.node_id(), "collect_s": time.perf_counter() - t0,
                "cpu_s": time.process_time() + cpu_seconds(workers) - c0}


# --------------------------------------------------------------------------------------------
# The learner's side


@dataclasses.dataclass
class CollectStats:
    """What the last collect moved and how long it took (docs/distributed.md's plan)."""

    wall_s: float
    """Learner's wall time of the whole collect (noise, put, actors, assembly)."""
    actor_s: list[float]
    """Each actor's time for its meta-episode, weights loading included."""
    actor_cpu_s: list[float]
    """Each actor's CPU time for it (below actor_s when the actor waited for a CPU)."""
    actor_steps: list[int]
    """Env steps each actor took (T * b_i)."""
    node_ids: list[str]
    weights_bytes: int
    """Payload of the one ray.put of the iteration (agent and obs_rms tensors)."""
    noise_bytes: int
    """Policy noise sent to the actors, all together (T * B * act_dim float32)."""
    returned_bytes: int
    """Trajectories returned by the actors, all together."""


def _nbytes(obj: Any) -> int:
    if isinstance(obj, Tensor):
        return obj.numel() * obj.element_size()
    if isinstance(obj, np.ndarray):
        return obj.nbytes
    if isinstance(obj, dict):
        return sum(_nbytes(v) for v in obj.values())
    return 0


class RayCollector:
    """Rollout actors for the n_envs envs of every iteration (see the module docstring)."""

    def __init__(self, cfg: Config, sizes: dict[str, int], n_actors: int, owns_ray: bool) -> None:
        """sizes: obs_dim, act_dim, instr_dim, n_components; owns_ray: close() shuts Ray down."""
        ray = import_ray()
        self.cfg = cfg
        self.sizes = sizes
        self.owns_ray = owns_ray
        self.blocks = env_blocks(cfg.env.n_envs, n_actors)
        self.n_workers = workers_per_actor(cfg, n_actors)
        self.last: CollectStats | None = None
        # SPREAD: on a cluster the actors go to as many nodes as have room, not all to the first.
        worker = ray.remote(num_cpus=max(1, self.n_workers), max_restarts=0)(RolloutWorker)
        self.actors = [worker.options(scheduling_strategy="SPREAD").remote(
                           cfg, sizes, (lo, hi), seed=cfg.seed * 1000 + i, n_workers=self.n_workers)
                       for i, (lo, hi) in enumerate(self.blocks)]
        # Wait for every actor to be placed and built, so a failure shows here and not mid-run.
        self.node_ids: list[str] = self._get([a.node_id.remote() for a in self.actors])
        self._closed = False

    @torch.no_grad()
    def collect(self, agent: Any, obs_rms: RunningMeanStd | None, tasks: Sequence[TaskSpec],
                instr: Tensor | None, noise_generator: torch.Generator | None = None
                ) -> tuple[MetaEpisodeStorage, Tensor, Tensor]:
        """One meta-episode on each of the B envs with the agent's current weights. obs_rms
        normalises the policy's obs (None: raw); tasks (B); instr (B, D) on the agent's device;
        noise_generator: the policy noise's generator, as run_batch takes it (None: torch's
        global RNG, as Agent.act draws it).
        Returns (storage (T, B, ...) on the CPU, full; final_obs (B, obs_dim) raw, the obs after
        the last step; final_feat (B, F) the belief after the last transition), both on the
        agent's device."""
        ray = import_ray()
        t0 = time.perf_counter()
        B, T = self.cfg.env.n_envs, self.cfg.env.meta_episode_len
        if len(tasks) != B:
            raise ValueError(f"collect needs {B} tasks (one per env), got {len(tasks)}")
        dev = next(agent.parameters()).device
        # The local loop's draws, in its order (module docstring): one (B, A) tensor per step.
        dtype = agent.log_std.dtype
        noise = torch.stack([torch.randn(B, self.sizes["act_dim"], device=dev, dtype=dtype,
                                         generator=noise_generator)
                             for _ in range(T)]).cpu().numpy()
        weights = {"agent": {k: v.detach().cpu() for k, v in agent.state_dict().items()},
                   "obs_rms": (None if obs_rms is None
                               else {k: v.cpu() for k, v in obs_rms.state_dict().items()}),
                   "training": agent.training}
        ref = ray.put(weights)  # once per iteration; every actor reads the same object
        rows = None if instr is None else instr.detach().cpu()
        results = self._get([
            actor.collect.remote(ref, list(tasks[lo:hi]), None if rows is None else rows[lo:hi],
                                 np.ascontiguousarray(noise[:, lo:hi]))
            for actor, (lo, hi) in zip(self.actors, self.blocks)])
        del ref
        storage = MetaEpisodeStorage(
            **{f: torch.from_numpy(np.concatenate([r["storage"][f] for r in results], axis=1))
               for f in STORAGE_FIELDS}, step=T)
        final_obs = torch.from_numpy(np.concatenate([r["final_obs"] for r in results])).to(dev)
        final_feat = torch.from_numpy(np.concatenate([r["final_feat"] for r in results])).to(dev)
        self.node_ids = [r["node_id"] for r in results]
        self.last = CollectStats(
            wall_s=time.perf_counter() - t0, actor_s=[r["collect_s"] for r in results],
            actor_cpu_s=[r["cpu_s"] for r in results],
            actor_steps=[T * (hi - lo) for lo, hi in self.blocks], node_ids=self.node_ids,
            weights_bytes=_nbytes(weights["agent"]) + _nbytes(weights["obs_rms"] or {}),
            noise_bytes=noise.nbytes,
            returned_bytes=sum(_nbytes(r["storage"]) + r["final_obs"].nbytes + r["final_feat"].nbytes
                               for r in results))
        return storage, final_obs, final_feat

    def _get(self, refs: list[Any]) -> list[Any]:
        """ray.get of one result per actor; a dead or failing actor becomes RolloutWorkerError."""
        ray = import_ray()
        try:
            return ray.get(refs)
        except (ray.exceptions.RayActorError, ray.exceptions.RayTaskError) as e:
            which = next((i for i, r in enumerate(refs) if _failed(ray, r)), None)
            name = f"rollout actor {which} (envs {self.blocks[which][0]}..{self.blocks[which][1] - 1})" \
                if which is not None else "a rollout actor"
            first = str(e).strip().splitlines()
            raise RolloutWorkerError(f"{name} failed: {first[-1] if first else type(e).__name__}"
                                     "; its traceback is in Ray's session logs") from e

    def close(self) -> None:
        """Stop the actors (and Ray, when open_collector started it); idempotent."""
        if getattr(self, "_closed", True):
            return
        self._closed = True
        ray = import_ray()
        for actor in self.actors:
            ray.kill(actor)
        self.actors = []
        if self.owns_ray:
            ray.shutdown()


def _failed(ray: Any, ref: Any) -> bool:
    try:
        ray.get(ref, timeout=0)
    except ray.exceptions.GetTimeoutError:
        return False
    except Exception:  # noqa: BLE001 - any failure marks this actor as the one that failed
        return True
    return False


def workers_per_actor(cfg: Config, n_actors: int) -> int:
    """Sampler processes of each actor: launch.n_workers shared among the actors (at most one per
    env); a share below 2 steps in the actor's own process (0): one worker would only add a pipe
    to the stepping the actor could do itself."""
    share = min(cfg.launch.n_workers // n_actors, cfg.env.n_envs // n_actors)
    return share if share >= 2 else 0


def n_actors_for(cfg: Config, cluster_cpus: int, nodes: int = 1) -> int:
    """launch.ray_actors, or (0) one per node of the cluster, at most n_envs (an actor then steps
    its share of launch.n_workers in sampler processes of its own: the faster layout, measured in
    docs/distributed.md); ConfigError when the asked number exceeds n_envs or the actors' CPUs
    (max(1, workers_per_actor) each) exceed the cluster's."""
    asked, n_envs = cfg.launch.ray_actors, cfg.env.n_envs
    if asked > n_envs:
        raise ConfigError(f"launch.ray_actors = {asked} exceeds env.n_envs = {n_envs}: each actor "
                          "needs at least one env")
    n = asked or max(1, min(n_envs, nodes))
    cpus = max(1, workers_per_actor(cfg, n))
    if n * cpus > cluster_cpus:
        raise ConfigError(f"launch.ray_actors = {n} of {cpus} CPU(s) each, but the Ray cluster has "
                          f"{cluster_cpus} CPUs (fewer actors or launch.n_workers, or more nodes)")
    return n


def open_collector(cfg: Config, obs_dim: int, act_dim: int, instr_dim: int, n_components: int
                   ) -> RayCollector:
    """Start or join Ray (init_ray) and place the rollout actors for cfg.env (n_envs envs in
    launch.ray_actors groups). Raises RayMissing when Ray is not installed, ConfigError when the
    cluster cannot hold the actors."""
    ray = import_ray()
    owns = init_ray()
    try:
        nodes = sum(1 for node in ray.nodes() if node.get("Alive"))
        n = n_actors_for(cfg, int(ray.cluster_resources().get("CPU", 0)), nodes)
        sizes = {"obs_dim": obs_dim, "act_dim": act_dim, "instr_dim": instr_dim,
                 "n_components": n_components}
        return RayCollector(cfg, sizes, n, owns)
    except BaseException:
        if owns:
            ray.shutdown()
        raise
