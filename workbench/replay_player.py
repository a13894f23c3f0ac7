"""The Replay page's state machine, without Streamlit: what is selected, what the scene shows,
playback and its polling, and the URL that names the view.

pages/replay.py keeps the widgets and hands this module the session-state mapping and the query
parameters (st.session_state and st.query_params, or plain dicts in the tests) and the session's
scene; it gets back what to draw and whether to redraw. The states and events:

- selection: a link (`apply_link`) or the URL at the session's first draw (`select`) seeds the
  split, task class and instance; each run writes them back (`write_url`), defaults included, so
  the URL always names the task shown;
- recording: `record_button` says which button to draw and whether a link records at once;
  `RecordButton.to_record` which requests (re)record;
- shown: `Player.show` loads the request's recording into the scene (the session's first one at
  the URL's frame, a later one at frame 0, a link's at its frame, paused) or empties it;
- playing | paused: the Play | Pause control (`Player.on_playback`), a seek (`Player.on_seek`,
  pauses), the scene's clock (`Clock.tick`, which stops at the last frame) and the viser panel move
  between them; the player polls every PLAYING_EVERY s while playing and PAUSED_EVERY s while
  paused, and asks for a full page run when that rate or the chart's cursor is out of date.

`Clock` is where playback is; `workbench.replay_scene.ReplayScene` moves one on its thread.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Mapping, MutableMapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

if TYPE_CHECKING:
    from workbench.links import ReplayLink

BASE_FPS = 30.0
"""Frames per second at speed 1."""
MIN_SPEED, MAX_SPEED = 0.05, 20.0
PLAYING_EVERY = 0.5
"""Seconds between the player's reruns while playing."""
PAUSED_EVERY = 3.0
"""... and while paused or with nothing to play: a paused tab cost the server about 0.4 of a core
at 2 reruns a second."""

# Session-state keys (and the URL's parameters) of the page.
SPLIT, TASK, INSTANCE = "split", "task", "instance"
"""The split's and the instance's widget keys, and the URL's parameters of all three."""
TASK_KEY = "replay-task"
"""The task selector's key base (one key per option set)."""
FRAME = "frame"
"""The seek slider's key prefix and the URL's ?frame= (a reload reopens the frame)."""
SHOWN = "replay-shown"
"""The scene key of the recording shown (None: the request is not recorded; absent: nothing
shown yet in this session)."""
CHART_FRAME = "replay-chart-frame"
"""The frame the chart's cursor was drawn at."""
SLIDER_N = "replay-slider-n"
"""The seek slider's generation (see Player.controls)."""
PENDING = "replay-pending-frame"
"""A link's frame, shown once its recording is."""
AUTO = "replay-auto-record"
"""A link records what it names without a press of Record."""
PLAYBACK = "replay-playback"
"""The Play | Pause control's key prefix (see Player.controls)."""
PLAYBACK_N = "replay-playback-n"
"""Its generation."""
PLAYER_PLAYING = "replay-player-playing"
"""Whether the page drew the player at its playing rate."""
SPEED = "replay-speed"
PAIR = "replay-pair"
"""The toggle: the edited instruction's episode beside the own one's."""
DETERMINISTIC = "replay-det"
HORIZON = "replay-horizon-"
"""The steps-per-rollout input's key prefix (one per checkpoint horizon)."""
INSTRUCTION = "replay-instr-"
"""The instruction input's key prefix (one per task class)."""
PLAY, PAUSE = "Play", "Pause"


