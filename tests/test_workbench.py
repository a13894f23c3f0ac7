"""The Streamlit workbench through streamlit.testing.v1.AppTest: every page with a checkpoint and
without one, the gate editor, latents, replay, evaluation and training runs, and the addresses
the servers bind."""

from __future__ import annotations

import base64
import csv
import dataclasses
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from needs import missing
from streamlit.testing.v1 import AppTest

from cfohlr import checkpoint as ckpt_io
from cfohlr.config import preset
from cfohlr.models.factory import build_modules
from workbench import checkpoints, exports, training

ROOT = Path(__file__).resolve().parent.parent
APP = str(ROOT / "workbench" / "app.py")
PAGES = ("overview", "latents", "gates", "replay", "evaluation", "training")
MINILM_DIM = 384  # the packaged all-MiniLM-L6-v2

pytestmark = pytest.mark.filterwarnings("ignore")


def make_checkpoint(path: Path, variant: str = "cfohlr", seed: int = 0,
                    n_components: int = 1) -> Path:
    """Random weights on the smoke benchmark (H=40 reach-v3), with a short progress.csv (with
    the virtual-reward columns for sdvt / ldm, the second iteration all virtual)."""
    cfg = dataclasses.replace(preset("smoke"), variant=variant, seed=seed)
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, n_components=n_components))
    torch.manual_seed(seed)
    instr_dim = MINILM_DIM if cfg.use_language else 0
    sizes = {"obs_dim": 39, "act_dim": 4, "instr_dim": instr_dim, "n_components": n_components}
    agent, obs_rms, scaler = build_modules(cfg, **sizes)
    meta = {**sizes, "variant": variant, "benchmark": "smoke", "seed": seed, "iteration": 2,
            "env_steps": 640, "wall_time_s": 3.0}
    out = ckpt_io.save(path, cfg, meta, agent, obs_rms, scaler)
    virtual = cfg.virtual_kind is not None
    with open(out / "progress.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["iteration", "env_steps", "success_r1", "success_r2", "success_max",
                    "return_r1", "return_r2"]
                   + (["virtual/frac", "virtual/p", "virtual/reward_mean",
                       "virtual/env_reward_mean"] if virtual else []))
        w.writerow([1, 320, 0.0, 0.25, 0.25, 60.0, 65.0] + ([0.0, 0.5, "nan", "nan"] if virtual else []))
        w.writerow([2, 640, 0.25, 0.5, 0.5, 70.0, 75.0] if not virtual
                   else [2, 640, "nan", "nan", "nan", "nan", "nan", 1.0, 0.5, 0.4, 0.2])
    return out


@pytest.fixture(scope="module", autouse=True)
def _close_viewers():
    yield
    from workbench.replay_scene import close_all

    close_all()  # before pytest closes the streams viser logs its shutdown to


