"""The 3-D replay: a viser scene of the Sawyer arm and objects, played from a recording.

One `ReplayScene` (one viser server, on its own port) per browser session, handed out by a
`ScenePool`: each session has its own recording, frame and speed. It draws each visual geom of
the recording's MuJoCo model once (meshes from the model, primitives built here in the geom's
frame) and per frame only moves the geoms that move. The playback controls (play/pause,
timeline, speed) live both in the viser panel (minimised, so it does not cover the scene) and on
the Streamlit page; both drive the same state here, so they stay in sync.

A counterfactual (the same task under an edited instruction) is shown in the same scene as a
second arm, table and objects beside the original, offset along x (`load(..., other=)`): one
playback clock moves both, one camera orbits both, and each session keeps one server (two
scenes would need two iframes kept in step and twice the ports).
"""

from __future__ import annotations

import os
import threading
import time
import weakref
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cfohlr.analysis.replay import Recording, mesh_of
from workbench.replay_player import BASE_FPS, Clock

HOST_ENV = "CFOHLR_VISER_HOST"
PORT_ENV = "CFOHLR_VISER_PORT"
URL_ENV = "CFOHLR_VISER_URL"
DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8502
_VISUAL_GROUPS = 2
"""Geom groups 0..2 are drawn; Meta-World puts collision-only geoms in 3 and up."""
_OPEN: weakref.WeakSet[ReplayScene] = weakref.WeakSet()
_MJ_PLANE, _MJ_SPHERE, _MJ_CAPSULE, _MJ_ELLIPSOID, _MJ_CYLINDER, _MJ_BOX, _MJ_MESH = (
    0, 2, 3, 4, 5, 6, 7)


def bind_address() -> tuple[str, int]:
    """(host, port) the viser server listens on: $CFOHLR_VISER_HOST (default 127.0.0.1) and
    $CFOHLR_VISER_PORT (default 8502; 0 picks a free port)."""
    host = os.environ.get(HOST_ENV, "").strip() or DEFAULT_HOST
    port = os.environ.get(PORT_ENV, "").strip()
    return host, int(port) if port else DEFAULT_PORT


def mat_to_wxyz(mat: np.ndarray) -> np.ndarray:
    """Row-major rotation matrices (..., 9) -> unit quaternions (..., 4) as w, x, y, z."""
    from scipy.spatial.transform import Rotation

    shape = mat.shape[:-1]
    xyzw = Rotation.from_matrix(mat.reshape(-1, 3, 3).astype(np.float64)).as_quat()
    return np.roll(xyzw, 1, axis=-1).reshape(*shape, 4).astype(np.float32)


