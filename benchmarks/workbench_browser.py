"""What a user waits for in the workbench, in a real browser (Debian's chromium driven by
playwright, headless, software WebGL), on the repo's checkpoints/ (issue 36's table). Each row is
timed once per round from the user's action to what the page shows:

    startup  `streamlit run workbench/app.py` started -> the health check answers (http_s) ->
             the Overview's title (title_s) -> its first plot is drawn (first_plot_s); the
             browser is already open. Then the same for a bare app (bare_*: one title, one
             three-point plotly chart): the floor that Streamlit and plotly.js set
    gates    Enter on an edited instruction (Expert gates) -> the total variation shown changes;
             then the same in a bare app (bare_edit_s: a text input and a metric), the floor
    export   a PNG of the Overview's chart: the click -> the file downloaded
    replay   arrival at the page's first view (shipped in views/) -> the arm drawn; Record
             (another task, nothing cached) -> the scene's frame on the page -> the arm drawn in it;
             then the server's CPU share with the tab paused and playing, and how often a
             second the page's frame readout changes while playing (the scene's own label
             moves with the arm; the page's readout is the player's polling)
    latents  Latent space on a shipped ML10 checkpoint: arrival -> plot (its views/), then a
             cold request (test split) -> plot
    viser    the 3-D scene alone in a new tab: one red box (the floor of viser's client in
             software WebGL), then the reach recording's arm

    .venv/bin/python benchmarks/workbench_browser.py [--rows startup gates export] [--rounds 3]
        [--tree DIR ...] [--json FILE]

--tree runs the rows for each source tree given (a worktree of another commit, say: `git
worktree add --detach /tmp/before COMMIT`), alternating them round by round, so that a before
and an after share one run's load.

Times are medians (and maxima) over rounds, in seconds; the load average is printed beside them
(other users share the CPUs). Compare rows measured in one run (docs/benchmarks.md).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

# This folder first on sys.path would shadow the workbench package (benchmarks/workbench.py).
if sys.path and Path(sys.path[0] or ".").resolve() == Path(__file__).resolve().parent:
    sys.path.pop(0)

ROOT = Path(__file__).resolve().parent.parent
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
                 "--disable-background-networking", "--use-angle=swiftshader",
                 "--enable-unsafe-swiftshader"]
ROWS = ("startup", "gates", "export", "replay", "latents", "viser")
GATES_CHECKPOINT = "checkpoints/ml10-cfohlr-s0"
"""The checkpoints are copied to a temporary root; the URL names them by their copies' paths."""
EDITS = ("open the drawer", "press the button from the top", "push the puck to the goal",
         "close the window", "pick up the peg and insert it")
ALL_PLOTS_DRAWN = ("() => { const c = [...document.querySelectorAll('[data-testid=\"stPlotlyChart\"]')];"
                   " return c.length > 1 && c.every(e => e.querySelector('.main-svg')) }")
PLOT_DRAWN = ("() => { const c = document.querySelector('[data-testid=\"stPlotlyChart\"]');"
              " return !!(c && c.querySelector('.main-svg')) }")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """`streamlit run workbench/app.py` (or `script`) on a free loopback port; t0 is its
    start."""

    def __init__(self, log: Path, tree: Path = ROOT, roots: Path | None = None,
                 script: str = "workbench/app.py") -> None:
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        # PYTHONPATH: the tree's own cfohlr and workbench, not the editable install's.
        env = {**os.environ, "CFOHLR_VISER_PORT": str(_free_port()), "PYTHONPATH": str(tree)}
        if roots is not None:
            env["CFOHLR_CHECKPOINT_ROOTS"] = str(roots)
        self._log = open(log, "wb")
        self.t0 = time.perf_counter()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "streamlit", "run", script, "--server.address",
             "127.0.0.1", "--server.port", str(self.port), "--server.headless", "true",
             "--browser.gatherUsageStats", "false"], cwd=tree, env=env, stdout=self._log,
            stderr=subprocess.STDOUT)

    def wait_healthy(self, timeout: float = 120.0) -> float:
        """Seconds from the start until /_stcore/health answers ok."""
        end = time.perf_counter() + timeout
        while time.perf_counter() < end:
            try:
                with urllib.request.urlopen(f"{self.url}/_stcore/health", timeout=2) as r:
                    if r.read() == b"ok":
                        return time.perf_counter() - self.t0
            except OSError:
                pass
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        raise RuntimeError(f"streamlit did not start; its log: {self._log.name}")

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        self._log.close()


