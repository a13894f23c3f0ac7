"""Record one meta-episode headlessly: the MuJoCo geometry once, every geom's pose per frame,
rewards, success, latents z_t and gate weights; saved as one npz that loads without MuJoCo.

Frames: each rollout k contributes its reset frame (step 0) and one frame after each of its H
steps, so a meta-episode has n_roll * (H + 1) frames. The sampler resets an env inside the step
that ends a rollout; the recorder snapshots the poses just before that reset, so the last frame
of a rollout shows where the arm ended, and the next frame shows the reset.

Geometry (MuJoCo conventions, model frame): geom_type (mjtGeom: 0 plane, 2 sphere, 3 capsule,
4 ellipsoid, 5 cylinder, 6 box, 7 mesh), geom_size (half-sizes / radius, half-length), geom_rgba
(the material colour where the geom uses the model's default grey), geom_group (visual groups
0-2; 3 and up are collision-only in Meta-World's models), geom_mesh (mesh id or -1), meshes as
concatenated mesh_vert (V, 3) / mesh_face (F, 3) with per-mesh offsets (faces index the mesh's
own vertices). Poses: geom_xpos (frames, G, 3) metres in the world frame, geom_xmat
(frames, G, 9) row-major rotation matrices.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cfohlr.progress import Progress, step_counter

# Only numpy at import time: load_recording must work where MuJoCo, metaworld or torch are not
# installed (a viewer machine); the recording side imports them when it runs.
if TYPE_CHECKING:
    import torch

    from cfohlr import checkpoint as ckpt_io
    from cfohlr.rollout import AgentStep
    from cfohlr.tasks import Sampler, StepResult, TaskSpec

RECORDING_FORMAT = "cfohlr-recording"
RECORDING_VERSION = 1
_DEFAULT_GREY = np.array([0.5, 0.5, 0.5, 1.0])


class RenderUnavailableError(RuntimeError):
    """No OpenGL context for offscreen rendering (set MUJOCO_GL=egl or osmesa before start)."""


@dataclass
class Recording:
    """A recorded meta-episode; every array is numpy (no MuJoCo needed to read it)."""

    meta: dict[str, Any]
    """task_id, category, instance, instruction, horizon, n_roll, deterministic, variant,
    checkpoint, geom_names, body_names (per geom), site_names, latent_dim."""
    geometry: dict[str, np.ndarray]
    """geom_type, geom_size, geom_rgba, geom_group, geom_mesh, geom_body, site_type, site_size,
    site_rgba, mesh_vert, mesh_face, mesh_vertadr, mesh_vertnum, mesh_faceadr, mesh_facenum."""
    rollout: np.ndarray
    """(F,) int: rollout index of each frame."""
    step: np.ndarray
    """(F,) int: 0 = reset frame, 1..H = after that step of the rollout."""
    reward: np.ndarray
    """(F,) float32: reward of the step that produced the frame (0 at reset frames)."""
    success: np.ndarray
    """(F,) float32: info["success"] of that step (0 at reset frames)."""
    action: np.ndarray
    """(F, act_dim) float32: the clipped action of that step (0 at reset frames)."""
    z: np.ndarray
    """(F, L) float32: posterior mean of z after the transitions up to this frame."""
    geom_xpos: np.ndarray
    """(F, G, 3) float32."""
    geom_xmat: np.ndarray
    """(F, G, 9) float32."""
    site_xpos: np.ndarray
    """(F, S, 3) float32 (the goal and object markers)."""
    gate: np.ndarray | None = None
    """(K,) gate weights of the instruction, gated variants only."""
    frames: np.ndarray | None = field(default=None, repr=False)
    """(ceil(F / render_every), height, width, 3) uint8 rendered images of frames 0,
    render_every, 2 * render_every, ... (meta["render_every"]), when rendered."""

    @property
    def n_frames(self) -> int:
        return int(self.rollout.shape[0])

    def rollout_success(self) -> np.ndarray:
        """(n_roll,) float32: success at any step of each rollout."""
        n_roll = int(self.meta["n_roll"])
        return np.array([self.success[self.rollout == k].max(initial=0.0) for k in range(n_roll)],
                        np.float32)

    def rollout_return(self) -> np.ndarray:
        """(n_roll,) float64: summed reward of each rollout."""
        n_roll = int(self.meta["n_roll"])
        return np.array([self.reward[self.rollout == k].sum(dtype=np.float64)
                         for k in range(n_roll)])

    def save(self, path: str | Path) -> Path:
        """Write one compressed npz (no pickle); returns the path."""
        path = Path(path)
        arrays = {f"geometry.{k}": v for k, v in self.geometry.items()}
        for name in ("rollout", "step", "reward", "success", "action", "z", "geom_xpos",
                     "geom_xmat", "site_xpos"):
            arrays[name] = getattr(self, name)
        if self.gate is not None:
            arrays["gate"] = self.gate
        if self.frames is not None:
            arrays["frames"] = self.frames
        header = {"format": RECORDING_FORMAT, "version": RECORDING_VERSION, **self.meta}
        arrays["header"] = np.array(json.dumps(header))
        tmp = path.with_name(f".{path.stem}.tmp.npz")
        np.savez_compressed(tmp, **arrays)
        tmp.replace(path)
        return path


def load_recording(path: str | Path) -> Recording:
    """Read a recording written by Recording.save (numpy only)."""
    with np.load(path, allow_pickle=False) as f:
        if "header" not in f.files:
            raise ValueError(f"{path} is not a CFOHLR recording (no header)")
        header = json.loads(str(f["header"]))
        if header.get("format") != RECORDING_FORMAT:
            raise ValueError(f"{path} is not a CFOHLR recording (format {header.get('format')!r})")
        if int(header.get("version", 0)) > RECORDING_VERSION:
            raise ValueError(f"{path} has recording version {header['version']}, newer than "
                             f"this cfohlr reads ({RECORDING_VERSION})")
        meta = {k: v for k, v in header.items() if k not in ("format", "version")}
        geometry = {k.split(".", 1)[1]: f[k] for k in f.files if k.startswith("geometry.")}
        get = {k: f[k] for k in f.files if not k.startswith("geometry.") and k != "header"}
    return Recording(meta, geometry, get["rollout"], get["step"], get["reward"], get["success"],
                     get["action"], get["z"], get["geom_xpos"], get["geom_xmat"],
                     get["site_xpos"], get.get("gate"), get.get("frames"))


# --------------------------------------------------------------------------------------------
# Geometry and poses from a live env


def geometry_of(model: Any) -> tuple[dict[str, np.ndarray], dict[str, list[str]]]:
    """Static geometry arrays and names of a mujoco.MjModel."""
    import mujoco

    rgba = np.array(model.geom_rgba, np.float32)
    matid = np.array(model.geom_matid)
    # MuJoCo draws a geom in its material's colour when the geom keeps the default rgba.
    use_mat = (matid >= 0) & np.all(np.isclose(rgba, _DEFAULT_GREY), axis=1)
    rgba[use_mat] = np.array(model.mat_rgba, np.float32)[matid[use_mat]]
    mesh = np.where(np.array(model.geom_type) == mujoco.mjtGeom.mjGEOM_MESH,
                    np.array(model.geom_dataid), -1)
    geometry = {
        "geom_type": np.array(model.geom_type, np.int8),
        "geom_size": np.array(model.geom_size, np.float32),
        "geom_rgba": rgba,
        "geom_group": np.array(model.geom_group, np.int8),
        "geom_mesh": mesh.astype(np.int32),
        "geom_body": np.array(model.geom_bodyid, np.int32),
        "site_type": np.array(model.site_type, np.int8),
        "site_size": np.array(model.site_size, np.float32),
        "site_rgba": np.array(model.site_rgba, np.float32),
        "mesh_vert": np.array(model.mesh_vert, np.float32),
        "mesh_face": np.array(model.mesh_face, np.int32),
        "mesh_vertadr": np.array(model.mesh_vertadr, np.int32),
        "mesh_vertnum": np.array(model.mesh_vertnum, np.int32),
        "mesh_faceadr": np.array(model.mesh_faceadr, np.int32),
        "mesh_facenum": np.array(model.mesh_facenum, np.int32),
    }

    def names(kind: Any, n: int) -> list[str]:
        return [mujoco.mj_id2name(model, kind, i) or "" for i in range(n)]

    body = names(mujoco.mjtObj.mjOBJ_BODY, model.nbody)
    labels = {"geom_names": names(mujoco.mjtObj.mjOBJ_GEOM, model.ngeom),
              "body_names": [body[b] for b in model.geom_bodyid],
              "site_names": names(mujoco.mjtObj.mjOBJ_SITE, model.nsite),
              "camera_names": names(mujoco.mjtObj.mjOBJ_CAMERA, model.ncam)}
    return geometry, labels


def mesh_of(rec: Recording, mesh_id: int) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) and faces (F, 3) of one mesh of a recording (mesh frame)."""
    g = rec.geometry
    va, vn = int(g["mesh_vertadr"][mesh_id]), int(g["mesh_vertnum"][mesh_id])
    fa, fn = int(g["mesh_faceadr"][mesh_id]), int(g["mesh_facenum"][mesh_id])
    return g["mesh_vert"][va:va + vn], g["mesh_face"][fa:fa + fn]


