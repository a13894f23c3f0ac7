"""Task latents z_t along meta-episodes: collection (cached beside the checkpoint), 2-D
embeddings (t-SNE, PCA) and separation scores.

z_t is the posterior mean of q(z | h_t) (moment-matched over the mixture components), i.e.
`feat[..., :latent_dim]` of the Agent's latent features; t = 0 is the prior belief (the same for
every task), t = 1..T the belief after t transitions. The hierarchy the paper claims, "first by
category, then by instance", is measured by two silhouette scores: of the points labelled by
category, and, within each category, of its points labelled by instance.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cfohlr import checkpoint as ckpt_io
from cfohlr.progress import Progress, step_counter

# Reading a cached LatentSet and embedding it (the figures) import no torch or Meta-World; the
# functions that collect latents import cfohlr.rollout, cfohlr.tasks and cfohlr.language.

CACHE_DIR = "cache"
CACHE_VERSION = 1
VIEWS_DIR = "views"
"""Latent sets shipped with a checkpoint (`cfohlr ship`, `cfohlr latents --ship-view`), read
like the cache (the same file names) and kept in git, while cache/ is local and ignored."""
DEFAULT_VIEW: dict[str, Any] = {"split": "train", "goals": 3, "deterministic": True, "seed": 0}
"""The request the workbench's Latent space page opens with; shipped in views/ so that a shipped
checkpoint shows its latents on arrival."""
STEP_CHOICES = ("all", "last", "rollout_end")


@dataclass
class LatentSet:
    """Posterior means of z along N meta-episodes (one per task)."""

    z: np.ndarray
    """(N, T + 1, L) float32: row 0 the prior belief, row t after t transitions."""
    task_ids: list[str]
    """N ids "class/instance"."""
    categories: list[str]
    """N class names."""
    instances: np.ndarray
    """(N,) int: instance (goal) index within the class."""
    success: np.ndarray
    """(N, n_roll) float32 success per rollout of the meta-episodes the latents come from."""
    horizon: int
    n_roll: int
    split: str
    deterministic: bool
    probs: np.ndarray | None = None
    """(N, n_roll, K) float32 mixture weights q(y | h) at the end of each rollout, for
    checkpoints with a mixture latent (K > 1); None otherwise, and in views collected before
    they were kept."""
    source: Path | None = field(default=None, compare=False)
    """The file it was read from (load), where its 2-D embeddings are kept beside it."""

    @property
    def embedding_store(self) -> tuple[Path, ...]:
        """Where embed_2d keeps this set's embeddings: the folder of the file it was read from."""
        return () if self.source is None else (self.source.parent,)

    @property
    def n_steps(self) -> int:
        """T: transitions per meta-episode."""
        return self.z.shape[1] - 1

    def points(self, steps: str = "all", stride: int = 10, start: int = 1
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Points for a 2-D view: (X (P, L), episode index (P,), t (P,)).

        steps: "all" = t = start, start + stride, ... T; "last" = t = T; "rollout_end" = the end
        of every rollout (t = H, 2H, ...). start=1 skips the prior belief, shared by all tasks.
        """
        T = self.n_steps
        if steps == "all":
            if stride < 1:
                raise ValueError(f"stride must be >= 1, got {stride}")
            ts = np.arange(max(0, start), T + 1, stride)
        elif steps == "last":
            ts = np.array([T])
        elif steps == "rollout_end":
            ts = np.arange(1, self.n_roll + 1) * self.horizon
        else:
            raise ValueError(f"unknown steps {steps!r}; choose one of {', '.join(STEP_CHOICES)}")
        n = self.z.shape[0]
        ep = np.repeat(np.arange(n), len(ts))
        t = np.tile(ts, n)
        return self.z[ep, t], ep, t

    def save(self, path: str | Path) -> Path:
        """npz: arrays plus a JSON header (no pickle)."""
        path = Path(path)
        header = {"version": CACHE_VERSION, "task_ids": self.task_ids,
                  "categories": self.categories, "horizon": self.horizon, "n_roll": self.n_roll,
                  "split": self.split, "deterministic": self.deterministic}
        tmp = path.with_name(f".{path.stem}.tmp.npz")
        extra = {} if self.probs is None else {"probs": self.probs}
        np.savez_compressed(tmp, z=self.z, instances=self.instances, success=self.success,
                            header=np.array(json.dumps(header)), **extra)
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> LatentSet:
        """Inverse of save; ValueError for a file of another format."""
        with np.load(path, allow_pickle=False) as f:
            header = json.loads(str(f["header"]))
            if header.get("version") != CACHE_VERSION:
                raise ValueError(f"{path}: latent cache version {header.get('version')}, "
                                 f"expected {CACHE_VERSION}")
            return cls(f["z"], header["task_ids"], header["categories"], f["instances"],
                       f["success"], header["horizon"], header["n_roll"], header["split"],
                       header["deterministic"], f["probs"] if "probs" in f.files else None,
                       source=Path(path))


def request_key(ck: ckpt_io.Checkpoint | ckpt_io.CheckpointInfo, request: dict[str, Any]) -> str:
    """Hash of the checkpoint's identity and a request. The identity is its weights (the
    sha256 meta.json holds), save time and env steps, not its folder, so a shipped view keeps
    its key in every clone; a checkpoint without checksums (older) is keyed by its folder."""
    weights = (ck.meta.get("checksums") or {}).get("model.safetensors")
    ident = {"weights": weights or str(Path(ck.path).resolve()),
             "saved_at": ck.meta.get("saved_at"), "env_steps": ck.meta.get("env_steps"),
             "cache_version": CACHE_VERSION, "key": 2}
    blob = json.dumps({"checkpoint": ident, "request": request}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _selection(ck: ckpt_io.Checkpoint | ckpt_io.CheckpointInfo, bench: Any, tasks: Sequence[str] | None,
               split: str | None, classes: Sequence[str] | None, goals: int | None,
               deterministic: bool, horizon: int | None, seed: int
               ) -> tuple[tuple[Any, ...], int, Path]:
    """The tasks a latent request selects, its horizon and its cache file."""
    from cfohlr.tasks import TaskSelectionError, find_task, select_tasks

    if tasks is not None:
        specs = tuple(find_task(bench, t, split) for t in tasks)
    else:
        specs = select_tasks(bench, split or "train", classes, goals)
    if not specs:
        raise TaskSelectionError("no tasks selected")
    H = horizon or ck.cfg.env.horizon
    request = {"kind": "latents", "tasks": [f"{t.split}:{t.task_id}" for t in specs],
               "deterministic": deterministic, "horizon": H, "n_roll": ck.cfg.env.n_roll,
               "seed": seed}
    return specs, H, Path(ck.path) / CACHE_DIR / f"latents-{request_key(ck, request)}.npz"


def latents_cache_file(ck: ckpt_io.Checkpoint | ckpt_io.CheckpointInfo, *, split: str | None = None,
                       goals: int | None = 5, deterministic: bool = True, seed: int = 0,
                       horizon: int | None = None) -> Path:
    """Where collect_latents caches this request (it may not exist yet): a page can show a
    collection done before without running anything."""
    from cfohlr.tasks import load_benchmark

    return _selection(ck, load_benchmark(ck.cfg.env), None, split, None, goals, deterministic,
                      horizon, seed)[2]


def latents_stored(ck: ckpt_io.Checkpoint | ckpt_io.CheckpointInfo, **request: Any) -> bool:
    """Whether collect_latents would answer this request (latents_cache_file's arguments) from
    disk: a shipped view or the local cache."""
    file = latents_cache_file(ck, **request)
    return (Path(ck.path) / VIEWS_DIR / file.name).exists() or file.exists()


FIRST_VIEW_POINTS = 20
"""Points per meta-episode of the latent page's first view (its slider's default)."""


def store_default_view(ck: ckpt_io.Checkpoint, progress: bool | Progress | None = False,
                       cache: bool = True) -> Path:
    """Collect DEFAULT_VIEW's latents (from disk when stored and `cache`) and write them to
    CHECKPOINT/views/, where a shipped checkpoint carries them. Returns the file."""
    dest = Path(ck.path) / VIEWS_DIR / latents_cache_file(ck, **DEFAULT_VIEW).name
    latent = collect_latents(ck, progress=progress, cache=cache, **DEFAULT_VIEW)
    dest.parent.mkdir(exist_ok=True)
    latent.save(dest)
    store_first_embeddings(dataclasses.replace(latent, source=dest))
    return dest


def store_first_embeddings(view: LatentSet) -> None:
    """Keep beside a stored view the 2-D embeddings of the latent page's first figures (t-SNE,
    FIRST_VIEW_POINTS a meta-episode, all classes and the first class alone), so that it draws
    without running t-SNE."""
    x, ep, _ = view.points("all", max(1, view.n_steps // FIRST_VIEW_POINTS))
    embed_2d(x, "tsne", store=view.embedding_store)
    first = np.array(view.categories)[ep] == view.categories[0]
    if first.sum() >= 2:
        embed_2d(x[first], "tsne", store=view.embedding_store)


def collect_latents(checkpoint: str | Path | ckpt_io.Checkpoint | ckpt_io.CheckpointInfo,
                    tasks: Sequence[str] | None = None, *, split: str | None = None,
                    classes: Sequence[str] | None = None, goals: int | None = 5,
                    deterministic: bool = True, horizon: int | None = None, seed: int = 0,
                    n_envs: int | None = None, n_workers: int | None = None,
                    cache: bool = True, progress: bool | Progress | None = False
                    ) -> LatentSet:
    """Run one meta-episode per task and keep z_t at every step.

    tasks: ids ("push-v3/3", "test:reach-v3/0"; searched in `split`, or in both splits when
    None); when None, the first `goals` instances of `classes` (all classes of `split`, default
    train, when None). Results are cached in
    CHECKPOINT/cache/latents-<hash>.npz, keyed by the checkpoint and the request. progress: a
    tqdm bar (True), none, or a callable receiving the env steps of every step.
    """
    from cfohlr.tasks import load_benchmark

    # A folder or a CheckpointInfo is loaded only when the latents are not on disk: showing a
    # stored view needs no weights (and no torch).
    info = (checkpoint if isinstance(checkpoint, ckpt_io.Checkpoint | ckpt_io.CheckpointInfo)
            else ckpt_io.describe(checkpoint))
    bench = load_benchmark(info.cfg.env)
    specs, H, file = _selection(info, bench, tasks, split, classes, goals, deterministic,
                                horizon, seed)
    # A shipped view first, then the local cache. An old or torn cache file is dropped and
    # recomputed; a shipped one of an older format is left as it is (collected anew into cache/).
    for stored in ((Path(info.path) / VIEWS_DIR / file.name, file) if cache else ()):
        if not stored.exists():
            continue
        try:
            return LatentSet.load(stored)
        except (ValueError, OSError, KeyError):
            if stored == file:
                file.unlink(missing_ok=True)
    from cfohlr.language import embed_instructions
    from cfohlr.rollout import run_meta_episodes
    from cfohlr.tasks import open_sampler

    ck = (info if isinstance(info, ckpt_io.Checkpoint)
          else ckpt_io.load(info.path, device="cpu"))
    instr, _ = embed_instructions(ck.cfg, bench.instructions)
    with (step_counter(progress, len(specs) * H * ck.cfg.env.n_roll, "latents") as count,
          open_sampler(ck.cfg, len(specs), n_envs=n_envs, n_workers=n_workers, horizon=H,
                       seed=seed) as sampler):
        res = run_meta_episodes(ck.agent, specs, sampler, instr if ck.cfg.use_language else None,
                                ck.policy_obs_rms, deterministic=deterministic, seed=seed,
                                record_latents=True, progress=count)
    probs = None
    if ck.agent.n_components > 1 and res.feats is not None:
        # The feature layout [mean (L), logvar (L), q(y | h) (K)] (task_encoder.py).
        ends = np.arange(1, ck.cfg.env.n_roll + 1) * H
        probs = np.ascontiguousarray(res.feats[:, ends, 2 * res.latent_dim:], dtype=np.float32)
    out = LatentSet(np.ascontiguousarray(res.latents, dtype=np.float32),
                    [t.task_id for t in specs], [t.category for t in specs],
                    np.array([t.instance for t in specs]), res.success, H, ck.cfg.env.n_roll,
                    specs[0].split if len({t.split for t in specs}) == 1 else "mixed",
                    deterministic, probs)
    if cache:
        file.parent.mkdir(exist_ok=True)
        out.save(file)
    return out


# --------------------------------------------------------------------------------------------
# 2-D embeddings


EMBED_VERSION = 1
"""Bump when embed_2d's settings change: stored embeddings of another version are not read."""


