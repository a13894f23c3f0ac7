"""Recorded meta-episodes for the Replay page, under any instruction, cached beside the checkpoint.

`cfohlr.analysis.replay.record_episode` records a task under its own instruction and does not
look for an earlier recording; this adds both (CHECKPOINT/cache/replay-<hash>.npz, keyed like the
latent cache by the checkpoint's identity and the request). A shipped checkpoint may carry the
page's first recording (default_request) under the same name in CHECKPOINT/views/ (ship_view;
`python -m workbench.recordings CHECKPOINT`), read when the cache has none.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from cfohlr import checkpoint as ckpt_io
from cfohlr.analysis import gates, latents, replay
from cfohlr.progress import Progress
from cfohlr.tasks import find_task, open_sampler
from workbench import replay_player as rp
from workbench.replay_scene import BASE_FPS

Described = ckpt_io.Checkpoint | ckpt_io.CheckpointInfo
"""A loaded checkpoint, or its config and meta alone (no torch): enough to name its files."""


@dataclass(frozen=True)
class ReplayRequest:
    """Which meta-episode to record."""

    task: str
    """"test:push-v3/3": split, class and instance."""
    instruction: str | None = None
    """None: the task's own instruction."""
    deterministic: bool = True
    horizon: int | None = None
    """Steps per rollout; None: the checkpoint's."""
    seed: int = 0


def _instruction(ck: Described, request: ReplayRequest) -> tuple[str, str]:
    from cfohlr.tasks import load_benchmark

    spec = find_task(load_benchmark(ck.cfg.env), request.task)
    text = request.instruction if request.instruction is not None else spec.instruction
    return spec.instruction, " ".join(text.split())


def cache_file(ck: Described, request: ReplayRequest) -> Path:
    """Where the recording of this request is (or will be) cached."""
    _, text = _instruction(ck, request)
    key = {"kind": "replay", "task": request.task, "instruction": text,
           "deterministic": request.deterministic,
           "horizon": request.horizon or ck.cfg.env.horizon, "n_roll": ck.cfg.env.n_roll,
           "seed": request.seed, "format": replay.RECORDING_VERSION}
    return Path(ck.path) / latents.CACHE_DIR / f"replay-{latents.request_key(ck, key)}.npz"


def _shipped(cached: Path) -> Path:
    # The same name in CHECKPOINT/views/ as in CHECKPOINT/cache/.
    return cached.parent.parent / latents.VIEWS_DIR / cached.name


def view_file(ck: Described, request: ReplayRequest) -> Path:
    """Where a shipped checkpoint carries this request's recording (CHECKPOINT/views/, beside
    the latent view): read, never written by the page, never deleted."""
    return _shipped(cache_file(ck, request))


def stored_file(ck: Described, request: ReplayRequest) -> Path:
    """The file this request's recording is read from: the cache's (a recording made here),
    else the shipped one in views/, else the cache's, where Record will write it."""
    cached = cache_file(ck, request)
    shipped = _shipped(cached)
    return shipped if shipped.exists() and not cached.exists() else cached


def cached_recording(ck: Described, request: ReplayRequest) -> replay.Recording | None:
    """The recording of this request if it is on disk (a torn or old cache file is dropped; a
    shipped one that cannot be read is passed over)."""
    cached = cache_file(ck, request)
    for file in (cached, _shipped(cached)):
        if not file.exists():
            continue
        try:
            return replay.load_recording(file)
        except (ValueError, OSError, KeyError):
            if file == cached:
                file.unlink(missing_ok=True)
    return None


def default_request(ck: Described) -> ReplayRequest:
    """What the Replay page shows first: the task workbench.replay_player.select picks with
    nothing chosen (instance 0 of the first class of the test split, or of the train split
    without test tasks), under its own instruction, mean action, the checkpoint's horizon."""
    from cfohlr.tasks import load_benchmark

    classes = rp.classes_by_split(load_benchmark(ck.cfg.env))
    sel = rp.select({}, {}, classes, key_of=lambda names: rp.TASK_KEY)
    return ReplayRequest(f"{sel.split}:{sel.category}/{sel.instance}", None, True,
                         ck.cfg.env.horizon)


def ship_view(ck: ckpt_io.Checkpoint, progress: Progress | None = None) -> Path:
    """Record default_request (or take it from the cache) into CHECKPOINT/views/, where a
    shipped checkpoint carries it, so the Replay page shows the arm on arrival. Returns the
    file (about 1.6 MB for an ML1 reach episode of 2 x 500 steps)."""
    request = default_request(ck)
    rec = cached_recording(ck, request)
    if rec is None:
        rec = _run(ck, request, progress)
    dest = view_file(ck, request)
    dest.parent.mkdir(exist_ok=True)
    return rec.save(dest)


