"""Streamlit glue shared by the pages: the checkpoint picker and card, the selected checkpoint,
its cached load, the message shown when there is none, and progress boxes for long runs."""

from __future__ import annotations

import contextlib
import hashlib
import time
import uuid
import weakref
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import streamlit as st

from cfohlr import checkpoint as ckpt_io
from cfohlr.progress import Progress
from workbench import checkpoints, navigation
from workbench.replay_scene import ReplayScene, ScenePool, bind_address
from workbench.training import TrainingJob

SELECTED_KEY = "cfohlr_selected_checkpoint"
PICKER_KEY = "cfohlr_picker"
TYPED_KEY = "cfohlr_typed_checkpoint"
PENDING_PICK = "cfohlr_pending_pick"
"""A folder the picker selects at its next draw (a training run that just finished)."""
OTHER = "__other__"
_SCENE_TOKEN = "cfohlr_replay_scene_token"
CHECKPOINT_PARAM = "checkpoint"
"""The URL's query parameter naming the checkpoint (?checkpoint=checkpoints/ml10-cfohlr-s0)."""



# The first load of a benchmark builds its tasks in Meta-World (tens of seconds for ML10 on a
# slow machine): the spinner says so, rather than leaving the page still.
@st.cache_resource(max_entries=6, show_spinner="Loading the checkpoint and, the first time, "
                                              "building its benchmark's tasks ...")
def _load(path: str, stamp: float) -> ckpt_io.Checkpoint:
    from cfohlr.tasks import load_benchmark

    ck = ckpt_io.load(path, device="cpu")
    # Under this spinner rather than in a later call (the core builds one at a time and keeps
    # it, in memory and on disk).
    load_benchmark(ck.cfg.env)
    return ck


def load(path: str | Path) -> ckpt_io.Checkpoint:
    """checkpoint.load, once per folder and save (keyed by the folder and meta.json's mtime)."""
    folder = ckpt_io.resolve(path)
    return _load(str(folder), checkpoints.stamp(folder))


@st.cache_resource(max_entries=16, show_spinner=False)
def _describe(path: str, stamp: float) -> ckpt_io.CheckpointInfo:
    return ckpt_io.describe(path)


def describe(path: str | Path) -> ckpt_io.CheckpointInfo:
    """checkpoint.describe (its config and meta, no weights, no torch), once per folder and save:
    what a page needs to find the views and caches stored beside a checkpoint."""
    folder = ckpt_io.resolve(path)
    return _describe(str(folder), checkpoints.stamp(folder))


@st.cache_data(max_entries=64, show_spinner=False)
def _card(path: str, stamp: float, eval_stamp: float) -> checkpoints.Card:
    return checkpoints.card(path)


def card(path: str | Path) -> checkpoints.Card:
    """The checkpoint's card, re-read when its weights or its eval.json change."""
    folder = ckpt_io.resolve(path)
    eval_file = folder / "eval.json"
    eval_stamp = eval_file.stat().st_mtime if eval_file.exists() else 0.0
    return _card(str(folder), checkpoints.stamp(folder), eval_stamp)


def sidebar() -> Path | None:
    """Draw the picker and the card in the sidebar; stores and returns the selected folder.

    The picker is a keyed widget: its value lives in st.session_state[PICKER_KEY], seeded once
    (from the URL's ?checkpoint=, else the best shipped checkpoint) and never passed back as an
    `index`. An unkeyed selectbox given index=<the stored selection> changed its identity
    whenever the selection changed, so the pick after each successful one went to a widget that
    no longer existed and snapped back: every second pick was lost.
    """
    found = checkpoints.find_checkpoints()
    listed = checkpoints.entries(found)
    titles = {str(e.path): e.title for e in listed}
    options = [str(e.path) for e in listed] + [OTHER]
    state = st.session_state
    pending = state.pop(PENDING_PICK, None)
    if pending in options:
        state[PICKER_KEY] = pending
    if state.get(PICKER_KEY) not in options:
        state[PICKER_KEY] = _initial_choice(listed, options)
    with st.sidebar:
        st.subheader("Checkpoint")
        choice = st.selectbox(
            "Checkpoint", options, key=PICKER_KEY, label_visibility="collapsed",
            format_func=lambda o: "a folder typed in ..." if o == OTHER else titles.get(o, o),
            help="Grouped by benchmark (experiments: research-lever runs), sorted by name")
        if choice == OTHER:
            typed = st.text_input("Checkpoint or run folder", key=TYPED_KEY,
                                  placeholder="runs/ml10-cfohlr-s0 or /abs/path/checkpoint")
            if not found and not typed:
                roots = ", ".join(str(r) for r in checkpoints.checkpoint_roots())
                st.caption(f"No checkpoint found in {roots}.")
            path = _checked(typed) if typed else None
        else:
            path = _checked(choice)
        state[SELECTED_KEY] = path
        if path is not None:
            _draw_card(card(path))
    to_url(CHECKPOINT_PARAM, None if path is None else url_name(path))
    return path