def primitive_mesh(geom_type: int, size: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Vertices and faces of a MuJoCo primitive in its geom frame (MuJoCo's size conventions:
    half-extents, radius and half-length along z), or None for a type not drawn."""
    import trimesh

    r, h = float(size[0]), float(size[1]) if len(size) > 1 else 0.0
    if geom_type == _MJ_BOX:
        mesh = trimesh.creation.box(extents=2 * np.asarray(size[:3], float))
    elif geom_type == _MJ_SPHERE:
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=r)
    elif geom_type == _MJ_ELLIPSOID:
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        mesh.apply_scale(np.asarray(size[:3], float))
    elif geom_type == _MJ_CAPSULE:
        mesh = trimesh.creation.capsule(height=2 * h, radius=r, count=[16, 16])
    elif geom_type == _MJ_CYLINDER:
        if h <= 0:
            return None
        mesh = trimesh.creation.cylinder(radius=r, height=2 * h, sections=24)
    elif geom_type == _MJ_PLANE:
        # An infinite plane has size 0: draw it as a 3 m square floor.
        sx, sy = (r or 1.5), (h or 1.5)
        v = np.array([[-sx, -sy, 0], [sx, -sy, 0], [sx, sy, 0], [-sx, sy, 0]], np.float32)
        return v, np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    else:
        return None
    return np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.int32)


class ReplayScene:
    """A viser server showing one recording at a time, with its playback state."""

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT) -> None:
        import viser

        self.server = viser.ViserServer(host=host, port=port, label="CFOHLR replay",
                                        verbose=False)
        self.host = host
        self.port = int(self.server.get_port())
        self.server.scene.set_up_direction("+z")
        # Lit for a browser without a GPU too: viser's default image-based light (an HDRI
        # environment map, prefiltered in the browser) and shadow maps kept a software WebGL
        # (SwiftShader) 30-80 s from its first frame of the arm; direct lights and a hemisphere
        # light draw it at once (benchmarks/workbench_browser.py, the replay row).
        self.server.scene.configure_environment_map(hdri=None)
        self.server.scene.configure_default_lights(enabled=True, cast_shadow=False)
        self.server.scene.add_light_hemisphere("/light/sky", sky_color=(255, 255, 255),
                                               ground_color=(120, 120, 130), intensity=1.6)
        # The page has the same controls: keep viser's panel narrow and minimised (a bar the
        # user can expand), not a third of the view.
        self.server.gui.configure_theme(control_width="small", show_logo=False,
                                        show_share_button=False)
        self.server.gui.main_panel.minimize()
        self.last_used = time.monotonic()
        self._lock = threading.RLock()
        self.recording: Recording | None = None
        self.key: str | None = None
        self.clock = Clock()
        """Where playback is (its frame, playing, speed); _play_loop moves it on."""
        self.other: Recording | None = None
        """The counterfactual drawn beside the recording, if any."""
        self._layers: list[_Layer] = []
        self._readout: Any = None
        """The scene's label of where playback is (None without a recording)."""
        self._nodes: list[Any] = []
        """Every scene node of the shown recording (removed before the next is drawn)."""
        self._gui: dict[str, Any] = {}
        self._updating_gui = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._play_loop, name="replay-playback",
                                        daemon=True)
        self._thread.start()
        self._placeholder()
        _OPEN.add(self)

    # ------------------------------------------------------------------ public state
    @property
    def url(self) -> str:
        """What a browser on this machine opens ($CFOHLR_VISER_URL overrides, e.g. behind a proxy)."""
        return os.environ.get(URL_ENV, "").strip() or f"http://{self.host}:{self.port}"

    @property
    def n_frames(self) -> int:
        return self.clock.n_frames

    @property
    def frame(self) -> int:
        return self.clock.frame

    @property
    def playing(self) -> bool:
        return self.clock.playing

    @property
    def speed(self) -> float:
        return self.clock.speed

    def n_clients(self) -> int:
        """Browsers connected to the scene."""
        return len(self.server.get_clients())

    @property
    def closed(self) -> bool:
        return self._stop.is_set()

    def load(self, rec: Recording, key: str, other: Recording | None = None,
             labels: tuple[str, str] = ("own instruction", "edited instruction")) -> bool:
        """Show `rec` (and `other` beside it, offset along +x, labelled); False (and nothing
        done) when what this key names is shown."""
        with self._lock:
            if key == self.key:
                return False
            self.clock.reset(rec.n_frames)
            self._clear()
            self.recording, self.other, self.key = rec, other, key
            self._layers = [self._build_layer(rec, "/a", np.zeros(3))]
            if other is not None:
                offset = np.array([pair_offset(rec, other), 0.0, 0.0])
                self._layers.append(self._build_layer(other, "/b", offset))
                for layer, text in zip(self._layers, labels):
                    self._nodes.append(self.server.scene.add_label(
                        f"{layer.prefix}/label", text, position=layer.label_at,
                        anchor="bottom-center"))
            # Where playback is, drawn in the scene itself: it moves in the same update as the
            # arm, so it is in step with what is shown (the page's readout follows by polling).
            # Above and behind the hands, where the initial camera looks (_aim).
            above = np.mean([layer.hand() + layer.offset for layer in self._layers], axis=0)
            self._readout = self.server.scene.add_label(
                "/readout", "", position=tuple(float(v) for v in above + (0.0, 0.3, 0.3)),
                anchor="bottom-center")
            self._nodes.append(self._readout)
            self._aim()
            self._build_gui(rec)
            self._apply(0)
            return True

    def unload(self) -> None:
        """Show nothing (the placeholder): the page's request has no recording yet."""
        with self._lock:
            if self.key is None:
                return
            self.clock.reset(0)
            self._clear()
            self.recording, self.other, self.key = None, None, None
            self._placeholder()

    def seek(self, frame: int) -> None:
        with self._lock:
            if self.clock.seek(frame):
                self._apply(self.frame)

    def play(self) -> None:
        with self._lock:
            if self.clock.play():
                self._sync_gui()

    def pause(self) -> None:
        with self._lock:
            self.clock.pause()
            self._sync_gui()

    def set_speed(self, speed: float) -> None:
        with self._lock:
            self.clock.set_speed(speed)
            self._sync_gui()

    def readout(self, frame: int | None = None) -> dict[str, Any]:
        """What the recording holds at `frame` (None: where playback is): frame, rollout, step,
        reward, success, z (and under "other" the counterfactual's reward, success and z at
        that frame)."""
        rec = self.recording
        if rec is None:
            return {}
        f = self.frame if frame is None else min(max(frame, 0), rec.n_frames - 1)
        out = {"frame": f, "rollout": int(rec.rollout[f]) + 1, "step": int(rec.step[f]),
               "reward": float(rec.reward[f]), "success": float(rec.success[f]),
               "z": rec.z[f].tolist()}
        if self.other is not None:
            g = min(f, self.other.n_frames - 1)
            out["other"] = {"reward": float(self.other.reward[g]),
                            "success": float(self.other.success[g]),
                            "z": self.other.z[g].tolist()}
        return out

    def close(self) -> None:
        """Stop playback and the server (idempotent)."""
        if self._stop.is_set():
            return
        self._stop.set()
        self.server.stop()
        _OPEN.discard(self)


    # ------------------------------------------------------------------ drawing
    def _placeholder(self) -> None:
        self._gui["title"] = self.server.gui.add_markdown(
            "**CFOHLR replay**: record an episode on the Replay page of the workbench.")

    def _clear(self) -> None:
        for h in self._nodes:
            h.remove()
        self._nodes, self._layers, self._readout = [], [], None
        for h in self._gui.values():
            h.remove()
        self._gui = {}

    def _build_layer(self, rec: Recording, prefix: str, offset: np.ndarray) -> _Layer:
        """Draw one recording's geoms and sites under a frame at `offset` (world metres)."""
        g = rec.geometry
        scene = self.server.scene
        layer = _Layer(rec, prefix, offset, rec.geom_xpos, mat_to_wxyz(rec.geom_xmat))
        self._nodes.append(scene.add_frame(prefix, show_axes=False, position=tuple(offset)))
        moving = np.ptp(rec.geom_xpos, axis=0).max(-1) > 1e-6
        moving |= np.ptp(rec.geom_xmat, axis=0).max(-1) > 1e-6
        self._nodes.append(scene.add_grid(f"{prefix}/floor_grid", width=2.0, height=2.0,
                                          cell_size=0.1, plane="xy",
                                          position=(0.0, 0.5, 0.0005)))
        for i, gtype in enumerate(g["geom_type"].tolist()):
            rgba = g["geom_rgba"][i]
            if g["geom_group"][i] > _VISUAL_GROUPS or rgba[3] <= 0.01:
                continue
            if gtype == _MJ_MESH and g["geom_mesh"][i] >= 0:
                verts, faces = mesh_of(rec, int(g["geom_mesh"][i]))
            else:
                prim = primitive_mesh(gtype, g["geom_size"][i])
                if prim is None:
                    continue
                verts, faces = prim
            colour = tuple(int(c) for c in np.clip(rgba[:3] * 255, 0, 255))
            if gtype == _MJ_PLANE:
                colour = (225, 225, 225)  # Meta-World's floor is a texture; white hides the grid
            handle = scene.add_mesh_simple(
                f"{prefix}/geoms/{i}", verts, faces, color=colour,
                opacity=None if rgba[3] >= 0.99 else float(rgba[3]),
                position=tuple(layer.pos[0, i].tolist()), wxyz=tuple(layer.quat[0, i].tolist()),
                side="double" if gtype == _MJ_PLANE else "front")
            self._nodes.append(handle)
            if moving[i]:
                layer.handles.append((i, handle))
        names = rec.meta.get("site_names", [])
        for s, rgba in enumerate(g["site_rgba"]):
            if rgba[3] <= 0.01:
                continue
            radius = float(g["site_size"][s][0])
            name = names[s] if s < len(names) else f"site{s}"
            colour = tuple(int(c) for c in np.clip(rgba[:3] * 255, 0, 255))
            handle = scene.add_icosphere(f"{prefix}/sites/{name or s}", radius=max(radius, 0.005),
                                         color=colour, position=tuple(rec.site_xpos[0, s].tolist()))
            self._nodes.append(handle)
            layer.site_handles.append((s, handle))
        return layer

    def _aim(self) -> None:
        """Point the initial camera at the hand, from the table's corner; a pair from the
        front, at the midpoint of both hands, far enough back to see both tables."""
        targets = [layer.hand() + layer.offset for layer in self._layers]
        target = np.mean(targets, axis=0)
        if len(targets) == 1:
            eye = target + np.array([1.1, -0.7, 0.7])
        else:
            spread = float(np.ptp([t[0] for t in targets]))
            eye = target + np.array([0.0, -1.0 - 0.9 * spread, 0.6 + 0.4 * spread])
        self.server.initial_camera.look_at = tuple(float(v) for v in target)
        self.server.initial_camera.position = tuple(float(v) for v in eye)

    def _build_gui(self, rec: Recording) -> None:
        gui = self.server.gui
        H = int(rec.meta.get("horizon", 0))
        starts = [int(f) for f in np.flatnonzero(rec.step == 0)]
        marks = tuple((f, f"rollout {int(rec.rollout[f]) + 1}") for f in starts)
        self._gui["title"] = gui.add_markdown(
            f"**{rec.meta.get('task_id')}** ({rec.meta.get('variant', '')}, H={H})  \n"
            f"_{rec.meta.get('instruction', '')}_")
        self._gui["play"] = gui.add_button("Play", icon=None)
        self._gui["frame"] = gui.add_slider("Frame", min=0, max=max(1, rec.n_frames - 1), step=1,
                                            initial_value=0, marks=marks)
        self._gui["speed"] = gui.add_slider("Speed", min=0.25, max=4.0, step=0.25,
                                            initial_value=float(self.speed))
        self._gui["readout"] = gui.add_markdown("")

        @self._gui["play"].on_click
        def _(_: Any) -> None:
            self.pause() if self.playing else self.play()

        @self._gui["frame"].on_update
        def _(event: Any) -> None:
            if event.client is not None and not self._updating_gui:
                self.clock.pause()
                self.seek(int(self._gui["frame"].value))

        @self._gui["speed"].on_update
        def _(event: Any) -> None:
            if event.client is not None and not self._updating_gui:
                self.set_speed(float(self._gui["speed"].value))

    def _sync_gui(self, r: dict[str, Any] | None = None) -> None:
        """The viser panel's widgets and readout from the playback state (r: readout(), when
        the caller has it already)."""
        if "frame" not in self._gui:
            return
        self._updating_gui = True
        try:
            self._gui["frame"].value = int(self.frame)
            self._gui["speed"].value = float(self.speed)
            self._gui["play"].label = "Pause" if self.playing else "Play"
            r = r or self.readout()
            self._gui["readout"].content = (
                f"rollout **{r['rollout']}**, step {r['step']}  \nreward {r['reward']:.3f}, "
                f"success {r['success']:.0f}")
        finally:
            self._updating_gui = False

    def _apply(self, f: int) -> None:
        if self.recording is None or not self._layers:
            return
        with self.server.atomic():
            for layer in self._layers:
                g = min(f, layer.rec.n_frames - 1)  # a shorter counterfactual holds its end
                for i, h in layer.handles:
                    h.position = layer.pos[g, i]
                    h.wxyz = layer.quat[g, i]
                for s, h in layer.site_handles:
                    h.position = layer.rec.site_xpos[g, s]
            r = self.readout()  # once a frame, for the scene's label and the panel
            if self._readout is not None:
                self._readout.text = self.readout_text(r)
        self._sync_gui(r)

    def readout_text(self, r: dict[str, Any] | None = None) -> str:
        """One line of where playback is ("rollout 1 · step 120 · reward 4.21 · success 0"), as
        the scene's label shows it (r: readout(), when the caller has it already)."""
        r = self.readout() if r is None else r
        if not r:
            return ""
        return (f"rollout {r['rollout']} · step {r['step']} · reward {r['reward']:.2f} · "
                f"success {r['success']:.0f}")

    def _play_loop(self) -> None:
        last = time.perf_counter()
        while not self._stop.is_set():
            time.sleep(1.0 / BASE_FPS)
            with self._lock:
                now = time.perf_counter()
                # Clamped: a long wait for the lock (a scene being built) is no reason to jump.
                dt, last = min(now - last, 0.2), now
                if self.clock.tick(dt):
                    self._apply(self.frame)


