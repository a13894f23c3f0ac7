"""The ray rollout backend (cfohlr.distributed): the same trajectories as the local sampler, a
training run through `cfohlr train --launch.backend ray`, actors on two nodes of a local cluster, and
the one-line error without Ray. Each test starts its own Ray (a few seconds on this machine) and
leaves none running."""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from needs import missing

from cfohlr import checkpoint as ckpt_io
from cfohlr import cli
from cfohlr.algo.storage import MetaEpisodeStorage
from cfohlr.config import ConfigError, preset
from cfohlr.distributed import (
    RayMissing,
    env_blocks,
    import_ray,
    init_ray,
    n_actors_for,
    open_collector,
    workers_per_actor,
)
from cfohlr.distributed.collector import INSTALL_HINT, STORAGE_FIELDS
from cfohlr.rollout import run_batch, storage_hook
from cfohlr.train import Trainer

try:
    ray = import_ray()  # before any other import of ray: a local Ray then binds to 127.0.0.1
except RayMissing:
    missing("ray", "make setup (pip install -e '.[dev]'), or pip install -e '.[distributed]'")

H = 10  # short rollouts: 2 * H steps per meta-episode


def _smoke(backend: str, actors: int = 0, workers: int = 0, variant: str = "varibad"):
    base = preset("smoke")
    return dataclasses.replace(
        base, variant=variant, env=dataclasses.replace(base.env, horizon=H),
        launch=dataclasses.replace(base.launch, backend=backend, ray_actors=actors, n_workers=workers))


@pytest.fixture(autouse=True)
def no_ray_left() -> Iterator[None]:
    yield
    running = ray.is_initialized()
    if running:
        ray.shutdown()
    assert not running, "a test left Ray running"


@pytest.mark.parametrize(("actors", "workers", "blocks", "actor_workers"), [
    (2, 0, [(0, 2), (2, 4)], 0),  # two actors stepping their envs in-process
    # one actor stepping its envs in two sampler processes of its own (slow: the same collect
    # path as above with sampler workers, which tests/test_sampler.py covers locally)
    pytest.param(1, 2, [(0, 4)], 2, marks=pytest.mark.slow),
])
def test_ray_collect_is_the_local_collect(tmp_path: Path, actors: int, workers: int,
                                          blocks: list[tuple[int, int]], actor_workers: int) -> None:
    local = Trainer(_smoke("local"), tmp_path / "local", quiet=True)
    remote = Trainer(_smoke("ray", actors=actors, workers=workers), tmp_path / "ray", quiet=True)
    try:
        assert remote.remote.owns_ray  # RAY_ADDRESS unset: it started a Ray of its own
        assert remote.remote.blocks == blocks and remote.remote.n_workers == actor_workers
        remote.agent.load_state_dict(local.agent.state_dict())
        tasks = local.task_sampler.sample()
        torch.manual_seed(7)
        a = local.collect(tasks)
        rng_local = torch.get_rng_state()
        torch.manual_seed(7)
        b = remote.collect(tasks)
        # Bit for bit, every stored field and the bootstrap value; and the learner's RNG is where
        # the local loop leaves it, so the updates after the collect draw the same numbers.
        for name in STORAGE_FIELDS:
            assert torch.equal(getattr(a.storage, name), getattr(b.storage, name)), name
        assert b.storage.full
        assert torch.equal(a.last_value, b.last_value)
        assert torch.equal(rng_local, torch.get_rng_state())
        stats = remote.remote.last
        assert stats.actor_steps == [2 * H * (hi - lo) for lo, hi in blocks]
        assert stats.weights_bytes == sum(v.numel() * v.element_size()
                                          for v in [*remote.agent.state_dict().values(),
                                                    *remote.obs_rms.state_dict().values()])
        assert stats.returned_bytes > 0 and stats.noise_bytes == 2 * H * 4 * 4 * 4
        # The noise from a generator of its own, as run_batch takes it; the
        # global RNG is then left alone.
        instr = torch.stack([local.instr[t.category] for t in tasks])
        ref = MetaEpisodeStorage.empty(2 * H, 4, 39, 4, local.agent.latent_feat_dim)
        run_batch(local.agent, local.sampler, tasks, instr, local.obs_rms, on_step=storage_hook(ref),
                  noise_generator=torch.Generator().manual_seed(3))
        before = torch.get_rng_state()
        got, _, _ = remote.remote.collect(remote.agent, remote.obs_rms, tasks, instr,
                                          noise_generator=torch.Generator().manual_seed(3))
        assert all(torch.equal(getattr(ref, f), getattr(got, f)) for f in STORAGE_FIELDS)
        assert torch.equal(before, torch.get_rng_state())
    finally:
        remote.remote.close()
        for t in (local, remote):
            t.sampler.close()
            t.lock.release()
    assert not ray.is_initialized()  # close() shut down the Ray it started