def _settled(page) -> None:
    page.wait_for_function(
        "() => { const w = document.querySelector('[data-testid=\"stStatusWidget\"]');"
        " return (!w || !/Running|Stop/.test(w.innerText))"
        " && !document.querySelector('[data-testid=\"stSkeleton\"]') }")


BARE_APP = """import plotly.graph_objects as go
import streamlit as st

st.title("A bare Streamlit app")
st.plotly_chart(go.Figure(go.Scatter(x=[0, 1, 2], y=[0.0, 0.5, 0.4])))
"""
"""The floor of the startup row: what Streamlit and plotly.js take for one title and one
three-point chart, nothing of the workbench's."""


BARE_EDIT_APP = """import streamlit as st

text = st.text_input("Instruction (press Enter to update)", "reach the goal")
st.metric("Total variation", f"{(sum(map(ord, text)) % 997) / 997:.3f}")
"""
"""The floor of the gates row: Enter in a text input -> a metric computed from it, redrawn (one
Streamlit round trip, no figure, no model)."""


def bare_edits(browser, tmp: Path, tree: Path, rounds: int) -> list[float]:
    """gate_edits against BARE_EDIT_APP on a server of its own."""
    app = tmp / "bare_edit_app.py"
    app.write_text(BARE_EDIT_APP)
    server = Server(tmp / "streamlit-bare-edit.log", tree, script=str(app))
    tab = browser.new_page(viewport={"width": 1440, "height": 1000})
    try:
        server.wait_healthy()
        tab.goto(server.url + "/")
        return _edits(tab, rounds)
    finally:
        tab.close()
        server.stop()


def startup(browser, tmp: Path, tree: Path) -> dict[str, float]:
    """One cold start: a new server, a new tab at the Overview (its title drawn, then its first
    plot); then the same for BARE_APP, the floor any Streamlit page with a plotly chart has
    on this machine."""
    bare = tmp / "bare_app.py"
    bare.write_text(BARE_APP)
    out: dict[str, float] = {}
    for name, script, heading in (("", "workbench/app.py", "CFOHLR workbench"),
                                  ("bare_", str(bare), "A bare Streamlit app")):
        tab = browser.new_page(viewport={"width": 1440, "height": 1000})
        server = Server(tmp / f"streamlit-startup-{name or 'app'}.log", tree, script=script)
        try:
            out[f"{name}http_s"] = server.wait_healthy()
            tab.goto(server.url + "/")
            tab.get_by_role("heading", name=heading).first.wait_for(timeout=300_000)
            out[f"{name}title_s"] = time.perf_counter() - server.t0
            tab.wait_for_function(PLOT_DRAWN, timeout=300_000)
            out[f"{name}first_plot_s"] = time.perf_counter() - server.t0
        finally:
            tab.close()
            server.stop()
    return out


def gate_edits(tab, url: str, roots: Path, rounds: int) -> list[float]:
    """Enter on a new instruction -> the total variation shown changes."""
    # An ML10 checkpoint: its gates differ by instruction (an ML1 one's barely do, and a TV
    # shown to 3 decimals may not change).
    tab.goto(url + f"/?page=gates&checkpoint={roots / Path(GATES_CHECKPOINT).name}")
    tab.get_by_role("heading", name="Expert gates").first.wait_for()
    return _edits(tab, rounds)


def _edits(tab, rounds: int) -> list[float]:
    _settled(tab)
    box = tab.get_by_label("Instruction (press Enter to update)")
    metric = tab.locator("[data-testid='stMetric']").filter(has_text="Total variation")
    times = []
    for i in range(rounds):
        before = metric.inner_text()
        # Texts far apart, so that successive ones never show the same TV to 3 decimals.
        box.fill(EDITS[i % len(EDITS)] + f" ({i // len(EDITS) + 1})")
        t0 = time.perf_counter()
        box.press("Enter")
        tab.wait_for_function("([sel, old]) => { const m = [...document.querySelectorAll(sel)]"
                              ".find(e => e.innerText.includes('Total variation'));"
                              " return m && m.innerText !== old }",
                              arg=["[data-testid='stMetric']", before], timeout=120_000)
        times.append(time.perf_counter() - t0)
    return times