def in_process_env(sampler: Sampler, index: int = 0) -> Any:
    """The Meta-World env of slot `index` of an in-process sampler (n_workers=0)."""
    # The Sampler keeps its in-process envs in _block.active (no public accessor yet).
    block = getattr(sampler, "_block", None)
    active = getattr(block, "active", None)
    if block is None or active is None:
        raise RuntimeError("recording needs an in-process sampler (n_workers=0): the envs of "
                           "worker processes cannot be read from here")
    env = active[index]
    if env is None:
        raise RuntimeError("the sampler has no task on that env yet (set_tasks first)")
    return env


class _Recorder:
    """Collects frames from the rollout hooks."""

    def __init__(self, sampler: Sampler, latent_dim: int, render: tuple[int, int] | None,
                 camera: str, render_every: int = 1, render_quality: str = "full") -> None:
        self.sampler = sampler
        self.render_quality = render_quality
        self.latent_dim = latent_dim
        self.render = render
        self.render_every = max(1, int(render_every))
        self.camera = camera
        self.env: Any = None
        self.renderer: Any = None
        self.pre_reset: tuple | None = None
        self.rows: dict[str, list] = {k: [] for k in ("rollout", "step", "reward", "success",
                                                      "action", "z", "geom_xpos", "geom_xmat",
                                                      "site_xpos", "frames")}
        self.geometry: dict[str, np.ndarray] = {}
        self.labels: dict[str, list[str]] = {}

    def _snapshot(self) -> tuple:
        d = self.env.data
        frame = None
        # Every snapshot is of the frame added next (a step's, or the reset after it).
        index = len(self.rows["rollout"])
        if self.renderer is not None and index % self.render_every == 0:
            self.renderer.update_scene(d, camera=self.camera)
            frame = self.renderer.render().copy()
        return (np.array(d.geom_xpos, np.float32), np.array(d.geom_xmat, np.float32),
                np.array(d.site_xpos, np.float32), frame)

    def _add(self, snap: tuple, rollout: int, step: int, reward: float, success: float,
             action: np.ndarray, z: np.ndarray) -> None:
        r = self.rows
        r["rollout"].append(rollout)
        r["step"].append(step)
        r["reward"].append(reward)
        r["success"].append(success)
        r["action"].append(action)
        r["z"].append(z)
        r["geom_xpos"].append(snap[0])
        r["geom_xmat"].append(snap[1])
        r["site_xpos"].append(snap[2])
        if snap[3] is not None:
            r["frames"].append(snap[3])

    def on_reset(self, obs: np.ndarray, prior_z: np.ndarray) -> None:
        self.env = in_process_env(self.sampler, 0)
        self.geometry, self.labels = geometry_of(self.env.model)
        if self.render is not None:
            self.renderer = _make_renderer(self.env.model, *self.render, self.render_quality)
        original = type(self.env).reset

        def reset(*args: Any, **kwargs: Any) -> Any:
            self.pre_reset = self._snapshot()
            return original(self.env, *args, **kwargs)

        # Instance attribute: shadows the class's reset for this env only, removed in close().
        self.env.reset = reset
        self._add(self._snapshot(), 0, 0, 0.0, 0.0, np.zeros(self.sampler.act_dim, np.float32),
                  prior_z)

    def on_step(self, res: StepResult, step: AgentStep) -> None:
        z = step.next_feat[0, :self.latent_dim].cpu().numpy()
        action = step.env_action[0].cpu().numpy()
        k = res.rollout_index
        H = self.sampler.horizon
        t_in = step.t - k * H + 1
        boundary = bool(res.rollout_done[0]) and not bool(res.meta_done[0])
        snap = self.pre_reset if boundary and self.pre_reset is not None else self._snapshot()
        self._add(snap, k, t_in, float(res.reward[0]), float(res.success[0]), action, z)
        if boundary:
            self._add(self._snapshot(), k + 1, 0, 0.0, 0.0, np.zeros_like(action), z)
        self.pre_reset = None

    def close(self) -> None:
        if self.env is not None:
            self.env.__dict__.pop("reset", None)
        if self.renderer is not None:
            self.renderer.close()

    def arrays(self) -> dict[str, np.ndarray]:
        r = self.rows
        out = {
            "rollout": np.array(r["rollout"], np.int16), "step": np.array(r["step"], np.int16),
            "reward": np.array(r["reward"], np.float32),
            "success": np.array(r["success"], np.float32),
            "action": np.stack(r["action"]).astype(np.float32),
            "z": np.stack(r["z"]).astype(np.float32).reshape(len(r["z"]), -1),
            "geom_xpos": np.stack(r["geom_xpos"]), "geom_xmat": np.stack(r["geom_xmat"]),
            "site_xpos": np.stack(r["site_xpos"]),
        }
        out["frames"] = np.stack(r["frames"]) if r["frames"] else None
        return out


