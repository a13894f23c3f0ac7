"""Seconds to export a recorded meta-episode as a GIF (the Replay page's "Render video"): the
episode run again with offscreen rendering of every 4th frame (251 frames of 320 x 240 for
2 x 500 steps), then the file written. Timed by workbench.recordings.render_video itself, from a
fresh cache each round, for each source tree given (an older commit's worktree for a before),
the trees alternating round by round so that they share the machine's load.

    .venv/bin/python benchmarks/video_export.py [--checkpoint checkpoints/ml1-reach-cfohlr-s0]
        [--tree DIR ...] [--quality fast full] [--rounds 3] [--every 4] [--exports 1]

A tree whose render_video has no quality argument (before it existed) renders at full quality.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

CHILD = r"""
import inspect, json, shutil, sys, tempfile, time
from pathlib import Path
from cfohlr import checkpoint as ckpt_io
from workbench import recordings
src, every, quality, n = sys.argv[1], int(sys.argv[2]), sys.argv[3], int(sys.argv[4])
tmp = Path(tempfile.mkdtemp()) / "ck"
shutil.copytree(src, tmp, ignore=shutil.ignore_patterns("cache", "optim.pt", "vae_buffer*"))
ck = ckpt_io.load(tmp, device="cpu")
kw = {"quality": quality} if "quality" in inspect.signature(recordings.render_video).parameters \
    else {}
if not kw and quality != "full":  # a tree from before the choice renders at full quality only
    print(json.dumps({"skipped": True}))
    sys.exit(0)
seconds = []
for i in range(n):  # instance i of the class; the first export of the process, then later ones
    task = f"test:{ck.cfg.env.ml1_class}/{i}" if ck.cfg.env.benchmark == "ml1" else None
    request = recordings.ReplayRequest(task or f"train:reach-v3/{i}", None, True, None)
    recordings.record(ck, request)  # the page records before it exports; not timed
    t0 = time.perf_counter()
    file = recordings.render_video(ck, [request], "gif", every, **kw)
    seconds.append(time.perf_counter() - t0)
print(json.dumps({"s": seconds[0], "later_s": seconds[1:], "bytes": file.stat().st_size,
                  "quality": kw.get("quality", "full")}))
shutil.rmtree(tmp.parent)
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", default=str(ROOT / "checkpoints" / "ml1-reach-cfohlr-s0"))
    parser.add_argument("--tree", nargs="+", type=Path, default=[ROOT])
    parser.add_argument("--quality", nargs="+", default=["fast", "full"])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--every", type=int, default=4)
    parser.add_argument("--exports", type=int, default=1,
                        help="exports per process (other instances): the first pays for the "
                             "renderer's start, the later ones are what a workbench that has "
                             "exported before waits")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
           "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1"}
    times: dict[str, list[float]] = {}
    for _ in range(args.rounds):
        for tree in args.tree:
            for quality in args.quality:
                out = subprocess.run([sys.executable, "-c", CHILD, args.checkpoint,
                                      str(args.every), quality, str(args.exports)], cwd=tree,
                                     capture_output=True,
                                     text=True, env={**env, "PYTHONPATH": str(tree)}, timeout=900)
                if out.returncode != 0:
                    raise SystemExit(f"{tree}: {out.stderr[-1500:]}")
                got = json.loads(out.stdout.strip().splitlines()[-1])
                if got.get("skipped"):
                    continue
                times.setdefault(f"{tree} {got['quality']}", []).append(got["s"])
                if got.get("later_s"):
                    times.setdefault(f"{tree} {got['quality']} later", []).extend(got["later_s"])
    load = os.getloadavg()[0]
    print(f"GIF export, every {args.every}th frame, {args.rounds} rounds, load avg {load:.1f}")
    for name, ts in times.items():
        print(f"  {name:<40} median {statistics.median(ts):6.1f} s  max {max(ts):6.1f} s")
    if args.json:
        Path(args.json).write_text(json.dumps({"load_avg": load, "times_s": times}, indent=1))


if __name__ == "__main__":
    main()