def url_name(path: Path) -> str:
    """How the URL names a checkpoint: its picker label (checkpoints/NAME, runs/NAME), or the
    folder for one typed in."""
    name = checkpoints.label(path)
    return str(path) if name == str(path) else name


def _initial_choice(listed: list[checkpoints.Entry], options: list[str]) -> str:
    """The picker's first value: the URL's checkpoint, else the previous selection (a folder
    typed in), else the best shipped checkpoint, else the first listed."""
    wanted = st.query_params.get(CHECKPOINT_PARAM)
    if wanted:
        for e in listed:
            if url_name(e.path) == wanted or str(e.path) == wanted:
                return str(e.path)
        # A link from before a checkpoint moved (checkpoints/NAME -> checkpoints/experiments/NAME)
        # still finds it when its folder name is unique.
        same = [e for e in listed if e.path.name == Path(wanted).name]
        if len(same) == 1:
            return str(same[0].path)
        st.session_state[TYPED_KEY] = wanted
        return OTHER
    previous = st.session_state.get(SELECTED_KEY)
    if previous is not None and str(previous) in options:
        return str(previous)
    if st.session_state.get(TYPED_KEY):
        return OTHER
    best = checkpoints.default_checkpoint([e.path for e in listed])
    if best is not None and str(best) in options:
        return str(best)
    newest = checkpoints.find_checkpoints()
    # The newest, but not one given the goal while another is there (it is never the default).
    hidden = [p for p in newest if not checkpoints.is_goal_given(p)]
    return str((hidden or newest)[0]) if newest else OTHER


def to_url(param: str, value: str | None) -> None:
    """Keep st.query_params[param] equal to value (removed for None); written only on change."""
    if value is None:
        if param in st.query_params:
            del st.query_params[param]
    elif st.query_params.get(param) != value:
        st.query_params[param] = value


def from_url(key: str, param: str, cast: Callable[[str], Any] = str) -> None:
    """Seed a keyed widget's value from the URL's `param` (a reload, a shared link) where the
    session holds none yet; an unreadable value is left out (the widget starts at its
    default). The page draws the widget without a value= of its own, and writes the value back
    with to_url, so the page and its URL never disagree."""
    if key in st.session_state or param not in st.query_params:
        return
    try:
        st.session_state[key] = cast(st.query_params[param])
    except ValueError:
        pass


def options_key(base: str, options: Sequence[str]) -> str:
    """The key of a selector for this set of options (BASE-<digest of the options>).

    Streamlit keeps a keyed widget's identity when its options change, and the browser went on
    showing (and sending back) a value of the old options: after the Tasks changed from train
    to test, the latent page's selector still named a train class while the plot drew a test
    one. A new option set now makes a new widget, seeded from the URL."""
    digest = hashlib.sha1("\x1f".join(map(str, options)).encode()).hexdigest()[:8]
    return f"{base}-{digest}"


def keep_valid(key: str, options: list) -> None:
    """Drop a keyed widget's stored value that is not among its options now (another
    checkpoint, split or task class), so the widget starts at its first option instead."""
    if key in st.session_state and st.session_state[key] not in options:
        del st.session_state[key]


def keep_in_range(key: str, lo: int, hi: int) -> None:
    """Clamp a keyed number widget's stored value into [lo, hi] (its bounds changed)."""
    if key in st.session_state:
        value = st.session_state[key]
        if value is not None and not lo <= value <= hi:
            st.session_state[key] = min(max(int(value), lo), hi)


def _checked(text: str) -> Path | None:
    try:
        folder = ckpt_io.resolve(Path(text.strip()).expanduser())
        ckpt_io.read_meta(folder)
    except ckpt_io.CheckpointError as e:
        st.error(str(e))
        return None
    return folder.resolve()