RENDER_QUALITIES = ("fast", "full")
"""Offscreen picture quality. "full": MuJoCo's defaults (shadows, reflections, 4x multisampling).
"fast": without them, about 10x less time a frame in a software OpenGL (Mesa's llvmpipe: 0.03 s
against 0.3 s at 320 x 240 on a loaded 2-core machine); the same scene, flatter and with jagged
edges."""


def _make_renderer(model: Any, height: int, width: int, quality: str = "full") -> Any:
    import warnings

    import mujoco

    if quality not in RENDER_QUALITIES:
        raise ValueError(f"render quality {quality!r}: one of {', '.join(RENDER_QUALITIES)}")
    if quality == "fast":
        # The env's own model (a copy per env); read when the renderer makes its framebuffer.
        model.vis.quality.offsamples = 0
    try:
        # Without MUJOCO_GL, mujoco tries GLFW, which warns about the missing display first.
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            renderer = mujoco.Renderer(model, height=height, width=width)
        if quality == "fast":  # scene flags persist across update_scene
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        return renderer
    except Exception as e:  # noqa: BLE001  (no EGL/OSMesa: mujoco raises several types)
        said = "; ".join(dict.fromkeys(str(w.message) for w in caught))
        raise RenderUnavailableError(
            f"offscreen rendering is unavailable ({type(e).__name__}: {e}"
            f"{'; ' + said if said else ''}); start Python with "
            "MUJOCO_GL=egl (GPU) or MUJOCO_GL=osmesa (CPU, needs libosmesa), or record without "
            "frames: the recorded poses replay without rendering") from None


