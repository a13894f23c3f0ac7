"""The Replay page's state machine (workbench.replay_player), driven without Streamlit: a page
session is a state dict, a query dict and a scene whose clock the test ticks. Pause holds, Play
advances, a seek and the end of playback stop, the URL names what is shown after each step, a
reload from the URL alone reopens the view, and the player polls slower while paused."""

from __future__ import annotations

from typing import Any

import pytest

from workbench import replay_player as rp
from workbench.links import ReplayLink

CLASSES = {"test": {"reach-v3": (3, "reach the goal")},
           "train": {"reach-v3": (5, "reach the goal"), "push-v3": (2, "push the puck")}}
N = 2 * (40 + 1)  # frames of a smoke meta-episode: two rollouts of H=40, initial states included
LAST = N - 1


class Scene(rp.Clock):
    """ReplayScene's playback without viser: load(rec, key) shows a recording of `rec` frames
    unless `key` is shown already."""

    def __init__(self) -> None:
        super().__init__()
        self.key: str | None = None

    def load(self, rec: Any, key: str, other: Any = None) -> bool:
        if key == self.key:
            return False
        self.key = key
        self.reset(rec)
        return True

    def unload(self) -> None:
        self.key = None
        self.reset(0)


def key_of(names: list[str]) -> str:
    return "replay-task-" + "|".join(names)


class Page:
    """One browser session of the Replay page, in the order Streamlit runs it: a full run
    (link, controls, Record, scene, player), the player fragment's timed reruns, and the
    widgets' callbacks before the rerun they cause. `disk` holds the tasks recorded (shared by
    sessions, as the cache files are)."""

    def __init__(self, disk: set[str], params: dict[str, str] | None = None,
                 link: ReplayLink | None = None) -> None:
        self.disk = disk
        self.state: dict[str, Any] = {}
        self.params: dict[str, str] = dict(params or {})
        self.scene = Scene()
        self.player = rp.Player(self.state, self.params, self.scene)
        self.runs = 0
        self.run(link=link)

    # ---------------------------------------------------------------- Streamlit's runs
    def run(self, link: ReplayLink | None = None, press: bool = False) -> None:
        """A full run of the page script (press: Record was clicked)."""
        self.runs += 1
        state = self.state
        if link is not None:
            rp.apply_link(state, link)
        self.sel = sel = rp.select(state, self.params, CLASSES, key_of,
                                   None if link is None else link.category)
        # A keyed widget drawn without a value in the state stores its default there.
        for key, value in ((rp.SPLIT, sel.split), (sel.task_key, sel.category),
                           (rp.INSTANCE, sel.instance)):
            state.setdefault(key, value)
        rp.write_url(self.params, rp.selection_url(sel.split, sel.category, sel.instance))
        self.task = f"{sel.split}:{sel.category}/{sel.instance}"
        recorded = [self.task in self.disk]
        self.button = rp.record_button(state, recorded)
        self.recorded_now = self.button.to_record(recorded, press)
        if self.recorded_now:
            self.disk.add(self.task)
        rp.record_done(state)
        shown = self.task in self.disk
        self.player.show(self.task if shown else None, N if shown else None)
        self.cursor, self.every = self.player.page_run()
        self.fragment()

    def fragment(self) -> None:
        """The player fragment's run (every `every` s, or after one of its widgets changed)."""
        if self.player.rate_changed():
            return self.run()  # st.rerun(scope="app")
        self.controls = c = self.player.controls()
        if c is None:
            return None
        self.state.setdefault(c.playback_key, c.playback)
        self.state.setdefault(c.slider_key, c.frame)
        self.player.shown(c)
        if self.player.chart_behind():
            return self.run()
        return None

    # ---------------------------------------------------------------- the user's events
    def choose(self, key: str, value: Any) -> None:
        self.state[key] = value
        self.run()

    def record(self) -> None:
        self.run(press=True)

    def playback(self, value: str, key: str | None = None) -> None:
        key = key or self.controls.playback_key
        self.state[key] = value
        self.player.on_playback(key)
        self.fragment()

    def seek(self, frame: int, key: str | None = None) -> None:
        key = key or self.controls.slider_key
        self.state[key] = frame
        self.player.on_seek(key)
        self.fragment()

    def speed(self, value: float) -> None:
        self.state[rp.SPEED] = value
        self.player.on_speed()
        self.fragment()

    def wait(self, seconds: float, dt: float = 0.1) -> None:
        """Let the scene's thread play for `seconds`, then the fragment's timed rerun."""
        for _ in range(round(seconds / dt)):
            self.scene.tick(dt)
        self.fragment()

    def reload(self) -> Page:
        """A new session from this one's URL alone."""
        return Page(self.disk, self.params)


