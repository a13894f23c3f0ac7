"""The workbench in a real browser: `streamlit run workbench/app.py` on a free loopback port, driven
by playwright with Debian's chromium (headless). Every page opens; three picks in the sidebar
each stick; an edited instruction changes the gate chart; the replay's viser canvas connects and
the page survives changing split, steps and checkpoint after a recording is shown; a replay link
reopens its frame; an evaluation from the page leaves eval.json byte-identical; a reload keeps
every setting the URL names (Overview's axis and smoothing, the edited instruction, the latent
view, the replay's task). Throughout, the page may ask nothing of a host beyond the loopback, get
no 4xx or 5xx answer, and the console may show no error.
Screenshots: one per page in docs/img/ when CFOHLR_DOC_SCREENSHOTS=1 (docs/workbench.md and the
README show them; else in tests/artifacts/docs-img/), the others in tests/artifacts/."""

from __future__ import annotations

import dataclasses
import os
import re
import socket
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from needs import missing

CHROMIUM = Path("/usr/bin/chromium")
ROOT = Path(__file__).resolve().parent.parent
ARTIFACTS = ROOT / "tests" / "artifacts"
# The docs' screenshots are rewritten only when asked (CFOHLR_DOC_SCREENSHOTS=1), so that a test
# run leaves the tracked PNGs alone; otherwise they go with the other artifacts.
DOC_IMAGES = (ROOT / "docs" / "img" if os.environ.get("CFOHLR_DOC_SCREENSHOTS") == "1"
              else ARTIFACTS / "docs-img")
MAX_DOC_IMAGE = 300_000
"""Bytes: docs/img/ PNGs are kept small (a 256-colour palette)."""
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                 "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync",
                 # Software WebGL for the viser canvas (there is no GPU).
                 "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
PAGES = {"overview": "CFOHLR workbench", "latents": "Latent space", "gates": "Expert gates",
         "replay": "Replay", "evaluation": "Evaluation", "training": "Training"}
NAV = {"overview": "Overview", "latents": "Latent space", "gates": "Expert gates",
       "replay": "Replay", "evaluation": "Evaluation", "training": "Training"}
CHECKPOINTS = {"smoke-a-s0": "reach-v3", "smoke-b-s0": "push-v3", "smoke-c-s1": "reach-v3"}
"""Name -> task class: smoke-b-s0's differs, so changing checkpoint changes the classes a page
offers (as changing the split does on ML10), and a selector must follow."""
LOOPBACK = {"127.0.0.1", "localhost", "[::1]", "::1"}

if not CHROMIUM.exists():
    missing(f"{CHROMIUM} (the browser these tests drive)", "make chromium (apt-get install chromium)")
try:
    from playwright import sync_api
except ImportError:
    missing("playwright (python)", "make setup (pip install -e '.[dev]')")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _make_checkpoint(path: Path, seed: int = 0, task_class: str = "reach-v3") -> None:
    from cfohlr import checkpoint as ckpt_io
    from cfohlr.config import preset
    from cfohlr.models.factory import build_modules

    base = preset("smoke")
    cfg = dataclasses.replace(base, variant="cfohlr", seed=seed,
                              env=dataclasses.replace(base.env, ml1_class=task_class))
    torch.manual_seed(seed)
    sizes = {"obs_dim": 39, "act_dim": 4, "instr_dim": 384, "n_components": 1}
    agent, obs_rms, scaler = build_modules(cfg, **sizes)
    ckpt_io.save(path, cfg, {**sizes, "variant": "cfohlr", "benchmark": "smoke", "seed": seed,
                             "iteration": 2, "env_steps": 640, "wall_time_s": 3.0},
                 agent, obs_rms, scaler)
    (path / "progress.csv").write_text(
        "iteration,env_steps,wall_time_s,success_r1,success_r2,success_max,return_r1,return_r2\n"
        "1,320,1.5,0.0,0.25,0.25,60.0,65.0\n2,640,3.0,0.25,0.5,0.5,70.0,75.0\n")


def _make_million_checkpoint(path: Path) -> None:
    """Million's agent with random weights, given the goal (its own setting)."""
    from cfohlr import checkpoint as ckpt_io
    from cfohlr.config import preset
    from cfohlr.models.factory import build_modules

    cfg = dataclasses.replace(preset("smoke"), variant="million")
    torch.manual_seed(0)
    sizes = {"obs_dim": 39, "act_dim": 4, "instr_dim": 0, "n_components": 1}
    agent, obs_rms, scaler = build_modules(cfg, **sizes)
    ckpt_io.save(path, cfg, {**sizes, "variant": "million", "benchmark": "smoke", "seed": 0,
                             "iteration": 2, "env_steps": 640, "wall_time_s": 3.0},
                 agent, obs_rms, scaler)
    (path / "progress.csv").write_text(
        "iteration,env_steps,wall_time_s,success_r1,success_r2,success_max,return_r1,return_r2\n"
        "1,320,1.5,0.0,0.25,0.25,60.0,65.0\n2,640,3.0,0.25,0.5,0.5,70.0,75.0\n")


