"""Replay: record a meta-episode headlessly and play it in a 3-D viser scene next to its reward,
success, z_t and gate weights; with an edited instruction, its counterfactual beside the original
in the same scene; export as a GIF or MP4. A click on a latent point (Latent space) or a
counterfactual (Expert gates) opens this page on that task and frame (workbench.links).

The page's layout is the same on every run, whatever is chosen: title, controls, the 3-D scene,
then two columns (player, gate weights | chart, video export). The player is a timed fragment;
Streamlit writes a fragment's output at the place it had in the run that drew it, so a run that
left that place out (a task not recorded yet, a changed checkpoint) made the next timed update
write into a place that no longer existed, and the browser blanked the page ("Bad delta path
index", "Cannot set a node at a delta path"). Nothing below stops the script before the player.
"""

from __future__ import annotations

from pathlib import Path

import streamlit as st

from cfohlr.analysis.replay import (
    MP4_HINT,
    RENDER_QUALITIES,
    RenderUnavailableError,
    video_formats,
)
from cfohlr.tasks import TaskSelectionError
from workbench import cached, checkpoints, exports, links, recordings, session
from workbench import replay_player as rp

# (Comments, not docstrings: Streamlit's magic would print a bare string in a page script.)
# The page's state machine (selection, recording, playback, polling, the URL) is
# workbench.replay_player; this script draws its widgets.
state, params = st.session_state, st.query_params

# A link (a latent point, a counterfactual) sets the widgets before they are drawn.
link = links.take()
if link is not None:
    rp.apply_link(state, link)

st.title("Replay")
top = st.container()
# The scene spans the page: viser lays its panel out as a bottom sheet over the scene in a
# frame narrower than 576 px, and as a minimised bar above that.
view = st.container()
left, right = st.columns([1, 1], gap="medium")


def _choose() -> tuple[list[recordings.ReplayRequest], list, list[Path]]:
    """The controls; returns the requests (the own instruction's first when side by side),
    their recordings (None: not recorded yet) and their cache files."""
    folder = session.selected()
    if folder is None:
        session.no_checkpoint()
        return [], [], []
    # Its config and meta only (no torch): the weights are loaded when Record records, so a
    # recording on disk (a shipped one too) shows without them.
    ck = session.describe(folder)
    classes = cached.task_classes(folder)
    st.caption(f"Checkpoint **{checkpoints.label(folder)}** (change it in the sidebar)")
    c1, c2, c3 = st.columns([1, 3, 1])
    sel = rp.select(state, params, classes, lambda names: session.options_key(rp.TASK_KEY, names),
                    None if link is None else link.category)
    split = c1.radio("Split", sel.splits, key=rp.SPLIT, horizontal=True)
    category = c2.selectbox("Task class", sel.names, key=sel.task_key)
    instance = c3.number_input("Instance", 0, sel.n_instances - 1, key=rp.INSTANCE)
    rp.write_url(params, rp.selection_url(split, category, instance))
    own = sel.instruction
    c1, c2, c3 = st.columns([4, 1, 1])
    text = c1.text_input("Instruction", value=own, key=f"{rp.INSTRUCTION}{category}",
                         disabled=not ck.cfg.use_language,
                         help=None if ck.cfg.use_language else "this variant ignores instructions")
    H = ck.cfg.env.horizon
    horizon = c2.number_input("Steps per rollout", min(10, H), H, H, step=10,
                              key=f"{rp.HORIZON}{H}")
    deterministic = c3.toggle("Mean action", True, key=rp.DETERMINISTIC)
    edited = ck.cfg.use_language and " ".join(text.split()) != " ".join(own.split())
    pair = c1.toggle("Side by side with the own instruction", key=rp.PAIR, disabled=not edited,
                     help="Record the episode under the edited instruction and under the task's "
                          "own, and play both in one scene (the edited one offset along x)")
    task = f"{split}:{category}/{int(instance)}"
    request = recordings.ReplayRequest(task, text if edited else None, deterministic,
                                       int(horizon))
    requests = [recordings.ReplayRequest(task, None, deterministic, int(horizon)), request] \
        if edited and pair else [request]
    try:
        files = [recordings.stored_file(ck, r) for r in requests]
        recs = [cached.recording(f) for f in files]
        done = [r is not None for r in recs]
        button = rp.record_button(state, done)
        pressed = st.button(button.label, type=button.type,
                            help="Runs the meta-episode headlessly (cached on disk)"
                                 + ("; both instructions" if len(requests) > 1 else ""))
        busy = st.container()  # always here, so the layout does not move when it fills
        todo = button.to_record(done, pressed)
        for i in todo:
            r = requests[i]
            # Recorded anew into the cache; a shipped recording in views/ stays as it is.
            files[i] = recordings.cache_file(ck, r)
            files[i].unlink(missing_ok=True)
            with busy, session.progress_box(f"Recording {r.task}"
                                            + (f" with: {r.instruction}" if r.instruction
                                               else "")) as progress:
                recordings.record(session.load(folder), r, progress, reuse=False)
        if todo:
            recs = [cached.recording(f) for f in files]
        rp.record_done(state)
    except TaskSelectionError as e:
        st.error(str(e))
        return [], [], []
    return requests, recs, files