def test_cli_train_with_the_ray_backend_writes_the_local_runs_checkpoint(tmp_path: Path) -> None:
    args = ["--preset", "smoke", "--variant", "varibad", "--env.horizon", str(H),
            "--train.total-env-steps", str(2 * 4 * 2 * H), "--quiet"]
    assert cli.main(["train", *args, "--launch.backend", "ray", "--out", str(tmp_path / "ray")]) == 0
    assert cli.main(["train", *args, "--out", str(tmp_path / "local")]) == 0
    ck = ckpt_io.load(tmp_path / "ray" / "checkpoint")
    ref = ckpt_io.load(tmp_path / "local" / "checkpoint")
    assert ck.cfg.launch.backend == "ray" and ck.meta["env_steps"] == 2 * 4 * 2 * H
    ours, theirs = ck.agent.state_dict(), ref.agent.state_dict()
    assert all(torch.equal(ours[k], theirs[k]) for k in theirs)  # same seed, same run


@pytest.mark.slow
def test_sigterm_to_a_ray_backend_trainer_saves_and_stops_ray(tmp_path: Path) -> None:
    """SIGTERM to `cfohlr train --launch.backend ray`: the iteration finishes, the checkpoint is
    saved, exit 143, and the Ray it started is gone (no raylet of its session left)."""
    import os
    import signal
    import subprocess
    import time

    out = tmp_path / "run"
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    proc = subprocess.Popen([sys.executable, "-m", "cfohlr", "train", "--preset", "smoke", "--variant",
                             "varibad", "--launch.backend", "ray", "--env.horizon", str(H),
                             "--train.total-env-steps", "1000000", "--launch.checkpoint-every", "1000",
                             "--quiet", "--out", str(out)], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 300
        while not (out / "progress.csv").exists() and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.5)
        assert proc.poll() is None, proc.stdout.read()
        proc.send_signal(signal.SIGTERM)
        output, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, output
    meta = ckpt_io.read_meta(out / "checkpoint")
    assert meta["env_steps"] > 0 and meta["env_steps"] % (4 * 2 * H) == 0
    # The raylet of the Ray it started names the session by the trainer's PID.
    leftover = subprocess.run(["pgrep", "-f", f"_{proc.pid}/sockets/raylet"], capture_output=True,
                              text=True)
    assert leftover.stdout == ""


@pytest.mark.slow  # a second Ray node costs half a minute; the one-node tests cover the collector
def test_two_node_cluster_collects_from_actors_on_both_nodes(tmp_path: Path) -> None:
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    try:
        cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        ray.init(address=cluster.address, log_to_driver=False, logging_level="WARNING")
        nodes = {n["NodeID"] for n in ray.nodes() if n["Alive"]}
        assert len(nodes) == 2
        base = preset("ml1")
        cfg = dataclasses.replace(
            base, variant="varibad",
            env=dataclasses.replace(base.env, horizon=5, n_envs=4, instances_per_category=4),
            launch=dataclasses.replace(base.launch, backend="ray", ray_actors=2))
        trainer = Trainer(cfg, tmp_path / "run", quiet=True)
        try:
            assert not trainer.remote.owns_ray  # joined the cluster this process connected to
            row = trainer.iteration()
            assert row["env_steps"] == 4 * 2 * 5
            assert set(trainer.remote.node_ids) == nodes  # one actor on each node
        finally:
            trainer.remote.close()
            trainer.sampler.close()
            trainer.lock.release()
        ray.shutdown()
    finally:
        cluster.shutdown()


def test_without_ray_the_backend_says_how_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    with pytest.raises(RayMissing) as err:
        open_collector(_smoke("ray"), 39, 4, 0, 1)
    assert isinstance(err.value, ConfigError)  # the CLI prints it as one line
    assert INSTALL_HINT in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(RayMissing):
        init_ray()


def test_actor_counts_and_env_blocks() -> None:
    cfg = _smoke("ray")  # 4 envs
    assert n_actors_for(cfg, cluster_cpus=2) == 1  # default: one actor per node
    assert n_actors_for(cfg, cluster_cpus=16, nodes=3) == 3
    assert n_actors_for(cfg, cluster_cpus=16, nodes=8) == 4  # at most one actor per env
    with pytest.raises(ConfigError, match="exceeds env.n_envs"):
        n_actors_for(dataclasses.replace(cfg, launch=dataclasses.replace(cfg.launch, ray_actors=5)), 16)
    with pytest.raises(ConfigError, match="has 2 CPUs"):
        n_actors_for(dataclasses.replace(cfg, launch=dataclasses.replace(cfg.launch, ray_actors=3)), 2)
    # launch.n_workers is shared among the actors; a share below 2 steps in the actor itself.
    wide = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, n_envs=8),
                               launch=dataclasses.replace(cfg.launch, n_workers=8))
    assert [workers_per_actor(wide, n) for n in (1, 2, 4, 8)] == [8, 4, 2, 0]
    two = dataclasses.replace(wide, launch=dataclasses.replace(wide.launch, ray_actors=2))
    assert n_actors_for(two, 8) == 2
    with pytest.raises(ConfigError, match="of 4 CPU"):
        n_actors_for(two, 6)
    assert env_blocks(5, 2) == [(0, 3), (3, 5)]
    with pytest.raises(ValueError):
        env_blocks(2, 3)