def record(agent: Any, task: TaskSpec, *, instr: torch.Tensor | None = None,
           obs_rms: Any = None, horizon: int = 500, n_roll: int = 2, deterministic: bool = True,
           seed: int = 0, render: tuple[int, int] | None = None, camera: str = "corner",
           render_every: int = 1, render_quality: str = "full",
           meta: dict[str, Any] | None = None,
           sampler_factory: Callable[[], Sampler] | None = None,
           progress: bool | Progress | None = None) -> Recording:
    """Record one meta-episode of `agent` (an Agent or a rollout.ScriptedPolicy) on `task`.

    instr (D,) or (1, D) the instruction embedding (None for variants without a gate);
    render (height, width) also renders every render_every-th frame from `camera` (needs
    MUJOCO_GL; with a software OpenGL about 0.3 s a frame at render_quality "full", 0.03 s at
    "fast": RENDER_QUALITIES). progress: as cfohlr.progress describes.
    """
    import torch

    from cfohlr.rollout import run_meta_episodes
    from cfohlr.tasks import Sampler

    make = sampler_factory or (lambda: Sampler(1, 0, horizon, n_roll, seed))
    rows = None if instr is None else instr.reshape(1, -1)
    latent_dim = int(getattr(agent, "latent_dim", 0))
    with torch.no_grad():
        prior_feat, _ = agent.prior(1)
    prior_z = prior_feat[0, :latent_dim].cpu().numpy()
    t0 = time.perf_counter()
    with make() as sampler:
        if sampler.n_envs != 1 or sampler.n_workers != 0:
            raise ValueError("record needs a sampler with one in-process env (n_envs=1, "
                             "n_workers=0)")
        rec = _Recorder(sampler, latent_dim, render, camera, render_every, render_quality)
        try:
            with step_counter(progress, sampler.horizon * sampler.n_roll, "record") as count:
                res = run_meta_episodes(agent, [task], sampler, rows, obs_rms,
                                        deterministic=deterministic, seed=seed,
                                        record_gates=rows is not None,
                                        on_reset=lambda obs: rec.on_reset(obs, prior_z),
                                        on_step=rec.on_step, progress=count)
        finally:
            rec.close()
    a = rec.arrays()
    info = {"task_id": task.task_id, "category": task.category, "instance": task.instance,
            "split": task.split, "instruction": task.instruction, "horizon": sampler.horizon,
            "n_roll": sampler.n_roll, "deterministic": deterministic, "seed": seed,
            "latent_dim": latent_dim, "camera": camera if render else None,
            "render_every": int(render_every) if render else None,
            "render_quality": render_quality if render else None,
            "rollout_success": res.success[0].tolist(), "rollout_return": res.returns[0].tolist(),
            "wall_time_s": round(time.perf_counter() - t0, 3), **rec.labels, **(meta or {})}
    return Recording(info, rec.geometry, a["rollout"], a["step"], a["reward"], a["success"],
                     a["action"], a["z"], a["geom_xpos"], a["geom_xmat"], a["site_xpos"],
                     None if res.gates is None else res.gates[0], a["frames"])