with top:
    requests, recs, files = _choose()
rec = recs[0] if recs and all(r is not None for r in recs) else None
other = recs[1] if rec is not None and len(recs) > 1 else None

scene = session.replay_scene()
playback = rp.Player(state, params, scene)
playback.show(None if rec is None else "|".join(str(f) for f in files), rec, other)

with view:
    if rec is None:
        if requests:
            st.info("Press **Record** to run this meta-episode (one task, both rollouts) and "
                    "replay it" + (" under both instructions." if len(requests) > 1 else "."))
    else:
        shown = [("", rec)] if other is None else [("Own instruction: ", rec),
                                                   ("Edited instruction: ", other)]
        for head, r in shown:
            summary = cached.recording_summary(r)
            st.caption(head + " · ".join(f"{k}: success {v['success']:.0f}, return "
                                         f"{v['return']:.1f}" for k, v in summary.items())
                       + f" · _{r.meta.get('instruction', '')}_")
        st.iframe(scene.url, height=460)
        st.caption(f"3-D scene of this browser session, served by viser at {scene.url} (drag: "
                   "orbit; its panel, minimised at the top, has the same controls; the label "
                   "above the table follows the frame shown). Without a GPU the browser takes a "
                   "few seconds to draw it the first time"
                   + ("; the own instruction's episode on the left, the edited one's offset "
                      "along +x on the right." if other is not None else "."))


