"""Replay: record a meta-episode headlessly and play it in a 3-D viser scene next to its reward,
success and z_t.

The page's layout is the same on every run, whatever is chosen: title, controls, the 3-D
scene, then two columns (player | chart). The player is a timed fragment; Streamlit writes
a fragment's output at the place it had in the run that drew it, so a run that left that place
out (a task not recorded yet, a changed checkpoint) made the next timed update write into a
place that no longer existed, and the browser blanked the page ("Bad delta path index",
"Cannot set a node at a delta path"). Nothing below stops the script before the player.
"""

from __future__ import annotations

from pathlib import Path

import streamlit as st

from cfohlr.rollout import TaskSelectionError
from workbench import cached, checkpoints, exports, recordings, session

# (Comments, not docstrings: Streamlit's magic would print a bare string in a page script.)
FRAME = "frame"  # the seek slider's key and the URL's ?frame= (a reload reopens the frame)
SHOWN = "replay-shown"  # cache file of the recording shown (None: the request is not recorded)
CHART_FRAME = "replay-chart-frame"  # the frame the chart's cursor was drawn at
SLIDER_N = "replay-slider-n"  # the seek slider's generation (see player)

st.title("Replay")
top = st.container()
# The scene spans the page: viser lays its panel out as a bottom sheet over the scene in a
# frame narrower than 576 px, and as a minimised bar above that.
view = st.container()
left, right = st.columns([1, 1], gap="medium")


def _choose() -> tuple[recordings.ReplayRequest | None, object | None, Path | None]:
    """The controls; returns the request, its recording (None: not recorded yet) and its file."""
    folder = session.selected()
    if folder is None:
        session.no_checkpoint()
        return None, None, None
    ck = session.load(folder)
    classes = cached.task_classes(folder)
    st.caption(f"Checkpoint **{checkpoints.label(folder)}** (change it in the sidebar)")
    c1, c2, c3 = st.columns([1, 3, 1])
    splits = [s for s in ("test", "train") if classes[s]]
    session.keep_valid("split", splits)
    split = c1.radio("Split", splits, key="split", horizontal=True, bind="query-params")
    names = list(classes[split])
    session.keep_valid("task", names)
    category = c2.selectbox("Task class", names, key="task", bind="query-params")
    n_inst, own = classes[split][category]
    session.keep_in_range("instance", 0, n_inst - 1)
    instance = c3.number_input("Instance", 0, n_inst - 1, key="instance", bind="query-params")
    c1, c2, c3 = st.columns([4, 1, 1])
    text = c1.text_input("Instruction", value=own, key=f"replay-instr-{category}",
                         disabled=not ck.cfg.use_language,
                         help=None if ck.cfg.use_language else "this variant ignores instructions")
    H = ck.cfg.env.horizon
    horizon = c2.number_input("Steps per rollout", min(10, H), H, H, step=10,
                              key=f"replay-horizon-{H}")
    deterministic = c3.toggle("Mean action", True, key="replay-det")
    request = recordings.ReplayRequest(f"{split}:{category}/{int(instance)}",
                                       None if text == own else text, deterministic, int(horizon))
    try:
        file = recordings.cache_file(ck, request)
        rec = cached.recording(file)
        pressed = st.button("Record" if rec is None else "Record again",
                            type="primary" if rec is None else "secondary",
                            help="Runs the meta-episode headlessly (cached on disk)")
        busy = st.container()  # always here, so the layout does not move when it fills
        if pressed:
            file.unlink(missing_ok=True)
            with busy, session.progress_box(f"Recording {request.task}") as progress:
                recordings.record(ck, request, progress)
            rec = cached.recording(file)
    except TaskSelectionError as e:
        st.error(str(e))
        return None, None, None
    return request, rec, file


with top:
    request, rec, file = _choose()

scene = session.replay_scene()
if rec is None or file is None:
    scene.unload()
    st.session_state[SHOWN] = None
else:
    first = st.session_state.get(SHOWN, "unset") == "unset"
    if scene.load(rec, key=str(file)):
        # A new recording starts at frame 0; the session's first one at the URL's frame.
        wanted = st.query_params.get(FRAME, "0") if first else "0"
        scene.seek(int(wanted) if wanted.isdigit() else 0)
    st.session_state[SHOWN] = str(file)

with view:
    if rec is None:
        if request is not None:
            st.info("Press **Record** to run this meta-episode (one task, both rollouts) and "
                    "replay it.")
    else:
        summary = cached.recording_summary(rec)
        st.caption(" · ".join(f"{k}: success {v['success']:.0f}, return {v['return']:.1f}"
                              for k, v in summary.items())
                   + f" · _{rec.meta.get('instruction', '')}_")
        st.iframe(scene.url, height=460)
        st.caption(f"3-D scene of this browser session, served by viser at {scene.url} (drag: "
                   "orbit; its panel, minimised at the top, has the same controls).")


def _seek(key: str) -> None:
    # The browser also sends the sliders it showed before (until it drops them): only the
    # current one is the user's.
    if key != f"{FRAME}-{st.session_state.get(SLIDER_N, 0)}":
        return
    scene.pause()
    scene.seek(int(st.session_state[key]))


def _speed() -> None:
    scene.set_speed(float(st.session_state["replay-speed"]))


@st.fragment(run_every=0.5)
def player() -> None:
    """Play/pause, speed, a seek slider that follows playback, and where playback is. Light on
    purpose (no chart): it reruns every 0.5 s, and a click waits for the rerun in progress."""
    if st.session_state.get(SHOWN) is None or scene.n_frames == 0:
        st.caption("The player appears once this meta-episode is recorded.")
        return
    last = scene.n_frames - 1
    c1, c2, c3 = st.columns([1, 1, 1.5], vertical_alignment="bottom")
    c1.button("Play", on_click=scene.play, icon=":material/play_arrow:", key="replay-play",
              width="stretch")
    c2.button("Pause", on_click=scene.pause, icon=":material/pause:", key="replay-pause",
              width="stretch")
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
    n = scene.n_clients()
    st.caption(f"{n} viewer{'' if n == 1 else 's'} connected to the 3-D scene")
    # The chart is drawn by the full page (not here, every 0.5 s): when playback has stopped
    # somewhere else than its cursor, redraw the page once so the cursor moves there.
    if not scene.playing and st.session_state.get(CHART_FRAME) != scene.frame:
        st.rerun(scope="app")


with left:
    # Set before the player runs: in this full run it must not ask for another one.
    cursor = st.session_state[CHART_FRAME] = scene.frame
    player()
with right:
    if rec is not None and file is not None and request is not None:
        base = cached.episode_figure(str(file), file.stat().st_mtime)
        st.plotly_chart(cached.with_cursor(base, cursor), key="replay-episode")
        exports.export_buttons(base, exports.stem(session.selected(), "episode", request.task),
                               key="replay-episode")
