"""Linked views (AppTest): a latent point opens the Replay page at its task and frame, the Replay
page shows the gate weights and z_t beside the scene, a counterfactual plays side by side with
the original in one scene, and a replay exports as a GIF (MP4 with imageio-ffmpeg)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from test_workbench import (
    app,
    button,
    charts,
    make_checkpoint,
    no_exception,
    scene_of,
    selectbox,
)

from cfohlr.analysis import replay
from workbench import checkpoints, exports, links

os.environ.setdefault("MUJOCO_GL", "egl")
pytestmark = pytest.mark.filterwarnings("ignore")
EDITED = "open the door"


@pytest.fixture(scope="module", autouse=True)
def _close_viewers():
    yield
    from workbench.replay_scene import close_all

    close_all()


@pytest.fixture(scope="module")
def shipped(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("links") / "checkpoints"
    make_checkpoint(root / "smoke-cfohlr-s0")
    return root


@pytest.fixture()
def folder(shipped: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv(checkpoints.ROOTS_ENV, str(shipped))
    monkeypatch.setenv(checkpoints.RUNS_ENV, str(shipped.parent / "runs"))
    monkeypatch.setenv("CFOHLR_VISER_PORT", "0")
    return shipped / "smoke-cfohlr-s0"


def test_a_latent_point_links_to_its_task_and_frame(folder: Path) -> None:
    at = app("latents")
    at.number_input[0].set_value(2)
    button(at, "Collect and show").click().run()
    no_exception(at)
    holistic = charts(at)[-2]
    points = [(trace, i) for trace in holistic["data"] if trace.get("customdata")
              for i, d in enumerate(trace["customdata"]) if d and d[1] > 40]
    trace, i = points[-1]  # a point of rollout 2 (H = 40)
    task_id, t = trace["customdata"][i]
    link = links.from_point({"customdata": [task_id, t]}, "train", 40, True)
    assert link is not None and f"{link.category}/{link.instance}" == task_id
    assert links.from_point({"x": 0.1}, "train", 40, True) is None  # a centroid: no link
    # What the click's selection callback leaves; the next run switches to the Replay page,
    # which records that episode and shows that frame.
    at.session_state[links.LINK_KEY] = link
    at.run()
    no_exception(at)
    assert at.radio(key="split").value == "train"
    assert selectbox(at, "Task class").value == link.category
    assert at.number_input(key="instance").value == link.instance
    scene = scene_of(at)
    assert scene.frame == link.frame == replay.frame_of_transition(t, 40)
    rec = scene.recording
    assert int(rec.rollout[scene.frame]) == 1 and int(rec.step[scene.frame]) == t - 40


def test_frame_of_transition_matches_the_recording_layout() -> None:
    H = 5
    rollout = np.repeat([0, 1], H + 1)
    step = np.tile(np.arange(H + 1), 2)
    for t in range(0, 2 * H + 1):
        f = replay.frame_of_transition(t, H)
        k = 0 if t == 0 else (t - 1) // H
        assert rollout[f] == k and step[f] == (t - k * H if t else 0)


def test_replay_shows_gates_and_z_t_beside_the_scene(folder: Path) -> None:
    at = app("replay")
    if any(b.label == "Record" for b in at.button):
        button(at, "Record").click().run()
    no_exception(at)
    gates = next(c for c in charts(at) if "Gate weights" in c["layout"]["title"]["text"])
    K = len(scene_of(at).recording.gate)
    assert len(gates["data"]) == 1 and len(gates["data"][0]["x"]) == K  # one bar per expert
    episode = charts(at)[-1]
    names = [d.get("name") for d in episode["data"]]
    assert "reward" in names and "z[0]" in names
    assert any(c.value.startswith("z_t = (") for c in at.caption)  # follows the frame


def test_a_counterfactual_plays_side_by_side(folder: Path) -> None:
    at = app("replay")
    toggle = at.toggle(key="replay-pair")
    assert toggle.disabled  # the own instruction: nothing to compare
    next(t for t in at.text_input if t.label == "Instruction").input(EDITED).run()
    at.toggle(key="replay-pair").set_value(True).run()
    button(at, "Record").click().run()
    no_exception(at)
    scene = scene_of(at)
    assert scene.other is not None and len(scene._layers) == 2
    assert scene.other.meta["instruction"] == EDITED
    assert scene.recording.meta["instruction"] != EDITED
    offset = scene._layers[1].offset[0]
    assert offset > 1.0  # the two tables do not overlap
    assert "other" in scene.readout()
    assert any(c.value.startswith("Edited instruction:") for c in at.caption)
    gates = next(c for c in charts(at) if "Gate weights" in c["layout"]["title"]["text"])
    assert [d["name"] for d in gates["data"]] == ["own instruction", "edited instruction"]
    assert "total variation" in gates["layout"]["title"]["text"]
    dotted = [d for d in charts(at)[-1]["data"] if d.get("line", {}).get("dash") == "dot"]
    assert any("edited instruction" in d["name"] for d in dotted)


def test_the_gates_page_opens_the_counterfactual_side_by_side(folder: Path) -> None:
    at = app("gates")
    assert button(at, "Replay side by side in 3-D").disabled
    at.text_input[0].input(EDITED).run()
    button(at, "Replay side by side in 3-D").click().run()
    no_exception(at)
    assert at.toggle(key="replay-pair").value
    assert next(t for t in at.text_input if t.label == "Instruction").value == EDITED
    scene = scene_of(at)  # recorded on arrival, both instructions
    assert scene.other is not None and scene.other.meta["instruction"] == EDITED


def test_replay_exports_a_gif_named_after_the_checkpoint(folder: Path) -> None:
    at = app("replay")
    if any(b.label == "Record" for b in at.button):
        button(at, "Record").click().run()
    at.select_slider(key="replay-video-every").set_value(8).run()
    assert at.radio(key="replay-video-quality").value == "fast"  # the default
    if "mp4" not in replay.video_formats():
        assert any(c.value == replay.MP4_HINT for c in at.caption)
    button(at, "Render video").click().run()
    no_exception(at)
    assert not at.error, [e.value for e in at.error]
    assert any(b.label == "GIF" for b in at.get("download_button"))  # serves the cached file
    videos = sorted((folder / "cache").glob("video-*-8-fast.gif"))
    assert len(videos) == 1
    import imageio.v3 as iio

    frames = iio.imread(videos[0], index=None)
    assert frames.shape[0] == -(-2 * 41 // 8)  # every 8th of n_roll * (H + 1) frames
    # Named like the other exports (the page's stem, then the format):
    assert exports.stem(folder, "replay", "test:reach-v3/0", "side-by-side") == \
        "smoke-cfohlr-s0_replay_test_reach-v3_0_side-by-side"


def test_a_side_by_side_video_and_mp4_without_ffmpeg(folder: Path, monkeypatch) -> None:
    from cfohlr import checkpoint as ckpt_io
    from workbench import recordings

    ck = ckpt_io.load(folder)
    own = recordings.ReplayRequest("test:reach-v3/0", None, True, 10)
    edited = recordings.ReplayRequest("test:reach-v3/0", EDITED, True, 10)
    file = recordings.render_video(ck, [own, edited], "gif", every=4)
    import imageio.v3 as iio

    frames = iio.imread(file, index=None)
    h, w = recordings.VIDEO_SIZE
    assert frames.shape[1:3] == (h, 2 * w + 8)  # original | gap | edited
    monkeypatch.setattr(replay, "video_formats", lambda: ("gif",))
    with pytest.raises(RuntimeError, match="imageio-ffmpeg"):
        recordings.render_video(ck, [own], "mp4")