@dataclass
class _Layer:
    """One recording drawn in the scene: its node prefix, offset and the nodes that move."""

    rec: Recording
    prefix: str
    offset: np.ndarray
    pos: np.ndarray
    """(F, G, 3) geom positions, in the layer's frame."""
    quat: np.ndarray
    """(F, G, 4) geom orientations, w x y z."""
    handles: list[tuple[int, Any]] = field(default_factory=list)
    site_handles: list[tuple[int, Any]] = field(default_factory=list)

    def hand(self) -> np.ndarray:
        """(3,) mean position of the gripper hand over the recording, in the layer's frame."""
        hand = [i for i, b in enumerate(self.rec.meta.get("body_names", [])) if b == "hand"]
        return self.rec.geom_xpos[:, hand[0]].mean(0) if hand else np.array([0.0, 0.6, 0.1])

    label_at = (0.0, 0.6, 0.55)
    """Where the layer's label floats (above its table), in the layer's frame."""


def pair_offset(rec: Recording, other: Recording, margin: float = 0.25) -> float:
    """How far along x the counterfactual is drawn from the original (metres): the x extent of
    both scenes' visual geoms (their centres; Meta-World's tables span about 1.4 m), plus a
    margin, so the two tables do not overlap."""
    widths = []
    for r in (rec, other):
        g = r.geometry
        visual = (g["geom_group"] <= _VISUAL_GROUPS) & (g["geom_type"] != _MJ_PLANE)
        x = r.geom_xpos[0][visual, 0] if visual.any() else np.zeros(1)
        widths.append(float(x.max() - x.min()))
    return max(widths) + margin