def png_exports(tab, url: str, rounds: int) -> list[float]:
    """The Overview chart's PNG button: click -> download finished."""
    tab.goto(url + "/")
    tab.wait_for_function(PLOT_DRAWN, timeout=300_000)
    _settled(tab)
    times = []
    for _ in range(rounds):
        button = tab.get_by_role("button", name="PNG").first
        t0 = time.perf_counter()
        with tab.expect_download(timeout=120_000) as info:
            button.click()
        info.value.path()  # waits for the file
        times.append(time.perf_counter() - t0)
    return times


REPLAY_CHECKPOINT = "checkpoints/ml1-reach-cfohlr-s0"


def _red_fraction(png: bytes) -> float:
    """Share of the pixels that are the Sawyer arm's red, lit or in shade (R > 60 and over 1.6x
    G and B)."""
    import io

    import numpy as np
    from PIL import Image

    a = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    red = (a[..., 0] > 60) & (a[..., 0] > 1.6 * a[..., 1]) & (a[..., 0] > 1.6 * a[..., 2])
    return float(red.mean())


def _until_red(tab, target=None, timeout: float = 300.0) -> None:
    """Wait until a screenshot of `target` (a locator in the tab; None: the tab) shows the arm's
    red over 0.5% of it."""
    shot = (target or tab).screenshot
    end = time.perf_counter() + timeout
    while time.perf_counter() < end and _red_fraction(shot()) <= 0.005:
        tab.wait_for_timeout(250)