def player() -> None:
    """Play/pause, speed, a seek slider that follows playback, and where playback is. Light on
    purpose (no chart): it reruns every rp.PLAYING_EVERY s while playing, and a click waits for
    the rerun in progress."""
    if playback.rate_changed():
        st.rerun(scope="app")
    controls = playback.controls()
    if controls is None:
        st.caption("The player appears once this meta-episode is recorded.")
        return
    last = controls.last
    c1, c3 = st.columns([2, 1.5], vertical_alignment="bottom")
    # Both keys name a generation: a widget is drawn anew when the scene moved without it.
    c1.segmented_control("Playback", [rp.PLAY, rp.PAUSE], default=controls.playback,
                         required=True, key=controls.playback_key, on_change=playback.on_playback,
                         args=(controls.playback_key,), width="stretch",
                         help="Play or pause the meta-episode in the 3-D scene")
    # value= always (not only the first time, through st.session_state): a slider the browser
    # draws anew starts at the value given, and without one at its minimum, which it then sent
    # back as the user's choice.
    c3.slider("Speed", 0.25, 4.0, value=float(scene.speed), step=0.25, key=rp.SPEED,
              on_change=playback.on_speed)
    st.slider("Frame", 0, max(1, last), value=controls.frame, key=controls.slider_key,
              on_change=playback.on_seek, args=(controls.slider_key,),
              help="Seek (pauses playback); follows playback while playing")
    r = scene.readout(controls.frame)  # the slider's frame, which ?frame= will name
    if r:
        m = st.columns(5)
        m[0].metric("Frame", r["frame"], help=f"of 0..{last}; "
                    + (f"playing at {scene.speed:g}x" if scene.playing else "paused"))
        m[1].metric("Rollout", r["rollout"])
        m[2].metric("Step", r["step"])
        m[3].metric("Reward", f"{r['reward']:.2f}", help=f"{r['reward']:.4f}")
        m[4].metric("Success", f"{r['success']:.0f}")
        st.caption("z_t = (" + ", ".join(f"{v:+.2f}" for v in r["z"]) + ")")
        if "other" in r:
            o = r["other"]
            st.caption(f"Edited instruction: reward {o['reward']:.2f}, success "
                       f"{o['success']:.0f}, z_t = (" + ", ".join(f"{v:+.2f}" for v in o["z"])
                       + ")")
    n = scene.n_clients()
    status = controls.status + (f" at {scene.speed:g}x" if controls.playback == rp.PLAY else "")
    st.caption(f"{status} · {n} viewer{'' if n == 1 else 's'} connected to the 3-D scene")
    playback.shown(controls)
    if playback.chart_behind():
        st.rerun(scope="app")


def _video(folder: Path) -> None:
    """Export the shown recording(s) as a GIF or MP4, rendered offscreen by MuJoCo."""
    formats = video_formats()
    c1, c2, c4, c3 = st.columns([1, 2, 1.4, 1], vertical_alignment="bottom")
    fmt = c1.radio("Format", formats, horizontal=True, key="replay-video-fmt",
                   format_func=str.upper)
    every = c2.select_slider("Frames", [1, 2, 4, 8], value=4, key="replay-video-every",
                             format_func=lambda n: "all" if n == 1 else f"every {n}th",
                             help="Fewer frames render faster; the video keeps the episode's "
                                  "pace")
    quality = c4.radio("Quality", RENDER_QUALITIES, horizontal=True, key="replay-video-quality",
                       help="fast: no shadows, reflections or anti-aliasing, about 10x "
                            "quicker without a GPU (about 0.03 s a frame, against 0.3 s)")
    if "mp4" not in formats:
        st.caption(MP4_HINT)
    ck = session.describe(folder)
    name = exports.stem(folder, "replay", requests[-1].task,
                        "side-by-side" if other is not None else "")
    file = recordings.video_file(ck, requests, fmt, every, quality)
    if not file.exists() and c3.button("Render video", key="replay-video-render"):
        try:
            with session.progress_box("Rendering the video") as progress:
                recordings.render_video(session.load(folder), requests, fmt, every, progress,
                                        quality)
        except (RenderUnavailableError, RuntimeError) as e:
            st.error(str(e))
    if file.exists():
        exports.file_button(file, f"{name}.{fmt}", key="replay-video", container=c3)


with left:
    # Set before the player runs: in this full run it must not ask for another one. Paused, it
    # still polls (slowly), to follow the viser panel's Play and the viewers connected.
    cursor, poll_every = playback.page_run()
    st.fragment(player, run_every=poll_every)()
    if rec is not None:
        gates_fig = cached.gate_figure(files)
        if gates_fig is None:
            st.caption("This variant has no expert gate (no instruction is read).")
        else:
            exports.chart(gates_fig, exports.stem(session.selected(), "replay", "gates",
                                                  requests[-1].task), key="replay-gates")
with right:
    if rec is not None:
        base = cached.replay_figure(files)
        st.plotly_chart(cached.with_cursor(base, cursor), key="replay-episode")
        exports.export_buttons(base, exports.stem(session.selected(), "episode",
                                                  requests[-1].task), key="replay-episode")
        with st.expander("Export as video (GIF or MP4)"):
            _video(session.selected())
