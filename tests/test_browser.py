"""The workbench in a real browser: `streamlit run workbench/app.py` on a free loopback port, driven
by playwright with Debian's chromium (headless). Every page opens, an edited instruction changes
the gate chart, the replay's viser canvas connects. Screenshots go to tests/artifacts/."""

from __future__ import annotations

import dataclasses
import os
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

CHROMIUM = Path("/usr/bin/chromium")
ROOT = Path(__file__).resolve().parent.parent
ARTIFACTS = ROOT / "tests" / "artifacts"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                 "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync",
                 # Software WebGL for the viser canvas (there is no GPU).
                 "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
PAGES = {"overview": "CFOHLR workbench", "latents": "Latent space", "gates": "Expert gates",
         "replay": "Replay", "evaluation": "Evaluation", "training": "Training"}

if not CHROMIUM.exists():
    pytest.skip(f"{CHROMIUM} is missing (apt-get install chromium): no browser to drive",
                allow_module_level=True)
sync_api = pytest.importorskip("playwright.sync_api", reason="playwright (python) not installed")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _make_checkpoint(path: Path) -> None:
    from cfohlr import checkpoint as ckpt_io
    from cfohlr.config import preset
    from cfohlr.models.factory import build_modules

    cfg = dataclasses.replace(preset("smoke"), variant="cfohlr")
    torch.manual_seed(0)
    sizes = {"obs_dim": 39, "act_dim": 4, "instr_dim": 384, "n_components": 1}
    agent, obs_rms, scaler = build_modules(cfg, **sizes)
    ckpt_io.save(path, cfg, {**sizes, "variant": "cfohlr", "benchmark": "smoke", "seed": 0,
                             "iteration": 2, "env_steps": 640, "wall_time_s": 3.0},
                 agent, obs_rms, scaler)
    (path / "progress.csv").write_text(
        "iteration,env_steps,success_r1,success_r2,success_max,return_r1,return_r2\n"
        "1,320,0.0,0.25,0.25,60.0,65.0\n2,640,0.25,0.5,0.5,70.0,75.0\n")


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    roots = tmp_path_factory.mktemp("browser")
    _make_checkpoint(roots / "checkpoints" / "smoke-cfohlr-s0")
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


@pytest.fixture(scope="module")
def page(server: str) -> Iterator[sync_api.Page]:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        tab = browser.new_page(viewport={"width": 1500, "height": 1900})
        tab.set_default_timeout(120_000)
        yield tab
        browser.close()


def _open(page: sync_api.Page, server: str, name: str) -> None:
    page.goto(f"{server}/{'' if name == 'overview' else name}")
    page.get_by_role("heading", name=PAGES[name]).first.wait_for()
    # Streamlit shows a running indicator while the script runs; wait for it to settle.
    page.wait_for_function("() => !document.querySelector('[data-testid=\"stStatusWidget\"]')"
                           " || document.querySelector('[data-testid=\"stStatusWidget\"]')"
                           ".innerText.indexOf('Running') < 0")
    _charts_drawn(page)


def _charts_drawn(page: sync_api.Page) -> None:
    """Wait until every plotly chart on the page has drawn (plotly.js loads on first use)."""
    page.wait_for_function(
        "() => [...document.querySelectorAll('[data-testid=\"stPlotlyChart\"]')]"
        ".every(c => c.querySelector('.main-svg'))")
    page.wait_for_timeout(300)


def _shot(page: sync_api.Page, name: str) -> None:
    page.screenshot(path=str(ARTIFACTS / f"{name}.png"), full_page=True)


def _no_exception(page: sync_api.Page) -> None:
    errors = page.locator("[data-testid='stException']")
    assert errors.count() == 0, errors.first.inner_text()


@pytest.mark.parametrize("name", list(PAGES))
def test_every_page_opens(page: sync_api.Page, server: str, name: str) -> None:
    _open(page, server, name)
    _no_exception(page)
    assert page.get_by_text("smoke", exact=False).first.is_visible()  # the sidebar card
    _shot(page, f"page_{name}")


def test_latent_views_draw(page: sync_api.Page, server: str) -> None:
    _open(page, server, "latents")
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


def test_replay_shows_a_connected_viser_canvas(page: sync_api.Page, server: str) -> None:
    _open(page, server, "replay")
    record = page.get_by_role("button", name="Record", exact=True)
    record.wait_for()  # count() does not wait: on a slow render the click was skipped
    record.click()
    frame = page.frame_locator("iframe[src*='127.0.0.1']").first
    frame.locator("canvas").first.wait_for(state="visible")
    # The page reports the viewers connected to its viser server (polled every 0.5 s).
    page.get_by_text("1 viewer connected").wait_for()
    page.get_by_role("button", name="Play", exact=True).click()
    # Playback runs in the workbench process; the page polls it: the frame shown moves on.
    page.wait_for_function(
        "() => [...document.querySelectorAll('[data-testid=\"stMetric\"]')].some(m => "
        "m.innerText.startsWith('Frame') && parseInt(m.innerText.split('\\n').pop()) > 10)")
    page.get_by_role("button", name="Pause", exact=True).click()
    page.wait_for_timeout(1000)
    _no_exception(page)
    _shot(page, "replay")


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
    # The finished run is in the picker now. While the sidebar reruns with the new option list,
    # a stale picker (without the run) can still be in the page, or be the one that opens: open
    # it, filter by typing as a user would (the dropdown renders only its first few options),
    # and look again after a rerun if the run is not listed yet.
    picker = page.locator("[data-testid='stSidebar'] [data-testid='stSelectbox']")
    option = page.get_by_role("option", name="runs/browser-smoke")
    deadline = time.monotonic() + 120
    while True:
        sync_api.expect(picker).to_have_count(1, timeout=30_000)
        picker.click()
        page.keyboard.type("browser-smoke")
        try:
            option.wait_for(timeout=5_000)
            break
        except sync_api.TimeoutError:
            page.keyboard.press("Escape")
            if time.monotonic() > deadline:
                raise
            page.wait_for_timeout(2_000)
    page.keyboard.press("Escape")


def test_evaluation_run_fills_the_table_and_bars(page: sync_api.Page, server: str) -> None:
    _open(page, server, "evaluation")
    page.locator("[data-testid='stExpander'] summary").filter(has_text="Run an evaluation").click()
    page.get_by_role("button", name="Evaluate 1 checkpoint(s)").click()
    page.locator("[data-testid='stDataFrame']").first.wait_for()
    page.locator(".js-plotly-plot").first.wait_for()
    _charts_drawn(page)
    _no_exception(page)
    _shot(page, "evaluation_done")
