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

# (Comments, not docstrings: Streamlit's magic would print a bare string in a page script.)
FRAME = "frame"  # the seek slider's key and the URL's ?frame= (a reload reopens the frame)
SHOWN = "replay-shown"  # cache file of the recording shown (None: the request is not recorded)
CHART_FRAME = "replay-chart-frame"  # the frame the chart's cursor was drawn at
SLIDER_N = "replay-slider-n"  # the seek slider's generation (see player)
PENDING = "replay-pending-frame"  # a link's frame, shown once its recording is
AUTO = "replay-auto-record"  # a link records what it names without a press of Record
PLAYBACK = "replay-playback"  # the Play | Pause control's key prefix (see player)
PLAYBACK_N = "replay-playback-n"  # its generation
PLAYER_PLAYING = "replay-player-playing"  # whether the page drew the player at its playing rate
PLAYING_EVERY = 0.5  # s between the player's reruns while playing
PAUSED_EVERY = 3.0  # ... and while paused or with nothing to play
PAIR = "replay-pair"  # the toggle: the edited instruction's episode beside the own one's

# A link (a latent point, a counterfactual) sets the widgets before they are drawn.
link = links.take()
if link is not None:
    # The task class is set in _choose, where its selector's key (one per split) is known.
    st.session_state.update({"split": link.split,
                             "instance": link.instance, "replay-det": link.deterministic,
                             PAIR: link.side_by_side, PENDING: link.frame, AUTO: True})
    for key in [k for k in st.session_state if str(k).startswith("replay-horizon-")]:
        del st.session_state[key]  # the link's episode has the checkpoint's full horizon
    if link.instruction is None:
        st.session_state.pop(f"replay-instr-{link.category}", None)
    else:
        st.session_state[f"replay-instr-{link.category}"] = link.instruction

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
    ck = session.load(folder)
    classes = cached.task_classes(folder)
    st.caption(f"Checkpoint **{checkpoints.label(folder)}** (change it in the sidebar)")
    c1, c2, c3 = st.columns([1, 3, 1])
    # Split, task and instance are read from the URL at the session's first draw and written
    # back at every run, defaults included: the URL always names the task shown (a default left
    # out depended on the split, so a reload could open another class than the one shown).
    session.from_url("split", "split")
    session.from_url("instance", "instance", int)
    splits = [s for s in ("test", "train") if classes[s]]
    session.keep_valid("split", splits)
    split = c1.radio("Split", splits, key="split", horizontal=True)
    names = list(classes[split])
    task_key = session.options_key("replay-task", names)
    if link is not None:
        st.session_state[task_key] = link.category
    session.from_url(task_key, "task")
    session.keep_valid(task_key, names)
    category = c2.selectbox("Task class", names, key=task_key)
    n_inst, own = classes[split][category]
    session.keep_in_range("instance", 0, n_inst - 1)
    instance = c3.number_input("Instance", 0, n_inst - 1, key="instance")
    for param, value in (("split", split), ("task", category),
                         ("instance", str(int(instance)))):
        session.to_url(param, value)
    c1, c2, c3 = st.columns([4, 1, 1])
    text = c1.text_input("Instruction", value=own, key=f"replay-instr-{category}",
                         disabled=not ck.cfg.use_language,
                         help=None if ck.cfg.use_language else "this variant ignores instructions")
    H = ck.cfg.env.horizon
    horizon = c2.number_input("Steps per rollout", min(10, H), H, H, step=10,
                              key=f"replay-horizon-{H}")
    deterministic = c3.toggle("Mean action", True, key="replay-det")
    edited = ck.cfg.use_language and " ".join(text.split()) != " ".join(own.split())
    pair = c1.toggle("Side by side with the own instruction", key=PAIR, disabled=not edited,
                     help="Record the episode under the edited instruction and under the task's "
                          "own, and play both in one scene (the edited one offset along x)")
    task = f"{split}:{category}/{int(instance)}"
    request = recordings.ReplayRequest(task, text if edited else None, deterministic,
                                       int(horizon))
    requests = [recordings.ReplayRequest(task, None, deterministic, int(horizon)), request] \
        if edited and pair else [request]
    try:
        files = [recordings.cache_file(ck, r) for r in requests]
        recs = [cached.recording(f) for f in files]
        missing = any(r is None for r in recs)
        auto = missing and st.session_state.pop(AUTO, False)  # recorded below, in this run
        pressed = st.button("Record" if missing and not auto else "Record again",
                            type="primary" if missing and not auto else "secondary",
                            help="Runs the meta-episode headlessly (cached on disk)"
                                 + ("; both instructions" if len(requests) > 1 else ""))
        busy = st.container()  # always here, so the layout does not move when it fills
        if pressed or auto:
            for r, f, rec in zip(requests, files, recs):
                if rec is not None and not pressed:
                    continue  # a link records only what is missing
                f.unlink(missing_ok=True)
                with busy, session.progress_box(f"Recording {r.task}"
                                                + (f" with: {r.instruction}" if r.instruction
                                                   else "")) as progress:
                    recordings.record(ck, r, progress)
            recs = [cached.recording(f) for f in files]
        st.session_state.pop(AUTO, None)
    except TaskSelectionError as e:
        st.error(str(e))
        return [], [], []
    return requests, recs, files


with top:
    requests, recs, files = _choose()
rec = recs[0] if recs and all(r is not None for r in recs) else None
other = recs[1] if rec is not None and len(recs) > 1 else None