@pytest.fixture(scope="session")
def roots(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("workbench")
    shipped = base / "checkpoints"
    make_checkpoint(shipped / "smoke-cfohlr-s0")
    empty = base / "empty"
    empty.mkdir()
    return {"shipped": shipped, "empty": empty, "runs": base / "runs"}


@pytest.fixture()
def with_checkpoint(roots: dict[str, Path], monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv(checkpoints.ROOTS_ENV, str(roots["shipped"]))
    monkeypatch.setenv(checkpoints.RUNS_ENV, str(roots["runs"]))
    monkeypatch.setenv("CFOHLR_VISER_PORT", "0")
    return roots["shipped"] / "smoke-cfohlr-s0"


@pytest.fixture()
def without_checkpoint(roots: dict[str, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(checkpoints.ROOTS_ENV, str(roots["empty"]))
    monkeypatch.setenv(checkpoints.RUNS_ENV, str(roots["empty"] / "runs"))
    monkeypatch.setenv("CFOHLR_VISER_PORT", "0")


def app(page: str = "overview") -> AppTest:
    at = AppTest.from_file(APP, default_timeout=180)
    at.run()
    if page != "overview":
        # Pages are named by the query (workbench.navigation), all served at the root path.
        at.query_params["page"] = page
        at.run()
    return at


def modules_of_a_fresh_visit(page: str, metric_label: str, modules: tuple[str, ...]) -> list[str]:
    """Open `page` in a new process (AppTest, the environment as set) and check it drew a
    metric labelled `metric_label`; returns which of `modules` that visit imported."""
    code = ("import sys, json; from streamlit.testing.v1 import AppTest\n"
            f"at = AppTest.from_file({APP!r}, default_timeout=120)\n"
            f"at.query_params['page'] = {page!r}\n"
            "at.run()\n"
            "assert not at.exception, at.exception[0].message\n"
            f"assert any(m.label == {metric_label!r} for m in at.metric), 'nothing drawn'\n"
            f"print('imported:', json.dumps([m for m in {modules!r} if m in sys.modules]),"
            " flush=True)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300, env=os.environ.copy(), cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    # (viser prints lines of its own, at its shutdown too)
    line = next(x for x in out.stdout.splitlines() if x.startswith("imported: "))
    return json.loads(line.removeprefix("imported: "))


def no_exception(at: AppTest) -> None:
    assert not at.exception, [e.message for e in at.exception]


def charts(at: AppTest) -> list[dict]:
    return [json.loads(c.proto.spec) for c in at.get("plotly_chart")]


def values(array: dict | list) -> np.ndarray:
    """A plotly array from a chart's JSON (plain list or base64 typed array)."""
    if isinstance(array, dict):
        return np.frombuffer(base64.b64decode(array["bdata"]), dtype=np.dtype(array["dtype"]))
    return np.asarray(array, dtype=float)


def metric(at: AppTest, label: str) -> str:
    return next(m.value for m in at.metric if m.label == label)


def selectbox(at: AppTest, label: str):
    """The selectbox of this label (its key names its option set: session.options_key)."""
    return next(s for s in at.selectbox if s.label == label)


def button(at: AppTest, label: str):
    return next(b for b in at.button if b.label == label)


# ------------------------------------------------------------------------------ every page


@pytest.mark.parametrize("page", PAGES)
def test_every_page_renders_with_a_checkpoint(page: str, with_checkpoint: Path) -> None:
    at = app(page)
    no_exception(at)
    assert not at.error, [e.value for e in at.error]
    sidebar = " ".join(m.value for m in at.sidebar.markdown)
    assert "cfohlr" in sidebar and "smoke" in sidebar and "640" in sidebar


@pytest.mark.parametrize("page", PAGES)
def test_every_page_says_what_to_do_without_a_checkpoint(page: str, without_checkpoint: None
                                                         ) -> None:
    at = app(page)
    no_exception(at)
    text = " ".join(i.value for i in at.info)
    if page == "training":  # needs no checkpoint: it makes them
        assert "Start one above" in text
    else:
        assert "No checkpoint selected" in text and "Training page" in text


def test_overview_shows_curves_and_card(with_checkpoint: Path) -> None:
    at = app()
    assert any(d["data"] for d in charts(at))
    assert "evaluation" in " ".join(m.value for m in at.sidebar.markdown)
    assert any(b.label == "HTML" for b in at.get("download_button"))


HEAVY = ("torch", "metaworld", "mujoco", "transformers", "sklearn")
"""What the Overview must not wait for (issue 36: first plot in seconds on a slow machine)."""


def test_the_overview_imports_no_torch_or_metaworld(with_checkpoint: Path) -> None:
    """The first page a user sees draws its curves, card and evaluation from JSON and CSV: run
    in a fresh interpreter, it leaves torch, Meta-World, MuJoCo, transformers and sklearn
    unimported (the other pages import them when they need them)."""
    code = ("import sys, json; from streamlit.testing.v1 import AppTest\n"
            f"at = AppTest.from_file({APP!r}, default_timeout=120).run()\n"
            "assert not at.exception, at.exception[0].message\n"
            "assert at.get('plotly_chart'), 'no curves drawn'\n"
            f"print(json.dumps([m for m in {HEAVY!r} if m in sys.modules]))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300, env=os.environ.copy(), cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []


def test_a_stored_latent_view_shows_without_loading_the_weights(
        with_checkpoint: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Issue 36: a view on disk (shipped in views/, or cached) is drawn on arrival without
    torch (the page reads the checkpoint's config and meta, not its agent) and without t-SNE
    (the first figures' embeddings are stored beside the view)."""
    import shutil

    from cfohlr.analysis.latents import store_default_view

    copy = tmp_path / "shipped" / with_checkpoint.name  # the shared fixture stays without views
    shutil.copytree(with_checkpoint, copy, ignore=shutil.ignore_patterns("cache", "views"))
    monkeypatch.setenv(checkpoints.ROOTS_ENV, str(copy.parent))
    store_default_view(ckpt_io.load(copy, device="cpu"))
    # nor t-SNE: its embeddings are stored too
    assert modules_of_a_fresh_visit("latents", "Points", ("torch", "openTSNE")) == []


def test_progress_text_estimates_the_time_left() -> None:
    from workbench.session import progress_text

    assert progress_text(0.25, 12.0) == "25% (12 s, about 36 s left)"
    assert progress_text(0.01, 3.0) == "1% (3 s)"  # too early to say
    assert progress_text(1.0, 40.0) == "100% (40 s)"
    assert progress_text(0.4, 8.0, (30, "meta-episodes")) == \
        "30 meta-episodes, 40% (8 s, about 12 s left)"


def test_a_typed_folder_that_is_no_checkpoint_says_why(with_checkpoint: Path, tmp_path: Path
                                                        ) -> None:
    at = app()
    at.sidebar.selectbox[0].select("__other__").run()
    at.sidebar.text_input[0].input(str(tmp_path)).run()
    no_exception(at)
    assert any("missing" in e.value for e in at.sidebar.error)
    assert any("No checkpoint selected" in i.value for i in at.info)
    at.sidebar.text_input[0].input(str(with_checkpoint)).run()
    assert not at.sidebar.error
    assert not any("No checkpoint selected" in i.value for i in at.info)


# ------------------------------------------------------------------------------ gates


def test_editing_the_instruction_changes_the_gate_weights(with_checkpoint: Path) -> None:
    at = app("gates")
    no_exception(at)
    assert metric(at, "Total variation from the original") == "0.000"
    before = charts(at)[1]["data"]
    assert np.allclose(values(before[0]["y"]), values(before[1]["y"]))  # edit == original
    at.text_input[0].input("pick up the red puck and place it on the shelf").run()
    no_exception(at)
    assert float(metric(at, "Total variation from the original")) > 0
    after = charts(at)[1]["data"]
    assert np.allclose(values(after[0]["y"]), values(before[0]["y"]))  # the original stays
    assert not np.allclose(values(after[1]["y"]), values(before[1]["y"]))
    assert np.isclose(values(after[1]["y"]).sum(), 1.0, atol=1e-4)
    # The edit is in the URL: a new session from it (a reload, a shared link) shows it again.
    edited = "pick up the red puck and place it on the shelf"
    assert at.query_params["instruction"] == edited
    again = AppTest.from_file(APP, default_timeout=180)
    again.query_params.update(at.query_params)
    again.run()
    no_exception(again)
    assert again.text_input[0].value == edited
    assert metric(again, "Total variation from the original") \
        == metric(at, "Total variation from the original")
    # Another class's edit is not carried to this one: a URL naming another class opens this
    # class's own instruction.
    other = AppTest.from_file(APP, default_timeout=180)
    other.query_params.update({**at.query_params, "task": "no-such-class-v3"})
    other.run()
    assert other.text_input[0].value != edited
    assert metric(other, "Total variation from the original") == "0.000"
    # An empty instruction is refused in words; the rest of the page stays.
    at.text_input[0].input("   ").run()
    no_exception(at)
    assert any("empty" in w.value for w in at.warning)
    assert {"Compare two texts", "Counterfactual episode"} <= {h.value for h in at.header}
    assert button(at, "Run counterfactual").disabled


def test_gate_notes_name_the_text_and_the_heatmap_marks_held_out_classes() -> None:
    """A note about a long edited text says which text ("the edited instruction"), never an
    internal index; held-out classes are marked in the heatmap's rows."""
    from cfohlr.analysis import figures
    from cfohlr.analysis.gates import GateTable

    table = GateTable(["reach-v3", "door-open-v3"], ["reach", "open"],
                      np.array([[0.5, 0.5], [0.9, 0.1]], dtype=np.float32))
    rows = list(figures.gate_heatmap_figure(table, {"door-open-v3"}).data[0].y)
    assert rows[0].startswith("reach-v3 · train") and rows[1].startswith("door-open-v3 · held out")
    assert not any("·" in r for r in figures.gate_heatmap_figure(table).data[0].y)


def test_counterfactual_episode_compares_success_and_return(with_checkpoint: Path) -> None:
    at = app("gates")
    at.text_input[0].input("open the door").run()
    button(at, "Run counterfactual").click().run()
    no_exception(at)
    table = at.table[-1].value
    assert list(table.columns) == ["own instruction", "edited instruction"]
    assert "return r2" in table.index


def test_variants_without_a_gate_say_so(roots: dict[str, Path], monkeypatch: pytest.MonkeyPatch,
                                        tmp_path: Path) -> None:
    make_checkpoint(tmp_path / "plain", variant="varibad")
    monkeypatch.setenv(checkpoints.ROOTS_ENV, str(tmp_path))
    at = app("gates")
    no_exception(at)
    assert any("no instruction gate" in i.value for i in at.info)


def test_a_million_checkpoint_runs_on_every_page_labelled_goal_given(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Issue 35: Million's agent (given the goal, its own setting) behind the same pages: the
    picker's group and the sidebar say the goal was given, the gate page says there is no
    gate, latents are collected from its transformer and the replay records it."""
    root = tmp_path / "checkpoints"
    make_checkpoint(root / "smoke-million-s0", variant="million")
    monkeypatch.setenv(checkpoints.ROOTS_ENV, str(root))
    monkeypatch.setenv(checkpoints.RUNS_ENV, str(tmp_path / "runs"))
    monkeypatch.setenv("CFOHLR_VISER_PORT", "0")
    assert checkpoints.entry(root / "smoke-million-s0").group == "smoke (goal given)"
    for page in PAGES:
        at = app(page)
        no_exception(at)
        assert not at.error, [e.value for e in at.error]
        sidebar = " ".join(m.value for m in [*at.sidebar.markdown, *at.sidebar.caption])
        assert "million" in sidebar and "hidden goal" in sidebar, page
    at = app("gates")
    assert any("no instruction gate" in i.value for i in at.info)
    at = app("latents")
    at.number_input[0].set_value(1)
    button(at, "Collect and show").click().run()
    no_exception(at)
    assert any(m.label == "Points" for m in at.metric)
    at = app("replay")
    button(at, "Record").click().run()
    no_exception(at)
    assert scene_of(at).n_frames == 2 * (40 // 2 + 1)  # agent steps: each action sent twice


# ------------------------------------------------------------------------------ latents, replay


def test_an_sdvt_checkpoint_shows_its_virtual_rewards_and_mixture_weights(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Issue 34: the Overview draws the virtual-reward columns (success curves skip the all-
    virtual iteration's NaN), and the latent page shows q(y | h) per class for a mixture."""
    root = tmp_path / "checkpoints"
    make_checkpoint(root / "smoke-sdvt-s0", variant="sdvt", n_components=3)
    monkeypatch.setenv(checkpoints.ROOTS_ENV, str(root))
    monkeypatch.setenv(checkpoints.RUNS_ENV, str(tmp_path / "runs"))
    monkeypatch.setenv("CFOHLR_VISER_PORT", "0")
    at = app("overview")
    no_exception(at)
    assert any(e.label == "Virtual rewards during training" for e in at.expander)
    titles = [c["layout"]["title"]["text"] for c in charts(at)]
    assert any("Virtual rewards" in t for t in titles)
    curves = next(c for c in charts(at) if c["layout"]["title"]["text"] == "Learning curves")
    success = next(t for t in curves["data"] if t["name"].endswith("success_r1"))
    assert len(values(success["x"])) == 1  # the virtual iteration has no real success
    at = app("latents")
    at.number_input[0].set_value(1)
    button(at, "Collect and show").click().run()
    no_exception(at)
    mixture = [c for c in charts(at) if "Mixture weights" in c["layout"]["title"]["text"]]
    assert mixture and mixture[0]["data"][0]["x"] == ["y = 0", "y = 1", "y = 2"]  # K components


def test_latent_page_collects_views_and_scores(with_checkpoint: Path) -> None:
    at = app("latents")
    assert any("Collect and show" in i.value for i in at.info)
    at.number_input[0].set_value(2)
    button(at, "Collect and show").click().run()
    no_exception(at)
    assert metric(at, "Silhouette by category") == "n/a"  # smoke has one category
    assert metric(at, "Points") != ""
    holistic, local = charts(at)[:2]
    hover = " ".join(str(t) for trace in holistic["data"] for t in (trace.get("text") or []))
    assert "instance" in hover and "rollout 1" in hover and "rollout 2" in hover
    assert local["data"]
    assert (with_checkpoint / "cache").is_dir()  # collected latents cached beside the checkpoint
    # "Stop collecting" shows only while a collection runs (then its slot is emptied).
    assert not any(b.label == "Stop collecting" for b in at.button)
    at.segmented_control[0].set_value("pca").run()
    no_exception(at)
    assert at.query_params["embedding"] == "pca" and at.query_params["goals"] == "2"
    # A reload (a new session from the URL): the same view at once, from the disk cache.
    again = AppTest.from_file(APP, default_timeout=180)
    again.query_params.update(at.query_params)
    again.run()
    no_exception(again)
    assert metric(again, "Points") == metric(at, "Points")
    assert again.segmented_control[0].value == "pca"


def scene_of(at: AppTest):
    """The replay scene of an AppTest's session (found by the port its page names)."""
    from workbench import session

    caption = next(c.value for c in at.caption if "served by viser at" in c.value)
    port = int(caption.split("served by viser at ")[1].split(" ")[0].rsplit(":", 1)[1])
    return next(s for s in session.scene_pool().sessions().values() if s.port == port)


def frame_slider(at: AppTest):
    return next(s for s in at.slider if s.label == "Frame")


def playback(at: AppTest, value: str) -> None:
    """Choose Play or Pause on the replay's control (its key changes with its generation)."""
    next(w for w in at.segmented_control if w.label == "Playback").set_value(value).run()


def test_replay_records_and_drives_the_viser_scene(with_checkpoint: Path) -> None:
    at = app("replay")
    button(at, "Record").click().run()
    no_exception(at)
    scene = scene_of(at)
    assert scene.n_frames == 2 * (40 + 1)
    assert scene.server.get_host() == "127.0.0.1"
    frame_slider(at).set_value(45).run()
    assert scene.frame == 45 and metric(at, "Rollout") == "2"
    assert metric(at, "Frame") == "45"
    # The scene's own label moves with the frame it shows (in the same update as the arm).
    r = scene.readout()
    assert scene._readout.text == scene.readout_text() == (
        f"rollout 2 · step {r['step']} · reward {r['reward']:.2f} · success {r['success']:.0f}")
    scene.seek(3)
    assert scene._readout.text.startswith("rollout 1 · step 3 ·")
    playback(at, "Play")
    assert scene.playing
    playback(at, "Pause")
    assert not scene.playing
    # Paused elsewhere (the viser panel's button, the end of the episode, a seek): the control
    # follows, and Play plays again.
    playback(at, "Play")
    scene.pause()
    at.run()
    assert next(w for w in at.segmented_control if w.label == "Playback").value == "Pause"
    playback(at, "Play")
    assert scene.playing
    playback(at, "Pause")
    at.slider(key="replay-speed").set_value(2.0).run()
    assert scene.speed == 2.0
    episode = charts(at)[-1]
    assert any(s.get("type") == "line" for s in episode["layout"]["shapes"])  # cursor, boundary
    # A second visit finds the recording on disk: no button press needed.
    again = app("replay")
    no_exception(again)
    assert any(b.label == "Record again" for b in again.button)


def test_a_shipped_recording_shows_on_arrival_and_record_again_keeps_it(
        with_checkpoint: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Issue 36: the Replay page's first request, stored in views/ (`python -m
    workbench.recordings CKPT`), is in the scene on arrival, without a press of Record; Record
    again records into the cache and leaves the shipped file as it was."""
    import shutil

    from workbench import recordings

    copy = tmp_path / "shipped" / with_checkpoint.name
    shutil.copytree(with_checkpoint, copy, ignore=shutil.ignore_patterns("cache", "views"))
    monkeypatch.setenv(checkpoints.ROOTS_ENV, str(copy.parent))
    recordings.main([str(copy)])
    ck = ckpt_io.load(copy, device="cpu")
    request = recordings.default_request(ck)
    shipped = recordings.view_file(ck, request)
    assert shipped.exists() and not recordings.cache_file(ck, request).exists()
    before = shipped.read_bytes()
    # In a fresh process: the shipped recording is in the scene without torch (the weights
    # are loaded when Record records).
    assert modules_of_a_fresh_visit("replay", "Frame", ("torch",)) == []
    at = app("replay")
    no_exception(at)
    shown = {k: at.query_params[k] for k in ("split", "task", "instance")}
    assert f"{shown['split']}:{shown['task']}/{shown['instance']}" == request.task
    assert scene_of(at).n_frames == 2 * (40 + 1)  # shown, not waiting for Record
    button(at, "Record again").click().run()
    no_exception(at)
    assert recordings.cache_file(ck, request).exists() and shipped.read_bytes() == before
    assert recordings.stored_file(ck, request) == recordings.cache_file(ck, request)


def test_the_seek_slider_follows_playback(with_checkpoint: Path) -> None:
    at = app("replay")
    if any(b.label == "Record" for b in at.button):
        button(at, "Record").click().run()
    scene = scene_of(at)
    at.slider(key="replay-speed").set_value(0.5).run()
    playback(at, "Play")
    _wait(lambda: scene.frame >= 5, 30, "playback")
    at.run()
    assert scene.playing, "a rerun while playing took the slider's old value for a seek"
    assert frame_slider(at).value >= 5
    playback(at, "Pause")
    at.run()  # the page redraws once when playback stops elsewhere than the chart's cursor
    cursor = [s for s in charts(at)[-1]["layout"]["shapes"]
              if s.get("line", {}).get("color") == "crimson"]
    assert frame_slider(at).value == scene.frame == cursor[0]["x0"]


def test_each_browser_session_has_its_own_scene_and_speed(with_checkpoint: Path) -> None:
    a = app("replay")
    if any(b.label == "Record" for b in a.button):
        button(a, "Record").click().run()
    b = app("replay")  # another session: the recording is on disk
    no_exception(b)
    scene_a, scene_b = scene_of(a), scene_of(b)
    assert scene_a is not scene_b and scene_a.port != scene_b.port
    a.slider(key="replay-speed").set_value(3.0).run()
    frame_slider(b).set_value(30).run()
    assert scene_a.speed == 3.0 and scene_b.speed == 1.0
    assert scene_b.frame == 30 and scene_a.frame != 30


def test_replay_keeps_its_layout_when_the_request_changes(with_checkpoint: Path,
                                                          several: Path,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """After a recording is shown, another instance, fewer steps or another checkpoint has no
    recording yet: the page keeps its player in place (a page that stopped before it blanked
    in the browser) and the 3-D scene is emptied."""
    monkeypatch.setenv(checkpoints.ROOTS_ENV, f"{with_checkpoint.parent}{os.pathsep}{several}")
    at = app("replay")
    at.sidebar.selectbox[0].select(str(with_checkpoint.resolve())).run()
    if any(b.label == "Record" for b in at.button):
        button(at, "Record").click().run()
    scene = scene_of(at)
    assert scene.n_frames > 0
    at.number_input(key="instance").set_value(1).run()
    no_exception(at)
    assert any("player appears" in c.value for c in at.caption)
    assert scene.n_frames == 0
    at.number_input(key="instance").set_value(0).run()
    next(n for n in at.number_input if n.label == "Steps per rollout").set_value(20).run()
    no_exception(at)
    assert any("player appears" in c.value for c in at.caption)
    at.sidebar.selectbox[0].select(str((several / "smoke-b-s0").resolve())).run()
    no_exception(at)
    assert any("player appears" in c.value for c in at.caption)
    assert "smoke-b-s0" in " ".join(c.value for c in at.caption)  # follows the sidebar


# ------------------------------------------------------------------------------ evaluation


def test_evaluation_page_runs_and_tabulates(with_checkpoint: Path) -> None:
    at = app("evaluation")
    assert any("not evaluated yet" in w.value for w in at.warning)
    at.number_input[0].set_value(2)
    button(at, "Evaluate 1 checkpoint(s)").click().run()  # the form's submit button
    no_exception(at)
    assert (with_checkpoint / "eval.json").exists()
    assert any(m.value.startswith("Evaluated") for m in at.success)
    assert "test success %" in " ".join(m.value for m in at.sidebar.markdown)  # card refreshed
    # The Overview states what the new numbers say.
    at.query_params["page"] = "overview"
    at.run()
    assert any(m.value.startswith("On held-out (test) tasks, rollout 1 succeeds in")
               for m in at.markdown)
    at.query_params["page"] = "evaluation"
    at.run()
    rows = at.dataframe[0].value
    assert "task" in rows.columns and any("max" in c for c in rows.columns)
    assert any(d["layout"]["barmode"] == "group" for d in charts(at))


def test_comparison_pools_seeds_of_a_variant(tmp_path: Path) -> None:
    from workbench import evaluation

    def report(variant: str, seed: int, success: float) -> dict:
        cls = {"n_goals": 1, "n_episodes": 1, "success": [success, success],
               "success_max": success, "return": [1.0, 1.0]}
        return {"checkpoint": {"variant": variant, "benchmark": "smoke", "path": f"{variant}{seed}",
                               "env_steps": 1},
                "settings": {"splits": ["test"], "goals": 1, "seeds": [0], "deterministic": True,
                             "policy": "mean action", "horizon": 40, "n_roll": 2, "classes": None},
                "splits": {"test": {"classes": {"reach-v3": cls},
                                    "mean": {**cls, "n_classes": 1}}}}

    summaries, errors = evaluation.summaries([report("cfohlr", 0, 0.5), report("cfohlr", 1, 1.0),
                                              report("varibad", 0, 0.0)])
    assert not errors and [s["n_runs"] for s in summaries] == [2, 1]
    rows = evaluation.comparison_rows(summaries, "test")
    # Two seeds (50%, 100%): the t-interval is far wider than 0..100; it is shown clipped.
    assert rows[0]["cfohlr (2) max"] == "75.0 [0.0, 100.0]"
    assert rows[0]["varibad (1) max"] == "0.0"
    fig = evaluation.comparison_figure(summaries, "test", "rollout 1")
    assert [t.name for t in fig.data] == ["cfohlr (2 run(s))", "varibad (1 run(s))"]
    bars = fig.data[0]
    assert all(y + e <= 100 and y - m >= 0 for y, e, m in
               zip(bars.y, bars.error_y.array, bars.error_y.arrayminus))


# ------------------------------------------------------------------------------ training


def _wait(predicate, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > end:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(0.5)


def test_training_page_starts_and_stops_a_smoke_run(tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    from workbench import session

    runs = tmp_path / "runs"
    monkeypatch.setenv(checkpoints.ROOTS_ENV, str(runs))
    monkeypatch.setenv(checkpoints.RUNS_ENV, str(runs))
    at = app("training")
    at.selectbox[0].select("smoke")
    steps = next(n for n in at.number_input if n.label.startswith("Env steps"))
    steps.set_value(1_000_000)  # runs until stopped
    next(t for t in at.text_input if t.label == "Run name").input("wb-smoke")
    next(b for b in at.button if b.label == "Start training").click().run()
    no_exception(at)
    job = session.training_jobs()["wb-smoke"]
    try:
        _wait(lambda: job.last_row() is not None or not job.running, 180, "the first iteration")
        assert job.running, job.log_tail()
        at.run()
        assert metric(at, "Status") == "running"
        assert any(d["data"] for d in charts(at))  # live curves
        button(at, "Stop (saves a checkpoint)").click().run()
        assert job.wait(120) in (0, training.STOPPED_BY_SIGTERM), job.log_tail()
    finally:
        if job.running:
            job.process.kill()
    assert (runs / "wb-smoke" / "checkpoint" / "meta.json").exists()
    at.run()
    no_exception(at)
    assert metric(at, "Status") == "stopped (saved)"
    picker = at.sidebar.selectbox[0]
    assert any("wb-smoke" in str(o) for o in picker.options)


def test_run_names_and_existing_runs_are_checked(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="run name"):
        training.start("smoke", "cfohlr", 0, 320, "../escape", tmp_path)
    make_checkpoint(tmp_path / "taken" / "checkpoint")
    with pytest.raises(ValueError, match="already holds a checkpoint"):
        training.start("smoke", "cfohlr", 0, 320, "taken", tmp_path)
    cmd = training.command("smoke", "no_hlc", 3, 640, tmp_path / "x")
    assert cmd[:4] == [sys.executable, "-m", "cfohlr", "train"]
    assert "--train.total-env-steps" in cmd and "no_hlc" in cmd


# ------------------------------------------------------------------------------ helpers


def test_discovery_skips_hidden_folders_and_labels_runs(tmp_path: Path) -> None:
    make_checkpoint(tmp_path / "runs" / "a" / "checkpoint")
    make_checkpoint(tmp_path / "runs" / ".a.tmp")
    found = checkpoints.find_checkpoints((tmp_path / "runs",))
    assert found == [(tmp_path / "runs" / "a" / "checkpoint").resolve()]
    assert checkpoints.label(found[0], (tmp_path / "runs",)) == "runs/a"
    card = checkpoints.card(found[0])
    assert dict(card.rows())["env steps"] == "640"


def test_html_export_always_works_and_static_ones_need_chromium() -> None:
    import plotly.graph_objects as go

    from cfohlr.analysis import export

    fig = go.Figure(go.Bar(x=[1, 2], y=[3, 4]))
    html = exports.figure_bytes(fig, "html")
    assert b"<html" in html[:200] and b"plotly" in html
    if export.find_browser() is None:
        missing("Chromium (kaleido's PNG export drives it)", "make chromium (apt-get install chromium)")
    assert exports.figure_bytes(fig, "png")[:8] == b"\x89PNG\r\n\x1a\n"


# ------------------------------------------------------------------------------ security


def _listening(port: int) -> list[str]:
    """Local addresses of the TCP sockets listening on `port` (Linux /proc/net/tcp{,6})."""
    out = []
    for name, width in (("tcp", 8), ("tcp6", 32)):
        try:
            lines = Path(f"/proc/net/{name}").read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            addr, p = local.split(":")
            if state == "0A" and int(p, 16) == port:  # 0A: LISTEN
                raw = bytes.fromhex(addr)
                if width == 8:
                    out.append(socket.inet_ntop(socket.AF_INET, raw[::-1]))
                else:
                    words = b"".join(raw[i:i + 4][::-1] for i in range(0, 16, 4))
                    out.append(socket.inet_ntop(socket.AF_INET6, words))
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="needs Linux /proc/net/tcp")
def test_viser_listens_on_loopback_only(monkeypatch: pytest.MonkeyPatch) -> None:
    from workbench.replay_scene import ReplayScene, bind_address

    monkeypatch.delenv("CFOHLR_VISER_HOST", raising=False)
    assert bind_address()[0] == "127.0.0.1"
    host, _ = bind_address()
    scene = ReplayScene(host, port=_free_port())
    try:
        assert _listening(scene.port) == ["127.0.0.1"]
    finally:
        scene.close()


@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="needs Linux /proc/net/tcp")
def test_streamlit_listens_on_loopback_only_by_default(without_checkpoint: None) -> None:
    """`streamlit run workbench/app.py` with no address option: .streamlit/config.toml binds it."""
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "streamlit", "run", "workbench/app.py",
                             "--server.port", str(port)], cwd=ROOT, env={**os.environ},
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait(lambda: _listening(port) or proc.poll() is not None, 60, "streamlit to listen")
        assert proc.poll() is None
        assert _listening(port) == ["127.0.0.1"]
    finally:
        proc.terminate()
        proc.wait(20)


# ------------------------------------------------------------------------------ picker


@pytest.fixture(scope="session")
def several(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A shipped root with three checkpoints (made in an order that is not their names') and one
    under experiments/."""
    shipped = tmp_path_factory.mktemp("several") / "checkpoints"
    for name in ("smoke-b-s0", "smoke-a-s0", "smoke-c-s1"):
        make_checkpoint(shipped / name)
    make_checkpoint(shipped / "experiments" / "smoke-a-s0")
    return shipped


def test_picker_keeps_every_pick(several: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(checkpoints.ROOTS_ENV, str(several))
    at = app()
    shown = []
    for name in ("smoke-c-s1", "smoke-a-s0", "smoke-b-s0", "experiments/smoke-a-s0",
                 "smoke-c-s1"):
        at.sidebar.selectbox[0].select(str((several / name).resolve())).run()
        no_exception(at)
        shown.append(Path(at.sidebar.selectbox[0].value).relative_to(several.resolve()).as_posix())
        assert Path(next(c.value for c in at.sidebar.caption if "`" in c.value).strip("`")) \
            == (several / name).resolve()
    assert shown == ["smoke-c-s1", "smoke-a-s0", "smoke-b-s0", "experiments/smoke-a-s0",
                     "smoke-c-s1"]


def test_picker_shows_full_names_grouped_and_sorted(several: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(checkpoints.ROOTS_ENV, str(several))
    at = app()
    assert at.sidebar.selectbox[0].options == [
        "smoke · smoke-a-s0", "smoke · smoke-b-s0", "smoke · smoke-c-s1",
        "experiments · smoke-a-s0", "a folder typed in ..."]


def test_the_url_names_the_checkpoint_and_reopens_it(several: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(checkpoints.ROOTS_ENV, str(several))
    at = app()
    at.sidebar.selectbox[0].select(str((several / "smoke-c-s1").resolve())).run()
    assert at.query_params["checkpoint"] in ("checkpoints/smoke-c-s1", ["checkpoints/smoke-c-s1"])
    # A shared link (a new session with that URL) opens the same checkpoint.
    again = AppTest.from_file(APP, default_timeout=180)
    again.query_params["checkpoint"] = "checkpoints/experiments/smoke-a-s0"
    again.run()
    no_exception(again)
    assert again.sidebar.selectbox[0].value == str((several / "experiments/smoke-a-s0").resolve())
    # A link from before a checkpoint moved to experiments/ finds it by its unique name.
    moved = AppTest.from_file(APP, default_timeout=180)
    moved.query_params["checkpoint"] = "checkpoints/smoke-c-s1-old"
    make_checkpoint(several / "experiments" / "smoke-c-s1-old")
    try:
        moved.run()
        assert moved.sidebar.selectbox[0].value \
            == str((several / "experiments/smoke-c-s1-old").resolve())
    finally:
        import shutil

        shutil.rmtree(several / "experiments" / "smoke-c-s1-old")


# ------------------------------------------------------------------------------ stale results


def test_a_counterfactual_stays_with_its_checkpoint(several: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(checkpoints.ROOTS_ENV, str(several))
    at = app("gates")
    at.sidebar.selectbox[0].select(str((several / "smoke-a-s0").resolve())).run()
    at.text_input[0].input("open the door").run()
    button(at, "Run counterfactual").click().run()
    no_exception(at)
    assert any("with: _open the door_" in c.value for c in at.caption)
    at.sidebar.selectbox[0].select(str((several / "smoke-b-s0").resolve())).run()
    no_exception(at)
    assert not any("with: _" in c.value for c in at.caption)  # not smoke-a-s0's result
    at.sidebar.selectbox[0].select(str((several / "smoke-a-s0").resolve())).run()
    assert any("with: _open the door_" in c.value for c in at.caption)  # its own comes back


def _fake_start(preset, variant, seed, total, name, runs, resume=False):
    out = runs / name
    out.mkdir(parents=True, exist_ok=True)
    (out / "progress.csv").write_text(
        "iteration,env_steps,success_r1,success_r2,success_max,return_r1,return_r2,steps_per_s,"
        "wall_time_s\n1,1000,0.0,0.0,0.0,1.0,1.0,100.0,10.0\n")
    process = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    return training.TrainingJob(name, out, ["fake"], process, int(total))


def test_the_run_started_last_is_shown_with_stop_and_eta(tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    from workbench import session

    runs = tmp_path / "runs"
    monkeypatch.setenv(checkpoints.ROOTS_ENV, str(runs))
    monkeypatch.setenv(checkpoints.RUNS_ENV, str(runs))
    monkeypatch.setattr(training, "start", _fake_start)
    at = app("training")
    assert "tensorboard --logdir" in " ".join(c.value for c in at.caption)
    try:
        for name in ("first-run", "second-run"):
            next(n for n in at.number_input if n.label.startswith("Env steps")).set_value(61_000)
            next(t for t in at.text_input if t.label == "Run name").input(name)
            next(b for b in at.button if b.label == "Start training").click().run()
            no_exception(at)
            assert at.selectbox(key="training-run").value == name
            assert not button(at, "Stop (saves a checkpoint)").disabled
            assert metric(at, "ETA") == "10 min 00 s"  # 60,000 steps left at 100 steps/s
    finally:
        for job in session.training_jobs().values():
            if job.cmd == ["fake"] and job.running:
                job.process.kill()


# ------------------------------------------------------------------------------ exports


def test_exports_are_named_after_the_checkpoint_and_the_view(with_checkpoint: Path) -> None:
    assert exports.stem(with_checkpoint, "latents", "holistic", "tsne") \
        == "smoke-cfohlr-s0_latents_holistic_tsne"
    assert exports.stem(with_checkpoint.parent / "run" / "checkpoint", "episode",
                        "test:reach-v3/0") == "run_episode_test_reach-v3_0"
    rows = {"own": {"success r1": "50%", "return_r2": "1.0"}}
    assert exports.table_bytes(rows, "csv").decode().splitlines() == [
        ",own", "success r1,50%", "return_r2,1.0"]
    tex = exports.table_bytes(rows, "tex").decode()
    assert "\\begin{tabular}" in tex and "50\\%" in tex and "return\\_r2" in tex


def test_figure_export_buttons_say_what_a_click_does(with_checkpoint: Path) -> None:
    """A static export takes seconds (kaleido starts a Chromium): its button says so before
    the click; HTML is made at once."""
    at = app()
    buttons = {b.label: b for b in at.get("download_button")}
    assert "HTML" in buttons and "made at once" in buttons["HTML"].help
    if "PNG" in buttons:  # only with a Chromium
        assert "a few seconds" in buttons["PNG"].help and "spins" in buttons["PNG"].help


def test_tables_have_csv_and_latex_buttons(with_checkpoint: Path) -> None:
    at = app("gates")
    at.text_input[0].input("open the door").run()
    button(at, "Run counterfactual").click().run()
    labels = [b.label for b in at.get("download_button")]
    assert "CSV" in labels and "LaTeX" in labels


# ------------------------------------------------------------------------------ the URL


def test_a_replay_link_reopens_task_instance_and_frame(with_checkpoint: Path) -> None:
    at = app("replay")
    split = "train" if at.radio(key="split").value == "test" else "test"  # not the default
    at.radio(key="split").set_value(split).run()
    at.number_input(key="instance").set_value(1).run()
    # The URL names the task shown, also at its default.
    assert at.query_params["task"] == "reach-v3" and at.query_params["split"] == split
    if any(b.label == "Record" for b in at.button):
        button(at, "Record").click().run()
    # A new session from a shared link: /replay?checkpoint=...&split=...&task=...&instance=1
    link = AppTest.from_file(APP, default_timeout=180)
    link.query_params.update({"page": "replay", "checkpoint": "checkpoints/smoke-cfohlr-s0",
                              "split": split, "task": "reach-v3", "instance": "1",
                              "frame": "50"})
    link.run()
    no_exception(link)
    assert link.radio(key="split").value == split
    assert selectbox(link, "Task class").value == "reach-v3"
    assert link.number_input(key="instance").value == 1
    assert scene_of(link).frame == 50 and frame_slider(link).value == 50


def test_an_evaluation_from_the_page_never_replaces_eval_json(tmp_path: Path,
                                                              monkeypatch: pytest.MonkeyPatch
                                                              ) -> None:
    shipped = tmp_path / "checkpoints"
    folder = make_checkpoint(shipped / "smoke-cfohlr-s0")
    monkeypatch.setenv(checkpoints.ROOTS_ENV, str(shipped))
    at = app("evaluation")
    at.number_input[0].set_value(2)
    button(at, "Evaluate 1 checkpoint(s)").click().run()  # none yet: it becomes eval.json too
    no_exception(at)
    own = (folder / "eval.json").read_bytes()
    assert len(list((folder / "evals").glob("*.json"))) == 1
    at.number_input[0].set_value(1)
    button(at, "Evaluate 1 checkpoint(s)").click().run()
    no_exception(at)
    assert (folder / "eval.json").read_bytes() == own  # byte-identical
    runs = sorted((folder / "evals").glob("*.json"))
    assert len(runs) == 2 and any("-1g-" in f.name for f in runs)
    # The page shows the run just made, and says which evaluation each table comes from.
    shown = " ".join(c.value for c in at.caption if c.value.startswith("Shown:"))
    assert "evals/" in shown and "1 goal per class x 1 seed, mean action" in shown
    picker = next(s for s in at.selectbox if s.label.endswith("smoke-cfohlr-s0"))
    assert [Path(o.split(":")[0]).name for o in picker.options][0] == "eval.json"
    # The card names its numbers' evaluation.
    assert "eval.json: test, 2 goals per class" in " ".join(m.value for m in at.sidebar.markdown)


# ------------------------------------------------------------------------------ learning curves


def test_curves_overlay_the_other_seeds_smooth_and_share_the_hover(
        several: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(checkpoints.ROOTS_ENV, str(several))
    at = app()
    at.sidebar.selectbox[0].select(str((several / "smoke-a-s0").resolve())).run()
    no_exception(at)
    overlay = next(m for m in at.multiselect if m.label == "Overlay")
    # The variant's other seeds in its group, not the experiments/ run of the same name.
    assert sorted(Path(p).name for p in overlay.value) == ["smoke-b-s0", "smoke-c-s1"]
    curves = charts(at)[0]
    names = {t["name"].split(":")[0] for t in curves["data"]}
    assert names == {"checkpoints/smoke-a-s0", "checkpoints/smoke-b-s0",
                     "checkpoints/smoke-c-s1"}
    assert curves["layout"]["hovermode"] == "x unified"
    assert len(values(curves["data"][0]["y"])) == 2
    at.slider(key="curves-smooth").set_value(2).run()
    assert len(values(charts(at)[0]["data"][0]["y"])) == 1  # a 2-iteration moving average
    assert curves["layout"]["legend"]["orientation"] == "h"  # under the chart, not beside it
    # The smoothing is in the URL (a reload keeps it); at its default it is left out.
    assert at.query_params["smooth"] == "2"
    again = AppTest.from_file(APP, default_timeout=180)
    again.query_params.update(at.query_params)
    again.run()
    assert again.slider(key="curves-smooth").value == 2


def test_overview_says_what_the_numbers_say() -> None:
    """The sentence beside the scores is computed from them: held-out tasks first, whether the
    last rollout beats the first, at the precision shown."""
    words = checkpoints.outcome({"train": {"success": [0.30, 0.42]},
                                 "test": {"success": [0.05, 0.02]}})
    assert words.startswith("On held-out (test) tasks, rollout 1 succeeds in 5.0%")
    assert "rollout 2 does 3.0 points worse than rollout 1: no adaptation" in words
    assert "On training tasks" in words and "rollout 2 beats rollout 1 by 12.0 points" in words
    assert "no better" in checkpoints.outcome({"test": {"success": [0.5, 0.5001]}})
    assert checkpoints.outcome(None) is None


def test_evaluations_differing_in_seeds_read_apart_and_ablation_gaps_are_said() -> None:
    from types import SimpleNamespace

    from workbench.evaluation import ablation_gaps

    def report(seeds: list[int]) -> dict:
        return {"settings": {"splits": ["test"], "goals": 1, "seeds": seeds, "policy": "mean"},
                "splits": {}}

    assert checkpoints.describe_evaluation(report([0])) \
        != checkpoints.describe_evaluation(report([1]))
    assert checkpoints.describe_evaluation(report([0, 1])).endswith("seeds 0, 1")
    e = SimpleNamespace(path=Path("checkpoints/ml10-cfohlr-s0"))
    ablations = {"shuffled": {"splits": {"train": {}}}, "constant": {"splits": {"train": {}}}}
    gaps = ablation_gaps([(e, ablations)], "test")
    assert gaps == ["checkpoints/ml10-cfohlr-s0: the shuffled, constant instructions ran on "
                    "the train split only, not on test"]
    assert ablation_gaps([(e, ablations)], "train") == []


def test_latent_and_gate_pages_show_the_diagnostics_of_training(monkeypatch: pytest.MonkeyPatch,
                                                               tmp_path: Path) -> None:
    """A run whose progress.csv has the belief and gate diagnostics gets their curves on the
    Latent space and Expert gates pages; one without them gets a caption saying so."""
    folder = make_checkpoint(tmp_path / "checkpoints" / "smoke-cfohlr-s0")
    cols = ["iteration", "env_steps", "success_r1", "success_r2", "belief/posterior_std",
            "belief/mean_spread", "belief/kl_dim0", "gate/entropy_mean", "gate/usage0"]
    with open(folder / "progress.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for i in (1, 2, 3):
            w.writerow([i, 320 * i, 0.0, 0.1, 0.9, 0.2, 0.05 * i, 0.69, 0.5])
    monkeypatch.setenv(checkpoints.ROOTS_ENV, str(tmp_path / "checkpoints"))
    monkeypatch.setenv(checkpoints.RUNS_ENV, str(tmp_path / "runs"))
    for page, column in (("latents", "belief/posterior_std"), ("gates", "gate/entropy_mean")):
        at = app(page)
        no_exception(at)
        names = {t.get("name") for c in charts(at) for t in c["data"]}
        assert f"run: {column}" in names, (page, names)
    (folder / "progress.csv").write_text("iteration,env_steps,success_r1\n1,320,0.0\n")
    at = app("gates")
    assert any("predates the gate diagnostics" in c.value for c in at.caption)


def test_evaluation_page_shows_instruction_ablations(monkeypatch: pytest.MonkeyPatch,
                                                     tmp_path: Path) -> None:
    """An eval.json with "instructions" (cfohlr evaluate --instructions) gets a table of own vs
    shuffled / constant instructions on the Evaluation page."""
    from cfohlr.evaluate import evaluate_checkpoint

    folder = make_checkpoint(tmp_path / "checkpoints" / "smoke-cfohlr-s0")
    evaluate_checkpoint(folder, split="test", goals=1, horizon=5, progress=False, write=True,
                        instructions=["constant"])
    monkeypatch.setenv(checkpoints.ROOTS_ENV, str(tmp_path / "checkpoints"))
    monkeypatch.setenv(checkpoints.RUNS_ENV, str(tmp_path / "runs"))
    at = app("evaluation")
    no_exception(at)
    assert any(s.value == "Does the instruction matter?" for s in at.subheader)
    frames = [d.value for d in at.dataframe]
    modes = next(f["instructions"].tolist() for f in frames if "instructions" in f.columns)
    assert modes == ["own", "constant"]
    per_class = next(f for f in frames if "task class" in f.columns)
    assert list(per_class.columns) == ["checkpoint", "task class", "own r2 %", "constant r2 %"]
    assert per_class["task class"].tolist() == ["reach-v3"]



def test_instruction_table_shows_the_paired_difference_per_checkpoint() -> None:
    """The Evaluation page's instruction table: own - shuffled on the same goals, rollout 2, in
    points with a bootstrap interval; an eval.json whose ablation kept no episodes says so."""
    from types import SimpleNamespace

    from workbench.evaluation import instruction_rows

    def split(values: list[float]) -> dict:
        classes = {"a-v3": {"success": [0.0, float(np.mean(values))]}}
        return {"classes": classes, "mean": {"success": [0.0, float(np.mean(values))],
                                             "success_max": float(np.mean(values))}}

    ids = [f"a-v3/{i}" for i in range(4)]
    episodes = lambda v: {"task_id": ids, "seed": [0] * 4, "success": [[0, x] for x in v]}  # noqa: E731
    report = {"splits": {"train": split([1, 1, 1, 0])}, "episodes": {"train": episodes([1, 1, 1, 0])},
              "instructions": {"shuffled": {"splits": {"train": split([0, 1, 0, 0])},
                                            "episodes": {"train": episodes([0, 1, 0, 0])}},
                               "constant": {"splits": {"train": split([1, 1, 1, 0])}}}}
    e = SimpleNamespace(report=report, path=Path("checkpoints/ml10-cfohlr-s0"))
    rows = {r["instructions"]: r for r in instruction_rows([(e, report["instructions"])], "train")}
    assert rows["own"]["own - this, r2 (points)"] == ""
    assert rows["shuffled"]["own - this, r2 (points)"].startswith("+50.0 [")  # (1+0+1+0) / 4
    assert rows["constant"]["own - this, r2 (points)"] == "no paired episodes"