def record(ck: ckpt_io.Checkpoint, request: ReplayRequest, progress: Progress | None = None,
           reuse: bool = True) -> tuple[replay.Recording, Path]:
    """Record the request's meta-episode (or, with `reuse`, load it from the cache or the
    shipped views/); returns it and its cache file."""
    file = cache_file(ck, request)
    hit = cached_recording(ck, request) if reuse else None
    if hit is not None:
        return hit, file
    rec = _run(ck, request, progress)
    file.parent.mkdir(exist_ok=True)
    rec.save(file)
    return rec, file


def _run(ck: ckpt_io.Checkpoint, request: ReplayRequest, progress: Progress | None,
         render: tuple[int, int] | None = None, render_every: int = 1,
         render_quality: str = "full") -> replay.Recording:
    """Run the request's meta-episode through cfohlr.analysis.replay.record (not cached)."""
    from cfohlr.tasks import load_benchmark

    spec = find_task(load_benchmark(ck.cfg.env), request.task)
    original, text = _instruction(ck, request)
    instr = None
    if ck.cfg.use_language:
        emb, clean, _ = gates.embed(ck, [text])
        instr, text = emb[0], clean[0]
    H = request.horizon or ck.cfg.env.horizon
    n_roll = ck.cfg.env.n_roll
    rec = replay.record(
        ck.agent, spec, instr=instr, obs_rms=ck.policy_obs_rms,
        horizon=H, n_roll=n_roll, deterministic=request.deterministic, seed=request.seed,
        render=render, render_every=render_every, render_quality=render_quality,
        meta={"variant": ck.cfg.variant, "checkpoint": str(ck.path),
              "env_steps": ck.meta.get("env_steps"), "instruction": text,
              "original_instruction": original},
        sampler_factory=lambda: open_sampler(ck.cfg, 1, n_envs=1, n_workers=0, horizon=H,
                                             seed=request.seed),
        progress=progress)
    return rec


# ------------------------------------------------------------------------------ videos

VIDEO_SIZE = (240, 320)
"""(height, width) of each recording's picture in an exported video."""


def video_file(ck: Described, requests: Sequence[ReplayRequest], fmt: str,
               every: int, quality: str = "fast") -> Path:
    """Where the video of these recordings (one, or a pair side by side) is cached."""
    names = "+".join(cache_file(ck, r).stem.removeprefix("replay-") for r in requests)
    return Path(ck.path) / latents.CACHE_DIR / f"video-{names}-{every}-{quality}.{fmt}"


def render_video(ck: ckpt_io.Checkpoint, requests: Sequence[ReplayRequest], fmt: str = "gif",
                 every: int = 4, progress: Progress | None = None, quality: str = "fast"
                 ) -> Path:
    """The requests' meta-episodes as a GIF or MP4 (two side by side: original | edited),
    every `every`-th frame at the replay's speed-1 pace, at render quality `quality`
    (cfohlr.analysis.replay.RENDER_QUALITIES); cached beside the checkpoint.

    MuJoCo's offscreen renderer needs the recorded state, not just the geom poses the
    recording keeps, so each meta-episode is run again with rendering (the same request, so
    the same episode: same seed, same actions when deterministic).
    """
    if fmt not in replay.video_formats():
        raise RuntimeError(replay.MP4_HINT if fmt == "mp4" else f"unknown video format {fmt!r}")
    file = video_file(ck, requests, fmt, every, quality)
    if file.exists():
        return file
    clips = []
    for i, request in enumerate(requests):
        # Each run reports its own 0..1; the bar shows the whole export.
        part = None if progress is None else (
            lambda f, i=i: progress((i + f) / len(requests)))
        clips.append(_run(ck, request, part, render=VIDEO_SIZE, render_every=every,
                          render_quality=quality).frames)
    frames = clips[0] if len(clips) == 1 else replay.side_by_side(clips[0], clips[1])
    file.parent.mkdir(exist_ok=True)
    tmp = file.with_name(f".{file.stem}.tmp{file.suffix}")
    replay.write_video(frames, tmp, fps=BASE_FPS / every)
    tmp.replace(file)
    return file


def main(argv: Sequence[str] | None = None) -> None:
    """`python -m workbench.recordings CHECKPOINT...`: store each checkpoint's first Replay
    recording in its views/ (see ship_view)."""
    import argparse

    parser = argparse.ArgumentParser(
        prog="python -m workbench.recordings",
        description="Store the Replay page's first recording (default_request) in "
                    "CHECKPOINT/views/, so the page shows it on arrival.")
    parser.add_argument("checkpoints", nargs="+", type=Path)
    args = parser.parse_args(argv)
    for path in args.checkpoints:
        try:
            ck = ckpt_io.load(path)
        except ckpt_io.CheckpointError as e:
            raise SystemExit(f"error: {e}") from None
        file = ship_view(ck)
        print(f"{file} ({file.stat().st_size / 1e6:.2f} MB): {default_request(ck).task}")


if __name__ == "__main__":
    main()
