"""Success of one checkpoint against another on the same episodes: the paired difference with a
95% interval (issue 32: the retrained ML10 cfohlr against the one it replaced).

    .venv/bin/python benchmarks/paired_checkpoints.py checkpoints/ml10-cfohlr-s0 \
        5990be5:checkpoints/ml10-cfohlr-s0 --split train --rollout 2

Each side is a checkpoint folder (its eval.json) or REV:FOLDER, the folder's eval.json at git
revision REV (a checkpoint since replaced), or several of them comma-separated, paired seed by
seed (A1 with B1, A2 with B2): the interval then resamples the pairs too. Episodes are matched
on (task id, evaluation seed); the difference A - B of each episode's success in the rollout is
grouped by task class, and the interval is cfohlr.stats.nested_bootstrap_interval over classes
and their episodes (the report's paired interval). Prints each side's mean over classes and the difference.
"""

from __future__ import annotations

import argparse
import json
import subprocess
from pathlib import Path

import numpy as np

from cfohlr import stats

ROOT = Path(__file__).resolve().parent.parent


def read_eval(spec: str) -> dict:
    """eval.json of a folder, or of REV:FOLDER at git revision REV."""
    if ":" in spec and not Path(spec).exists():
        rev, folder = spec.split(":", 1)
        text = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:{folder.rstrip('/')}/eval.json"],
                              check=True, capture_output=True, text=True).stdout
        return json.loads(text)
    return json.loads((Path(spec) / "eval.json").read_text())


def episodes(report: dict, split: str, rollout: int) -> dict[tuple[str, int], float]:
    """{(task id, seed): success in the rollout} of one split."""
    ep = (report.get("episodes") or {}).get(split)
    if ep is None:
        raise SystemExit(f"{report['checkpoint']['path']}: eval.json keeps no {split} episodes "
                         f"(evaluate it with --split {split})")
    return {(t, int(s)): float(x[rollout - 1])
            for t, s, x in zip(ep["task_id"], ep["seed"], ep["success"], strict=True)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("a", help="checkpoint folder, or REV:FOLDER")
    parser.add_argument("b", help="checkpoint folder, or REV:FOLDER")
    parser.add_argument("--split", default="train", choices=["train", "test"])
    parser.add_argument("--rollout", type=int, default=2)
    args = parser.parse_args()
    a_specs, b_specs = args.a.split(","), args.b.split(",")
    if len(a_specs) != len(b_specs):
        raise SystemExit("A and B need as many checkpoints each (comma-separated, seed by seed)")
    runs, means_a, means_b, n_pairs = [], [], [], 0
    for sa, sb in zip(a_specs, b_specs, strict=True):
        a, b = (episodes(read_eval(s), args.split, args.rollout) for s in (sa, sb))
        shared = [k for k in a if k in b]
        if not shared:
            raise SystemExit(f"no episode (task id, seed) is in both {sa} and {sb}")
        classes = list(dict.fromkeys(k[0].split("/")[0] for k in shared))
        runs.append([np.array([a[k] - b[k] for k in shared if k[0].split("/")[0] == c])
                     for c in classes])
        means_a.append(np.mean([np.mean([a[k] for k in shared if k[0].split("/")[0] == c])
                                for c in classes]))
        means_b.append(np.mean([np.mean([b[k] for k in shared if k[0].split("/")[0] == c])
                                for c in classes]))
        n_pairs += len(shared)
    ci = stats.nested_bootstrap_interval(runs)
    print(f"{args.split} split, rollout {args.rollout}, {n_pairs} paired episodes in {len(runs)} "
          "pair(s) of checkpoints (mean over classes, then over pairs):")
    print(f"  A {args.a}: {100 * np.mean(means_a):.1f}%")
    print(f"  B {args.b}: {100 * np.mean(means_b):.1f}%")
    level = "pairs, classes and episodes" if len(runs) > 1 else "classes and episodes"
    print(f"  A - B: {100 * ci.estimate:+.1f} points, 95% interval [{100 * ci.low:+.1f}, "
          f"{100 * ci.high:+.1f}] (nested bootstrap over {level})")


if __name__ == "__main__":
    main()
