"""Server-side speed of the workbench (streamlit.testing.v1.AppTest: one script run, no browser),
with a random-weights cfohlr checkpoint (speed does not depend on what the weights learned).

    switch   a page switch with its data cached (latents collected, episode recorded, eval.json
             present): the time of the script run of each page, after one warm-up visit
    gates    an edit of the instruction on the Expert gates page (a new, uncached text) until the
             updated gate chart is sent

Other users share the CPUs: timings are medians (and maxima) of --rounds runs.

    .venv/bin/python benchmarks/workbench.py [--preset ml10] [--rounds 5] [--goals 2]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

# This file is named workbench.py: its folder first on sys.path would shadow the workbench package.
if sys.path and Path(sys.path[0] or ".").resolve() == Path(__file__).resolve().parent:
    sys.path.pop(0)

ROOT = Path(__file__).resolve().parent.parent
PAGES = ("overview", "latents", "gates", "replay", "evaluation", "training")


def random_checkpoint(folder: Path, preset_name: str) -> Path:
    from cfohlr import checkpoint as ckpt_io
    from cfohlr.config import preset
    from cfohlr.models.factory import build_modules
    from cfohlr.tasks import load_benchmark

    cfg = dataclasses.replace(preset(preset_name), variant="cfohlr")
    bench = load_benchmark(cfg.env)
    torch.manual_seed(0)
    k = cfg.n_components_for(len(bench.train_classes))
    sizes = {"obs_dim": 39, "act_dim": 4, "instr_dim": 384, "n_components": k}
    agent, obs_rms, scaler = build_modules(cfg, **sizes)
    meta = {**sizes, "variant": cfg.variant, "benchmark": bench.name, "seed": 0, "iteration": 0,
            "env_steps": 0, "wall_time_s": 0.0}
    path = ckpt_io.save(folder / f"{preset_name}-random" / "checkpoint", cfg, meta, agent,
                        obs_rms, scaler)
    rows = ["iteration,env_steps,success_r1,success_r2,success_max,return_r1,return_r2"]
    rows += [f"{i},{i * cfg.steps_per_iter},0.1,0.2,0.2,100,120" for i in range(1, 201)]
    (path.parent / "progress.csv").write_text("\n".join(rows) + "\n")
    return path


def timed_run(at, times: list[float]) -> None:
    t0 = time.perf_counter()
    at.run()
    times.append(time.perf_counter() - t0)
    if at.exception:
        raise RuntimeError(at.exception[0].message)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="ml10", choices=("smoke", "ml1", "ml10"))
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--goals", type=int, default=2, help="latents: instances per class")
    parser.add_argument("--json", default=None, help="also write the results here")
    args = parser.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="cfohlr-bench-workbench-"))
    ck_path = random_checkpoint(tmp, args.preset)
    os.environ["CFOHLR_CHECKPOINT_ROOTS"] = str(tmp)
    os.environ["CFOHLR_RUNS_DIR"] = str(tmp / "runs")
    os.environ["CFOHLR_VISER_PORT"] = "0"

    from streamlit.testing.v1 import AppTest

    from cfohlr import checkpoint as ckpt_io
    from cfohlr.evaluate import evaluate_checkpoint

    t0 = time.perf_counter()
    evaluate_checkpoint(ckpt_io.load(ck_path), goals=1, progress=False)
    print(f"setup: eval.json written in {time.perf_counter() - t0:.1f} s")

    at = AppTest.from_file(str(ROOT / "workbench" / "app.py"), default_timeout=1800)
    t0 = time.perf_counter()
    at.run()
    at.switch_page("../pages/latents.py").run()
    at.number_input[0].set_value(args.goals)
    next(b for b in at.button if b.label == "Collect and show").click().run()
    at.switch_page("../pages/replay.py").run()
    next(b for b in at.button if b.label == "Record").click().run()
    for page in PAGES:  # warm-up: first visits load the sentence model, build t-SNE, ...
        at.switch_page(f"../pages/{page}.py").run()
    print(f"setup: latents, recording and first visits in {time.perf_counter() - t0:.1f} s")

    switch: dict[str, list[float]] = {p: [] for p in PAGES}
    for _ in range(args.rounds):
        for page in PAGES:
            at.switch_page(f"../pages/{page}.py")
            timed_run(at, switch[page])

    at.switch_page("../pages/gates.py").run()
    edits: list[float] = []
    for i in range(args.rounds * 4):
        at.text_input[0].input(f"push the puck {i} cm to the left of the goal")
        timed_run(at, edits)
    tv = next(m.value for m in at.metric if m.label.startswith("Total variation"))

    result = {"preset": args.preset, "rounds": args.rounds, "load_avg": os.getloadavg()[0],
              "switch_s": {p: {"median": statistics.median(t), "max": max(t)}
                           for p, t in switch.items()},
              "gate_edit_s": {"median": statistics.median(edits), "max": max(edits),
                              "n": len(edits), "last_total_variation": tv}}
    print(f"{args.preset} checkpoint, {args.rounds} rounds, load avg {result['load_avg']:.1f}")
    for page, t in result["switch_s"].items():
        print(f"  switch to {page:<11} median {1000 * t['median']:6.0f} ms  max "
              f"{1000 * t['max']:6.0f} ms")
    g = result["gate_edit_s"]
    print(f"  gate edit            median {1000 * g['median']:6.0f} ms  max "
          f"{1000 * g['max']:6.0f} ms  ({g['n']} edits)")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    from workbench.replay_scene import close_all

    close_all()


if __name__ == "__main__":
    main()