def assert_url_names_the_view(page: Page) -> None:
    """The URL and the page agree: the task the controls show and the frame the player shows."""
    state, params, sel = page.state, page.params, page.sel
    assert params[rp.SPLIT] == state[rp.SPLIT] == sel.split
    assert params[rp.TASK] == state[sel.task_key] == sel.category
    assert params[rp.INSTANCE] == str(state[rp.INSTANCE]) == str(sel.instance)
    if page.controls is not None:
        assert page.controls.frame == page.scene.frame
        assert params.get(rp.FRAME) == (str(page.scene.frame) if page.scene.frame else None)


@pytest.fixture()
def page() -> Page:
    """A session on the default task (test:reach-v3/0), recorded, at frame 0, paused."""
    p = Page(set())
    p.record()
    assert p.controls is not None and p.scene.n_frames == N
    return p


# ------------------------------------------------------------------------------ playback


def test_pause_holds_the_frame_across_ticks(page: Page) -> None:
    page.playback(rp.PLAY)
    page.wait(1.0)
    page.playback(rp.PAUSE)
    held = page.scene.frame
    assert held == 30 and not page.scene.playing
    for _ in range(5):
        page.wait(1.0)
        assert page.scene.frame == held and page.controls.frame == held
        assert page.controls.playback == rp.PAUSE and page.params[rp.FRAME] == str(held)


def test_play_advances_at_its_speed(page: Page) -> None:
    page.playback(rp.PLAY)
    page.wait(1.0)
    assert page.scene.frame == 30 and page.controls.frame == 30  # BASE_FPS at speed 1
    page.speed(0.5)
    page.wait(1.0)
    assert page.scene.frame == 45 and page.scene.playing
    assert page.controls.playback == rp.PLAY and page.params[rp.FRAME] == "45"


def test_seek_sets_the_frame_and_pauses(page: Page) -> None:
    page.playback(rp.PLAY)
    page.wait(0.5)
    page.seek(17)
    assert page.scene.frame == 17 and not page.scene.playing
    assert page.controls.playback == rp.PAUSE and page.controls.frame == 17
    assert page.params[rp.FRAME] == "17" and page.cursor == 17  # the chart's cursor moved too
    page.wait(2.0)
    assert page.scene.frame == 17


def test_the_end_of_playback_stops_and_play_starts_over(page: Page) -> None:
    page.seek(LAST - 6)
    page.playback(rp.PLAY)
    page.wait(1.0)
    assert page.scene.frame == LAST and not page.scene.playing
    # The control and the chart follow without a click: a new Pause control, the cursor at
    # the end, the slow rate.
    assert page.controls.playback == rp.PAUSE and page.controls.frame == LAST
    assert page.cursor == LAST and page.every == rp.PAUSED_EVERY
    assert page.params[rp.FRAME] == str(LAST)
    page.playback(rp.PLAY)
    assert page.scene.playing and page.scene.frame == 0


def test_the_status_says_what_the_server_took(page: Page) -> None:
    """The caption beside the readout: a click on Pause that the server took reads "Paused",
    playback that ran on to the last frame "Paused at the end"."""
    assert page.controls.status == "Paused"
    page.playback(rp.PLAY)
    assert page.controls.status == "Playing"
    page.wait(0.5)
    page.playback(rp.PAUSE)
    assert page.controls.status == "Paused" and page.controls.frame == 15
    page.playback(rp.PLAY)
    page.wait(3.0)
    assert page.controls.status == "Paused at the end" and page.controls.frame == LAST