@pytest.fixture(scope="module")
def roots(tmp_path_factory: pytest.TempPathFactory) -> Path:
    base = tmp_path_factory.mktemp("browser")
    for i, (name, task_class) in enumerate(CHECKPOINTS.items()):
        _make_checkpoint(base / "checkpoints" / name, seed=i, task_class=task_class)
    _make_million_checkpoint(base / "checkpoints" / "smoke-million-s0")
    return base


@pytest.fixture(scope="module")
def server(roots: Path) -> Iterator[str]:
    port = _free_port()
    env = {**os.environ, "CFOHLR_CHECKPOINT_ROOTS": str(roots / "checkpoints"),
           "CFOHLR_RUNS_DIR": str(roots / "runs"), "CFOHLR_VISER_PORT": str(_free_port())}
    env["CFOHLR_CHECKPOINT_ROOTS"] += os.pathsep + env["CFOHLR_RUNS_DIR"]
    log = open(roots / "streamlit.log", "wb")
    proc = subprocess.Popen(
        [sys.executable, "-m", "streamlit", "run", "workbench/app.py", "--server.address",
         "127.0.0.1", "--server.port", str(port), "--server.headless", "true",
         "--browser.gatherUsageStats", "false"], cwd=ROOT, env=env, stdout=log,
        stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        end = time.monotonic() + 60
        while True:
            try:
                with urllib.request.urlopen(f"{url}/_stcore/health", timeout=2) as r:
                    if r.read() == b"ok":
                        break
            except OSError:
                pass
            if proc.poll() is not None or time.monotonic() > end:
                raise RuntimeError("streamlit did not start:\n"
                                   + (roots / "streamlit.log").read_text()[-3000:])
            time.sleep(0.5)
        yield url
    finally:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()


@dataclasses.dataclass
class Watch:
    """What the browser asked of other hosts, which requests failed (4xx, 5xx) and what its
    console reported as errors."""

    outside: list[str] = dataclasses.field(default_factory=list)
    failed: list[str] = dataclasses.field(default_factory=list)
    errors: list[str] = dataclasses.field(default_factory=list)

    def on_request(self, request) -> None:
        url = urllib.parse.urlsplit(request.url)
        if url.scheme in ("http", "https", "ws", "wss") and url.hostname not in LOOPBACK:
            self.outside.append(request.url)

    def on_response(self, response) -> None:
        if response.status >= 400:
            self.failed.append(f"{response.status} {response.url}")

    def on_console(self, message) -> None:
        if message.type != "error":
            return
        where = (message.location or {}).get("url", "")
        self.errors.append(f"{message.text} ({where})")

    def check(self) -> None:
        """Fail on anything seen since the last check."""
        outside, failed, errors = self.outside[:], self.failed[:], self.errors[:]
        self.outside.clear()
        self.failed.clear()
        self.errors.clear()
        assert not outside, f"requests beyond the loopback: {outside}"
        assert not failed, f"failed requests: {failed}"
        assert not errors, f"console errors: {errors}"


@pytest.fixture(scope="module")
def browser_page(server: str) -> Iterator[tuple[sync_api.Page, Watch]]:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    watch = Watch()
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        tab = browser.new_page(viewport={"width": 1440, "height": 1000})
        tab.set_default_timeout(120_000)
        tab.on("request", watch.on_request)
        tab.on("response", watch.on_response)
        tab.on("websocket", lambda ws: watch.on_request(ws))
        tab.on("console", watch.on_console)
        yield tab, watch
        browser.close()


@pytest.fixture()
def page(browser_page: tuple[sync_api.Page, Watch]) -> Iterator[sync_api.Page]:
    """The tab; after each test, no request beyond the loopback and no console error."""
    tab, watch = browser_page
    watch.check()  # left over from an earlier test's teardown: counted there
    yield tab
    watch.check()


def _settled(page: sync_api.Page) -> None:
    """Wait until the script has run (Streamlit's status widget offers Stop while it runs, and
    skeletons stand in for elements not drawn yet) and the charts are drawn."""
    page.wait_for_function(
        "() => { const w = document.querySelector('[data-testid=\"stStatusWidget\"]');"
        " return (!w || !/Running|Stop/.test(w.innerText))"
        " && !document.querySelector('[data-testid=\"stSkeleton\"]') }")
    _charts_drawn(page)


def _open(page: sync_api.Page, server: str, name: str) -> None:
    """Load the app anew at page NAME (a new session). Every page is at the root path, named
    by ?page= (workbench.navigation)."""
    page.goto(f"{server}/" + ("" if name == "overview" else f"?page={name}"))
    page.get_by_role("heading", name=PAGES[name]).first.wait_for()
    _settled(page)


def _go(page: sync_api.Page, name: str) -> None:
    """Switch page as a user does: the sidebar's navigation (the session and URL state stay)."""
    page.locator("[data-testid='stSidebar']").get_by_role("button", name=NAV[name]).click()
    page.get_by_role("heading", name=PAGES[name]).first.wait_for()
    page.wait_for_function("n => (new URL(location.href).searchParams.get('page') || "
                           "'overview') === n", arg=name)
    _settled(page)


def _query(page: sync_api.Page) -> dict[str, str]:
    """The URL's query parameters (the last value of each)."""
    return {k: v[-1] for k, v in urllib.parse.parse_qs(urllib.parse.urlsplit(page.url).query
                                                       ).items()}


def _reload(page: sync_api.Page, heading: str) -> None:
    """F5: a new session from the same URL."""
    page.reload()
    page.get_by_role("heading", name=heading).first.wait_for()
    _settled(page)


def _charts_drawn(page: sync_api.Page) -> None:
    """Wait until every plotly chart on the page has drawn (plotly.js loads on first use)."""
    page.wait_for_function(
        "() => [...document.querySelectorAll('[data-testid=\"stPlotlyChart\"]')]"
        ".every(c => c.querySelector('.main-svg'))")
    page.wait_for_timeout(300)


def _shot(page: sync_api.Page, name: str) -> None:
    page.screenshot(path=str(ARTIFACTS / f"{name}.png"), full_page=True)


def _doc_shot(page: sync_api.Page, name: str, height: int | None = None) -> None:
    """docs/img/workbench-NAME.png: the visible window (`height` px tall for this picture), as a
    256-colour PNG (small in git)."""
    from PIL import Image

    DOC_IMAGES.mkdir(parents=True, exist_ok=True)
    raw = ARTIFACTS / f"doc-{name}.png"
    size = page.viewport_size
    if height is not None and size is not None:
        page.set_viewport_size({"width": size["width"], "height": height})
        page.wait_for_timeout(1000)
        _settled(page)
    try:
        page.screenshot(path=str(raw))
    finally:
        if height is not None and size is not None:
            page.set_viewport_size(size)
    out = DOC_IMAGES / f"workbench-{name}.png"
    Image.open(raw).convert("RGB").quantize(256, method=Image.Quantize.MEDIANCUT).save(
        out, optimize=True)
    assert out.stat().st_size < MAX_DOC_IMAGE, f"{out}: {out.stat().st_size:,} bytes"


def _no_exception(page: sync_api.Page) -> None:
    errors = page.locator("[data-testid='stException']")
    assert errors.count() == 0, errors.first.inner_text()


def _picker(page: sync_api.Page) -> sync_api.Locator:
    return page.locator("[data-testid='stSidebar'] [data-testid='stSelectbox']").first


def _pick(page: sync_api.Page, name: str, group: str = "smoke") -> None:
    """Choose a checkpoint in the sidebar as a user does: open, type to filter, Enter."""
    picker = _picker(page)
    picker.click()
    page.keyboard.type(name)
    page.get_by_role("option", name=f"{group} · {name}").wait_for()
    page.keyboard.press("Enter")
    page.wait_for_timeout(500)
    _settled(page)


def _shown_checkpoint(page: sync_api.Page) -> str:
    """The folder named by the sidebar card (its last line)."""
    return page.locator("[data-testid='stSidebar'] code").last.inner_text().strip()


@pytest.mark.parametrize("name", list(PAGES))
def test_every_page_opens(page: sync_api.Page, server: str, name: str) -> None:
    _open(page, server, name)
    _no_exception(page)
    assert page.get_by_text("smoke", exact=False).first.is_visible()  # the sidebar card
    _shot(page, f"page_{name}")
    if name == "overview":
        _doc_shot(page, "overview")


def test_three_successive_picks_each_stick(page: sync_api.Page, server: str, roots: Path) -> None:
    _open(page, server, "overview")
    for name in ("smoke-c-s1", "smoke-a-s0", "smoke-b-s0"):
        _pick(page, name)
        page.wait_for_timeout(1500)  # a dropped pick snapped back after the next rerun
        assert _picker(page).locator("input").input_value() == f"smoke · {name}"
        assert Path(_shown_checkpoint(page)) == (roots / "checkpoints" / name).resolve()
        assert f"checkpoint=checkpoints%2F{name}" in page.url \
            or f"checkpoint=checkpoints/{name}" in page.url
    _no_exception(page)
    # The curves' x axis and smoothing are in the URL, and a reload keeps them.
    _segment(page, "x axis", "wall time").click()
    page.wait_for_function("() => new URL(location.href).searchParams.get('x') == 'wall_time_s'")
    smoothing = page.locator("[data-testid='stSlider']").filter(has_text="Smoothing")
    smoothing.locator("input[type=range]").focus()
    page.keyboard.press("ArrowRight")
    page.wait_for_function("() => new URL(location.href).searchParams.get('smooth')")
    _settled(page)
    smooth = _query(page)["smooth"]
    _reload(page, PAGES["overview"])
    assert _query(page)["x"] == "wall_time_s" and _query(page)["smooth"] == smooth
    assert _segment(page, "x axis", "wall time").get_attribute("aria-checked") == "true"
    assert smoothing.locator("input[type=range]").input_value() == smooth
    # The legend sits under the chart (one row per few entries), not in a column beside it.
    # (waited for: right after a reload the chart may not be in the page yet)
    page.wait_for_function("() => document.querySelector('.js-plotly-plot')?.layout?.legend")
    assert page.evaluate("() => document.querySelector('.js-plotly-plot')"
                         ".layout.legend.orientation") == "h"
    _no_exception(page)


def _segment(page: sync_api.Page, label: str, option: str) -> sync_api.Locator:
    """One option of a segmented control (a radio; aria-checked says whether it is on)."""
    return page.get_by_role("radiogroup", name=label).get_by_role("radio", name=option)


def _selected(page: sync_api.Page, label: str) -> str:
    """The value a selectbox of the main area shows."""
    box = page.locator("[data-testid='stMain'] [data-testid='stSelectbox']").filter(
        has_text=label).first
    return box.locator("input").input_value()


def test_latent_views_draw(page: sync_api.Page, server: str) -> None:
    _open(page, server, "latents")
    _pick(page, "smoke-a-s0")
    page.get_by_role("button", name="Collect and show").click()
    try:
        page.get_by_text("Silhouette by category").wait_for(timeout=150_000)
    except Exception:
        _shot(page, "latents_failed")
        raise
    page.locator(".js-plotly-plot").nth(1).wait_for()
    _charts_drawn(page)
    _no_exception(page)
    _shot(page, "latents_views")
    page.get_by_role("heading", name="Holistic view: all categories").scroll_into_view_if_needed()
    _doc_shot(page, "latents")
    # The view's choices are in the URL; a reload shows the same view from the disk cache,
    # without a click.
    _segment(page, "Embedding", "PCA").click()
    page.wait_for_function("() => new URL(location.href).searchParams.get('embedding') == 'pca'")
    _settled(page)
    _reload(page, PAGES["latents"])
    page.get_by_text("Silhouette by category").wait_for(timeout=30_000)
    assert _segment(page, "Embedding", "PCA").get_attribute("aria-checked") == "true"
    # Other classes (another checkpoint here; the test split on ML10): the selector, the
    # heading and the URL name the class drawn, not the one shown before.
    assert _selected(page, "Category of the local view") == "reach-v3"
    _pick(page, "smoke-b-s0")
    page.get_by_role("button", name="Collect and show").click()
    page.get_by_role("heading", name="Local view: push-v3 by instance").wait_for(timeout=150_000)
    _settled(page)
    assert _selected(page, "Category of the local view") == "push-v3"
    assert _query(page)["task"] == "push-v3"
    _no_exception(page)


def test_a_latent_point_opens_the_replay_at_its_task_and_frame(page: sync_api.Page,
                                                               server: str) -> None:
    """Click a point of the holistic t-SNE: the Replay page opens on that task and instance,
    records the meta-episode and shows the frame of the point's time step."""
    from cfohlr.analysis.replay import frame_of_transition

    _open(page, server, "overview")
    _pick(page, "smoke-a-s0")
    _go(page, "latents")
    page.get_by_role("button", name="Collect and show").click()
    page.get_by_text("Silhouette by category").wait_for(timeout=150_000)
    page.wait_for_function(
        "() => [...document.querySelectorAll('.js-plotly-plot')].some(g => g._fullData && "
        "(g.layout.title.text || '').includes('Task latents by category'))")
    _charts_drawn(page)
    # The points are drawn with WebGL (no DOM node each): find the screen position of the
    # point farthest from its neighbours (a click picks the nearest point), and what it names
    # (_fullData: x and y decoded from the figure's typed arrays).
    found = page.evaluate(
        "() => { const gd = [...document.querySelectorAll('.js-plotly-plot')].find(g => "
        "(g.layout.title.text || '').includes('Task latents by category'));"
        " gd.scrollIntoView(); const r = gd.getBoundingClientRect();"
        " const xa = gd._fullLayout.xaxis, ya = gd._fullLayout.yaxis; const pts = [];"
        " gd._fullData.forEach(tr => (tr.customdata || []).forEach((d, i) => { if (d) pts.push({"
        " task: d[0], t: d[1], x: r.left + xa._offset + xa.l2p(tr.x[i]),"
        " y: r.top + ya._offset + ya.l2p(tr.y[i])}) }));"
        " let best = null, far = -1; for (const p of pts) { let near = Infinity;"
        " for (const q of pts) if (q !== p) near = Math.min(near, Math.hypot(p.x - q.x, p.y - q.y));"
        " if (near > far) { far = near; best = p; } } return best }")
    assert found, "no point with customdata in the holistic view"
    page.mouse.move(found["x"], found["y"])
    page.wait_for_timeout(500)  # the hover label first, as a user's pointer does
    page.mouse.click(found["x"], found["y"])
    page.get_by_role("heading", name="Replay").first.wait_for()
    page.get_by_text("1 viewer connected").wait_for(timeout=150_000)  # recorded on arrival
    _settled(page)
    _no_exception(page)
    category, _, instance = found["task"].rpartition("/")
    frame = frame_of_transition(found["t"], 40)
    query = _query(page)
    assert urllib.parse.urlsplit(page.url).path == "/" and query["page"] == "replay"
    # The URL names the task shown, defaults included.
    assert query["task"] == category == _selected(page, "Task class")
    assert query["instance"] == instance
    page.wait_for_function(f"() => new URL(location.href).searchParams.get('frame') == '{frame}'")
    assert _frame_shown(page) == frame
    _shot(page, "latents_point_to_replay")


def _total_variation(page: sync_api.Page) -> str:
    box = page.locator("[data-testid='stMetric']").filter(has_text="Total variation")
    return box.locator("[data-testid='stMetricValue']").inner_text()


def test_typing_an_instruction_changes_the_gate_chart(page: sync_api.Page, server: str) -> None:
    _open(page, server, "gates")
    assert _total_variation(page) == "0.000"
    bars = page.locator(".js-plotly-plot").nth(1)
    before = bars.inner_html()
    box = page.get_by_label("Instruction (press Enter to update)")
    box.fill("pick up the red puck and place it on the shelf")
    box.press("Enter")
    page.wait_for_function(
        "() => [...document.querySelectorAll('[data-testid=\"stMetric\"]')].some(m => "
        "m.innerText.includes('Total variation') && !m.innerText.includes('0.000'))")
    _charts_drawn(page)
    assert float(_total_variation(page)) > 0
    assert bars.inner_html() != before
    _no_exception(page)
    _shot(page, "gates_edited")
    page.get_by_role("heading", name="Edit an instruction").scroll_into_view_if_needed()
    _doc_shot(page, "gates")
    # The edit is in the URL: a reload keeps it, and its total variation.
    edited = "pick up the red puck and place it on the shelf"
    assert _query(page)["instruction"] == edited
    tv = _total_variation(page)
    _reload(page, PAGES["gates"])
    assert page.get_by_label("Instruction (press Enter to update)").input_value() == edited
    assert _total_variation(page) == tv
    # A long text: the note names the text it is about, not an internal index.
    box = page.get_by_label("Instruction (press Enter to update)")
    box.fill("push the puck " * 400)
    box.press("Enter")
    note = page.get_by_text("the edited instruction: instruction truncated").first
    note.wait_for()
    assert "text 1" not in page.locator("[data-testid='stMain']").inner_text()
    # An empty instruction is refused in words, and the rest of the page stays.
    box.fill("")
    box.press("Enter")
    page.get_by_text("type an instruction to see its gate").first.wait_for()
    _settled(page)
    for heading in ("Compare two texts", "Counterfactual episode"):
        # .first: while a rerun replaces the page, Streamlit may show the old element beside the new
        page.get_by_role("heading", name=heading).first.wait_for(state="visible", timeout=30_000)
    _no_exception(page)


# slow: it records two meta-episodes; the one-scene replay test above drives the same viser
# canvas, and tests/test_workbench_links.py the side-by-side logic (AppTest).
@pytest.mark.slow
def test_a_counterfactual_replays_side_by_side(page: sync_api.Page, server: str) -> None:
    """Expert gates: edit the instruction, then "Replay side by side in 3-D" records both
    episodes and plays them in one scene, with the gate weights of both beside it."""
    _open(page, server, "overview")
    _pick(page, "smoke-b-s0")
    _go(page, "gates")
    box = page.get_by_label("Instruction (press Enter to update)")
    box.fill("open the door")
    box.press("Enter")
    _settled(page)
    page.get_by_role("button", name="Replay side by side in 3-D").click()
    page.get_by_role("heading", name="Replay").first.wait_for()
    page.get_by_text("1 viewer connected").wait_for(timeout=150_000)
    page.get_by_text("Edited instruction:").first.wait_for()
    _settled(page)
    _no_exception(page)
    page.get_by_text("own vs edited instruction").first.wait_for()  # the gate bars of both
    frame = page.frame_locator("iframe[src*='127.0.0.1']").first
    frame.locator("canvas").first.wait_for(state="visible")
    page.wait_for_timeout(1500)  # the scene's meshes and labels arrive over its websocket
    notice = frame.locator("#webgl-software-rendering .mantine-Notification-closeButton")
    if notice.count():
        notice.first.click()
        page.wait_for_timeout(500)
    _shot(page, "replay_side_by_side")
    # The picture: both scenes, the player and the charts beside it.
    page.locator("iframe[src*='127.0.0.1']").first.evaluate(
        "f => f.scrollIntoView({block: 'start'})")
    _doc_shot(page, "replay-side-by-side", height=1250)


def _frame_shown(page: sync_api.Page) -> int:
    return int(page.evaluate(
        "() => { const m = [...document.querySelectorAll('[data-testid=\"stMetric\"]')]"
        ".find(m => m.innerText.startsWith('Frame')); "
        "return m ? parseInt(m.innerText.split('\\n').pop()) : -1 }"))


def _playback(page: sync_api.Page, value: str) -> None:
    """Choose Play or Pause on the replay's control. It is drawn anew when playback changes on
    the server, so for a moment an old copy may be in the page beside the new one: the newest."""
    group = page.get_by_role("radiogroup", name="Playback").last
    group.get_by_role("radio", name=value, exact=True).click()


def _status(page: sync_api.Page) -> str:
    """Where playback stands as the server last drew it ("Playing at 0.25x", "Paused", "Paused
    at the end"): the caption beside the viewers connected. The Play | Pause control shows a
    click at once, in the browser; this says the server took it."""
    return str(page.evaluate(
        "() => { const c = [...document.querySelectorAll('[data-testid=\"stCaptionContainer\"]')]"
        ".find(c => c.innerText.includes('connected to the 3-D scene'));"
        " return c ? c.innerText.split(' · ')[0] : '' }"))


def _wait_status(page: sync_api.Page, prefix: str) -> str:
    page.wait_for_function(
        "p => [...document.querySelectorAll('[data-testid=\"stCaptionContainer\"]')].some(c => "
        "c.innerText.includes('connected to the 3-D scene') && c.innerText.startsWith(p))",
        arg=prefix, timeout=60_000)
    return _status(page)


def _play_slowly_past(page: sync_api.Page, past: int) -> None:
    """Play at the slowest speed (the smoke recording's 82 frames then take 11 s or more, so a
    Pause can land before the end) until the frame readout is past `past`."""
    speed = page.locator("[data-testid='stSlider']").filter(has_text="Speed")
    speed.locator("input[type=range]").focus()
    page.keyboard.press("Home")
    _settled(page)
    _playback(page, "Play")
    _wait_status(page, "Playing at 0.25x")
    page.wait_for_function(
        "n => [...document.querySelectorAll('[data-testid=\"stMetric\"]')].some(m => "
        "m.innerText.startsWith('Frame') && parseInt(m.innerText.split('\\n').pop()) > n)",
        arg=past)


def _pause(page: sync_api.Page) -> None:
    """Click Pause and wait until the server has drawn the player paused; playback that ran on
    to the end means the click was lost."""
    _playback(page, "Pause")
    status = _wait_status(page, "Paused")
    assert status == "Paused", f"after a click on Pause the page says {status!r}: lost click"


def _record_and_play(page: sync_api.Page, past: int) -> None:
    """On Replay: record (unless a recording is shown), play until the frame readout is past
    `past`, then pause (and wait until the server has paused)."""
    if page.get_by_role("button", name="Record", exact=True).count():
        page.get_by_role("button", name="Record", exact=True).click()
    page.get_by_text("connected to the 3-D scene").wait_for(timeout=150_000)
    _play_slowly_past(page, past)
    _pause(page)


def _replay_renders(page: sync_api.Page, watch: Watch) -> None:
    """The page is still there a few player updates later (a blanked page lost its heading),
    with no exception and no console error."""
    page.wait_for_timeout(2500)  # five timed updates of the player
    _settled(page)
    assert page.get_by_role("heading", name="Replay").first.is_visible()
    assert page.get_by_text("Task class").first.is_visible()
    _no_exception(page)
    watch.check()


def test_replay_records_plays_and_survives_every_change(
        browser_page: tuple[sync_api.Page, Watch], page: sync_api.Page, server: str) -> None:
    _, watch = browser_page
    _open(page, server, "overview")
    _pick(page, "smoke-a-s0")
    _go(page, "replay")
    record = page.get_by_role("button", name="Record", exact=True)
    record.wait_for()  # count() does not wait: on a slow render the click was skipped
    record.click()
    frame = page.frame_locator("iframe[src*='127.0.0.1']").first
    frame.locator("canvas").first.wait_for(state="visible")
    # The page reports the viewers connected to this session's viser server.
    page.get_by_text("1 viewer connected").wait_for()
    # Playback runs in the workbench process; the page polls it: the frame shown moves on and
    # the seek slider follows it.
    _play_slowly_past(page, 10)
    # The seek slider is redrawn as a new widget at each frame, so for a moment the old copy may
    # still be in the page beside the new one: read the newest.
    slider = page.locator("[data-testid='stSlider']").filter(has_text="Frame").last
    assert int(slider.locator("input[type=range]").input_value()) > 0
    _pause(page)
    page.wait_for_timeout(1500)
    _settled(page)
    # Pause holds: the frame shown stays where it stopped (a lost click once kept it playing).
    held = _frame_shown(page)
    page.wait_for_timeout(1500)
    assert _frame_shown(page) == held
    assert page.get_by_role("radiogroup", name="Playback").last.get_by_role(
        "radio", name="Pause", exact=True).is_checked()
    _no_exception(page)
    # Without a GPU the viewer says so in a notice over the scene: closed for the picture.
    notice = frame.locator("#webgl-software-rendering .mantine-Notification-closeButton")
    if notice.count():
        notice.first.click()
        page.wait_for_timeout(500)
    _shot(page, "replay")
    _doc_shot(page, "replay", height=1450)
    watch.check()
    # Every control that used to blank the page once a recording was shown.
    split = page.get_by_role("radiogroup", name="Split")
    other = next(s for s in ("train", "test") if not split.get_by_role(
        "radio", name=s).is_checked())
    split.get_by_text(other, exact=True).click()
    _replay_renders(page, watch)
    steps = page.get_by_label("Steps per rollout")
    steps.fill("20")
    steps.press("Enter")
    _replay_renders(page, watch)
    assert _query(page)["split"] == other
    assert _query(page)["task"] == _selected(page, "Task class")
    _pick(page, "smoke-b-s0")
    _replay_renders(page, watch)
    caption = page.get_by_text("(change it in the sidebar)").first.inner_text()
    assert "smoke-b-s0" in caption  # the page follows the sidebar
    # Another checkpoint's class: the selector and the URL name it (the link test below
    # reloads such a URL).
    assert _selected(page, "Task class") == "push-v3" == _query(page)["task"]


def test_a_replay_link_reopens_the_same_view(page: sync_api.Page, server: str) -> None:
    _open(page, server, "overview")
    _pick(page, "smoke-a-s0")
    _go(page, "replay")
    _record_and_play(page, past=5)
    page.wait_for_function("() => new URL(location.href).searchParams.get('frame')")
    # Paused (the server says so), the page and its URL come to name one frame and stay there.
    # The readout and the URL are written by one run, but reach the browser in two messages, so
    # wait for them to agree before reading them. (Before the server's "Paused" was waited
    # for, a playing run's readout and URL once agreed at 20 and the paused frame came later.)
    page.wait_for_function(
        "() => { const m = [...document.querySelectorAll('[data-testid=\"stMetric\"]')]"
        ".find(m => m.innerText.startsWith('Frame')); const f = new URL(location.href)"
        ".searchParams.get('frame'); return m && f && parseInt(m.innerText.split('\\n').pop())"
        " === parseInt(f) }", timeout=15_000)
    page.wait_for_timeout(1500)
    frame = int(urllib.parse.parse_qs(urllib.parse.urlsplit(page.url).query)["frame"][0])
    assert _frame_shown(page) == frame
    # The URL names the task shown even at its default (a URL without it reopened another
    # class than the one shown once the split changed).
    shown = {k: _query(page)[k] for k in ("split", "task", "instance")}
    assert shown["task"] == _selected(page, "Task class")
    link = page.url
    page.goto(link)  # a reload, or the link opened elsewhere: a new session
    page.get_by_role("heading", name="Replay").first.wait_for()
    page.get_by_text("1 viewer connected").wait_for()
    _settled(page)
    assert _frame_shown(page) == frame
    assert Path(_shown_checkpoint(page)).name == "smoke-a-s0"
    assert _selected(page, "Task class") == shown["task"]
    assert {k: _query(page)[k] for k in shown} == shown


@pytest.mark.slow
def test_a_million_checkpoint_runs_on_every_page(page: sync_api.Page, server: str) -> None:
    """Issue 35: Million's agent behind the same pages, labelled as given the goal; its gate
    page says there is no gate; its latents, replay and evaluation run."""
    _open(page, server, "overview")
    _pick(page, "smoke-million-s0", group="smoke (goal given)")
    assert page.get_by_text("given the hidden goal").first.is_visible()
    _go(page, "gates")
    page.get_by_text("no instruction gate").first.wait_for()
    _go(page, "latents")
    page.get_by_role("button", name="Collect and show").click()
    page.locator("[data-testid='stPlotlyChart']").first.wait_for()
    _settled(page)
    _no_exception(page)
    _go(page, "replay")
    _record_and_play(page, past=3)
    _no_exception(page)
    _go(page, "evaluation")
    page.locator("[data-testid='stExpander'] summary").filter(has_text="Run an evaluation").click()
    _evaluate(page, 1)
    _no_exception(page)
    assert Path(_shown_checkpoint(page)).name == "smoke-million-s0"


def test_training_run_shows_live_progress_and_finishes(page: sync_api.Page, server: str) -> None:
    _open(page, server, "training")
    page.get_by_label("Run name").fill("browser-smoke")
    page.get_by_role("button", name="Start training").click()
    page.get_by_text("running", exact=True).wait_for()
    page.get_by_text("finished", exact=True).wait_for(timeout=180_000)
    page.locator(".js-plotly-plot").first.wait_for()
    _charts_drawn(page)
    _no_exception(page)
    _shot(page, "training_finished")
    _doc_shot(page, "training")
    # Success reads as a percentage, as on every other page.
    success = page.locator("[data-testid='stMetric']").filter(has_text="Success r1 / max")
    assert re.fullmatch(r"\d+% / \d+%", success.locator(
        "[data-testid='stMetricValue']").inner_text().strip())
    # The finished run is in the picker now, and selected there.
    sync_api.expect(_picker(page).locator("input")).to_have_value(
        "smoke · runs/browser-smoke", timeout=60_000)
    assert Path(_shown_checkpoint(page)).parent.name == "browser-smoke"


def _evaluate(page: sync_api.Page, goals: int) -> None:
    page.get_by_label("Goals per class").fill(str(goals))
    page.get_by_label("Goals per class").blur()  # the form sends the value it holds
    _settled(page)
    page.get_by_role("button", name="Evaluate 1 checkpoint(s)").click()
    # The caption naming the evaluation shown changes to this run's once it is done.
    label = f"{goals} goal{'' if goals == 1 else 's'} per class"
    shown = page.locator("[data-testid='stCaptionContainer']").filter(has_text="Shown:").filter(
        has_text=label).first
    try:
        shown.wait_for(timeout=180_000)
    except sync_api.TimeoutError:
        main = page.locator("[data-testid='stMain']").inner_text()[-1500:]
        raise AssertionError(f"no evaluation of {goals} goals shown after 180 s; the page "
                             f"ends with:\n{main}") from None
    page.locator("[data-testid='stDataFrame']").first.wait_for()
    page.locator(".js-plotly-plot").first.wait_for()
    _settled(page)


def test_evaluation_run_fills_the_table_and_bars(page: sync_api.Page, server: str,
                                                 roots: Path) -> None:
    _open(page, server, "overview")
    _pick(page, "smoke-c-s1")
    _go(page, "evaluation")
    page.locator("[data-testid='stExpander'] summary").filter(has_text="Run an evaluation").click()
    _evaluate(page, 2)  # the first: it becomes the checkpoint's eval.json
    own = roots / "checkpoints" / "smoke-c-s1" / "eval.json"
    before = own.read_bytes()
    _evaluate(page, 1)  # another: its own file, eval.json untouched
    assert own.read_bytes() == before
    assert len(list(own.parent.glob("evals/*.json"))) == 2
    _no_exception(page)
    _shot(page, "evaluation_done")
    page.get_by_role("heading", name="Evaluation").first.scroll_into_view_if_needed()
    _doc_shot(page, "evaluation")