class Clock:
    """Where playback is in a recording of n_frames frames (0: none), whether it moves and how
    fast. tick(dt) moves it on by the time passed and stops it at the last frame."""

    def __init__(self) -> None:
        self.n_frames = 0
        self.frame = 0
        self.playing = False
        self.speed = 1.0
        self._carry = 0.0  # the part of a frame the ticks so far owe, so slow speeds still move

    def reset(self, n_frames: int) -> None:
        """A new recording of n_frames frames (0: none): at frame 0, paused."""
        self.n_frames, self.frame, self.playing = int(n_frames), 0, False

    def seek(self, frame: int) -> bool:
        """Show `frame` (clamped to the recording); False (nothing done) without a recording."""
        if self.n_frames == 0:
            return False
        self.frame = min(max(int(frame), 0), self.n_frames - 1)
        return True

    def play(self) -> bool:
        """Play on (from frame 0 when at the end); False (nothing done) without a recording."""
        if self.n_frames == 0:
            return False
        if self.frame >= self.n_frames - 1:
            self.frame = 0
        self.playing = True
        return True

    def pause(self) -> None:
        self.playing = False

    def set_speed(self, speed: float) -> None:
        """Frames per second = BASE_FPS * speed (clamped to [MIN_SPEED, MAX_SPEED])."""
        self.speed = min(max(float(speed), MIN_SPEED), MAX_SPEED)

    def tick(self, dt: float) -> bool:
        """Move on by `dt` seconds of playback; whether the frame changed. At the last frame it
        stops (playing is False)."""
        if not self.playing or self.n_frames == 0:
            self._carry = 0.0
            return False
        self._carry += dt * BASE_FPS * self.speed
        step = int(self._carry)
        self._carry -= step
        if step == 0:
            return False
        nxt = self.frame + step
        if nxt >= self.n_frames:
            nxt = self.n_frames - 1
            self.playing = False
        self.frame = nxt
        return True


class Scene(Protocol):
    """What the player asks of the scene (workbench.replay_scene.ReplayScene); what its
    methods return is not used."""

    @property
    def frame(self) -> int: ...
    @property
    def playing(self) -> bool: ...
    @property
    def speed(self) -> float: ...
    @property
    def n_frames(self) -> int: ...
    def load(self, rec: Any, key: str, other: Any = None) -> bool: ...
    def unload(self) -> object: ...
    def seek(self, frame: int) -> object: ...
    def play(self) -> object: ...
    def pause(self) -> object: ...
    def set_speed(self, speed: float) -> object: ...


@dataclass(frozen=True)
class Selection:
    """The task the controls name: the split, its task classes, the task selector's key (one per
    option set), the class with its instance count and own instruction, and the instance."""

    splits: list[str]
    split: str
    names: list[str]
    task_key: str
    category: str
    n_instances: int
    instruction: str
    instance: int


@dataclass(frozen=True)
class RecordButton:
    """The Record button: its label and type, and whether a link records at once (no press)."""

    label: str
    type: str
    auto: bool

    def to_record(self, recorded: Sequence[bool], pressed: bool) -> list[int]:
        """Which requests (by index) to record: all on a press; on a link's automatic
        recording only the missing ones."""
        if not (pressed or self.auto):
            return []
        return [i for i, done in enumerate(recorded) if pressed or not done]


@dataclass(frozen=True)
class Controls:
    """The player's widgets: the Play | Pause control (its key and value) and the seek slider
    (its key, the frame it shows and its last frame)."""

    playback_key: str
    playback: str
    slider_key: str
    frame: int
    last: int

    @property
    def status(self) -> str:
        """Where playback stands, as the page states it beside the readout: "Playing",
        "Paused" or "Paused at the end". Drawn by the server in the same run as the readout,
        so a reader (and the browser test) can tell a click the server has taken from one it
        has not: the control itself shows the click at once, in the browser."""
        if self.playback == PLAY:
            return "Playing"
        return "Paused at the end" if self.frame == self.last else "Paused"


def write_url(params: MutableMapping[str, str], values: Mapping[str, str | None]) -> None:
    """Make the query parameters hold `values` (None: removed), each written only on change (a
    write is a message to the browser)."""
    for param, value in values.items():
        if value is None:
            params.pop(param, None)
        elif params.get(param) != value:
            params[param] = value


def _seed(state: MutableMapping[str, Any], params: Mapping[str, str], key: str, param: str,
          cast: Callable[[str], Any] = str) -> None:
    # The URL names the view at the session's first draw (a reload, a shared link); later the
    # session's own value wins. An unreadable value is left out: the widget starts at its default.
    if key not in state and param in params:
        with contextlib.suppress(ValueError):
            state[key] = cast(params[param])