def test_the_player_polls_slower_while_paused(page: Page) -> None:
    assert page.every == rp.PAUSED_EVERY
    runs = page.runs
    page.playback(rp.PLAY)
    assert page.every == rp.PLAYING_EVERY and page.runs == runs + 1  # the page redrew it
    page.wait(0.5)
    assert page.runs == runs + 1  # playing on: the fragment alone
    page.playback(rp.PAUSE)
    assert page.every == rp.PAUSED_EVERY and page.runs == runs + 2
    assert rp.PLAYING_EVERY < rp.PAUSED_EVERY
    assert Page(set()).every == rp.PAUSED_EVERY  # nothing recorded, nothing to play


def test_playback_stopped_elsewhere_redraws_the_control(page: Page) -> None:
    """The viser panel's button pauses the scene: the next poll shows Pause on a new control,
    whose key the callback then takes as the user's."""
    page.playback(rp.PLAY)
    before = page.controls.playback_key
    page.scene.pause()
    page.wait(0.5)
    assert page.controls.playback == rp.PAUSE and page.controls.playback_key != before
    page.playback(rp.PLAY)
    assert page.scene.playing


def test_widgets_drawn_before_are_not_the_users(page: Page) -> None:
    """The browser sends the seek sliders and controls it showed before until it drops them:
    their values are no seek and no click."""
    old_slider = page.controls.slider_key
    page.playback(rp.PLAY)
    page.wait(0.5)
    assert page.controls.slider_key != old_slider  # the slider follows as a new widget
    page.seek(3, key=old_slider)
    assert page.scene.playing and page.scene.frame == 15
    old_control = page.controls.playback_key
    page.scene.pause()
    page.wait(0.5)
    page.playback(rp.PLAY, key=old_control)
    assert not page.scene.playing


# ------------------------------------------------------------------------------ the URL


def test_the_url_and_the_page_agree_after_each_transition() -> None:
    page = Page(set())
    assert_url_names_the_view(page)
    for event in (lambda: page.choose(rp.SPLIT, "train"),
                  lambda: page.choose(page.sel.task_key, "push-v3"),
                  lambda: page.choose(rp.INSTANCE, 1),
                  page.record,
                  lambda: page.seek(50),
                  lambda: page.playback(rp.PLAY),
                  lambda: page.wait(0.4),
                  lambda: page.playback(rp.PAUSE),
                  lambda: page.seek(0),
                  lambda: page.choose(rp.INSTANCE, 0)):
        event()
        assert_url_names_the_view(page)
    assert page.params == {"split": "train", "task": "push-v3", "instance": "0"}
    assert page.controls is None  # train:push-v3/0 is not recorded


def test_a_reload_from_the_url_restores_the_same_view() -> None:
    page = Page(set())
    page.choose(rp.SPLIT, "train")
    page.choose(page.sel.task_key, "push-v3")
    page.choose(rp.INSTANCE, 1)
    page.record()
    page.seek(50)
    again = page.reload()
    assert again.sel == page.sel
    assert again.scene.frame == 50 and again.controls.frame == 50 and not again.scene.playing
    assert again.params == page.params == {"split": "train", "task": "push-v3",
                                           "instance": "1", "frame": "50"}


def test_only_the_sessions_first_recording_opens_at_the_urls_frame(page: Page) -> None:
    page.seek(50)
    page.choose(rp.INSTANCE, 1)
    page.record()  # a later recording in this session starts at its beginning
    assert page.scene.frame == 0 and rp.FRAME not in page.params
    bad = Page(page.disk, {**page.params, rp.FRAME: "x"})
    assert bad.scene.frame == 0 and rp.FRAME not in bad.params