def record_episode(checkpoint: str | Path | ckpt_io.Checkpoint, task: str, *,
                   deterministic: bool = True, horizon: int | None = None, seed: int = 0,
                   render: tuple[int, int] | None = None, camera: str = "corner",
                   out: str | Path | None = None) -> Recording:
    """Record one meta-episode of a checkpoint's agent on task "push-v3/3" (or
    "test:push-v3/3"); saved to `out` (npz) when given."""
    from cfohlr import checkpoint as ckpt_io
    from cfohlr.language import embed_instructions
    from cfohlr.tasks import find_task, load_benchmark, open_sampler

    ck = (checkpoint if isinstance(checkpoint, ckpt_io.Checkpoint)
          else ckpt_io.load(checkpoint, device="cpu"))
    bench = load_benchmark(ck.cfg.env)
    spec = find_task(bench, task)
    instr = None
    if ck.cfg.use_language:
        emb, _ = embed_instructions(ck.cfg, bench.instructions)
        instr = emb[spec.category]
    H = horizon or ck.cfg.env.horizon
    rec = record(ck.agent, spec, instr=instr, obs_rms=ck.policy_obs_rms,
                 horizon=H, n_roll=ck.cfg.env.n_roll, deterministic=deterministic, seed=seed,
                 render=render, camera=camera,
                 meta={"variant": ck.cfg.variant, "checkpoint": str(ck.path),
                       "env_steps": ck.meta.get("env_steps")},
                 sampler_factory=lambda: open_sampler(ck.cfg, 1, n_envs=1, n_workers=0,
                                                      horizon=H, seed=seed))
    if out is not None:
        rec.save(out)
    return rec