scene = session.replay_scene()
if rec is None:
    scene.unload()
    st.session_state[SHOWN] = None
else:
    first = st.session_state.get(SHOWN, "unset") == "unset"
    key = "|".join(str(f) for f in files)
    pending = st.session_state.pop(PENDING, None)
    if scene.load(rec, key=key, other=other):
        # A new recording starts at frame 0; the session's first one at the URL's frame.
        wanted = st.query_params.get(FRAME, "0") if first else "0"
        scene.seek(int(wanted) if wanted.isdigit() else 0)
    if pending is not None:  # a link's frame, also when its recording was shown already
        scene.pause()
        scene.seek(int(pending))
    st.session_state[SHOWN] = key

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


def _seek(key: str) -> None:
    # The browser also sends the sliders it showed before (until it drops them): only the
    # current one is the user's.
    if key != f"{FRAME}-{st.session_state.get(SLIDER_N, 0)}":
        return
    scene.pause()
    scene.seek(int(st.session_state[key]))


def _playback(key: str) -> None:
    # One stateful control, not two buttons: a button's click is a one-run trigger, and one
    # that arrived while the 0.5 s fragment was rerunning could be lost, so Pause sometimes did
    # not hold. A value the browser keeps is sent again with the next rerun. As for the seek
    # slider, only the current widget is the user's.
    if key != f"{PLAYBACK}-{st.session_state.get(PLAYBACK_N, 0)}":
        return
    scene.play() if st.session_state[key] == "Play" else scene.pause()


def _speed() -> None:
    scene.set_speed(float(st.session_state["replay-speed"]))


def player() -> None:
    """Play/pause, speed, a seek slider that follows playback, and where playback is. Light on
    purpose (no chart): it reruns every PLAYING_EVERY s while playing, and a click waits for
    the rerun in progress."""
    if scene.playing != st.session_state.get(PLAYER_PLAYING):
        # Its rate is set when the page draws it: from paused to playing and back, the page.
        st.rerun(scope="app")
    if st.session_state.get(SHOWN) is None or scene.n_frames == 0:
        st.caption("The player appears once this meta-episode is recorded.")
        return
    last = scene.n_frames - 1
    c1, c3 = st.columns([2, 1.5], vertical_alignment="bottom")
    # Drawn anew (a new key) when playback changed without the user (it reached the end, a
    # seek paused it, the viser panel's button), so the control shows what the scene does.
    state = "Play" if scene.playing else "Pause"
    n = st.session_state.get(PLAYBACK_N, 0)
    if st.session_state.get(f"{PLAYBACK}-{n}", state) != state:
        n = st.session_state[PLAYBACK_N] = n + 1
    key = f"{PLAYBACK}-{n}"
    c1.segmented_control("Playback", ["Play", "Pause"], default=state, required=True, key=key,
                         on_change=_playback, args=(key,), width="stretch",
                         help="Play or pause the meta-episode in the 3-D scene")
    # value= always (not only the first time, through st.session_state): a slider the browser
    # draws anew starts at the value given, and without one at its minimum, which it then sent
    # back as the user's choice.
    c3.slider("Speed", 0.25, 4.0, value=float(scene.speed), step=0.25, key="replay-speed",
              on_change=_speed)
    # The slider follows playback as a new widget (a new key) at each frame it shows: a value
    # written into one widget raced with the browser, which could send the value it had before
    # (it had not drawn the write yet), and that read as a seek and stopped playback. A new
    # widget starts at the frame given, and _seek ignores the ones shown before.
    n = st.session_state.get(SLIDER_N, 0)
    if scene.frame != st.session_state.get(f"{FRAME}-{n}", scene.frame):
        n = st.session_state[SLIDER_N] = n + 1
    key = f"{FRAME}-{n}"
    st.slider("Frame", 0, max(1, last), value=min(scene.frame, last), key=key,
              on_change=_seek, args=(key,),
              help="Seek (pauses playback); follows playback while playing")
    session.to_url(FRAME, str(scene.frame) if scene.frame else None)
    r = scene.readout()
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
    st.caption(f"{n} viewer{'' if n == 1 else 's'} connected to the 3-D scene")
    # The chart is drawn by the full page (not here, every 0.5 s): when playback has stopped
    # somewhere else than its cursor, redraw the page once so the cursor moves there.
    if not scene.playing and st.session_state.get(CHART_FRAME) != scene.frame:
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
    ck = session.load(folder)
    name = exports.stem(folder, "replay", requests[-1].task,
                        "side-by-side" if other is not None else "")
    file = recordings.video_file(ck, requests, fmt, every, quality)
    if not file.exists() and c3.button("Render video", key="replay-video-render"):
        try:
            with session.progress_box("Rendering the video") as progress:
                recordings.render_video(ck, requests, fmt, every, progress, quality)
        except (RenderUnavailableError, RuntimeError) as e:
            st.error(str(e))
    if file.exists():
        exports.file_button(file, f"{name}.{fmt}", key="replay-video", container=c3)


with left:
    # Set before the player runs: in this full run it must not ask for another one.
    cursor = st.session_state[CHART_FRAME] = scene.frame
    # Paused, the player polls slowly: a paused tab cost the server about 0.4 of a core at
    # 2 reruns a second. It still follows the viser panel's Play and the viewers connected.
    st.session_state[PLAYER_PLAYING] = scene.playing
    st.fragment(player, run_every=PLAYING_EVERY if scene.playing else PAUSED_EVERY)()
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