def test_the_url_seeds_the_controls_once_and_invalid_values_fall_back() -> None:
    page = Page(set(), {"split": "train", "task": "push-v3", "instance": "7"})
    assert (page.sel.split, page.sel.category, page.sel.instance) == ("train", "push-v3", 1)
    assert page.params["instance"] == "1"  # clamped into push-v3's two instances
    page.params["task"] = "reach-v3"  # the session's own value wins over a later URL
    page.run()
    assert page.sel.category == "push-v3" and page.params["task"] == "push-v3"
    page = Page(set(), {"split": "nope", "task": "nope", "instance": "x"})
    assert page.params == {"split": "test", "task": "reach-v3", "instance": "0"}
    assert key_of(["reach-v3"]) == page.sel.task_key != key_of(list(CLASSES["train"]))


# ------------------------------------------------------------------------------ links, recording


def test_a_link_records_what_it_names_and_opens_its_frame_paused() -> None:
    disk: set[str] = set()
    page = Page(disk)
    page.state[f"{rp.HORIZON}40"] = 20  # fewer steps than the link's episode has
    link = ReplayLink("train", "push-v3", 1, frame=12, instruction="push it")
    page.run(link=link)
    assert page.recorded_now == [0] and disk == {"train:push-v3/1"}
    assert page.button.auto and page.button.label == "Record again"
    assert page.scene.frame == 12 and not page.scene.playing
    assert page.params == {"split": "train", "task": "push-v3", "instance": "1", "frame": "12"}
    assert f"{rp.HORIZON}40" not in page.state
    assert page.state[f"{rp.INSTRUCTION}push-v3"] == "push it"
    assert rp.AUTO not in page.state and rp.PENDING not in page.state
    # A link to what is shown, while it plays: paused at the link's frame, nothing recorded.
    page.playback(rp.PLAY)
    page.wait(0.5)
    page.run(link=ReplayLink("train", "push-v3", 1, frame=5))
    assert page.recorded_now == [] and page.scene.frame == 5 and not page.scene.playing
    page.wait(1.0)
    assert page.scene.frame == 5 and page.params[rp.FRAME] == "5"


def test_the_record_button_and_what_it_records() -> None:
    assert rp.record_button({}, [False]) == rp.RecordButton("Record", "primary", False)
    assert rp.record_button({}, [True]) == rp.RecordButton("Record again", "secondary", False)
    state = {rp.AUTO: True}
    button = rp.record_button(state, [True, False])  # a pair: the own episode is recorded
    assert button.auto and rp.AUTO not in state and button.label == "Record again"
    assert button.to_record([True, False], pressed=False) == [1]
    assert button.to_record([True, False], pressed=True) == [0, 1]
    assert rp.record_button({}, [False]).to_record([False], pressed=False) == []
    state = {rp.AUTO: True}
    assert not rp.record_button(state, [True]).auto and rp.AUTO in state
    rp.record_done(state)  # a link's recording lasts one run
    assert rp.AUTO not in state


def test_a_request_without_a_recording_empties_the_scene(page: Page) -> None:
    page.seek(30)
    page.choose(rp.INSTANCE, 2)
    assert page.scene.n_frames == 0 and page.controls is None
    assert page.state[rp.SHOWN] is None and page.button.label == "Record"
    page.choose(rp.INSTANCE, 0)  # recorded already: back, from its start
    assert page.scene.n_frames == N and page.scene.frame == 0


# ------------------------------------------------------------------------------ the clock


def test_the_clock() -> None:
    clock = rp.Clock()
    assert not clock.play() and not clock.seek(3) and not clock.playing  # nothing loaded
    clock.reset(10)
    assert clock.seek(99) and clock.frame == 9
    assert clock.seek(-4) and clock.frame == 0
    clock.set_speed(100)
    assert clock.speed == rp.MAX_SPEED
    clock.set_speed(0.25)
    clock.play()
    moved = [clock.tick(1 / rp.BASE_FPS) for _ in range(8)]  # a quarter frame a tick
    assert moved == [False, False, False, True] * 2 and clock.frame == 2
    clock.pause()
    assert not clock.tick(10.0) and clock.frame == 2