def apply_link(state: MutableMapping[str, Any], link: ReplayLink) -> None:
    """Set the widgets' values from a link (before they are drawn); `select` sets its task
    class, whose selector's key depends on the split."""
    state.update({SPLIT: link.split, INSTANCE: link.instance, DETERMINISTIC: link.deterministic,
                  PAIR: link.side_by_side, PENDING: link.frame, AUTO: True})
    for key in [k for k in state if str(k).startswith(HORIZON)]:
        del state[key]  # the link's episode has the checkpoint's full horizon
    if link.instruction is None:
        state.pop(f"{INSTRUCTION}{link.category}", None)
    else:
        state[f"{INSTRUCTION}{link.category}"] = link.instruction


def classes_by_split(bench: Any) -> dict[str, dict[str, tuple[int, str]]]:
    """What `select` chooses from: per split ("train", "test"), each task class of the
    benchmark (cfohlr.tasks.Benchmark), in its order, with its instance count and its own
    instruction."""
    out: dict[str, dict[str, tuple[int, str]]] = {}
    for split in ("train", "test"):
        classes: dict[str, tuple[int, str]] = {}
        for t in bench.tasks(split):
            n, _ = classes.get(t.category, (0, t.instruction))
            classes[t.category] = (n + 1, t.instruction)
        out[split] = classes
    return out


def select(state: MutableMapping[str, Any], params: Mapping[str, str],
           classes: Mapping[str, Mapping[str, tuple[int, str]]],
           key_of: Callable[[list[str]], str], link_category: str | None = None) -> Selection:
    """Seed and validate the split, task class and instance widgets' values (from a link, else
    the URL at the session's first draw, else their defaults) and return what they will show.

    classes: per split, each class's (instance count, own instruction). key_of: the task
    selector's key for an option set (session.options_key). A value no longer among the options
    (another checkpoint or split) is dropped, an instance out of range clamped."""
    _seed(state, params, SPLIT, SPLIT)
    _seed(state, params, INSTANCE, INSTANCE, int)
    splits = [s for s in ("test", "train") if classes[s]]
    if state.get(SPLIT, splits[0]) not in splits:
        del state[SPLIT]
    split = state.get(SPLIT, splits[0])
    names = list(classes[split])
    task_key = key_of(names)
    if link_category is not None:
        state[task_key] = link_category
    _seed(state, params, task_key, TASK)
    if state.get(task_key, names[0]) not in names:
        del state[task_key]
    category = state.get(task_key, names[0])
    n_instances, own = classes[split][category]
    instance = state.get(INSTANCE)
    if instance is not None and not 0 <= instance <= n_instances - 1:
        state[INSTANCE] = min(max(int(instance), 0), n_instances - 1)
    return Selection(splits, split, names, task_key, category, n_instances, own,
                     int(state.get(INSTANCE, 0)))


def selection_url(split: str, category: str, instance: int) -> dict[str, str | None]:
    """The query parameters naming the task shown, defaults included: a default left out
    depended on the split, so a reload could open another class than the one shown."""
    return {SPLIT: split, TASK: category, INSTANCE: str(int(instance))}


def record_button(state: MutableMapping[str, Any], recorded: Sequence[bool]) -> RecordButton:
    """The Record button for requests recorded or not: "Record" (primary) while one is missing,
    else "Record again"; a link's pending automatic recording is taken here when one is
    missing (it records in this run, so the button says "Record again")."""
    missing = not all(recorded)
    auto = missing and bool(state.pop(AUTO, False))
    new = missing and not auto
    return RecordButton("Record" if new else "Record again", "primary" if new else "secondary",
                        auto)


def record_done(state: MutableMapping[str, Any]) -> None:
    """End of the record step: a link's automatic recording lasts one run (a later request
    that is not recorded waits for Record)."""
    state.pop(AUTO, None)