def frame_of_transition(t: int, horizon: int) -> int:
    """The recording frame that shows the state after t transitions of a meta-episode (the
    latents' time index: t = 0 the prior, t = 1..n_roll * H). Each rollout k has its reset
    frame k * (H + 1) before its H step frames, so t = k * H + s (s in 1..H) is frame
    k * (H + 1) + s."""
    t, horizon = int(t), int(horizon)
    if t <= 0:
        return 0
    k = (t - 1) // horizon
    return k * (horizon + 1) + (t - k * horizon)


def side_by_side(left: np.ndarray, right: np.ndarray, gap: int = 8) -> np.ndarray:
    """Two (F, H, W, 3) uint8 videos as one, left | white gap | right (the shorter one holds
    its last frame)."""
    n = max(len(left), len(right))

    def padded(v: np.ndarray) -> np.ndarray:
        return np.concatenate([v, np.repeat(v[-1:], n - len(v), axis=0)]) if len(v) < n else v

    a, b = padded(left), padded(right)
    h = max(a.shape[1], b.shape[1])
    a = np.pad(a, ((0, 0), (0, h - a.shape[1]), (0, 0), (0, 0)), constant_values=255)
    b = np.pad(b, ((0, 0), (0, h - b.shape[1]), (0, 0), (0, 0)), constant_values=255)
    spacer = np.full((n, h, gap, 3), 255, np.uint8)
    return np.concatenate([a, spacer, b], axis=2)


def video_formats() -> tuple[str, ...]:
    """What write_video can write here: "gif" always (imageio with Pillow), "mp4" when
    imageio-ffmpeg is installed."""
    import importlib.util

    return ("gif", "mp4") if importlib.util.find_spec("imageio_ffmpeg") else ("gif",)


MP4_HINT = "MP4 needs imageio-ffmpeg (pip install imageio-ffmpeg); GIF works without it."


def _write_gif(frames: np.ndarray, path: Path, fps: float) -> None:
    """A GIF with one 256-colour palette for every frame, taken from up to 8 frames spread over
    the video: a rendered scene keeps its colours, and quantising each frame anew (imageio's
    default) took 20x as long (2.9 s against 0.13 s for 120 frames at 320 x 240)."""
    from PIL import Image

    picks = frames[np.linspace(0, len(frames) - 1, min(8, len(frames))).round().astype(int)]
    palette = Image.fromarray(np.concatenate(list(picks), axis=0)).quantize(
        256, method=Image.Quantize.FASTOCTREE)
    images = [Image.fromarray(f).quantize(palette=palette, dither=Image.Dither.NONE)
              for f in frames]
    images[0].save(path, format="GIF", save_all=True, append_images=images[1:],
                   duration=1000 / fps, loop=0, optimize=False)


def write_video(frames: np.ndarray, path: str | Path, fps: float = 30) -> Path:
    """Write (F, H, W, 3) uint8 frames as a video: .mp4 needs imageio-ffmpeg; .gif always works
    (Pillow)."""
    import imageio.v3 as iio

    path = Path(path)
    if frames is None or len(frames) == 0:
        raise ValueError("no frames: record with render=(height, width)")
    if path.suffix.lower() == ".gif":
        _write_gif(frames, path, fps)
        return path
    if path.suffix.lower() == ".mp4" and "mp4" not in video_formats():
        raise RuntimeError(f"cannot write {path.name}: {MP4_HINT}")
    try:
        iio.imwrite(path, frames, fps=fps)
    except Exception as e:  # noqa: BLE001  (imageio: plugin-specific error types)
        raise RuntimeError(f"cannot write {path.suffix} video ({type(e).__name__}: {e}); "
                           "install imageio-ffmpeg or write a .gif") from None
    return path