def _draw_card(c: checkpoints.Card) -> None:
    st.markdown("\n".join(f"- **{k}**: {v}" for k, v in c.rows()))
    for note in c.notes:
        st.caption(f":warning: {note}")
    st.caption(f"`{c.path}`")


def selected() -> Path | None:
    """The checkpoint folder chosen in the sidebar (None when there is none)."""
    return st.session_state.get(SELECTED_KEY)


def require_checkpoint() -> Path:
    """The selected checkpoint; without one, say what to do and stop the page here."""
    path = selected()
    if path is None:
        no_checkpoint()
        st.stop()
    return path


def no_checkpoint() -> None:
    """What to do when there is no checkpoint to look at."""
    roots = ", ".join(f"`{r}`" for r in checkpoints.checkpoint_roots())
    st.info(
        "**No checkpoint selected.** Train one on the Training page (the *smoke* preset takes "
        "about 15 s), or run `cfohlr train --preset smoke --out runs/smoke`, or type a "
        f"checkpoint folder in the sidebar. The picker searches {roots} "
        f"(set `{checkpoints.ROOTS_ENV}` to search elsewhere).", icon=":material/info:")
    navigation.link("training", "Go to Training")


def progress_text(fraction: float, elapsed: float, count: tuple[int, str] | None = None) -> str:
    """"42% (12 s, about 16 s left)": the time left at the pace so far, once 5% is done (before
    that the pace says little). count (N, "meta-episodes"): the run is N items, named first
    ("30 meta-episodes, 40% (...)"); not how many are done, since they may run side by side."""
    text = f"{100 * fraction:.0f}% ({elapsed:.0f} s"
    if 0.05 <= fraction < 1:
        text += f", about {elapsed * (1 - fraction) / fraction:.0f} s left"
    text += ")"
    if count is not None:
        n, unit = count
        text = f"{n} {unit}, " + text
    return text


@contextlib.contextmanager
def progress_box(label: str, lazy: bool = False, count: tuple[int, str] | None = None
                 ) -> Iterator[Progress]:
    """A status box with a progress bar for a long run; yields the progress callback.

    lazy: the box appears only when the run reports progress, so a result found in a cache
    shows nothing. count: (N, unit), what the run is made of (progress_text).
    """
    slot = st.empty()
    parts: dict = {}
    t0 = time.perf_counter()

    def open_box() -> None:
        with slot.container():
            parts["status"] = st.status(label, expanded=True)
            with parts["status"]:
                parts["bar"] = st.progress(0.0)

    def update(fraction: float) -> None:
        if "bar" not in parts:
            open_box()
        parts["bar"].progress(float(min(max(fraction, 0.0), 1.0)),
                              text=progress_text(fraction, time.perf_counter() - t0, count))

    if not lazy:
        open_box()
    try:
        yield update
    except Exception:
        if "status" in parts:
            parts["status"].update(label=f"{label}: failed", state="error")
        raise
    if "status" in parts:
        parts["status"].update(label=f"{label}: done in {time.perf_counter() - t0:.1f} s",
                               state="complete", expanded=False)


@st.cache_resource
def scene_pool() -> ScenePool:
    """The process's replay scenes, one per browser session (bound to $CFOHLR_VISER_HOST,
    default 127.0.0.1; the first on $CFOHLR_VISER_PORT)."""
    host, port = bind_address()
    return ScenePool(host, port)


class _SessionToken:
    """Kept in a session's state, it names the session's scene. When Streamlit drops the
    session, the token goes with it and its finaliser closes the scene."""

    def __init__(self) -> None:
        self.id = uuid.uuid4().hex


def replay_scene() -> ReplayScene:
    """This browser session's 3-D scene (its own viser server, recording, frame and speed)."""
    pool = scene_pool()
    token = st.session_state.get(_SCENE_TOKEN)
    if not isinstance(token, _SessionToken):
        token = _SessionToken()
        weakref.finalize(token, pool.release, token.id)
        st.session_state[_SCENE_TOKEN] = token
    if token.id in pool.sessions():
        return pool.get(token.id)
    with st.spinner("Starting the 3-D viewer ..."):
        return pool.get(token.id)


@st.cache_resource
def training_jobs() -> dict[str, TrainingJob]:
    """Training runs started from this Streamlit process, by name (shared by every tab)."""
    return {}