class Player:
    """The playback side of the page over one session's state, query parameters and scene.

    The on_* methods are the widgets' callbacks; page_run is the full page's run, rate_changed,
    controls and chart_behind the player fragment's (timed) run."""

    def __init__(self, state: MutableMapping[str, Any], params: MutableMapping[str, str],
                 scene: Scene) -> None:
        self.state, self.params, self.scene = state, params, scene

    def show(self, key: str | None, rec: Any = None, other: Any = None) -> None:
        """Show the recording `rec` (and `other` beside it) under the scene key `key`, or
        nothing (key None: the request is not recorded). A recording new to the scene starts
        at frame 0, the session's first at the URL's frame; a link's frame (paused) wins, also
        when its recording was shown already."""
        state, scene = self.state, self.scene
        if key is None:
            scene.unload()
            state[SHOWN] = None
            return
        first = SHOWN not in state
        pending = state.pop(PENDING, None)
        if scene.load(rec, key=key, other=other):
            wanted = self.params.get(FRAME, "0") if first else "0"
            scene.seek(int(wanted) if wanted.isdigit() else 0)
        if pending is not None:
            scene.pause()
            scene.seek(int(pending))
        state[SHOWN] = key

    # ------------------------------------------------------------------ callbacks
    def on_seek(self, key: str) -> None:
        """The seek slider `key` moved: pause there. The browser also sends the sliders it
        showed before (until it drops them): only the current one is the user's."""
        if key != f"{FRAME}-{self.state.get(SLIDER_N, 0)}":
            return
        self.scene.pause()
        self.scene.seek(int(self.state[key]))

    def on_playback(self, key: str) -> None:
        """The Play | Pause control `key` changed: play or pause (only the current control is
        the user's, as for the seek slider)."""
        # One stateful control, not two buttons: a button's click is a one-run trigger, and one
        # that arrived while the 0.5 s fragment was rerunning could be lost, so Pause sometimes
        # did not hold. A value the browser keeps is sent again with the next rerun.
        if key != f"{PLAYBACK}-{self.state.get(PLAYBACK_N, 0)}":
            return
        self.scene.play() if self.state[key] == PLAY else self.scene.pause()

    def on_speed(self) -> None:
        """The speed slider moved."""
        self.scene.set_speed(float(self.state[SPEED]))

    # ------------------------------------------------------------------ runs
    def page_run(self) -> tuple[int, float]:
        """The full page's run, before the player: the frame the chart's cursor is drawn at,
        and the player's polling interval (PLAYING_EVERY while playing, else PAUSED_EVERY)."""
        cursor = self.state[CHART_FRAME] = self.scene.frame
        playing = self.state[PLAYER_PLAYING] = self.scene.playing
        return cursor, PLAYING_EVERY if playing else PAUSED_EVERY

    def rate_changed(self) -> bool:
        """Whether the player polls at the wrong rate (playback started or stopped since the
        page drew it): its rate is set when the page draws it, so the page must run again."""
        return self.scene.playing != self.state.get(PLAYER_PLAYING)

    def controls(self) -> Controls | None:
        """The player's widgets (None: nothing to play), all at one frame of the scene (its
        thread moves the frame while a run goes on); `shown(controls)` writes ?frame= once the
        page has drawn them.

        Each widget is drawn anew (a new key, the next generation) when the scene changed
        without it: the control when playback stopped or started elsewhere (the end, a seek, the
        viser panel), the slider at each frame playback shows. A value written into one widget
        raced with the browser, which could send back the value it had before, read as a seek
        that stopped playback; a new widget starts at the value given."""
        scene = self.scene
        if self.state.get(SHOWN) is None or scene.n_frames == 0:
            return None
        last = scene.n_frames - 1
        playback = PLAY if scene.playing else PAUSE
        frame = scene.frame  # once: the scene's thread moves it while this runs
        controls = Controls(self._generation(PLAYBACK, PLAYBACK_N, playback), playback,
                            self._generation(FRAME, SLIDER_N, frame), min(frame, last), last)
        return controls

    def shown(self, controls: Controls) -> None:
        """The page drew `controls` and the readout at their frame: ?frame= names it now (left
        out at 0). Written last, so a run cut short by the next one (a click reruns at once)
        never leaves the URL ahead of the frame the page shows."""
        write_url(self.params, {FRAME: str(controls.frame) if controls.frame else None})

    def chart_behind(self) -> bool:
        """Whether the page must run again to move the chart's cursor: playback has stopped
        elsewhere than it (the chart is drawn by the full page, not every PLAYING_EVERY s)."""
        return not self.scene.playing and self.state.get(CHART_FRAME) != self.scene.frame

    def _generation(self, prefix: str, counter: str, value: Any) -> str:
        n = self.state.get(counter, 0)
        if self.state.get(f"{prefix}-{n}", value) != value:
            n = self.state[counter] = n + 1
        return f"{prefix}-{n}"