def _cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a process so far, all its threads (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _frame_shown(tab) -> int:
    return int(tab.evaluate(
        "() => { const m = [...document.querySelectorAll('[data-testid=\"stMetric\"]')]"
        ".find(m => m.innerText.startsWith('Frame')); "
        "return m ? parseInt(m.innerText.split('\\n').pop()) : -1 }"))


def _playback(tab, value: str) -> None:
    tab.get_by_role("radiogroup", name="Playback").last.get_by_role(
        "radio", name=value, exact=True).click()


def replay_costs(tab, pid: int, seconds: float = 10.0) -> dict[str, float]:
    """On a recorded Replay page: the server's CPU share while the tab sits paused, then while
    it plays at 1x, and how many distinct frames a second the page's readout shows then
    (sampled every 0.1 s; bounded by the player's rerun rate)."""
    _playback(tab, "Pause")
    tab.wait_for_timeout(2000)
    c0, t0 = _cpu_seconds(pid), time.perf_counter()
    tab.wait_for_timeout(seconds * 1000)
    paused = (_cpu_seconds(pid) - c0) / (time.perf_counter() - t0)
    _playback(tab, "Play")
    tab.wait_for_timeout(1000)
    c0, t0, shown = _cpu_seconds(pid), time.perf_counter(), set()
    while time.perf_counter() - t0 < seconds / 2:
        shown.add(_frame_shown(tab))
        tab.wait_for_timeout(100)
    wall = time.perf_counter() - t0
    playing = (_cpu_seconds(pid) - c0) / wall
    _playback(tab, "Pause")
    return {"paused_cpu_share": paused, "playing_cpu_share": playing,
            "readout_updates_per_s": len(shown) / wall}


def replay_record(tab, url: str, roots: Path, rounds: int,
                  pid: int | None = None) -> dict[str, list[float]]:
    """Record on the Replay page (a fresh copy of the checkpoint, so nothing is cached) ->
    the 3-D scene's frame is on the page (canvas_s) -> the arm is drawn in it (arm_s: red
    pixels over 0.5% of the frame's screenshot). With the server's pid, then replay_costs."""
    out: dict[str, list[float]] = {"arrival_to_arm_s": [], "record_to_canvas_s": [],
                                   "record_to_arm_s": []}
    for r in range(rounds):
        # The page's first view, which the checkpoint ships in views/: no Record to press. The
        # first round pays for the server's first torch and Meta-World imports.
        t0 = time.perf_counter()
        tab.goto(url + f"/?page=replay&checkpoint={roots / Path(REPLAY_CHECKPOINT).name}")
        frame = tab.locator("iframe").first
        record = tab.get_by_role("button", name="Record", exact=True)
        frame.or_(record).first.wait_for(timeout=300_000)
        if not record.count():  # a tree whose checkpoint ships no recording: nothing to time
            _until_red(tab, frame)
            out["arrival_to_arm_s"].append(time.perf_counter() - t0)
        tab.goto(url + f"/?page=replay&checkpoint={roots / Path(REPLAY_CHECKPOINT).name}"
                 f"&split=test&task=reach-v3&instance={r + 1}")
        tab.get_by_role("heading", name="Replay").first.wait_for()
        _settled(tab)
        record = tab.get_by_role("button", name="Record", exact=True)
        t0 = time.perf_counter()
        record.click()
        frame = tab.locator("iframe").first
        frame.wait_for(timeout=300_000)
        out["record_to_canvas_s"].append(time.perf_counter() - t0)
        # A screenshot waits for the canvas's next frame: the time is taken when the first one
        # that shows the arm (over 0.5% of the frame) is back, an upper bound by the time a
        # screenshot takes once frames come quickly (0.2-0.5 s here).
        _until_red(tab, frame)
        out["record_to_arm_s"].append(time.perf_counter() - t0)
        if pid is not None:
            for k, v in replay_costs(tab, pid).items():
                out.setdefault(k, []).append(v)
    return out


def viser_scenes(browser, tmp: Path, rounds: int) -> dict[str, list[float]]:
    """The 3-D scene alone, opened in a new tab (no Streamlit): the floor, a ReplayScene (its
    lights, no HDRI, no shadows) with one red box, until the box is drawn (floor_s); then the
    same scene with the Sawyer reach recording loaded, until the arm is drawn (arm_s). Their
    difference is what the recording's meshes cost; the floor is viser's client (its script,
    the WebGL context and shaders in SwiftShader)."""
    from cfohlr import checkpoint as ckpt_io
    from workbench import recordings
    from workbench.replay_scene import ReplayScene

    ck_dir = tmp / "viser-ck"
    shutil.copytree(ROOT / REPLAY_CHECKPOINT, ck_dir, ignore=shutil.ignore_patterns("cache"))
    rec, _ = recordings.record(ckpt_io.load(ck_dir), recordings.ReplayRequest("test:reach-v3/0"))
    out: dict[str, list[float]] = {"floor_s": [], "arm_s": []}
    for _ in range(rounds):
        for name in ("floor_s", "arm_s"):
            scene = ReplayScene("127.0.0.1", _free_port())
            if name == "floor_s":
                scene.server.scene.add_box("/floor-box", color=(200, 30, 30),
                                           dimensions=(0.4, 0.4, 0.4), position=(0.0, 0.0, 0.2))
                scene.server.initial_camera.look_at = (0.0, 0.0, 0.2)  # as close as the arm's
                scene.server.initial_camera.position = (1.1, -0.7, 0.7)
            else:
                scene.load(rec, key="bench")
            tab = browser.new_page(viewport={"width": 900, "height": 460})
            try:
                t0 = time.perf_counter()
                tab.goto(scene.url)
                tab.locator("canvas").first.wait_for(timeout=300_000)
                _until_red(tab)
                out[name].append(time.perf_counter() - t0)
            finally:
                tab.close()
                scene.close()
    return out


def latent_views(tab, url: str, roots: Path, rounds: int) -> dict[str, list[float]]:
    """Latent space on the ML10 checkpoint's copy: arriving at the page (its shipped first view
    in views/) -> the holistic plot drawn (arrival_s); then a cold request (the test split, 3
    per class: nothing on disk) from Collect -> its plot drawn (cold_s)."""
    out: dict[str, list[float]] = {"first_arrival_s": [], "arrival_s": [], "cold_s": []}
    ck = roots / Path(GATES_CHECKPOINT).name
    for r in range(rounds):
        t0 = time.perf_counter()
        tab.goto(url + f"/?page=latents&checkpoint={ck}")
        # The latent views (the page's first chart is the run's belief diagnostics): their
        # scores show with them, then every chart is drawn. Without a view on disk the page
        # waits for Collect, and this row times out.
        tab.get_by_text("Silhouette by category").first.wait_for(timeout=120_000)
        tab.wait_for_function(ALL_PLOTS_DRAWN, timeout=300_000)
        # The first after the server started pays for torch, the checkpoint and the benchmark.
        out["first_arrival_s" if r == 0 else "arrival_s"].append(time.perf_counter() - t0)
        if r == 0:  # one cold collection (then it is cached)
            tab.get_by_role("radiogroup", name="Tasks").get_by_text("test", exact=True).click()
            t0 = time.perf_counter()
            tab.get_by_role("button", name="Collect and show").click()
            # The old view stays on the page while the new one is collected: wait for the
            # collection's box to say it is done, then for the charts.
            tab.get_by_text("along the meta-episodes: done in").first.wait_for(timeout=600_000)
            _settled(tab)
            tab.wait_for_function(ALL_PLOTS_DRAWN, timeout=300_000)
            out["cold_s"].append(time.perf_counter() - t0)
    return out


def _summary(times: list[float]) -> dict[str, float]:
    return {"median": statistics.median(times), "max": max(times), "n": len(times)}


def rows(browser, tmp: Path, tree: Path, which: list[str], rounds: int) -> dict[str, object]:
    """The rows `which` for the source tree `tree`: one cold start, the in-page rows `rounds`
    times (gate edits 4x as many)."""
    result: dict[str, object] = {}
    if "startup" in which:
        result["startup"] = {k: [v] for k, v in startup(browser, tmp, tree).items()}
    if "viser" in which:
        result["viser"] = viser_scenes(browser, tmp, rounds)
    if {"gates", "export", "replay", "latents"} & set(which):
        # Copies of the checkpoints the rows use, without their caches: nothing is recorded yet.
        roots = tmp / f"roots-{len(list(tmp.glob('roots-*')))}"
        for name in (GATES_CHECKPOINT, REPLAY_CHECKPOINT):
            shutil.copytree(tree / name, roots / Path(name).name,
                            ignore=shutil.ignore_patterns("cache"))
        server = Server(tmp / "streamlit.log", tree, roots)
        try:
            server.wait_healthy()
            tab = browser.new_page(viewport={"width": 1440, "height": 1000},
                                   accept_downloads=True)
            tab.set_default_timeout(120_000)
            if "gates" in which:
                result["gate_edit_s"] = gate_edits(tab, server.url, roots, 4 * rounds)
                result["bare_edit_s"] = bare_edits(browser, tmp, tree, 4 * rounds)
            if "export" in which:
                result["png_export_s"] = png_exports(tab, server.url, rounds)
            if "replay" in which:
                result["replay"] = replay_record(tab, server.url, roots, rounds,
                                                 server.proc.pid)
            if "latents" in which:
                result["latents"] = latent_views(tab, server.url, roots, rounds)
            tab.close()
        finally:
            server.stop()
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rows", nargs="+", default=list(ROWS), choices=ROWS)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--tree", nargs="+", type=Path, default=[ROOT],
                        help="source trees to measure (default: this one)")
    parser.add_argument("--json", default=None, help="also write the results here")
    args = parser.parse_args()
    from playwright import sync_api

    tmp = Path(tempfile.mkdtemp(prefix="cfohlr-bench-browser-"))
    times: dict[str, dict[str, list[float]]] = {str(t): {} for t in args.tree}
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        for r in range(args.rounds):  # trees alternate, so that they share the load
            for tree in args.tree:
                # One cold start per round; the in-page rows once (they repeat inside).
                which = [w for w in args.rows if w == "startup" or r == 0]
                got = rows(browser, tmp, tree, which, args.rounds)
                for name, value in got.items():
                    flat = value.items() if isinstance(value, dict) else [("", value)]
                    for sub, ts in flat:
                        times[str(tree)].setdefault((name + " " + sub).strip(), []).extend(ts)
        browser.close()
    load = os.getloadavg()[0]
    result = {"rounds": args.rounds, "load_avg": load,
              "trees": {t: {k: _summary(v) for k, v in rows_.items() if v}
                        for t, rows_ in times.items()}}
    print(f"workbench in a browser, {args.rounds} rounds, load avg {load:.1f}")
    for tree, rows_ in result["trees"].items():
        print(f" {tree}")
        for name, t in rows_.items():
            print(f"  {name:<24} median {t['median']:6.2f} s  max {t['max']:6.2f} s  "
                  f"(n {t['n']})")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