def embed_2d(x: np.ndarray, method: str = "tsne", seed: int = 0, perplexity: float = 30.0,
             n_jobs: int | None = None, store: Sequence[Path] = ()) -> np.ndarray:
    """(P, L) points -> (P, 2) float32. method "tsne" (openTSNE) or "pca" (scikit-learn).

    store: folders holding embeddings computed before, each a file named by a hash of the
    points and the settings (embed-<hash>.npy), looked up in order; a new one is written to the
    first (a latent view's folder: the shipped views/ carry their first page's embeddings, so
    it draws on arrival without t-SNE).

    t-SNE settings (docs/benchmarks.md, "Analysis"): Barnes-Hut gradients with theta 0.8 and
    125 + 375 iterations (early exaggeration + main; openTSNE's defaults are 250 + 500): about
    twice as fast at the same cluster separation on these low-dimensional latents. openTSNE's
    FFT gradients and scikit-learn were slower on 2 cores; n_jobs defaults to 1 below 2,000
    points, where worker threads cost more than they save.
    """
    x = np.ascontiguousarray(x, dtype=np.float32)
    if x.ndim != 2 or x.shape[0] < 2:
        raise ValueError(f"need (P >= 2, L) points, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError("latents contain NaN or inf")
    settings = json.dumps([EMBED_VERSION, method, seed, perplexity, list(x.shape)])
    name = f"embed-{hashlib.sha256(x.tobytes() + settings.encode()).hexdigest()[:20]}.npy"
    for folder in store:
        try:
            xy = np.load(Path(folder) / name, allow_pickle=False)
            if xy.shape == (x.shape[0], 2):
                return xy.astype(np.float32)
        except (OSError, ValueError):
            continue
    xy = _embed(x, method, seed, perplexity, n_jobs)
    if store:
        with contextlib.suppress(OSError):
            folder = Path(store[0])
            folder.mkdir(parents=True, exist_ok=True)
            tmp = folder / f".{name}.{os.getpid()}.tmp"
            with open(tmp, "wb") as f:
                np.save(f, xy)
            os.replace(tmp, folder / name)
    return xy


def _embed(x: np.ndarray, method: str, seed: int, perplexity: float, n_jobs: int | None
           ) -> np.ndarray:
    if method == "pca":
        from sklearn.decomposition import PCA

        if x.shape[1] == 1:
            return np.concatenate([x, np.zeros_like(x)], axis=1)
        return PCA(n_components=2, random_state=seed).fit_transform(x).astype(np.float32)
    if method == "tsne":
        from openTSNE import TSNE

        if n_jobs is None:
            n_jobs = 1 if x.shape[0] < 2000 else min(2, os.cpu_count() or 1)
        # Perplexity must stay below the number of points (openTSNE would lower it, warning).
        perp = float(min(perplexity, max(1.0, (x.shape[0] - 1) / 3.0)))
        tsne = TSNE(perplexity=perp, n_jobs=n_jobs, random_state=seed, verbose=False,
                    negative_gradient_method="bh", theta=0.8, early_exaggeration_iter=125,
                    n_iter=375)
        return np.asarray(tsne.fit(x), dtype=np.float32)
    raise ValueError(f"unknown embedding method {method!r}; choose tsne or pca")


# --------------------------------------------------------------------------------------------
# Separation


@dataclass(frozen=True)
class SeparationScores:
    """Silhouette scores in [-1, 1] (higher: tighter, better separated clusters)."""

    category: float
    """Points labelled by category (the holistic view). NaN with fewer than 2 categories."""
    instance: dict[str, float]
    """Per category: its points labelled by instance (the local view); NaN if < 2 instances."""
    n_points: int

    @property
    def instance_mean(self) -> float:
        """Mean of the finite per-category instance scores (NaN if none)."""
        vals = [v for v in self.instance.values() if np.isfinite(v)]
        return float(np.mean(vals)) if vals else float("nan")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (NaN -> None)."""
        def clean(v: float) -> float | None:
            return None if not np.isfinite(v) else float(v)

        return {"category": clean(self.category),
                "instance": {k: clean(v) for k, v in self.instance.items()},
                "instance_mean": clean(self.instance_mean), "n_points": self.n_points}


def _silhouette(x: np.ndarray, labels: np.ndarray, sample: int, seed: int) -> float:
    from sklearn.metrics import silhouette_score

    n_labels = len(np.unique(labels))
    if n_labels < 2 or n_labels >= len(labels):
        return float("nan")
    # Silhouette is O(P^2): score a fixed random subsample of large sets.
    size = sample if len(labels) > sample else None
    try:
        return float(silhouette_score(x, labels, sample_size=size, random_state=seed))
    except ValueError:  # a subsample that drew a single label
        return float("nan")


def separation_scores(x: np.ndarray, category: Sequence[str] | np.ndarray,
                      instance: Sequence[Any] | np.ndarray, sample: int = 4000,
                      seed: int = 0) -> SeparationScores:
    """Silhouette of points x (P, L) by category, and by instance within each category."""
    x = np.asarray(x, dtype=np.float64)
    cat = np.asarray(category)
    inst = np.asarray(instance)
    if not len(x) == len(cat) == len(inst):
        raise ValueError(f"lengths differ: {len(x)} points, {len(cat)} categories, "
                         f"{len(inst)} instances")
    per: dict[str, float] = {}
    for c in dict.fromkeys(cat.tolist()):
        m = cat == c
        per[str(c)] = _silhouette(x[m], inst[m], sample, seed)
    return SeparationScores(_silhouette(x, cat, sample, seed), per, len(x))


def latent_scores(latents: LatentSet, steps: str = "all", stride: int = 10
                  ) -> SeparationScores:
    """separation_scores of a LatentSet's points (see LatentSet.points)."""
    x, ep, _ = latents.points(steps, stride)
    cats = np.array(latents.categories)[ep]
    return separation_scores(x, cats, latents.instances[ep])