class ScenePool:
    """One ReplayScene per browser session (viser serves several clients, but they would all
    see one scene and one playback state). The first scene listens on `port` (viser moves to
    the next free one when taken), later ones on the next free ports; 0: any free port. At most
    `limit` scenes stay open: a new session closes the one used least recently."""

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, limit: int = 8
                 ) -> None:
        self.host, self.port, self.limit = host, int(port), int(limit)
        self._scenes: OrderedDict[str, ReplayScene] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, session_id: str) -> ReplayScene:
        """The session's scene, started on first use."""
        with self._lock:
            scene = self._scenes.get(session_id)
            if scene is None or scene.closed:
                while len(self._scenes) >= self.limit:
                    _, old = self._scenes.popitem(last=False)
                    old.close()
                scene = ReplayScene(self.host, self.port)
                self._scenes[session_id] = scene
            self._scenes.move_to_end(session_id)
            scene.last_used = time.monotonic()
            return scene

    def release(self, session_id: str) -> None:
        """Close the session's scene (its browser session has ended)."""
        with self._lock:
            scene = self._scenes.pop(session_id, None)
        if scene is not None:
            scene.close()

    def sessions(self) -> dict[str, ReplayScene]:
        with self._lock:
            return dict(self._scenes)

    def close(self) -> None:
        for sid in list(self.sessions()):
            self.release(sid)


def close_all() -> None:
    """Close every scene of this process (tests, before their log streams close)."""
    for scene in list(_OPEN):
        scene.close()
